"""Feed-forward network speed and memory: frames per second and peak memory for the shipped checkpoint.

    .venv/bin/python tests/benchmarks/network_bench.py [--checkpoint PATH] [--no-pose-correction]

Cases (each in its own process, so that peak RSS is its own): a 12-frame clip with a 5k-vertex mesh
(FPS = frames / seconds, the median of 5 after a warm-up, and the best of the 5), a 300-frame clip with 5k
vertices, and a 12-frame clip with a 100k-vertex mesh, each timed as the product runs it: the network, then the correction of
feedforward/pose.py (default settings; ``--no-pose-correction``: the network alone), matched on 256-pixel frames of noise: every point is textured
and matched in every frame, and the matches fail, so each frame costs its correlations and one fit; and a
fourth case where it succeeds: the first 12 frames of a rendered held-out clip (the hexapod's random motion
of ``pose_errors.py --set dev``, 5.4k vertices, 256 pixels), timed as the network (and the correction) on it.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

CASES = {"12 frames, 5k vertices": (12, 5000), "300 frames, 5k vertices": (300, 5000),
         "12 frames, 100k vertices": (12, 100_000)}
RENDERED = "12 frames of a rendered held-out clip"


def _seconds(run, repeats: int) -> tuple[float, float]:
    """Median and least wall time of ``repeats`` calls of ``run()`` (the least: this machine's speed moves from second
    to second with its other load)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def one(name: str, checkpoint: str, pose_correction: bool = False) -> dict:
    import numpy as np
    import torch
    import trimesh

    from feedforward.predict import DEFAULT_POSE_CORRECTION, MotionPredictor

    torch.set_num_threads(2)
    predictor = MotionPredictor.from_checkpoint(checkpoint,
                                                pose_correction=DEFAULT_POSE_CORRECTION if pose_correction else None)
    if name == RENDERED:
        return _rendered(predictor)
    frames, vertices = CASES[name]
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
    seconds, best = _seconds(lambda: predictor.predict_normalized(video, v, f, colors, pose_frames=full),
                             5 if frames <= 12 else 1)
    return {"case": name, "vertices": int(len(v)), "frames": frames, "seconds": seconds, "fps": frames / seconds,
            "best_fps": frames / best, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _rendered(predictor) -> dict:
    """The network and the correction on the first 12 frames of a rendered held-out clip (the network sees
    its own size, the correction the 256-pixel frames)."""
    from dataclasses import replace

    import numpy as np
    import torch
    import torch.nn.functional as F

    from refine import benchmark as B

    config, subsets = next((c, s) for c, s in B.evaluation_configs() if (c.family, c.motion) == ("hexapod", "random"))
    config = replace(config, seed=config.seed + 100, yaw_deg=(config.yaw_deg + 45) % 360)  # as pose_errors.py --set dev
    case = B.procedural_case(config, subsets, 256)
    size = predictor.model.config.image_size
    full = case.video[:12].astype(np.float32)
    small = F.interpolate(torch.from_numpy(full).permute(0, 3, 1, 2), size=(size, size), mode="area")
    small = small.permute(0, 2, 3, 1).numpy()
    gt = case.gt
    args = (small, gt.vertices[0], gt.faces, gt.colors)
    predictor.predict_normalized(small[:2], *args[1:], pose_frames=full[:2])
    seconds, best = _seconds(lambda: predictor.predict_normalized(*args, pose_frames=full), 5)
    return {"case": RENDERED, "vertices": int(gt.vertices.shape[1]), "frames": 12, "seconds": seconds,
            "fps": 12 / seconds, "best_fps": 12 / best,
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "report": predictor.pose_report}


def main() -> None:
    from feedforward.predict import SHIPPED_CHECKPOINT

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    parser.add_argument("--pose-correction", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.checkpoint, args.pose_correction)))
        return
    print("| case | vertices | seconds (median) | frames per second (median) | best frames per second | peak RSS, MB |\n"
          "|---|---|---|---|---|---|")
    for name in [*CASES, RENDERED]:
        out = subprocess.run([sys.executable, __file__, "--one", name, "--checkpoint", args.checkpoint]
                             + (["--pose-correction"] if args.pose_correction else ["--no-pose-correction"]),
                             capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        r = json.loads(out)
        print(f"| {r['case']} | {r['vertices']:,} | {r['seconds']:.3f} | {r['fps']:.1f} | {r['best_fps']:.1f} | "
              f"{r['peak_mb']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
