"""Feed-forward network speed and memory: frames per second and peak memory for the shipped checkpoint.

    .venv/bin/python tests/benchmarks/network_bench.py [--checkpoint PATH] [--pose-correction]

Cases (each in its own process, so that peak RSS is its own): a 12-frame clip with a 5k-vertex mesh
(FPS = frames / seconds, median of 5 after a warm-up), a 300-frame clip with 5k vertices, and a
12-frame clip with a 100k-vertex mesh. ``--pose-correction`` adds the correction of feedforward/pose.py,
matched on 256-pixel frames of noise: every point is textured and matched in every frame, and the matches
fail, so each frame costs its correlations and one fit (the correlations, computed once a frame, are most
of the cost of the up to three rounds of a frame that is corrected).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

CASES = {"12 frames, 5k vertices": (12, 5000), "300 frames, 5k vertices": (300, 5000),
         "12 frames, 100k vertices": (12, 100_000)}


def one(name: str, checkpoint: str, pose_correction: bool = False) -> dict:
    import numpy as np
    import torch
    import trimesh

    from feedforward.pose import PoseCorrection
    from feedforward.predict import MotionPredictor

    torch.set_num_threads(2)
    frames, vertices = CASES[name]
    predictor = MotionPredictor.from_checkpoint(checkpoint, pose_correction=PoseCorrection() if pose_correction else None)
    level = {5000: 5, 100_000: 7}[vertices]
    sphere = trimesh.creation.icosphere(level, radius=0.4)
    keep = min(vertices, len(sphere.vertices))
    v = np.asarray(sphere.vertices, np.float32)
    f = np.asarray(sphere.faces)
    f = f[(f < keep).all(axis=1)]
    v = v[:keep]
    size = predictor.model.config.image_size
    video = np.random.default_rng(0).random((frames, size, size, 3)).astype(np.float32)
    full = np.random.default_rng(1).random((frames, 256, 256, 3)).astype(np.float32) if pose_correction else None
    colors = np.full_like(v, 0.7)
    predictor.predict_normalized(video[:2], v, f, colors, pose_frames=None if full is None else full[:2])
    times = []
    for _ in range(5 if frames <= 12 else 1):
        t0 = time.perf_counter()
        predictor.predict_normalized(video, v, f, colors, pose_frames=full)
        times.append(time.perf_counter() - t0)
    seconds = float(np.median(times))
    return {"case": name, "vertices": int(len(v)), "frames": frames, "seconds": seconds, "fps": frames / seconds,
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    from feedforward.predict import SHIPPED_CHECKPOINT

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    parser.add_argument("--pose-correction", action="store_true")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.checkpoint, args.pose_correction)))
        return
    print("| case | vertices | seconds | frames per second | peak RSS, MB |\n|---|---|---|---|---|")
    for name in CASES:
        out = subprocess.run([sys.executable, __file__, "--one", name, "--checkpoint", args.checkpoint]
                             + (["--pose-correction"] if args.pose_correction else []),
                             capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        r = json.loads(out)
        print(f"| {r['case']} | {r['vertices']:,} | {r['seconds']:.3f} | {r['fps']:.1f} | {r['peak_mb']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
