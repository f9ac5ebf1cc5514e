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
from .model import MotionNetwork, check_windows
from .pose import PoseCorrection, correct_poses
from .surface import decoding_split, interpolate, sample_surface

_CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
SHADED_CHECKPOINT = _CHECKPOINTS / "motion_shaded.safetensors"
"""The small network trained with shading augmentation (``mesh4d-train --shading 0.5``), the default from
2026-12-18 to 2026-12-20: raw and refined output as good as :data:`SMALL_CHECKPOINT`'s on unlit input and
better on shaded input (docs/network.md); the default image encoder of the ``network`` perceptual loss."""
SMALL_CHECKPOINT = _CHECKPOINTS / "motion_small.safetensors"
"""The same recipe trained on unlit renders only: the default until 2026-12-17 (most figures of
docs/refinement.md start from it)."""
POSE_CHECKPOINT = _CHECKPOINTS / "motion_pose.safetensors"
"""The network with the per-frame rigid-motion head: better raw output on the training families, not the
default (the refinement measured worse from it; docs/network.md)."""
RIGID_CHECKPOINT = _CHECKPOINTS / "motion_rigid.safetensors"
"""The pose network trained with the rigid-motion loss (``mesh4d-train --pose-loss 1``), without the pose
head's depth (``--net-pose-depth false``) and with shading augmentation on twice the clips: the lowest raw
error on the benchmark's held-out procedural clips; with :data:`DEFAULT_POSE_CORRECTION` after it, the
default since 2026-12-20 (docs/network.md, "The default since 2026-12-20")."""
SHIPPED_CHECKPOINT = RIGID_CHECKPOINT
"""The default checkpoint of the predictor, the ``refine`` command and the benchmark."""
DEFAULT_INTERPOLATE: int | None = 3
"""The predictor's default :attr:`MotionPredictor.interpolate`."""
INTERPOLATE_MIN_VERTICES = 2000
"""Meshes with fewer vertices are decoded whole (their one-rings span much of the surface, and they decode fast)."""
DEFAULT_POSE_CORRECTION = PoseCorrection()
"""The pose correction that :meth:`MotionPredictor.from_checkpoint`, the ``refine`` command and the benchmark
run after the network unless told otherwise."""


def window_plan(num_frames: int, window: int, stride: int) -> list[np.ndarray]:
    """Frame indices of each window: frame 0 followed by up to ``window - 1`` consecutive later frames, the
    later frames of window k starting at 1 + k ``stride``. ``stride = window - 1`` (the paper's) tiles the
    clip; a smaller stride makes consecutive windows share ``window - 1 - stride`` frames, which
    :func:`window_weights` cross-fades."""
    check_windows(window, stride)
    if num_frames <= window:
        return [np.arange(num_frames)]
    plans, start = [], 1
    while True:
        end = min(start + window - 1, num_frames)
        plans.append(np.concatenate([[0], np.arange(start, end)]))
        if end == num_frames:
            return plans
        start += stride


def window_weights(plans: list[np.ndarray]) -> list[np.ndarray]:
    """Per window of :func:`window_plan`, the weight of each of its frames in the result, before normalising
    each frame's weights to sum 1: 1 where one window has the frame, and a linear cross-fade where windows
    share it (a window's weight rising over the frames it shares with the previous one, falling over those it
    shares with the next). With ``stride >= (window - 1) / 2`` at most two windows share a frame and the
    weights already sum to 1. Frame 0 is the reference, not blended."""
    weights = []
    for k, ids in enumerate(plans):
        w = np.ones(len(ids))
        later = ids[1:]
        if k > 0:  # fade in over the frames shared with the previous window
            shared = plans[k - 1][-1] - later[0] + 1
            w[1:] = np.minimum(w[1:], (np.arange(len(later)) + 1) / (shared + 1))
        if k + 1 < len(plans):  # fade out over the frames shared with the next window
            shared = later[-1] - plans[k + 1][1] + 1
            w[1:] = np.minimum(w[1:], (np.arange(len(later))[::-1] + 1) / (shared + 1))
        weights.append(w)
    return weights


class MotionPredictor:
    """Inference with a network. ``window`` / ``window_stride`` override the network config's inference windows
    (a stride below ``window - 1`` overlaps consecutive windows and cross-fades them: :func:`window_weights`;
    ``window`` alone tiles, with stride ``window - 1``). The network sees a frame's position within its
    window, so a shared frame is predicted at two temporal positions; the cross-fade blends the two."""

    def __init__(self, model: MotionNetwork, device: str = "cpu", seed: int = 0, window: int | None = None,
                 window_stride: int | None = None, pose_correction: PoseCorrection | None = None,
                 interpolate: int | None = DEFAULT_INTERPOLATE):
        self.model = model.to(device).eval()
        self.interpolate = interpolate
        """Vertices with at least this many decoded neighbours may be interpolated from them instead of decoded
        (:func:`feedforward.surface.decoding_split`; about half of them with 3); None: every vertex decoded."""
        self.pose_correction = pose_correction
        """None, or the settings of the correction of each frame's rigid motion after the network
        (:mod:`feedforward.pose`); its last report is ``pose_report``."""
        self.pose_report: dict | None = None
        self.decode_report: dict | None = None
        """The last call's vertex count and how many of them the network decoded (the others interpolated)."""
        self.device = device
        self.seed = seed
        self.window = model.config.window if window is None else window
        # a window given alone tiles (stride window - 1); neither given: the config's pair
        self.window_stride = window_stride if window_stride is not None else (
            model.config.window_stride if window is None else self.window - 1)
        check_windows(self.window, self.window_stride)

    @classmethod
    def from_checkpoint(cls, path: str | Path = SHIPPED_CHECKPOINT, device: str = "cpu", window: int | None = None,
                        window_stride: int | None = None,
                        pose_correction: PoseCorrection | None = DEFAULT_POSE_CORRECTION,
                        interpolate: int | None = DEFAULT_INTERPOLATE) -> "MotionPredictor":
        """The network of a checkpoint (default the shipped one) followed by ``pose_correction`` (None: the
        network alone)."""
        model, _ = load_model(path, device)
        return cls(model, device, window=window, window_stride=window_stride, pose_correction=pose_correction,
                   interpolate=interpolate)

    @torch.no_grad()
    def predict_normalized(self, frames: np.ndarray, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                           camera: Camera | None = None, track=None, pose_frames: np.ndarray | None = None,
                           pose_camera: Camera | None = None, pose_masks: np.ndarray | None = None) -> np.ndarray:
        """Shape: frames [T, H, W, 3] in [0, 1]; vertices [V, 3] in the normalised cube -> [T, V, 3].

        ``track(iterable, total, description)`` (optional) wraps the loop over windows for a progress bar.
        With :attr:`pose_correction`, each frame's rigid motion is then corrected against ``pose_frames``
        (the same video at any resolution, e.g. the input's own; default ``frames``) seen by ``pose_camera``
        (default ``camera``; any resolution of those frames' aspect), with their foreground ``pose_masks``
        [T, H, W] (default: their non-black pixels).

        A mesh whose file splits vertices at seams is welded first (:func:`render.io.mesh.weld`): the network
        sees the surface's smooth normals, as in training, and duplicates get one position."""
        from render.io.mesh import vertex_normals, weld

        welded = weld(vertices, faces)
        if not welded.identity:
            pred = self.predict_normalized(frames, np.asarray(vertices)[welded.first], welded.faces,
                                           welded.reduce(np.asarray(colors, np.float32)), camera, track, pose_frames,
                                           pose_camera, pose_masks)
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
        split = decoding_split(faces, vertices, self.interpolate if len(vertices) >= INTERPOLATE_MIN_VERTICES else None,
                               normals=vn)
        ids = split.decoded
        self.decode_report = {"vertices": int(len(vertices)), "decoded": int(len(ids))}
        uv, _ = camera.project(torch.as_tensor(vertices[ids], dtype=torch.float32))
        uv = torch.stack([uv[:, 0] / camera.width * 2 - 1, uv[:, 1] / camera.height * 2 - 1], dim=-1)
        video = torch.as_tensor(np.asarray(frames, np.float32)).permute(0, 3, 1, 2)
        decoded = (t(vertices[ids]), t(vn[ids]), t(np.asarray(colors)[ids]))
        out = np.full((len(frames), len(ids), 3), -0.0, np.float32)  # -0.0 + x is x, bit for bit
        total = np.zeros(len(frames), np.float32)
        total[0] = 1.0
        plan = window_plan(len(frames), self.window, self.window_stride)
        windows = list(zip(plan, window_weights(plan)))
        for frame_ids, w in (track(windows, len(windows), "predicting") if track else windows):
            # every window starts with frame 0, the reference mesh (the output contract): not decoded
            pred = self.model(video[frame_ids][None].to(self.device), t(pts), t(pn), t(pc), *decoded,
                              uv[None].to(self.device), first=1)[0]
            w = w[1:].astype(np.float32)
            out[frame_ids[1:]] += w[:, None, None] * pred.cpu().numpy()
            total[frame_ids[1:]] += w
        out /= total[:, None, None]
        out = split.expand(out, vertices)
        out[0] = vertices
        self.pose_report = None
        if self.pose_correction is not None:
            out, self.pose_report = correct_poses(frames if pose_frames is None else pose_frames, vertices, faces,
                                                  out, pose_camera or camera, self.pose_correction,
                                                  pose_masks)
        return out

    def predict(self, frames: np.ndarray, mesh: Mesh, camera: Camera | None = None) -> np.ndarray:
        """Positions in the mesh's own coordinates. Shape: frames [T, H, W, 3] -> [T, V, 3].

        ``camera`` is in the mesh's coordinates (None: the default camera of the normalised space)."""
        norm = Normalization.fit(mesh.vertices)
        if camera is not None:
            camera = camera.transformed(norm.scale, -np.asarray(norm.center) * norm.scale)
        pred = self.predict_normalized(frames, norm.apply(mesh.vertices), mesh.faces, mesh.colors, camera)
        return norm.invert(pred)
