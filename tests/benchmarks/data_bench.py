"""Training-data generator throughput: clips per minute at 12 frames, 4 views, 256 px, and the loader.

    .venv/bin/python tests/benchmarks/data_bench.py [--clips 12]

Prints the time split between asset generation (skeleton, marching cubes, skinning, motion) and rendering,
the clips per minute, the vertex counts seen, and the loader's windows per second and peak memory.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from dataclasses import replace

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clips", type=int, default=12)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--size", type=int, default=256)
    args = parser.parse_args()

    from feedforward.data.clips import ClipCache, ClipConfig, WindowDataset, render_clip, training_config
    from feedforward.data.procedural import AssetConfig, generate

    render_clip(generate(AssetConfig(0, "blob", "wave", 2)), ClipConfig(size=args.size))  # warm-up (JIT)
    gen_s = render_s = 0.0
    counts = []
    for i in range(args.clips):
        c = training_config(i)
        c = replace(c, frames=args.frames)
        t0 = time.perf_counter()
        asset = generate(c)
        t1 = time.perf_counter()
        render_clip(asset, ClipConfig(size=args.size, views=4))
        t2 = time.perf_counter()
        gen_s += t1 - t0
        render_s += t2 - t1
        counts.append(asset.sequence.vertices.shape[1])
    total = gen_s + render_s
    print(f"{args.clips} clips x {args.frames} frames x 4 views x {args.size} px: {total:.1f} s "
          f"(generation {gen_s:.1f} s, rendering {render_s:.1f} s) -> {60 * args.clips / total:.1f} clips/min")
    print(f"vertices per asset: min {min(counts)}, median {int(np.median(counts))}, max {max(counts)}")

    with tempfile.TemporaryDirectory() as tmp:
        cache = ClipCache(tmp, ClipConfig(size=args.size, views=4))
        paths = [cache.get(training_config(i)) for i in range(4)]
        ds = WindowDataset(paths, points=2048, samples_per_clip=16)
        t0 = time.perf_counter()
        for i in range(len(ds)):
            ds[i]
        dt = time.perf_counter() - t0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"loader: {len(ds) / dt:.1f} windows/s (12 frames, 2048 points, from a disk cache); peak RSS {peak:.0f} MB")


if __name__ == "__main__":
    main()
