"""Optional first step: a similarity transform that aligns the reference mesh with frame 0 of the video.

The product assumes that frame 0 shows the mesh's pose from the given camera (DESIGN.md). When the
frame-0 silhouette IoU of the rendered mesh against the video's mask is low, the mesh and the video are
not aligned (wrong placement, scale or orientation); this step fits x -> s R x + t (normalised space) to
the frame-0 silhouette: first by matching the masks' centroids and areas in the image plane, then by
gradient descent on the silhouette through the renderer from several starting yaws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from feedforward.metrics import silhouette_iou
from regularizers.losses import silhouette_loss
from render.camera import Camera


@dataclass
class Similarity:
    scale: float = 1.0
    rotation: np.ndarray | None = None
    """[3, 3] rotation (None: identity)."""
    translation: np.ndarray | None = None
    """[3] translation (None: zero)."""

    def apply(self, points: np.ndarray) -> np.ndarray:
        r = np.eye(3) if self.rotation is None else self.rotation
        t = np.zeros(3) if self.translation is None else self.translation
        return (self.scale * np.asarray(points, np.float64) @ r.T + t).astype(np.float32)

    def invert(self, points: np.ndarray) -> np.ndarray:
        r = np.eye(3) if self.rotation is None else self.rotation
        t = np.zeros(3) if self.translation is None else self.translation
        return ((np.asarray(points, np.float64) - t) @ r / self.scale).astype(np.float32)

    def to_dict(self) -> dict:
        return {"scale": float(self.scale),
                "rotation": (np.eye(3) if self.rotation is None else self.rotation).tolist(),
                "translation": (np.zeros(3) if self.translation is None else self.translation).tolist()}


def frame0_iou(renderer, vertices: np.ndarray, camera: Camera, mask: np.ndarray) -> float:
    _, alpha = renderer.render_numpy(vertices, camera, seed=0)
    return silhouette_iou(alpha[0, 0], mask)


ALIGN_FACES = 20_000
"""A mesh of more than twice this many faces is aligned on a simplified copy of this many (quadric decimation by
fast-simplification, after welding the seams): the similarity depends on the silhouette, not on the mesh's
resolution, while each of the fit's 240 renders costs time in proportion to the faces (the whole fit: 55 s for a
41k-vertex sphere and 128 s for 164k, measured)."""


def _proxy(renderer, rest: np.ndarray):
    """(renderer, vertices) of the mesh to fit: ``renderer``'s own, or a simplified copy (:data:`ALIGN_FACES`)."""
    faces = renderer.faces
    if len(faces) <= 2 * ALIGN_FACES:
        return renderer, rest
    import fast_simplification

    from render.io.mesh import weld
    from render.renderer import Renderer

    welded = weld(rest, faces)
    points = np.ascontiguousarray(np.asarray(rest, np.float32)[welded.first])
    simple, simple_faces = fast_simplification.simplify(points, np.ascontiguousarray(welded.faces, np.int32),
                                                         target_reduction=1.0 - ALIGN_FACES / len(welded.faces))
    if len(simple_faces) == 0:  # nothing left to fit: the mesh itself, however slow
        return renderer, rest
    colors = np.full((len(simple), 3), 0.5, np.float32)  # the fit sees the silhouette only
    return Renderer(simple_faces, colors, renderer.config), np.asarray(simple, np.float32)


def _params_to_similarity(log_scale, axis_angle, translation) -> Similarity:
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    rot = axis_angle_to_rotation_matrix(axis_angle.detach()[None].double())[0].numpy()
    return Similarity(float(torch.exp(log_scale.detach())), rot, translation.detach().double().numpy())


def align_to_frame0(renderer, rest: np.ndarray, camera: Camera, mask: np.ndarray, iters: int = 60,
                    yaws=(0.0, 90.0, 180.0, 270.0), seed: int = 0) -> tuple[Similarity, float]:
    """Fit a similarity of ``rest`` (normalised, [V, 3]; ``renderer`` draws its faces) to frame 0's mask [H, W] seen
    by ``camera`` (of the same size); a large mesh is fitted on a simplified copy (:data:`ALIGN_FACES`). Returns
    (transform, IoU after, of ``rest`` itself)."""
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    full, full_rest = renderer, rest
    renderer, rest = _proxy(renderer, rest)

    mask_t = torch.as_tensor(np.asarray(mask, np.float32))[None]
    rest_t = torch.as_tensor(np.asarray(rest, np.float32))
    centre = rest_t.mean(0)
    # image-plane moments: move the render's mask centroid onto the target's and match areas
    _, alpha = renderer.render_numpy(rest, camera, seed=seed)
    a0 = alpha[0, 0]
    init_scale = math.sqrt(max(float(mask.sum()), 1.0) / max(float(a0.sum()), 1.0))
    right, up, forward = camera.basis()
    dist = float(np.linalg.norm(np.subtract(camera.target, camera.position)))
    pixel = dist / camera.focal_px  # world units per pixel at the target's depth

    def centroid(m):
        ys, xs = np.nonzero(m > 0.5)
        return (xs.mean(), ys.mean()) if len(xs) else (camera.width / 2, camera.height / 2)

    (tx, ty), (rx, ry) = centroid(mask), centroid(a0)
    shift = (tx - rx) * pixel * np.asarray(right) - (ty - ry) * pixel * np.asarray(up)
    best = (-1.0, Similarity())
    for yaw in yaws:
        log_scale = torch.tensor(math.log(max(init_scale, 1e-3)), requires_grad=True)
        axis_angle = torch.tensor([0.0, math.radians(yaw), 0.0], requires_grad=True)
        translation = torch.tensor(shift, dtype=torch.float32, requires_grad=True)
        opt = torch.optim.Adam([{"params": [log_scale], "lr": 0.02}, {"params": [axis_angle], "lr": 0.03},
                                {"params": [translation], "lr": 0.01}])
        for _ in range(iters):
            rot = axis_angle_to_rotation_matrix(axis_angle[None])[0]
            v = torch.exp(log_scale) * (rest_t - centre) @ rot.T + centre + translation
            out = renderer.render(v[None], [camera])
            loss = silhouette_loss(out.alpha[:, 0], mask_t, "iou") + silhouette_loss(out.alpha[:, 0], mask_t)
            opt.zero_grad()
            loss.backward()
            opt.step()
        sim = _params_to_similarity(log_scale, axis_angle, translation)
        # express about the origin: s R (x - c) + c + t = s R x + (c - s R c + t)
        c = centre.double().numpy()
        sim.translation = c - sim.scale * sim.rotation @ c + sim.translation
        iou = frame0_iou(renderer, sim.apply(rest), camera, mask)
        if iou > best[0]:
            best = (iou, sim)
    if renderer is full:
        return best[1], best[0]
    return best[1], frame0_iou(full, best[1].apply(full_rest), camera, mask)
