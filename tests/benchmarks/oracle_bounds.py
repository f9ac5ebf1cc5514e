"""Oracle runs on benchmark cases: the refinement's start, objective and input given more than the product
has, one at a time, to split a failure into what the graph's start misses, where the objective takes a
start near the truth, and what the one input view hides (docs/refinement.md, "Oracle runs").

    .venv/bin/python tests/benchmarks/oracle_bounds.py --cases arms_against,legs_together,torus-wave \
        [--modes fit,truth_start,views4] [--overrides '{"nodes": 128}'] [--out out/oracle.json [--append]]

Modes (each with the benchmark's protocol otherwise: front view at 256 px, metrics of refine.benchmark):

- ``input``: the refinement from the raw frames (the benchmark's ``refined`` with the overrides);
- ``fit``: no optimisation. The graph's rigid start (with ``anchor="rest"``, node-wise rigid fits blended
  by the graph weights, as the refinement starts) fitted to the ground-truth frames. Not the best the
  graph could hold (the per-vertex residuals could hold anything): an upper bound on that error;
- ``truth_start``: the refinement given the ground-truth frames in place of the raw ones. It starts from
  the ``fit`` row, and the terms measured from the given frames (the Laplacian of the correction, the
  prior, the depth term) then measure from the truth: where the objective takes a start near the truth;
- ``views4``: the refinement from the raw frames with the ground truth rendered from the three other
  orthogonal views added as input views (float renders, not quantised to 8 bits as the input clip is;
  the escalation then judges the mean IoU over all four views). Their IoU is printed as ``iou_other``,
  not ``iou_unseen``: what the single view hides.

``--out`` rewrites the file on each run unless ``--append``. About 2 min per case for ``input`` and
``truth_start``, 6-9 min for ``views4``, seconds for ``fit``.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from feedforward import metrics
from refine import benchmark as B
from refine.optimize import RefineConfig, Refiner, View
from render.camera import default_camera, orthogonal_views
from render.renderer import RenderConfig, Renderer

MODES = ("input", "fit", "truth_start", "views4")


def graph_fit(refiner: Refiner, frames: np.ndarray) -> np.ndarray:
    """The refinement's starting deformation (``anchor="rest"``: node-wise rigid fits, no correction yet) for
    ``frames`` of the file's vertices, expanded back to them; frame 0 stays the reference mesh unless
    ``refine_frame0``. Shape: [T, V, 3] -> [T, V, 3]."""
    cfg = refiner.config
    if cfg.anchor != "rest":
        raise ValueError(f"fit needs anchor='rest' (with {cfg.anchor!r} the start is the given frames themselves)")
    welded = refiner.weld.reduce(frames.astype(np.float32))
    model = refiner.deformation_graph(welded)
    fitted = Refiner._frames(model, welded, np.arange(0 if cfg.refine_frame0 else 1, len(welded)))
    return refiner.weld.expand(fitted)


def run(case: B.BenchmarkCase, mode: str, overrides: dict) -> tuple[np.ndarray, list]:
    """One oracle run (see the module docstring): the predicted frames [T, V, 3] and, per refinement
    stage, (input-view IoU, kept)."""
    gt = case.gt
    refiner = Refiner(gt.vertices[0], gt.faces, gt.colors, RefineConfig(**overrides))
    if mode == "fit":
        return graph_fit(refiner, gt.vertices), []
    size = case.video.shape[1]
    cameras = orthogonal_views(default_camera(size, size))
    views = [View(cameras[0], case.video, case.masks)]
    if mode == "truth_start":
        start = gt.vertices.astype(np.float32)
    else:
        start = np.asarray(B.raw_method(case), np.float32)
    if mode == "views4":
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
    parser.add_argument("--append", action="store_true", help="add the rows to those already in --out")
    args = parser.parse_args()
    modes = args.modes.split(",")
    if unknown := sorted(set(modes) - set(MODES)):
        parser.error(f"unknown modes {unknown}; choose from {', '.join(MODES)}")
    torch.set_flush_denormal(True)
    overrides = json.loads(args.overrides)
    if "fit" in modes and overrides.get("anchor", "rest") != "rest":
        parser.error("mode fit needs anchor 'rest' (with another anchor the start is the given frames themselves)")
    rows = json.loads(args.out.read_text()) if args.append and args.out and args.out.exists() else []
    for _, build in B.cases(256, B.DEFAULT_ASSETS_DIR, only=args.cases.split(",")):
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
