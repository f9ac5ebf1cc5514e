"""Is a render and its gradient the same from run to run? Renders an icosphere (642 vertices, 128 px)
with a fresh renderer (so the same seeds) ``--repeats`` times, backpropagates the same loss, and prints
whether the forward images and the vertex gradients are bitwise equal to the first repeat's.

    python tests/benchmarks/render_determinism.py [--repeats 3] [--threads 1]

With ``--threads 1`` (what ``RefineConfig.deterministic``, the default, uses) the gradients are equal too.

A few seconds. Figures in docs/refinement.md ("Reproducible runs")."""

import argparse

import numpy as np
import torch
import trimesh

from render.camera import default_camera
from render.renderer import RenderConfig, Renderer


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="Dr.Jit threads (default: one per core)")
    args = parser.parse_args()
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    vertices = np.asarray(mesh.vertices, np.float32)
    faces = np.asarray(mesh.faces, np.int32)
    colors = np.clip(0.5 + vertices / 0.6, 0, 1).astype(np.float32)
    camera = default_camera(128, 128)
    results = []
    for _ in range(max(2, args.repeats)):
        x = torch.as_tensor(vertices[None] + 0.01).requires_grad_(True)
        out = Renderer(faces, colors, RenderConfig(threads=args.threads)).render(x, [camera])
        ((out.alpha ** 2).mean() + out.rgb.mean()).backward()
        results.append((out.alpha.detach().numpy().copy(), x.grad.numpy().copy()))
    alpha0, grad0 = results[0]
    for k, (alpha, grad) in enumerate(results[1:], 1):
        print(f"repeat {k}: forward identical {np.array_equal(alpha0, alpha)} (max difference {np.abs(alpha0 - alpha).max():.3g});"
              f" gradient identical {np.array_equal(grad0, grad)} (max difference relative to the largest"
              f" component {np.abs(grad0 - grad).max() / np.abs(grad0).max():.3g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
