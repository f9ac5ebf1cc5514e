"""Meshes and mesh sequences: containers, validation, normalisation, loading.

Vertex count and order are always kept exactly as in the file (the output contract indexes vertices by
their position in the input). ``colors`` are display-referred (sRGB-encoded) values in [0, 1], the same
space as video pixels, so that rendered vertex colours compare directly with input frames.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MeshError

MAX_VERTICES = 5_000_000
"""Meshes beyond this are refused before anything is allocated for them."""

DEFAULT_COLOR = (0.7, 0.7, 0.7)
"""Colour of vertices whose file gives none."""

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply")


@dataclass
class Mesh:
    """A triangle mesh with per-vertex colours.

    Shape:
        vertices: [V, 3] float32; faces: [F, 3] int32; colors: [V, 3] float32 in [0, 1].
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    name: str = ""

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        if self.colors is None:
            self.colors = np.tile(np.asarray(DEFAULT_COLOR, np.float32), (len(self.vertices), 1))
        self.colors = np.ascontiguousarray(np.clip(self.colors, 0.0, 1.0), dtype=np.float32)
        validate_mesh(self.vertices, self.faces, self.colors, self.name)
        v = self.vertices.astype(np.float64)
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        extent = float(np.ptp(v, axis=0).max())
        if not np.linalg.norm(np.cross(b - a, c - a), axis=1).max() > 1e-12 * extent ** 2:
            raise MeshError(f"mesh {self.name + ': ' if self.name else ''}every face has zero area (a degenerate mesh)")

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    def vertex_normals(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """Area-weighted unit vertex normals of these faces over ``vertices`` (default: the rest pose)."""
        return vertex_normals(self.vertices if vertices is None else vertices, self.faces)


@dataclass
class MeshSequence:
    """An animated mesh: one position per vertex per frame, shared faces and colours.

    Shape:
        vertices: [T, V, 3] float32; faces: [F, 3] int32; colors: [V, 3] float32.
    """

    vertices: np.ndarray
    faces: np.ndarray
    fps: float
    colors: np.ndarray | None = None
    name: str = ""
    times: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        if self.vertices.ndim != 3 or self.vertices.shape[-1] != 3 or len(self.vertices) == 0:
            raise MeshError(f"sequence vertices must have shape [T, V, 3] with T >= 1, got {self.vertices.shape}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise MeshError(f"sequence fps must be a positive number, got {self.fps}")
        self.fps = float(self.fps)
        rest = Mesh(self.vertices[0], self.faces, self.colors, self.name)
        self.faces, self.colors = rest.faces, rest.colors
        if not np.isfinite(self.vertices).all():
            bad = int(np.argwhere(~np.isfinite(self.vertices).all(axis=(1, 2)))[0, 0])
            label = f"sequence {self.name}" if self.name else "sequence"
            raise MeshError(f"{label} has NaN or infinite vertices in frame {bad}")
        if self.times is None:
            self.times = np.arange(len(self.vertices), dtype=np.float64) / self.fps

    @property
    def num_frames(self) -> int:
        return len(self.vertices)

    def rest_mesh(self) -> Mesh:
        return Mesh(self.vertices[0], self.faces, self.colors, self.name)


@dataclass(frozen=True)
class Normalization:
    """``x -> (x - center) * scale``: bounding-box centre to the origin, largest extent to 1.

    The Motion 3-to-4 convention (objects inside [-0.5, 0.5]^3); kept so that every output can be
    mapped back to the input mesh's own coordinates.
    """

    center: tuple[float, float, float]
    scale: float

    @classmethod
    def fit(cls, vertices: np.ndarray) -> "Normalization":
        lo, hi = vertices.min(axis=0).astype(np.float64), vertices.max(axis=0).astype(np.float64)
        extent = float((hi - lo).max())
        if not np.isfinite(extent) or extent <= 0:
            raise MeshError("mesh has zero extent: all vertices coincide")
        return cls(center=tuple((lo + hi) / 2), scale=1.0 / extent)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return ((np.asarray(points, np.float64) - self.center) * self.scale).astype(np.float32)

    def invert(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, np.float64) / self.scale + self.center).astype(np.float32)


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None, name: str = "") -> None:
    """Raise :class:`MeshError` unless the arrays form a usable triangle mesh."""
    label = f"mesh {name}: " if name else "mesh: "
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshError(f"{label}vertices must have shape [V, 3], got {vertices.shape}")
    if len(vertices) == 0:
        raise MeshError(f"{label}has no vertices")
    if len(vertices) > MAX_VERTICES:
        raise MeshError(f"{label}{len(vertices)} vertices exceed the limit of {MAX_VERTICES}")
    if not np.isfinite(vertices).all():
        raise MeshError(f"{label}has NaN or infinite vertex coordinates")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{label}faces must have shape [F, 3] (triangles), got {faces.shape}")
    if len(faces) == 0:
        raise MeshError(f"{label}has no faces")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{label}face indices out of range [0, {len(vertices)})")
    if colors is not None and colors.shape != vertices.shape:
        raise MeshError(f"{label}colors must have shape {vertices.shape}, got {colors.shape}")


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals. Shape: vertices [V, 3], faces [F, 3] -> [V, 3]."""
    v = np.asarray(vertices, np.float64)
    tri = v[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area: area weighting
    normals = np.zeros_like(v)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return (normals / np.where(length > 0, length, 1.0)).astype(np.float32)


WELD_TOLERANCE = 1e-7
"""Vertices closer than this fraction of the bounding-box diagonal (directly or through a chain of such
vertices) are one point of the surface."""


@dataclass(frozen=True)
class Weld:
    """The surface's own topology when a file splits vertices at seams.

    glTF and most exporters duplicate a vertex wherever its normal, UV or colour changes (flat shading,
    texture seams). Fox.glb, for example, is 576 separate triangles, 1,728 vertices on 290 points. Code
    that needs neighbours works on the welded mesh: the deformation graph, ARAP, the Laplacian, and the
    network's normals and surface. Everything given back is expanded to the file's vertices, so duplicates
    move together and seams do not tear.

    Shape: index [V] (file vertex -> welded vertex); first [W] (welded vertex -> its first file vertex,
    welded vertices numbered in that order); faces [F', 3] over welded vertices (faces that collapse to an
    edge or a point are dropped).
    """

    index: np.ndarray
    first: np.ndarray
    faces: np.ndarray

    @property
    def identity(self) -> bool:
        """True when no two vertices share a position (nothing to weld)."""
        return len(self.first) == len(self.index)

    def reduce(self, values: np.ndarray) -> np.ndarray:
        """Mean over each welded vertex's duplicates, in the input's dtype. Shape: [..., V, C] -> [..., W, C]."""
        values = np.asarray(values)
        if values.ndim < 2 or values.shape[-2] != len(self.index):
            raise ValueError(f"expected values of shape [..., {len(self.index)}, C], got {values.shape}")
        if self.identity:
            return values
        order = np.argsort(self.index, kind="stable")
        counts = np.bincount(self.index, minlength=len(self.first))[:, None]
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        flat = values.reshape((-1,) + values.shape[-2:])
        out = np.empty((len(flat), len(self.first), flat.shape[-1]), values.dtype)
        for i in range(0, len(flat), 16):  # in float64 (equal duplicates stay exact), 16 frames at a time
            sums = np.add.reduceat(np.take(flat[i:i + 16], order, axis=1), starts, axis=1, dtype=np.float64)
            out[i:i + 16] = sums / counts
        return out.reshape(values.shape[:-2] + out.shape[-2:])

    def expand(self, values: np.ndarray) -> np.ndarray:
        """Welded values back on the file's vertices. Shape: [..., W, C] -> [..., V, C]."""
        return values if self.identity else np.take(values, self.index, axis=-2)


@contextmanager
def _denormals_kept():
    """Denormal floats kept (not flushed to zero) inside the block. The commands flush them for speed
    (``torch.set_flush_denormal``), and scipy's cKDTree then crashes (segmentation fault, measured with
    scipy 1.17) on point sets with duplicate points."""
    flushed = (np.array([1e-300]) * 1e-10)[0] == 0.0  # the calling thread's current mode
    if not flushed:
        yield
        return
    import torch

    torch.set_flush_denormal(False)
    try:
        yield
    finally:
        torch.set_flush_denormal(True)


def weld(vertices: np.ndarray, faces: np.ndarray, tolerance: float = WELD_TOLERANCE) -> Weld:
    """Merge vertices that share a position (closer than ``tolerance`` times the bounding-box diagonal);
    vertex order and count of the file are untouched (see :class:`Weld`)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    n = len(v)
    labels = np.arange(n)
    if n > 1:
        radius = float(np.linalg.norm(v.max(0) - v.min(0))) * tolerance
        if radius > 0:
            with _denormals_kept():
                pairs = cKDTree(v).query_pairs(radius, output_type="ndarray")
        else:  # every vertex at one position
            pairs = np.stack([np.zeros(n - 1, np.int64), np.arange(1, n)], axis=1)
        if len(pairs):
            graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
            labels = connected_components(graph, directed=False)[1]
    # welded vertices numbered in the order of their first file vertex
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index, first = rank[inverse.reshape(-1)], first[order]
    welded = index[faces]
    keep = (welded[:, 0] != welded[:, 1]) & (welded[:, 1] != welded[:, 2]) & (welded[:, 0] != welded[:, 2])
    return Weld(index.astype(np.int64), first.astype(np.int64), np.ascontiguousarray(welded[keep], np.int32))


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)


def load_mesh(path: str | Path) -> Mesh:
    """Load a static mesh (.glb, .gltf incl. Draco, .obj, .ply) with vertex order kept.

    glTF assets are returned in their default pose (node transforms applied, skinning evaluated with the
    joints' rest transforms, default morph weights); several primitives are concatenated in scene order.
    """
    path = Path(path)
    if not path.exists():
        raise MeshError(f"mesh file not found: {path}")
    if not path.is_file():
        raise MeshError(f"mesh path is not a file: {path}")
    suffix = path.suffix.lower()
    if suffix in (".glb", ".gltf"):
        from .gltf import GltfAsset

        return GltfAsset(path).rest_mesh()
    if suffix in (".obj", ".ply"):
        return _load_with_trimesh(path)
    raise MeshError(f"unsupported mesh format {suffix or '(none)'} for {path}; use one of {', '.join(MESH_SUFFIXES)}")


def _load_with_trimesh(path: Path) -> Mesh:
    import warnings

    import trimesh

    # numbers beyond float32 (or garbage read as numbers) warn while they are cast; the Mesh's own check then
    # says in one line that they are not finite
    with warnings.catch_warnings(), np.errstate(over="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            loaded = trimesh.load(str(path), process=False, maintain_order=True, force="mesh")
        except Exception as exc:  # trimesh raises many unrelated types on corrupt files
            raise MeshError(f"cannot read mesh {path}: {type(exc).__name__}: {exc}".rstrip(": ")) from None
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
            raise MeshError(f"cannot read mesh {path}: no triangle geometry found (no faces)")
        vertices = np.asarray(loaded.vertices, np.float32)
    faces = np.asarray(loaded.faces, np.int64).reshape(-1, 3)
    colors = None
    visual = loaded.visual
    try:
        if visual is not None and visual.kind == "texture":
            visual = visual.to_color()
        if visual is not None and visual.kind in ("vertex", "face"):
            vc = np.asarray(visual.vertex_colors, np.float32)[:, :3] / 255.0
            if len(vc) == len(vertices):
                colors = vc
    except Exception:
        colors = None  # a broken material should not make the geometry unusable
    return Mesh(vertices, faces, colors, name=path.stem)
