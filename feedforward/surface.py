"""Surface sampling shared by training samples and metrics: area-weighted points at fixed barycentric
coordinates per face (the Motion 3-to-4 tracking scheme: the same (face, barycentric) pairs in every frame
give exact correspondence over time)."""

from __future__ import annotations

import numpy as np


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator):
    """Area-weighted surface samples: (face ids [N], barycentric coordinates [N, 3])."""
    tri = vertices[faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    prob = area / total if total > 0 else np.full(len(faces), 1.0 / len(faces))
    face_ids = rng.choice(len(faces), size=count, p=prob)
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return face_ids, bary


def interpolate(values: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex values. Shape: values [..., V, C] -> [..., N, C]."""
    corners = faces[face_ids]  # [N, 3]
    return np.einsum("...nkc,nk->...nc", values[..., corners, :], bary)
