"""Surface sampling shared by training samples and metrics: area-weighted points at fixed barycentric
coordinates per face (the Motion 3-to-4 tracking scheme: the same (face, barycentric) pairs in every frame
give exact correspondence over time)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from render.io.mesh import vertex_normals

from .pose import _best_rotation, tangent_frames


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


@dataclass(frozen=True)
class DecodingSplit:
    """The vertices the network decodes and those taken from their decoded neighbours (:func:`decoding_split`).

    ``decoded`` [S] and ``interpolated`` [I] are vertex indices (together every vertex once, each sorted);
    ``weights`` (sparse [I, S], rows summing to 1) weighs each interpolated vertex's decoded neighbours
    (:func:`_weights`)."""

    count: int
    decoded: np.ndarray
    interpolated: np.ndarray
    weights: object = None

    def expand(self, decoded_positions: np.ndarray, rest: np.ndarray) -> np.ndarray:
        """All vertices' positions [T, V, 3] from the decoded ones [T, S, 3] and the rest pose ``rest`` [V, 3]:
        each interpolated vertex at the weighted mean of its decoded neighbours plus its rest-pose offset from
        that mean, turned by the frame's rotation (the Procrustes fit of the decoded vertices from the rest pose).
        The offset lies along the vertex's normal and is the surface's bend over an edge (the weights put the mean on
        the normal), so the turn of a part against the whole frame moves the vertex by a small fraction of an edge."""
        t_count = len(decoded_positions)
        out = np.empty((t_count, self.count, 3), np.float32)
        out[:, self.decoded] = decoded_positions
        if not len(self.interpolated):
            return out
        rest = np.asarray(rest, np.float64)
        ref = rest[self.decoded]
        positions = np.asarray(decoded_positions, np.float64)
        rot = _best_rotation(ref, positions)  # [T, 3, 3]
        mean = self.weights @ positions.transpose(1, 0, 2).reshape(len(self.decoded), -1)  # [I, T 3]
        offset = rest[self.interpolated] - self.weights @ ref  # [I, 3]
        out[:, self.interpolated] = mean.reshape(-1, t_count, 3).transpose(1, 0, 2) + offset @ rot.transpose(0, 2, 1)
        return out


ROUNDS = 6
"""Rounds of :func:`decoding_split` (each takes a set of vertices no two of which are neighbours)."""
MAX_NEGATIVE = 0.5
"""How negative an interpolation weight may be (a vertex a little outside its decoded neighbours: the weights'
absolute values then sum to at most 2); a vertex that needs more is decoded."""


def decoding_split(faces: np.ndarray, vertices: np.ndarray, min_decoded: int | None = 3, seed: int = 0,
                   normals: np.ndarray | None = None) -> DecodingSplit:
    """Which of a mesh's ``vertices`` [V, 3] (with ``faces`` [F, 3]) the network must decode, the others being
    interpolated from their decoded one-ring neighbours (:meth:`DecodingSplit.expand`): a vertex may be interpolated
    where at least ``min_decoded`` of its neighbours stay decoded and its interpolated neighbours keep as many; in
    :data:`ROUNDS` rounds, each taking the vertices that may and outrank each neighbour that may too (Luby's
    independent sets), by a pseudo-random rank of their position (the same split for any order of the vertices).
    None: every vertex decoded. With 3, about half of a triangle mesh's vertices are interpolated. ``normals``
    [V, 3]: the vertices' unit normals, if known (default: the area-weighted ones)."""
    count = len(vertices)
    everything = np.arange(count)
    if min_decoded is None or count == 0 or len(faces) == 0:
        return DecodingSplit(count, everything, everything[:0])
    import scipy.sparse as sp

    f = np.asarray(faces, np.int64)
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()  # each face's edges
    a, b = np.concatenate([a, b]), np.concatenate([b, a])
    apart = a != b
    adjacency = sp.csr_matrix((np.ones(int(apart.sum()), np.int32), (a[apart], b[apart])), shape=(count, count))
    adjacency.sum_duplicates()
    adjacency.data[:] = 1  # an edge of two faces once
    left = np.diff(adjacency.indptr)  # each vertex's decoded neighbours
    src, dst = np.repeat(np.arange(count), left), adjacency.indices  # every edge both ways
    taken = np.zeros(count, bool)
    directions = np.random.default_rng(seed).normal(size=(ROUNDS, 3)) * 1e3
    position = np.asarray(vertices, np.float64)
    per = lambda values: adjacency @ values.astype(np.int32)  # the sum over each vertex's neighbours
    for r in range(ROUNDS):
        # in rounds (Luby's): eligible vertices that outrank every eligible neighbour are taken at once, so no two
        # neighbours in one round; an interpolated vertex must keep min_decoded decoded neighbours
        full = taken & (left <= min_decoded)
        eligible = ~taken & (left >= min_decoded) & (per(full) == 0)
        if not eligible.any():
            break
        rank = np.modf(np.abs(np.sin(position @ directions[r]) * 43758.5453))[0]  # in [0, 1), from the position
        lower = (rank[src] < rank[dst]) | ((rank[src] == rank[dst]) & (src < dst))
        beaten = eligible[src] & eligible[dst] & lower
        chosen = eligible & (np.bincount(src[beaten], minlength=count) == 0)
        short = taken & (left - per(chosen) < min_decoded)  # two chosen around one interpolated vertex
        chosen &= per(short) == 0
        taken |= chosen
        left -= per(chosen)
    normals = vertex_normals(position, f) if normals is None else np.asarray(normals, np.float64)
    while True:  # decode the vertices that lie outside their decoded neighbours, until none does
        interpolated = np.flatnonzero(taken)
        decoded = np.flatnonzero(~taken)
        if not len(interpolated):
            return DecodingSplit(count, everything, everything[:0])
        # each interpolated vertex's decoded neighbours, side by side (padded): [I, k]
        row = np.full(count, -1)
        row[interpolated] = np.arange(len(interpolated))
        keep = taken[src] & ~taken[dst]
        rows, cols = row[src[keep]], dst[keep]  # (src is sorted: the rows come in order)
        counts = np.bincount(rows, minlength=len(interpolated))
        slot = np.arange(len(rows)) - np.repeat(np.cumsum(counts) - counts, counts)
        near = np.zeros((len(interpolated), counts.max()), np.int64)
        near[rows, slot] = cols
        valid = np.zeros(near.shape, bool)
        valid[rows, slot] = True
        weights, outside = _weights(position, normals, interpolated, near, valid)
        if not outside.any():
            break
        taken[interpolated[outside]] = False
    index = np.full(count, -1)
    index[decoded] = np.arange(len(decoded))
    matrix = sp.csr_matrix((weights[rows, slot], (rows, index[cols])), shape=(len(interpolated), len(decoded)))
    return DecodingSplit(count, decoded, interpolated, matrix)


def _weights(position: np.ndarray, normals: np.ndarray, interpolated: np.ndarray, near: np.ndarray,
             valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The weights [I, k] of each interpolated vertex's decoded neighbours ``near`` [I, k] (where ``valid``): the
    nearest to equal weights that sum to 1 and whose weighted mean of the neighbours lies on the normal through the
    vertex (no offset in its tangent plane: the offset left is the surface's bend over an edge, so a part's own
    turn barely moves the vertex from where it belongs). -> (weights [I, k], which vertices lie too far outside
    their neighbours for that: a weight below -:data:`MAX_NEGATIVE`)."""
    uniform = valid / valid.sum(1, keepdims=True)
    first, second = tangent_frames(normals[interpolated])
    rel = position[near] - position[interpolated][:, None]  # [I, k, 3]
    # the constraints C w = (0, 0, 1), C's rows the neighbours' tangent coordinates (x, y: the weighted mean's, both
    # 0) and ones (the weights' sum); w = u + C^T (C C^T)^-1 ((0, 0, 1) - C u), the 3x3 C C^T solved by its adjugate
    x = np.einsum("ikd,id->ik", rel, first) * valid
    y = np.einsum("ikd,id->ik", rel, second) * valid
    gxx, gxy, gyy = (x * x).sum(1), (x * y).sum(1), (y * y).sum(1)
    gx, gy, n = x.sum(1), y.sum(1), valid.sum(1).astype(np.float64)
    r = np.stack([-(x * uniform).sum(1), -(y * uniform).sum(1), 1.0 - uniform.sum(1)], -1)
    a00, a01, a02 = gyy * n - gy * gy, gx * gy - gxy * n, gxy * gy - gx * gyy  # the adjugate (symmetric)
    a11, a12, a22 = gxx * n - gx * gx, gxy * gx - gxx * gy, gxx * gyy - gxy * gxy
    det = gxx * a00 + gxy * a01 + gx * a02
    with np.errstate(divide="ignore", invalid="ignore"):  # det 0 (neighbours on a line, duplicate faces): the
        # weights come out non-finite, and such a vertex is decoded instead (below)
        lx = (a00 * r[:, 0] + a01 * r[:, 1] + a02 * r[:, 2]) / det
        ly = (a01 * r[:, 0] + a11 * r[:, 1] + a12 * r[:, 2]) / det
        ls = (a02 * r[:, 0] + a12 * r[:, 1] + a22 * r[:, 2]) / det
        w = uniform + (x * lx[:, None] + y * ly[:, None] + ls[:, None]) * valid
    return w, ~np.isfinite(w).all(1) | (w < -MAX_NEGATIVE).any(1)
