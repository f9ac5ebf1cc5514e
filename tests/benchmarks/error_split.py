"""Where is the error? For benchmark cases, the static, raw and refined frames against the ground truth:
the squared error (Rec MSE) before and after removing each frame's best rigid motion (Procrustes), the
centroid's error along the input camera's axis (depth) and across it, its motion towards the camera, the
per-vertex error along the view rays and across them (root mean square), and the same split for the
stuck parts of the sticking cases (per part). ``--chamfer N``: also each method's CD (the benchmark's, on N
samples) as it is, with each frame moved along the line of sight to its centroid until the centroid's depth is the
truth's (``depth oracle``: what a perfect per-frame depth would give), with the centroid moved onto the truth's
(``centroid oracle``), and with each frame's best rigid motion removed (``rigid oracle``).

    python tests/benchmarks/error_split.py --cases torus-wave,arms_against [--save DIR] [--overrides '{"crease": 0}']
        [--chamfer 20000]

Runs the shipped network and the default refinement on each case (about 2-3 minutes per case on 2
cores); ``--save`` keeps the frames as DIR/CASE.npz. Figures in docs/refinement.md ("Torus wave and
raised arms", measured with the plain graph of that date: ``--overrides '{"crease": 0}'``; and, with ``--chamfer``,
"Where the refined error is: each frame's depth")."""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from feedforward import metrics
from feedforward.data.procedural import generate
from refine.benchmark import DEFAULT_ASSETS_DIR, cases, evaluation_configs, raw_method, refine_method, static_method
from regularizers.arap import rotation_from_covariance
from render.camera import default_camera


def procrustes(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a`` [V, 3] moved by the rotation and translation that best map it onto ``b`` (the ARAP
    regulariser's Procrustes: no reflection)."""
    ca, cb = a.mean(0), b.mean(0)
    rot = rotation_from_covariance(torch.from_numpy((a - ca).T @ (b - cb)), 1e-12).numpy()
    return (a - ca) @ rot.T + cb


def split(pred: np.ndarray, gt: np.ndarray, position: np.ndarray, axis: np.ndarray, mask=None) -> dict:
    """Error figures of ``pred`` against ``gt`` [T, V, 3] for a camera at ``position`` [3] looking along the
    unit vector ``axis`` [3], over all vertices or the vertices of ``mask`` [V] (bool). ``l2``: the mean
    distance; ``ray_rms`` / ``across_rms``: root-mean-square error along the view rays / across them."""
    err = pred - gt
    ray = gt - position
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    along = (err * ray).sum(-1)
    across = err - along[..., None] * ray
    m = slice(None) if mask is None else mask
    row = {"l2": float(np.linalg.norm(err[:, m], axis=-1).mean()),
           "ray_rms": float(np.sqrt((along[:, m] ** 2).mean())),
           "across_rms": float(np.sqrt((across[:, m] ** 2).sum(-1).mean())),
           "gt_motion": float(np.linalg.norm(gt[:, m] - gt[:1, m], axis=-1).mean())}
    if mask is None:
        row["rec_mse"] = float((err ** 2).sum(-1).mean())
        row["rec_mse_rigid_removed"] = float(np.mean([((procrustes(p, g) - g) ** 2).sum(-1).mean()
                                                      for p, g in zip(pred, gt)]))
        c = pred.mean(1) - gt.mean(1)
        depth = c @ axis
        row["centroid_depth_rms"] = float(np.sqrt((depth ** 2).mean()))
        row["centroid_across_rms"] = float(np.sqrt(((c - depth[:, None] * axis) ** 2).sum(-1).mean()))
        row["centroid_towards_camera"] = -(pred.mean(1) - pred[:1].mean(1)) @ axis  # [T]
    return row


def depth_oracle(pred: np.ndarray, gt: np.ndarray, position: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``pred`` [T, V, 3] with each frame moved along the line of sight from ``position`` to its centroid until the
    centroid's depth (along the camera's unit ``axis``) is ``gt``'s: the centroid keeps its image position."""
    centre = pred.mean(1)
    ray = centre - position
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    shift = ((gt.mean(1) - centre) @ axis) / (ray @ axis)  # along the ray, as far as the depth error
    return pred + (shift[:, None] * ray)[:, None]


def chamfer_split(pred: np.ndarray, gt: np.ndarray, faces: np.ndarray, position: np.ndarray, axis: np.ndarray,
                  samples: int) -> dict:
    """The benchmark's CD (mean over frames) of ``pred`` against ``gt`` [T, V, 3], as it is and with three oracles:
    the truth's centroid depth, its centroid, and each frame's best rigid motion."""
    cd = lambda p: float(metrics.sequence_chamfer(p, faces, gt, faces, samples=samples)["cd"].mean())
    return {"cd": cd(pred), "depth_oracle": cd(depth_oracle(pred, gt, position, axis)),
            "centroid_oracle": cd(pred + (gt.mean(1) - pred.mean(1))[:, None]),
            "rigid_oracle": cd(np.stack([procrustes(p, g) for p, g in zip(pred, gt)]))}


def _towards(values: np.ndarray) -> str:
    """A centroid's motion towards the camera [T]: its range over all frames, and every 4th frame."""
    return (f"min {values.min():+.4f} max {values.max():+.4f}; every 4th frame "
            f"{[round(float(x), 4) for x in values[::4]]}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", required=True, help="comma-separated substrings of benchmark case names")
    parser.add_argument("--save", type=Path, help="folder for the frames (CASE.npz)")
    parser.add_argument("--overrides", default="{}", help="RefineConfig fields of the refinement, as JSON")
    parser.add_argument("--chamfer", type=int, default=0, metavar="N",
                        help="also each method's CD on N samples, as it is and with the depth, centroid and rigid oracles")
    args = parser.parse_args()
    overrides = json.loads(args.overrides)
    configs = {f"{c.family}-{c.motion}-{c.seed}": c for c, _ in evaluation_configs()}
    for name, build in cases(256, DEFAULT_ASSETS_DIR, only=args.cases.split(",")):
        case = build()
        gt = np.asarray(case.gt.vertices, np.float64)
        size = case.video.shape[1]
        camera = default_camera(size, size)
        position = np.asarray(camera.position, np.float64)
        axis = np.asarray(camera.target, np.float64) - position
        axis /= np.linalg.norm(axis)
        preds = {"static": static_method(case), "raw": raw_method(case), "refined": refine_method(overrides)(case)}
        print(f"== {name}  (input mask area relative to frame 0: max "
              f"{(case.masks.reshape(len(case.masks), -1).mean(1) / case.masks[0].mean()).max():.2f})")
        print(f"   ground truth centroid towards the camera: {_towards(-(gt.mean(1) - gt[:1].mean(1)) @ axis)}")
        asset = generate(configs[name]) if case.stuck.any() and name in configs else None
        for method, pred in preds.items():
            pred = np.asarray(pred, np.float64)
            row = split(pred, gt, position, axis)
            print(f"   {method:8s} Rec MSE {row['rec_mse']:.5f} (per-frame rigid motion removed {row['rec_mse_rigid_removed']:.5f})"
                  f"  centroid error: depth {row['centroid_depth_rms']:.4f} across {row['centroid_across_rms']:.4f}"
                  f"  vertices: along rays {row['ray_rms']:.4f} across {row['across_rms']:.4f}")
            if args.chamfer:
                c = chamfer_split(pred, gt, case.gt.faces, position, axis, args.chamfer)
                print(f"   {'':8s} CD {c['cd']:.4f}, depth oracle {c['depth_oracle']:.4f}, centroid oracle "
                      f"{c['centroid_oracle']:.4f}, rigid oracle {c['rigid_oracle']:.4f}")
            if method != "static":
                print(f"   {'':8s} centroid towards the camera: {_towards(row['centroid_towards_camera'])}")
            if asset is not None:
                for i, part in enumerate(asset.part_names):
                    mask = (asset.parts == i) & case.stuck
                    if mask.sum() >= 20:
                        p = split(pred, gt, position, axis, mask)
                        print(f"   {'':8s} stuck part {part:10s} ({mask.sum()} vertices): mean L2 {p['l2']:.4f}, rms along rays"
                              f" {p['ray_rms']:.4f} across {p['across_rms']:.4f} (ground-truth motion, mean L2 {p['gt_motion']:.4f})")
        if args.save:
            args.save.mkdir(parents=True, exist_ok=True)
            np.savez(args.save / (name.replace(":", "_") + ".npz"), gt=gt, faces=case.gt.faces, **{k: np.asarray(v) for k, v in preds.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
