"""Refinement speed and memory: 200 iterations on a 12-frame clip at 128 px with a 5,334-vertex mesh.

    .venv/bin/python tests/benchmarks/refine_bench.py [--iters 200] [--frames 12] [--size 128] \
        [--overrides '{"w_pixel": 1.0}'] [--checkpoint PATH] [--no-pose-correction]

The clip is a held-out procedural creature (hexapod, seed 11, walking) rendered from the front; the raw
frames come from the shipped network and the pose correction (or ``--checkpoint``, with or without the
correction). Prints the seconds of set-up (graph, weights) and of the
iterations, seconds per iteration, the peak resident memory of the process (ru_maxrss), that of each gradient-replay
helper process (render.replay) and their sum.
"""

from __future__ import annotations

import argparse
import json
import resource
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--deterministic", action=argparse.BooleanOptionalAction, default=True,
                        help="RefineConfig.deterministic (default on, as in the command)")
    parser.add_argument("--overrides", default="{}", help="other RefineConfig fields as JSON")
    parser.add_argument("--checkpoint", default=None, help="the network of the raw frames (default: the shipped one)")
    parser.add_argument("--pose-correction", action=argparse.BooleanOptionalAction, default=True,
                        help="the pose correction after the network (default on, as in the command)")
    args = parser.parse_args()

    import numpy as np
    import torch

    from feedforward.data.clips import ClipConfig, render_clip
    from feedforward.data.procedural import AssetConfig, generate
    from feedforward.predict import DEFAULT_POSE_CORRECTION, SHIPPED_CHECKPOINT, MotionPredictor
    from refine.optimize import RefineConfig, Refiner, View
    from render.camera import default_camera

    torch.set_num_threads(2)
    torch.set_flush_denormal(True)  # as the commands do (render.console.run_cli)
    asset = generate(AssetConfig(11, "hexapod", "walk", args.frames))
    seq = asset.sequence
    clip = render_clip(asset, ClipConfig(size=256, views=1))
    video, masks = clip.frames[:, 0] / 255.0, clip.masks[:, 0] / 255.0
    predictor = MotionPredictor.from_checkpoint(args.checkpoint or SHIPPED_CHECKPOINT,
                                                pose_correction=DEFAULT_POSE_CORRECTION if args.pose_correction else None)
    raw = predictor.predict_normalized(video, seq.vertices[0], seq.faces, seq.colors)
    t0 = time.perf_counter()
    refiner = Refiner(seq.vertices[0], seq.faces, seq.colors, RefineConfig(iters=args.iters, size=args.size,
                                                                         deterministic=args.deterministic,
                                                                         **json.loads(args.overrides)))
    setup = time.perf_counter() - t0
    result = refiner.refine(raw, [View(default_camera(256, 256), video, masks)])
    total = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2
    from render import replay

    helpers = [round(mb / 1024, 2) for mb in replay.peak_rss_mb()]
    row = {"vertices": int(seq.vertices.shape[1]), "frames": args.frames, "size": args.size, "iters": args.iters,
           "setup_s": round(setup, 2), "refine_s": round(result.seconds, 1), "total_s": round(total, 1),
           "s_per_iter": round(result.seconds / max(1, len(result.history)), 3), "peak_rss_gb": round(peak, 2),
           "helpers_peak_rss_gb": helpers, "total_peak_rss_gb": round(peak + sum(helpers), 2),
           "frames_replayed_by_helpers": replay.replayed(),
           "stopped": result.stopped, "deterministic": args.deterministic, "overrides": json.loads(args.overrides),
           "checkpoint": str(args.checkpoint or SHIPPED_CHECKPOINT.name), "pose_correction": args.pose_correction,
           "escalation": [{"input_iou": round(st["input_iou"], 3), "kept": st["kept"]} for st in result.stages]}
    print(json.dumps(row))


if __name__ == "__main__":
    main()
