"""Benchmark methods on input videos that the refinement's renderer cannot reproduce: shaded and tinted.

The benchmark renders its input view with the refinement's own renderer (albedo, no lighting), so a pixel
term there sees a perfect colour match. Real footage has shading and its own white balance. This script
re-renders each case's input view with per-frame Lambertian shading from a light above and to the left of
the camera, times a colour gain, then runs and scores the methods as ``mesh4d-benchmark`` does (the masks
stay the benchmark's). docs/refinement.md, "The pixel term and creases together, and shaded input".

    .venv/bin/python tests/benchmarks/shaded_input.py --cases hexapod-walk,Fox.glb:Walk \
        --methods raw,refined --out out/shaded.json [--ambient 0.3] [--gain 1.0,0.85,0.7]

Prints one line per case and method: CD, unseen-view IoU, edge distortion, seconds.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from feedforward import metrics
from refine import benchmark as B
from render.camera import default_camera
from render.io.mesh import vertex_normals
from render.renderer import RenderConfig, Renderer

LIGHT = np.array([-0.5, 0.7, 1.0]) / np.linalg.norm([-0.5, 0.7, 1.0])
"""Towards the light, in world space (the input camera looks along -Z from +Z)."""


def shaded_video(case: B.BenchmarkCase, ambient: float, gain: np.ndarray) -> np.ndarray:
    """The case's input view rendered with Lambertian shading per frame and a colour gain: [T, H, W, 3]."""
    gt, size = case.gt, case.video.shape[1]
    frames = []
    for t in range(gt.num_frames):
        shade = ambient + (1.0 - ambient) * np.clip(vertex_normals(gt.vertices[t], gt.faces) @ LIGHT, 0.0, 1.0)
        colors = np.clip(gt.colors * shade[:, None] * gain, 0.0, 1.0).astype(np.float32)
        rgb, _ = Renderer(gt.faces, colors, RenderConfig(spp=4)).render_numpy(gt.vertices[t], default_camera(size, size))
        frames.append(rgb[0, 0])
    return np.stack(frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", required=True, help="comma-separated case name parts (as mesh4d-benchmark)")
    parser.add_argument("--methods", default="raw,refined", help="comma-separated mesh4d-benchmark methods")
    parser.add_argument("--ambient", type=float, default=0.3, help="the shading's ambient share")
    parser.add_argument("--gain", default="1.0,0.85,0.7", help="colour gain R,G,B (a warm light)")
    parser.add_argument("--out", type=Path, help="write the rows as JSON")
    args = parser.parse_args()
    torch.set_flush_denormal(True)
    gain = np.array([float(g) for g in args.gain.split(",")], np.float32)
    methods = args.methods.split(",")
    unknown = [m for m in methods if m not in B.METHODS]
    if unknown:
        raise SystemExit(f"unknown methods: {', '.join(unknown)}")
    rows = []
    for name, build in B.cases(256, B.DEFAULT_ASSETS_DIR, only=args.cases.split(",")):
        case = build()
        plain = case.video
        case.video = shaded_video(case, args.ambient, gain)
        change = float(np.abs(case.video - plain).mean())
        for method_name in methods:
            method = B.METHODS[method_name]
            start = time.perf_counter()
            pred = np.asarray(method(case), np.float32)
            seconds = time.perf_counter() - start
            m = B.evaluate(case, pred, 256, metrics.CHAMFER_SAMPLES)
            rows.append({"asset": case.name, "method": method_name, "ambient": args.ambient, "gain": gain.tolist(),
                         "video_change": change, "seconds": seconds, "metrics": m,
                         "refine": getattr(method, "last_info", None)})
            print(name, method_name, f"cd {m['cd']:.4f} iou_unseen {m['iou_unseen']:.3f} "
                  f"edge {m['edge_distortion']:.3f} s {seconds:.0f} (video change {change:.3f})", flush=True)
            if args.out:
                args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
