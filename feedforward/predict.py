"""Inference: a video of the input view + a reference mesh -> per-vertex positions in every frame.

Long videos run in windows of ``window`` frames with stride ``window_stride``, each window starting with
frame 0 (the reference), as in the paper; any vertex count is decoded in chunks. Everything happens in
the mesh's normalised space and comes back in the mesh's own coordinates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from render.camera import Camera, default_camera
from render.io.mesh import Mesh, Normalization

from .checkpoint import load_model
from .model import MotionNetwork
from .surface import interpolate, sample_surface

SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "motion_small.safetensors"
POSE_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "motion_pose.safetensors"
"""The network with the per-frame rigid-motion head: better raw output on the training families, not the
default (the refinement measured worse from it; docs/network.md)."""


def window_plan(num_frames: int, window: int, stride: int) -> list[np.ndarray]:
    """Frame indices of each window: frame 0 followed by up to ``window - 1`` consecutive later frames."""
    if num_frames <= window:
        return [np.arange(num_frames)]
    if stride != window - 1:
        raise ValueError("windows start with frame 0, so the stride must be window - 1")
    plans, start = [], 1
    while start < num_frames:
        plans.append(np.concatenate([[0], np.arange(start, min(start + stride, num_frames))]))
        start += stride
    return plans


class MotionPredictor:
    def __init__(self, model: MotionNetwork, device: str = "cpu", seed: int = 0):
        self.model = model.to(device).eval()
        self.device = device
        self.seed = seed

    @classmethod
    def from_checkpoint(cls, path: str | Path = SHIPPED_CHECKPOINT, device: str = "cpu") -> "MotionPredictor":
        model, _ = load_model(path, device)
        return cls(model, device)

    @torch.no_grad()
    def predict_normalized(self, frames: np.ndarray, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                           camera: Camera | None = None, track=None) -> np.ndarray:
        """Shape: frames [T, H, W, 3] in [0, 1]; vertices [V, 3] in the normalised cube -> [T, V, 3].

        ``track(iterable, total, description)`` (optional) wraps the loop over windows for a progress bar.

        A mesh whose file splits vertices at seams is welded first (:func:`render.io.mesh.weld`): the network
        sees the surface's smooth normals, as in training, and duplicates get one position."""
        from render.io.mesh import vertex_normals, weld

        welded = weld(vertices, faces)
        if not welded.identity:
            pred = self.predict_normalized(frames, np.asarray(vertices)[welded.first], welded.faces,
                                           welded.reduce(np.asarray(colors, np.float32)), camera, track)
            return welded.expand(pred)
        c = self.model.config
        camera = camera or default_camera(c.image_size, c.image_size)
        rng = np.random.default_rng(self.seed)
        face_ids, bary = sample_surface(vertices, faces, c.points, rng)
        vn = vertex_normals(vertices, faces)
        pts = interpolate(vertices[None], faces, face_ids, bary)[0]
        pn = interpolate(vn[None], faces, face_ids, bary)[0]
        pn /= np.maximum(np.linalg.norm(pn, axis=1, keepdims=True), 1e-8)
        pc = interpolate(np.asarray(colors)[None], faces, face_ids, bary)[0]
        t = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=self.device)[None]
        uv, _ = camera.project(torch.as_tensor(vertices, dtype=torch.float32))
        uv = torch.stack([uv[:, 0] / camera.width * 2 - 1, uv[:, 1] / camera.height * 2 - 1], dim=-1)
        video = torch.as_tensor(np.asarray(frames, np.float32)).permute(0, 3, 1, 2)
        out = np.empty((len(frames),) + vertices.shape, np.float32)
        plan = window_plan(len(frames), c.window, c.window_stride)
        for ids in (track(plan, len(plan), "predicting") if track else plan):
            pred = self.model(video[ids][None].to(self.device), t(pts), t(pn), t(pc), t(vertices), t(vn), t(colors),
                              uv[None].to(self.device))[0]
            out[ids] = pred.cpu().numpy()
        out[0] = vertices  # frame 0 is the reference mesh (the output contract)
        return out

    def predict(self, frames: np.ndarray, mesh: Mesh, camera: Camera | None = None) -> np.ndarray:
        """Positions in the mesh's own coordinates. Shape: frames [T, H, W, 3] -> [T, V, 3].

        ``camera`` is in the mesh's coordinates (None: the default camera of the normalised space)."""
        norm = Normalization.fit(mesh.vertices)
        if camera is not None:
            camera = camera.transformed(norm.scale, -np.asarray(norm.center) * norm.scale)
        pred = self.predict_normalized(frames, norm.apply(mesh.vertices), mesh.faces, mesh.colors, camera)
        return norm.invert(pred)
