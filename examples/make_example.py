"""Make the bundled examples: ``wiggle.glb``, a striped worm undulating for 2 s at 24 fps (the animated
ground truth, written through the project's own morph-target exporter), and the input of the ``refine``
example made from it: ``wiggle_frame0.ply`` (the reference mesh, frame 0's pose, vertex colours) and
``wiggle_front.mp4`` (its first second seen by the default camera, on black).

Procedural, so it is reproducible.

    .venv/bin/python examples/make_example.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from render.io.export import write_morph_glb
from render.io.mesh import MeshSequence

FRAMES, FPS = 48, 24.0
VIDEO_FRAMES, VIDEO_SIZE = 24, 256


def worm_rest() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    body = trimesh.creation.capsule(height=0.9, radius=0.14, count=[24, 24])
    body.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # along X
    v, f = trimesh.remesh.subdivide_to_size(body.vertices, body.faces, max_edge=0.07)
    body = trimesh.Trimesh(v, f, process=False)
    v = np.asarray(body.vertices, np.float64)
    stripes = 0.5 + 0.5 * np.sign(np.sin(v[:, 0] * 18.0))
    colors = np.stack([0.9 * stripes + 0.1, 0.35 + 0.3 * (1 - stripes), 0.2 + 0.6 * (v[:, 1] > 0)], axis=1)
    head = v[:, 0] > 0.45
    colors[head] = [0.95, 0.85, 0.3]
    return v, np.asarray(body.faces), np.clip(colors, 0, 1)


def undulate(v: np.ndarray, t: float) -> np.ndarray:
    """Travelling wave along the body; cross-sections turn with the centre line, so they stay rigid."""
    amplitude, k, omega = 0.13, 2 * np.pi / 0.8, 2 * np.pi
    phase = k * v[:, 0] - omega * t
    centre = amplitude * np.sin(phase) * (0.4 + 0.6 * (v[:, 0] + 0.6) / 1.2)
    angle = np.arctan(amplitude * k * np.cos(phase))
    out = v.copy()
    out[:, 0] = v[:, 0] - v[:, 1] * np.sin(angle)
    out[:, 1] = centre + v[:, 1] * np.cos(angle)
    out[:, 2] = v[:, 2] + 0.04 * np.sin(omega * t) * v[:, 0]
    return out


def main() -> None:
    v, f, c = worm_rest()
    frames = np.stack([undulate(v, i / FPS) for i in range(FRAMES)])
    frames = frames - frames[0].mean(axis=0)  # frame 0 centred
    out = Path(__file__).with_name("wiggle.glb")
    write_morph_glb(out, MeshSequence(frames.astype(np.float32), f, FPS, c.astype(np.float32), name="wiggle"))
    print(f"wrote {out}: {frames.shape[0]} frames, {frames.shape[1]} vertices")
    make_refine_example(frames, f, c)


def make_refine_example(frames: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> None:
    from render.camera import default_camera
    from render.io.mesh import Normalization
    from render.io.video import write_video
    from render.renderer import RenderConfig, Renderer

    here = Path(__file__).parent
    mesh = trimesh.Trimesh(frames[0], faces, vertex_colors=(np.clip(colors, 0, 1) * 255).astype(np.uint8),
                           process=False)
    mesh.export(here / "wiggle_frame0.ply")
    norm = Normalization.fit(frames[0])
    renderer = Renderer(faces, colors.astype(np.float32), RenderConfig(spp=16))
    rgb, _ = renderer.render_numpy(norm.apply(frames[:VIDEO_FRAMES]), default_camera(VIDEO_SIZE, VIDEO_SIZE), seed=0)
    write_video(here / "wiggle_front.mp4", rgb[:, 0], FPS)
    print(f"wrote {here / 'wiggle_frame0.ply'} and {here / 'wiggle_front.mp4'} ({VIDEO_FRAMES} frames)")


if __name__ == "__main__":
    main()
