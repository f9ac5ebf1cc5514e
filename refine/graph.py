"""Embedded deformation graph (Sumner et al. 2007) with geodesic node weights: the correction model.

Nodes are farthest-point samples of the rest mesh's vertices. Each vertex is driven by its ``k`` nearest
nodes in *geodesic* distance (Dijkstra along mesh edges), with Gaussian weights of that distance. This is
what lets the refinement pull stuck parts apart (DESIGN.md, "vertex sticking"): two legs that touch in the
rest pose are close in space but far apart along the surface, so no node drives both, and each can
follow its own silhouette. Euclidean weights (``geodesic=False``, kept for the measurement) tie them.
Where a mesh fuses the touching parts (marching cubes of touching limbs, as the benchmark's sticking assets
are), the surface path is short too; ``crease`` lengthens it across the concave valley along the contact.

Per frame t every node k has a rotation R_k(t) (axis-angle) and a translation t_k(t), applied about the
node's position in the raw (feed-forward) frame:
    v_i(t) = sum_k w_ik [R_k(t) (x_i(t) - g_k(t)) + g_k(t) + t_k(t)] + r_i(t)
with x(t) the raw vertices, g_k(t) = x_{node k}(t) and optional per-vertex residuals r_i(t). Zero
parameters give back the raw frames exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from regularizers.arap import mesh_edges, rotation_from_covariance


def farthest_points(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices of ``count`` farthest-point samples (deterministic, from ``start``)."""
    count = min(int(count), len(points))
    chosen = np.empty(count, np.int64)
    chosen[0] = start
    dist = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, count):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def vertex_concavity(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per vertex, the largest angle (radians) between the normals of two adjacent faces that meet in a
    concave (valley) edge at the vertex; 0 where every incident edge is convex or flat. Parts fused
    where they touch (an arm meshed against the torso) meet in such a valley.

    Shape: vertices [V, 3], faces [F, 3] -> [V]."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    out = np.zeros(len(vertices))
    if len(mesh.face_adjacency) == 0:
        return out
    if not mesh.is_winding_consistent:  # a flipped face would read as a crease along its edges
        trimesh.repair.fix_winding(mesh)
    angle = np.nan_to_num(np.asarray(mesh.face_adjacency_angles, np.float64))
    angle = np.where(mesh.face_adjacency_convex, 0.0, angle)
    edges = mesh.face_adjacency_edges
    np.maximum.at(out, edges[:, 0], angle)
    np.maximum.at(out, edges[:, 1], angle)
    return out


def edge_graph(vertices: np.ndarray, faces: np.ndarray, crease: float = 0.0):
    """Sparse symmetric matrix of mesh edge lengths; with ``crease`` > 0 each edge is lengthened by the
    factor 1 + crease * c, c the larger :func:`vertex_concavity` of its ends, so that a path across a
    valley between fused parts is long (part boundaries lie along concave creases, the "minima rule" of
    mesh segmentation)."""
    e = mesh_edges(faces)
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1) + 1e-12
    if crease > 0:
        c = vertex_concavity(vertices, faces)
        length = length * (1.0 + crease * np.maximum(c[e[:, 0]], c[e[:, 1]]))
    n = len(vertices)
    return coo_matrix((np.concatenate([length, length]), (np.concatenate([e[:, 0], e[:, 1]]),
                                                           np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)).tocsr()


@dataclass
class GraphWeights:
    nodes: np.ndarray
    """[N] vertex index of each node."""
    neighbors: np.ndarray
    """[V, k] node indices driving each vertex."""
    weights: np.ndarray
    """[V, k] non-negative weights, rows summing to 1."""
    spacing: float
    """Node spacing (the largest distance from a vertex to its nearest node, Euclidean)."""


def graph_weights(vertices: np.ndarray, faces: np.ndarray, num_nodes: int = 256, k: int = 4,
                  geodesic: bool = True, chunk: int = 32, crease: float = 0.0) -> GraphWeights:
    """Nodes and vertex weights. Without ``crease``, a vertex with no node within the geodesic search radius
    (a thin or separate part) gets a node of its own, so every connected component is driven by its own
    nodes; with it, the radius is unbounded and only a vertex that reaches no node at all (a separate part)
    gets one.
    ``crease``: geodesic distances lengthened across concave creases (:func:`edge_graph`), so that parts
    fused where they touch take their weights from their own nodes; the nodes stay the same farthest-point
    samples, and the search radius is unbounded (the spacing does not bound creased distances), so even a
    tiny ``crease`` is not quite the plain graph. Euclidean weights (``geodesic=False``) ignore it."""
    vertices = np.asarray(vertices, np.float64)
    nodes = list(farthest_points(vertices, num_nodes))
    # node spacing: the largest distance from a vertex to its nearest node
    spacing = max(float(cKDTree(vertices[nodes]).query(vertices)[0].max()), 1e-6)
    # the search radius bounds the Dijkstra runs; across creases distances are longer than the spacing says,
    # so there it is unbounded (the farthest-point nodes stay the same; every vertex takes its k nearest)
    unbounded = geodesic and crease > 0
    radius = np.inf if unbounded else 3.0 * spacing
    sigma = spacing
    n = len(vertices)
    best_d = np.full((n, k), np.inf)
    best_i = np.zeros((n, k), np.int64)

    def add(node_ids: list[int], first: int) -> None:
        nonlocal best_d, best_i
        if geodesic:
            d = dijkstra(graph, indices=node_ids, limit=radius)  # [m, V], inf beyond the radius
        else:
            d = np.linalg.norm(vertices[None] - vertices[node_ids][:, None], axis=-1)
            d[d > radius] = np.inf
        all_d = np.concatenate([best_d, d.T], axis=1)
        all_i = np.concatenate([best_i, np.arange(first, first + len(node_ids))[None].repeat(n, 0)], axis=1)
        order = np.argsort(all_d, axis=1, kind="stable")[:, :k]
        best_d = np.take_along_axis(all_d, order, 1)
        best_i = np.take_along_axis(all_i, order, 1)

    graph = edge_graph(vertices, faces, crease) if geodesic else None
    for start in range(0, len(nodes), chunk):
        add(nodes[start:start + chunk], start)
    while True:
        uncovered = np.flatnonzero(~np.isfinite(best_d[:, 0]))
        if len(uncovered) == 0:
            break
        new = int(uncovered[0])
        nodes.append(new)
        add([new], len(nodes) - 1)
    # unbounded (crease), all k nodes may lie far: subtracting the nearest one's squared distance keeps the
    # exponentials from underflowing and leaves the normalised weights as they are
    near = best_d[:, :1] ** 2 if unbounded else 0.0
    w = np.where(np.isfinite(best_d), np.exp(-(best_d ** 2 - near) / (2 * sigma ** 2)), 0.0)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    return GraphWeights(np.asarray(nodes, np.int64), best_i, w.astype(np.float32), spacing)


def fit_node_transforms(rest: torch.Tensor, frames: torch.Tensor, weights: GraphWeights,
                        chunk: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """Per frame and node, the rigid transform that best maps the node's rest neighbourhood onto the frame
    (weighted Procrustes over the vertices the node drives, with the reflection fix), ``chunk`` frames at a time.

    Shape: rest [V, 3], frames [T, V, 3] -> rotations [T, N, 3, 3], translations [T, N, 3] in the
    parameterisation R (p - g) + g + t of :class:`DeformationGraph` (g: the node's rest position)."""
    if frames.shape[0] > chunk:
        parts = [fit_node_transforms(rest, frames[i:i + chunk], weights, chunk) for i in range(0, frames.shape[0], chunk)]
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    nb = torch.as_tensor(weights.neighbors).reshape(-1)  # [V*k]
    w = torch.as_tensor(weights.weights, dtype=frames.dtype).reshape(-1)
    vid = torch.arange(rest.shape[0]).repeat_interleave(weights.neighbors.shape[1])
    n = len(weights.nodes)
    t_count = frames.shape[0]
    mass = torch.zeros(n, dtype=frames.dtype).index_add(0, nb, w).clamp_min(1e-12)
    p = rest[vid].to(frames.dtype)  # [M, 3]
    q = frames[:, vid]  # [T, M, 3]
    c = torch.zeros(n, 3, dtype=frames.dtype).index_add(0, nb, w[:, None] * p) / mass[:, None]
    c2 = torch.zeros(t_count, n, 3, dtype=frames.dtype).index_add(1, nb, w[None, :, None] * q) / mass[None, :, None]
    a = p - c[nb]
    b = q - c2[:, nb]
    cov = torch.zeros(t_count, n, 3, 3, dtype=frames.dtype).index_add(1, nb, w[None, :, None, None] * a[None, :, :, None] * b[..., None, :])
    rot = rotation_from_covariance(cov, 1e-9)
    g = rest[torch.as_tensor(weights.nodes)].to(frames.dtype)
    trans = c2 - g[None] - (rot @ (c - g)[None, ..., None])[..., 0]
    return rot, trans


def keyframe_basis(num_frames: int, every: int) -> np.ndarray:
    """Linear interpolation weights [T, K] from keyframes 0, every, 2 * every, ... and the last frame."""
    if every < 1:
        raise ValueError(f"keyframe spacing must be >= 1, got {every}")
    keys = np.unique(np.append(np.arange(0, num_frames, every), num_frames - 1))
    if len(keys) == 1:
        return np.ones((num_frames, 1), np.float32)
    t = np.arange(num_frames)
    basis = np.zeros((num_frames, len(keys)), np.float32)
    right = np.clip(np.searchsorted(keys, t, side="right"), 1, len(keys) - 1)
    left = right - 1
    frac = (t - keys[left]) / (keys[right] - keys[left])
    basis[t, left] = 1 - frac
    basis[t, right] += frac
    return basis


class DeformationGraph(torch.nn.Module):
    """Corrections on top of the raw frames. Parameters ``rotation`` (axis-angle) and ``translation``
    [T, N, 3], and ``residual`` [T, V, 3] when enabled, all starting at zero.

    ``anchor="raw"``: the graph deforms each raw frame (x = raw, g = the node's raw position); zero
    parameters give the raw frames exactly. ``anchor="rest"``: the graph deforms the rest mesh and every
    node starts from its best rigid fit to the raw frame (:func:`fit_node_transforms`), so the start is
    the raw motion made locally rigid: the raw frames' stretching is gone before any image loss acts.

    ``keyframe_every`` = s > 0: the node corrections live on keyframes (frames 0, s, 2s, ..., and the last)
    and are interpolated linearly in between (``rotation``/``translation`` [K, N, 3]); every step then moves
    all the frames near the ones it renders, and the correction is smooth in time. The rest anchor's
    starting fits stay per frame."""

    def __init__(self, weights: GraphWeights, num_frames: int, num_vertices: int, residuals: bool = True,
                 anchor: str = "raw", rest: np.ndarray | None = None, raw: np.ndarray | None = None,
                 keyframe_every: int = 0):
        super().__init__()
        if anchor not in ("raw", "rest"):
            raise ValueError(f"anchor must be 'raw' or 'rest', got {anchor!r}")
        self.anchor = anchor
        self.register_buffer("nodes", torch.as_tensor(weights.nodes))
        self.register_buffer("neighbors", torch.as_tensor(weights.neighbors))
        self.register_buffer("weights", torch.as_tensor(weights.weights))
        n = len(weights.nodes)
        if anchor == "rest":
            if rest is None or raw is None:
                raise ValueError("anchor='rest' needs the rest vertices and the raw frames")
            rest_t = torch.as_tensor(np.asarray(rest, np.float32))
            rot0, trans0 = fit_node_transforms(rest_t.double(), torch.as_tensor(np.asarray(raw, np.float64)), weights)
            self.register_buffer("rest", rest_t)
            self.register_buffer("rotation0", rot0.float())
            self.register_buffer("translation0", trans0.float())
        self.keyframed = keyframe_every > 0
        if self.keyframed:
            self.register_buffer("basis", torch.as_tensor(keyframe_basis(num_frames, keyframe_every)))
        count = self.basis.shape[1] if self.keyframed else num_frames
        self.rotation = torch.nn.Parameter(torch.zeros(count, n, 3))
        self.translation = torch.nn.Parameter(torch.zeros(count, n, 3))
        self.residual = torch.nn.Parameter(torch.zeros(num_frames, num_vertices, 3)) if residuals else None

    @property
    def num_nodes(self) -> int:
        return len(self.nodes)

    def forward(self, raw: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Corrected vertices of the given frames. Shape: raw [B, V, 3] (the raw frames ``frames`` [B]) -> [B, V, 3]."""
        from kornia.geometry.conversions import axis_angle_to_rotation_matrix

        b = raw.shape[0]
        if self.keyframed:
            basis = self.basis[frames]  # [B, K]
            rotation = torch.einsum("bk,knc->bnc", basis, self.rotation)
            trans = torch.einsum("bk,knc->bnc", basis, self.translation)
        else:
            rotation, trans = self.rotation[frames], self.translation[frames]
        rot = axis_angle_to_rotation_matrix(rotation.reshape(-1, 3)).reshape(b, -1, 3, 3)
        if self.anchor == "rest":
            rot = rot @ self.rotation0[frames]
            trans = trans + self.translation0[frames]
            x = self.rest[None].expand(b, -1, -1)
            centres = self.rest[self.nodes][None].expand(b, -1, -1)
        else:
            x, centres = raw, raw[:, self.nodes]
        nb = self.neighbors  # [V, k]
        g = centres[:, nb]  # [B, V, k, 3]
        moved = (rot[:, nb] @ (x[:, :, None, :] - g)[..., None])[..., 0] + g + trans[:, nb]
        out = (self.weights[None, :, :, None] * moved).sum(2)
        if self.residual is not None:
            out = out + self.residual[frames]
        return out
