"""Where a checkpoint's raw error lies on the benchmark's held-out and real clips (docs/network.md, "The
rigid-loss checkpoint"): per case, the Rec MSE of the network and of the static mesh, and the rest pose moved
by the truth's best per-frame translation and rigid motion (what a perfect pose head would give), then the
mean angle and translation of the truth's rigid motion against the error of the prediction's (both fitted by
Procrustes to the rest pose), the translation error split into depth (along the input camera's axis) and
across it.

``--set dev`` uses other clips of the held-out families instead: the benchmark's procedural held-out configs
with the seed plus 100 and the yaw plus 45 degrees (not benchmark cases; for looking at a run without
choosing on the benchmark). ``--no-depth`` zeroes the depth of the pose head's translation at inference;
``--pose-correction`` corrects the network's frames by feedforward/pose.py (default settings), on the
full-size input view, with ``--pose-settings '{"field": value}'`` changing its settings.

    .venv/bin/python tests/benchmarks/pose_errors.py --checkpoint feedforward/checkpoints/motion_rigid.safetensors
"""

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from feedforward import metrics
from feedforward.model import MotionNetwork
from feedforward.pose import PoseCorrection
from feedforward.predict import SHIPPED_CHECKPOINT, MotionPredictor
from refine import benchmark as B
from regularizers.arap import rotation_from_covariance


def fit(ref: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The best rigid motion (Procrustes): rotation R and translation t with R (ref - c) + c + t ~ target, c
    the centroid of ``ref``. [N, 3] each."""
    a, b = ref - ref.mean(0), target - target.mean(0)
    rot = rotation_from_covariance(torch.from_numpy((a.T @ b).astype(np.float64)), 1e-12).numpy()
    return rot, target.mean(0) - ref.mean(0)


def rigid(ref: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``ref`` moved by its best rigid motion onto ``target``."""
    rot, shift = fit(ref, target)
    return (ref - ref.mean(0)) @ rot.T + ref.mean(0) + shift


def angle(rot: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1))))


def cases(which: str, size: int, assets: Path):
    if which == "benchmark":
        for name, build in B.cases(size, assets):
            yield name, build
        return
    for config, subsets in B.evaluation_configs():
        if any(s.startswith("held_out") for s in subsets):
            c = replace(config, seed=config.seed + 100, yaw_deg=(config.yaw_deg + 45) % 360)
            yield f"{c.family}-{c.motion}-{c.seed}", (lambda c=c, s=subsets: B.procedural_case(c, s, size))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--set", choices=("benchmark", "dev"), default="benchmark")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--assets", default=str(B.DEFAULT_ASSETS_DIR))
    p.add_argument("--no-depth", action="store_true")
    p.add_argument("--pose-correction", action="store_true")
    p.add_argument("--pose-settings", default="{}", help="JSON object of PoseCorrection fields, with --pose-correction")
    args = p.parse_args()
    correction = PoseCorrection(**json.loads(args.pose_settings)) if args.pose_correction else None
    predictor = MotionPredictor.from_checkpoint(args.checkpoint, pose_correction=correction)
    if args.no_depth:  # the same weights with the pose head's depth held at 0 (NetworkConfig.pose_depth)
        model = MotionNetwork(replace(predictor.model.config, pose_depth=False))
        model.load_state_dict(predictor.model.state_dict())
        predictor = MotionPredictor(model, pose_correction=correction)
    held = {k: [] for k in ("raw", "static", "translation", "rigid")}
    print(f"{'case':28s} {'raw':>8s} {'static':>8s} {'transl.':>8s} {'rigid':>8s} | rotation: true, error (deg) |"
          f" translation: true, error, depth error, across")
    for name, build in cases(args.set, args.size, Path(args.assets)):
        case = build()
        if "sticking" in case.subsets:
            continue
        gt = case.gt.vertices
        rest = gt[0]
        pred = predictor.predict_normalized(case.video, rest, case.gt.faces, case.gt.colors)
        rows = {"raw": pred, "static": np.repeat(rest[None], len(gt), 0),
                "translation": rest[None] + (gt.mean(1) - rest.mean(0))[:, None],
                "rigid": np.stack([rigid(rest, g) for g in gt])}
        rec = {k: metrics.trajectory_errors(v, gt)["rec_mse"] for k, v in rows.items()}
        if any(s.startswith("held_out") for s in case.subsets):
            for k in held:
                held[k].append(rec[k])
        stats = []
        for t in range(1, len(gt)):
            r_true, t_true = fit(rest, gt[t])
            r_pred, t_pred = fit(rest, pred[t])
            err = t_pred - t_true
            stats.append((angle(r_true), angle(r_pred @ r_true.T), np.linalg.norm(t_true), np.linalg.norm(err),
                          abs(err[2]), np.linalg.norm(err[:2])))
        s = np.mean(stats, axis=0)
        print(f"{name:28s} {rec['raw']:8.5f} {rec['static']:8.5f} {rec['translation']:8.5f} {rec['rigid']:8.5f} |"
              f" {s[0]:5.1f} {s[1]:5.1f} | {s[2]:.3f} {s[3]:.3f} {s[4]:.3f} {s[5]:.3f}", flush=True)
    print("held-out mean: " + ", ".join(f"{k} {np.mean(v):.5f}" for k, v in held.items()))


if __name__ == "__main__":
    main()
