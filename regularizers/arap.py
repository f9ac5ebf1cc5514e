"""As-rigid-as-possible (ARAP) energy on a triangle mesh, with Procrustes-fitted rotations.

Sorkine and Alexa (2007): E(p') = sum_i sum_{j in N(i)} w_ij || (p'_i - p'_j) - R_i (p_i - p_j) ||^2 with
cotangent weights w_ij and, per vertex, the rotation R_i that best maps the reference one-ring edges
onto the deformed ones (weighted orthogonal Procrustes: SVD of the covariance S_i, with the reflection
fix that flips the last singular vector when det < 0).

"ARAP rotation" (Gaussian See, Gaussian Do): the rotations are not free parameters; they are re-fitted by
Procrustes from the current deformation and treated as constants (no gradient through the SVD). Because
the fitted rotations minimise E for the current positions, the gradient with them held fixed is the exact
gradient of min_R E (the envelope theorem), which the tests check against finite differences.

The energy is returned relative to the reference: divided by sum_ij w_ij |p_i - p_j|^2, so it is
dimensionless and a value of 0.01 means edges are off by about 10% of their length.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class EdgeWeights:
    """Directed one-ring edges (i, j) in both directions. Shape: edges [E, 2] int64, weights [E]."""

    edges: torch.Tensor
    weights: torch.Tensor
    num_vertices: int


def cotangent_weights(vertices: np.ndarray, faces: np.ndarray, clamp: float | None = 0.0,
                      uniform_fallback: bool = True) -> EdgeWeights:
    """Cotangent weights w_ij = (cot a_ij + cot b_ij) / 2 from libigl's ``cotmatrix``.

    Args:
        clamp: weights below this are raised to it (negative cotangents of obtuse triangles make the
            energy indefinite); None keeps them as they are.
        uniform_fallback: if every weight of a vertex vanishes (a degenerate one-ring), use uniform
            weights with the mean magnitude for it instead, so no vertex is left unconstrained.
    """
    import igl

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    laplacian = igl.cotmatrix(v, f).tocoo()
    keep = laplacian.row != laplacian.col
    rows, cols, w = laplacian.row[keep], laplacian.col[keep], laplacian.data[keep].astype(np.float64)
    w = np.nan_to_num(w, nan=0.0, posinf=0.0, neginf=0.0)
    if clamp is not None:
        w = np.maximum(w, clamp)
    if uniform_fallback and len(w):
        total = np.bincount(rows, weights=np.abs(w), minlength=len(v))
        scale = float(np.abs(w).mean()) or 1.0
        dead = total[rows] <= 1e-12
        w = np.where(dead, scale, w)
    edges = torch.as_tensor(np.stack([rows, cols], axis=1), dtype=torch.long)
    return EdgeWeights(edges, torch.as_tensor(w, dtype=torch.float32), len(v))


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """The undirected edges of a triangle mesh, each once as (i, j) with i < j. Shape: [F, 3] -> [E, 2]."""
    f = np.asarray(faces, np.int64)
    return np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)


def uniform_weights(faces: np.ndarray, num_vertices: int) -> EdgeWeights:
    """Weight 1 on every mesh edge (both directions)."""
    e = mesh_edges(faces)
    e = np.concatenate([e, e[:, ::-1]])
    return EdgeWeights(torch.as_tensor(e), torch.ones(len(e)), num_vertices)


def _edge_vectors(points: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    return points[..., edges[:, 0], :] - points[..., edges[:, 1], :]


def procrustes_rotations(reference: torch.Tensor, deformed: torch.Tensor, graph: EdgeWeights) -> torch.Tensor:
    """Per-vertex best-fit rotations R_i with R_i (p_i - p_j) ~ (p'_i - p'_j). Shape: [..., V, 3] -> [..., V, 3, 3].

    Weighted orthogonal Procrustes: S_i = sum_j w_ij e_ij e'_ij^T = U S V^T, R_i = V D U^T with
    D = diag(1, 1, det(V U^T)) so that R_i is a rotation, never a reflection."""
    e_ref = _edge_vectors(reference, graph.edges).to(deformed.dtype)
    e_def = _edge_vectors(deformed, graph.edges)
    w = graph.weights.to(deformed)
    outer = w[:, None, None] * e_ref[..., :, None] * e_def[..., None, :]  # [..., E, 3, 3]
    batch = deformed.shape[:-2]
    cov = deformed.new_zeros(batch + (graph.num_vertices, 3, 3))
    cov = cov.index_add(-3, graph.edges[:, 0], outer.expand(batch + outer.shape[-3:]))
    return rotation_from_covariance(cov, 1e-12)


PARALLEL_SVD_MIN = 4096
"""Batches of at least this many 3x3 matrices are split over torch's CPU threads (:func:`_svd_uv`)."""
_svd_pool: tuple[int, int, ThreadPoolExecutor] | None = None  # (process id, threads, pool)


def _svd_uv(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """U and V^T of the SVD of every matrix of ``m`` [..., 3, 3]. torch decomposes a batch on the CPU one
    matrix after another on one thread; a large batch that needs no gradient is split into as many parts as
    torch has threads, decomposed side by side (each matrix on its own, so the result is bitwise the same)."""
    global _svd_pool
    threads = torch.get_num_threads()
    flat = m.reshape(-1, 3, 3)
    if (m.device.type != "cpu" or threads < 2 or len(flat) < PARALLEL_SVD_MIN
            or (m.requires_grad and torch.is_grad_enabled())):
        u, _, vh = torch.linalg.svd(m)
        return u, vh
    if _svd_pool is None or _svd_pool[:2] != (os.getpid(), threads):  # a forked child has none of its threads
        if _svd_pool is not None:
            _svd_pool[2].shutdown(wait=False)
        _svd_pool = (os.getpid(), threads, ThreadPoolExecutor(threads, thread_name_prefix="svd"))
    parts = list(_svd_pool[2].map(lambda part: torch.linalg.svd(part.detach())[::2], flat.chunk(threads)))
    return (torch.cat([p[0] for p in parts]).view(m.shape), torch.cat([p[1] for p in parts]).view(m.shape))


def rotation_from_covariance(cov: torch.Tensor, eps: float) -> torch.Tensor:
    """The Procrustes rotation of a covariance S = sum w a b^T (R a ~ b): S + eps I = U S V^T, R = V D U^T,
    D = diag(1, 1, det(V U^T)) (a rotation, never a reflection). Shape: [..., 3, 3] -> [..., 3, 3].

    The tiny isotropic ``eps`` gives a degenerate covariance the identity, not an arbitrary rotation."""
    cov = cov + eps * torch.eye(3, dtype=cov.dtype, device=cov.device)
    u, vh = _svd_uv(cov)
    v = vh.transpose(-1, -2)
    det = torch.det(v @ u.transpose(-1, -2))
    d = torch.ones_like(u[..., 0])
    d[..., 2] = torch.sign(det) + (det == 0).to(det.dtype)
    return v @ (d[..., :, None] * u.transpose(-1, -2))


def arap_energy(reference: torch.Tensor, deformed: torch.Tensor, graph: EdgeWeights,
                rotations: torch.Tensor | None = None, robust: float = 0.0) -> torch.Tensor:
    """Relative ARAP energy per frame. Shape: reference [V, 3] or [..., V, 3], deformed [..., V, 3] -> [...].

    ``rotations`` None: the "ARAP rotation" mode (Procrustes fit, held constant). Otherwise [..., V, 3, 3]
    free rotations (gradients flow into them).

    ``robust`` = c > 0: each vertex's cell (its one-ring edges) is judged on its own relative energy x_i
    (the cell's share of the energy divided by its share of the reference's), which costs
    c log(1 + x_i / c) instead of x_i, weighted by the cell's share of the reference. Small strains cost as
    before (for x << c the two agree, and as c grows the energy tends to the plain one); a few cells
    stretched far (a membrane of skin between an arm and the body, a joint) cost little more than
    moderately stretched ones, so they no longer outweigh everything else. The Procrustes rotation of a
    cell minimises its energy, hence also any increasing function of it: the "ARAP rotation" gradient stays
    exact."""
    if rotations is None:
        with torch.no_grad():
            rotations = procrustes_rotations(reference, deformed.detach(), graph)
    e_ref = _edge_vectors(reference, graph.edges).to(deformed.dtype)
    e_def = _edge_vectors(deformed, graph.edges)
    r_i = rotations[..., graph.edges[:, 0], :, :]
    residual = e_def - (r_i @ e_ref[..., :, None])[..., 0]
    w = graph.weights.to(deformed)
    energy = w * (residual ** 2).sum(-1)  # [..., E]
    scale = w * (e_ref ** 2).sum(-1)  # [E] or [..., E]
    if robust <= 0:
        return energy.sum(-1) / scale.sum(-1).clamp_min(1e-20)
    first = graph.edges[:, 0]

    def cells(x: torch.Tensor) -> torch.Tensor:  # per-edge [..., E] -> per-vertex sums [..., V]
        return x.new_zeros(*x.shape[:-1], graph.num_vertices).index_add(x.dim() - 1, first, x)

    cell_scale = cells(scale)
    relative = cells(energy) / cell_scale.clamp_min(1e-20)
    return (cell_scale * robust * torch.log1p(relative / robust)).sum(-1) / cell_scale.sum(-1).clamp_min(1e-20)


class ARAPLoss(torch.nn.Module):
    """ARAP against a fixed reference pose (``against="rest"``) or between consecutive frames
    (``against="previous"``: frame t against frame t-1 of the same input). Returns the mean over frames."""

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray, weighting: str = "cotangent", robust: float = 0.0):
        super().__init__()
        self.robust = float(robust)
        """Scale of the robust (per-cell Cauchy) energy, 0: the plain energy (:func:`arap_energy`)."""
        self.graph = (cotangent_weights(rest_vertices, faces) if weighting == "cotangent"
                      else uniform_weights(faces, len(rest_vertices)))
        self.register_buffer("rest", torch.as_tensor(np.asarray(rest_vertices, np.float32)))

    def forward(self, deformed: torch.Tensor, against: str = "rest", pairs: torch.Tensor | None = None) -> torch.Tensor:
        """``pairs`` (with ``against="previous"``): indices t of the frames whose frame t + 1 follows in
        ``deformed`` (for batches with gaps); default: every consecutive pair."""
        if against == "rest":
            return arap_energy(self.rest, deformed, self.graph, robust=self.robust).mean()
        if against == "previous":
            if pairs is None:
                pairs = torch.arange(deformed.shape[0] - 1)
            if len(pairs) == 0:
                return deformed.sum() * 0
            return arap_energy(deformed[pairs].detach(), deformed[pairs + 1], self.graph, robust=self.robust).mean()
        raise ValueError(f"against must be 'rest' or 'previous', got {against!r}")
