"""Renderer benchmark: seconds per forward+backward per frame, and peak memory, by mesh size and resolution.

Each configuration runs in its own process so that its peak resident memory is its own. The loss is an
L2 on RGB and silhouette against fixed targets (both backward passes), T = 4 frames, one camera, the
default RenderConfig (spp 4 forward, sppc = sppp = 1, sppi = 0). Figures are medians over the timed
iterations, after warm-up (kernel compilation).

    .venv/bin/python tests/benchmarks/render_bench.py [--out docs/render_benchmark.md] [--iters 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

MESHES = {"2.5k": ("ico", 4), "5k": ("uv", (36, 72)), "10k": ("ico", 5), "40k": ("ico", 6)}
RESOLUTIONS = (128, 256)
FRAMES = 4


def one(mesh: str, size: int, iters: int) -> dict:
    import numpy as np
    import torch
    import trimesh

    from render.camera import default_camera
    from render.renderer import RenderConfig, Renderer

    kind, arg = MESHES[mesh]
    s = trimesh.creation.icosphere(arg, radius=0.4) if kind == "ico" else trimesh.creation.uv_sphere(0.4, count=arg)
    v = torch.tensor(np.asarray(s.vertices), dtype=torch.float32)
    colors = (0.5 + 0.5 * v.numpy() / 0.4).astype(np.float32)
    renderer = Renderer(np.asarray(s.faces), colors, RenderConfig())
    cam = default_camera(size, size)
    frames = torch.stack([v * (1 + 0.02 * t) for t in range(FRAMES)])
    target_rgb, target_alpha = renderer.render_numpy((frames * 1.03).numpy(), cam)
    target_rgb, target_alpha = torch.from_numpy(target_rgb), torch.from_numpy(target_alpha)
    x = frames.clone().requires_grad_(True)

    def step():
        x.grad = None
        out = renderer.render(x, cam)
        loss = ((out.rgb - target_rgb) ** 2).mean() + ((out.alpha - target_alpha) ** 2).mean()
        loss.backward()
        return float(x.grad.abs().sum())

    for _ in range(2):
        step()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        step()
        times.append((time.perf_counter() - t0) / FRAMES)
    forward = []
    for _ in range(iters):
        t0 = time.perf_counter()
        renderer.render_numpy(frames.numpy(), cam)
        forward.append((time.perf_counter() - t0) / FRAMES)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"mesh": mesh, "vertices": int(len(v)), "size": size, "fwd_bwd_s": float(np.median(times)),
            "forward_s": float(np.median(forward)), "peak_mb": peak_mb}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", help="also write the markdown table to this file")
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--one", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]), args.iters)))
        return
    rows = []
    for mesh in MESHES:
        for size in RESOLUTIONS:
            result = subprocess.run([sys.executable, __file__, "--one", mesh, str(size), "--iters", str(args.iters)],
                                    capture_output=True, text=True, check=True)
            row = json.loads(result.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"{row['mesh']:>5} {row['vertices']:>6} v  {row['size']} px  fwd+bwd {row['fwd_bwd_s']:.3f} s/frame"
                  f"  forward {row['forward_s']:.3f} s/frame  peak {row['peak_mb']:.0f} MB", flush=True)
    lines = ["| mesh | vertices | px | forward + backward, s / frame | forward only, s / frame | peak RSS, MB |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['mesh']} | {r['vertices']:,} | {r['size']} | {r['fwd_bwd_s']:.3f} | {r['forward_s']:.3f} | "
              f"{r['peak_mb']:.0f} |" for r in rows]
    header = (f"Measured {time.strftime('%Y-%m-%d')} on {platform.processor() or platform.machine()}, "
              f"{os.cpu_count()} cores, `{' '.join(['python', 'tests/benchmarks/render_bench.py'] + sys.argv[1:])}`")
    table = "\n".join(lines)
    print("\n" + table)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write("# Renderer benchmark\n\n" + __doc__.split("\n\n")[1] + "\n\n" + header + "\n\n" + table + "\n")


if __name__ == "__main__":
    main()
