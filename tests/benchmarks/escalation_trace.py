"""The escalated (wider) refinement's input-view silhouette IoU every few steps, on benchmark cases: the
measurement behind ``RefineConfig.escalate_trial`` (docs/refinement.md).

    .venv/bin/python tests/benchmarks/escalation_trace.py --cases wings,Fox.glb:Walk --out out/trace.json

Runs only the wider run (keyframes, learning rates x ``escalate_lr_scale``) from the raw frames, with the
trial check off, and prints one line per probe: case, steps, input IoU, seconds.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from refine import benchmark as B
from refine.optimize import RefineConfig, Refiner, View, deterministic_torch
from render.camera import default_camera


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", required=True, help="comma-separated case name parts (as mesh4d-benchmark)")
    parser.add_argument("--every", type=int, default=20, help="steps between probes")
    parser.add_argument("--iters", type=int, default=RefineConfig.iters, help="steps of the wider run")
    parser.add_argument("--seeds", default="0", help="comma-separated RefineConfig seeds: one wider run per case and seed")
    parser.add_argument("--deterministic", action=argparse.BooleanOptionalAction, default=True,
                        help="RefineConfig.deterministic (default on, as in the command)")
    parser.add_argument("--out", type=Path, help="write the probes as JSON")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    with deterministic_torch(args.deterministic):  # as Refiner.refine does (this script calls _optimize)
        trace(args)


def trace(args) -> None:
    out = {}
    for name, seed in [(n, int(s)) for n in args.cases.split(",") for s in args.seeds.split(",")]:
        wider = RefineConfig(iters=args.iters, seed=seed, deterministic=args.deterministic).escalated()
        for case_name, build in B.cases(256, B.DEFAULT_ASSETS_DIR, only=[name]):
            case = build()
            raw = B.raw_method(case)
            gt = case.gt
            if seed:
                case_name = f"{case_name} seed {seed}"
            refiner = Refiner(gt.vertices[0], gt.faces, gt.colors, wider)
            views = [View(default_camera(256, 256), case.video, case.masks)]
            trainable = np.arange(1, len(raw))
            targets = refiner.prepare(views, len(raw))
            probes, start = [], time.time()

            def probe(steps: int, frames: np.ndarray) -> bool:  # frames on the welded vertices, as _optimize's
                probes.append([steps, refiner.input_iou(refiner.weld.expand(frames), views, trainable), time.time() - start])
                print(case_name, steps, f"{probes[-1][1]:.4f}", f"{probes[-1][2]:.1f}", flush=True)
                return False

            result = refiner._optimize(refiner.weld.reduce(raw), targets, trainable, None,
                                       (set(range(args.every, wider.iters + 1, args.every)), probe))
            final = refiner.input_iou(refiner.weld.expand(result.vertices), views, trainable)
            print(case_name, "final", f"{final:.4f}", flush=True)
            out[case_name] = {"probes": probes, "final": final}
            if args.out:
                args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
