"""What the refinement could reach with more than it is given: oracle runs on benchmark cases that split a
failure into what the representation cannot hold, what the objective pulls away from, and what the one
input view does not show (docs/refinement.md, "Oracle runs").

    .venv/bin/python tests/benchmarks/oracle_bounds.py --cases arms_against,legs_together,torus-wave \
        [--modes fit,truth_start,views4] [--overrides '{"nodes": 128}'] [--out out/oracle.json]

Modes (each with the benchmark's protocol otherwise: front view at 256 px, metrics of refine.benchmark):

- ``input``: the default refinement from the raw frames (the benchmark's ``refined``), for comparison;
- ``fit``: no optimisation; the deformation graph's start (node-wise rigid fits, as the refinement starts
  with) fitted to the ground-truth frames: the best the graph holds before any loss is seen;
- ``truth_start``: the refinement started from the ground-truth frames instead of the raw ones: where its
  objective (the input view plus the regularisers) pulls the truth;
- ``views4``: the refinement from the raw frames with the ground truth rendered from the three other
  orthogonal views added as input views (their IoU is then no longer "unseen"; it is printed as
  ``iou_other``): what the single view hides.

About 2 min per case for ``input`` and ``truth_start``, 8-9 min for ``views4``, seconds for ``fit``.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from feedforward import metrics
from refine import benchmark as B
from refine.graph import DeformationGraph
from refine.optimize import RefineConfig, Refiner, View
from render.camera import default_camera, orthogonal_views
from render.renderer import RenderConfig, Renderer

MODES = ("input", "fit", "truth_start", "views4")


def graph_fit(refiner: Refiner, frames: np.ndarray) -> np.ndarray:
    """The refinement's starting deformation (anchor ``rest``: node-wise rigid fits) for ``frames`` [T, V, 3]
    of the file's vertices, expanded back to them; frame 0 stays the reference mesh."""
    cfg = refiner.config
    welded = refiner.weld.reduce(frames.astype(np.float32))
    model = DeformationGraph(refiner.graph_weights(cfg.crease), len(welded), len(refiner._rest), cfg.residuals,
                             cfg.anchor, refiner._rest, welded, cfg.keyframe_every)
    fitted = Refiner._frames(model, welded, np.arange(1, len(welded)))
    return refiner.weld.expand(fitted)


def run(case: B.BenchmarkCase, mode: str, overrides: dict) -> tuple[np.ndarray, list]:
    gt = case.gt
    refiner = Refiner(gt.vertices[0], gt.faces, gt.colors, RefineConfig(**overrides))
    if mode == "fit":
        return graph_fit(refiner, gt.vertices), []
    size = case.video.shape[1]
    cameras = orthogonal_views(default_camera(size, size))
    views = [View(cameras[0], case.video, case.masks)]
    start = np.asarray(B.raw_method(case), np.float32)
    if mode == "truth_start":
        start = gt.vertices.astype(np.float32)
    elif mode == "views4":
        renderer = Renderer(gt.faces, gt.colors, RenderConfig(spp=4))
        for camera in cameras[1:]:
            rgb, alpha = renderer.render_numpy(gt.vertices, camera)
            views.append(View(camera, rgb[:, 0], alpha[:, 0]))
    result = refiner.refine(start, views)
    return np.asarray(result.vertices, np.float32), [(round(s["input_iou"], 3), s["kept"]) for s in result.stages]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", required=True, help="comma-separated case name parts (as mesh4d-benchmark)")
    parser.add_argument("--modes", default="fit,truth_start,views4", help=f"comma-separated, from {', '.join(MODES)}")
    parser.add_argument("--overrides", default="{}", help="RefineConfig overrides as JSON")
    parser.add_argument("--out", type=Path, help="write the rows as JSON")
    args = parser.parse_args()
    modes = args.modes.split(",")
    if unknown := sorted(set(modes) - set(MODES)):
        parser.error(f"unknown modes {unknown}; choose from {', '.join(MODES)}")
    torch.set_flush_denormal(True)
    overrides = json.loads(args.overrides)
    rows = []
    for name, build in B.cases(256, B.DEFAULT_ASSETS_DIR, only=args.cases.split(",")):
        case = build()
        for mode in modes:
            start = time.perf_counter()
            pred, stages = run(case, mode, overrides)
            seconds = time.perf_counter() - start
            m = B.evaluate(case, pred, 256, metrics.CHAMFER_SAMPLES)
            if mode == "views4":
                m["iou_other"] = m.pop("iou_unseen")
            rows.append({"asset": case.name, "mode": mode, "overrides": overrides, "seconds": seconds,
                         "metrics": m, "stages": stages})
            shown = {k: round(float(m[k]), 4) for k in ("cd", "iou_unseen", "iou_other", "iou_input",
                                                        "edge_distortion", "stuck_traj_l2") if k in m}
            print(case.name, mode, overrides or "", shown, f"s {seconds:.0f}", stages, flush=True)
            if args.out:
                args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
