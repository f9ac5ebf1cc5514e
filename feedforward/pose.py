"""Pose correction: the network's per-frame rigid motion corrected by matching frame-0 patches in each frame.

The small network reads the image-plane translation of the object well but hardly its rotation
(docs/network.md, "Where the error is"). This step, run after the network and before any refinement, takes
surface points that frame 0 shows with texture, looks in frame t for each point's frame-0 patch near where
the network put the point (normalised cross-correlation over a search window), and fits one small rigid
correction of the whole frame (a rotation about the frame's centroid and a translation across the camera's
axis, never along it) to those matches by robust Gauss-Newton on the reprojection error. A correction is
kept only where it explains the matches clearly better than none; otherwise the network's frame stands.
The non-rigid part of the network's prediction moves with the correction, unchanged.

Each frame-0 patch is warped by the frame's current pose estimate before matching (the map of the surface's
tangent plane from frame t's image to frame 0's), so that a turned surface is still recognised. Each frame
also starts from the previous frame's correction carried over, beside the network's own frame; the carried
start is kept where clearly more points support its result. A correction that moves the mesh off the frame's
silhouette (more of its vertices projecting onto the background than the network's frame, by a margin) is
refused: it fitted the matches of a bend, not the frame's pose. Last, the frames' corrections are smoothed over
time (a Gaussian over the frames; a frame without one counts as none): each is fitted to its own frame's matches and
is off by a few degrees either way from frame to frame.

With ``depth`` (off by default), each corrected frame is also moved along the camera's line of sight to fit the
scale of its matches, and those shifts are smoothed over time. That fits the benchmark's procedural clips and
not the real assets: the scale of the matches is as much the mesh's size as its depth (docs/network.md, "Depth
from the scale of the matches").

It is an estimator of five numbers per frame (six with ``depth``), not an optimisation of the mesh (docs/network.md, "Pose
correction", for its cost on this CPU). Its settings were chosen on clips of the held-out families that are
not benchmark cases (``tests/benchmarks/pose_errors.py --set dev``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F

from render.camera import Camera, visible_vertices
from render.errors import InputError, check_integer_fields


LOSSES = ("cauchy", "huber")


@dataclass(frozen=True)
class PoseCorrection:
    """Settings of :func:`correct_poses`."""

    size: int = 128
    """Longer image side the matching runs at (frames are area-downsampled to it, never upsampled)."""
    patch: int = 7
    """Side of the matched square patches, in pixels at ``size`` (odd)."""
    radius: int = 12
    """Search radius around the network's projection of each point, in pixels at ``size``."""
    points: int = 200
    """Surface points (vertices seen and textured in frame 0) matched in every frame."""
    min_ncc: float = 0.7
    """Normalised cross-correlation a match needs to count."""
    min_texture: float = 0.15
    """Norm of a point's zero-mean frame-0 patch (colours in [0, 1]) below which it is too plain to match."""
    min_matches: int = 20
    """Matches a frame needs before it is corrected at all."""
    min_gain: float = 0.2
    """A correction is kept only where it lowers the robust reprojection cost of the matches by this fraction,
    and the carried start only where it is this fraction less unsupported than the network's."""
    rounds: int = 3
    """Match-and-fit rounds per frame (each from the frame as the previous round left it)."""
    iterations: int = 6
    """Gauss-Newton iterations per fit."""
    loss: str = "cauchy"
    """Robust loss of the reprojection error: cauchy or huber."""
    robust_px: float = 2.0
    """Scale of the robust loss, in pixels at ``size``."""
    warp: bool = True
    """Warp each frame-0 patch by the frame's current pose estimate before matching it."""
    carry: bool = True
    """Also start each frame from the previous frame's correction, kept where clearly more points support it."""
    support_px: float = 3.0
    """Distance from its match beyond which a point does not support a pose, in pixels at ``size``."""
    depth: bool = False
    """Also fit each corrected frame's shift along the camera's line of sight to its centroid to the scale of its
    matches, then smooth those shifts over time (a running median, then a Gaussian; frames without a fit count as
    no shift): one view sees depth only through a small change of scale, too noisy to trust frame by frame. Off by
    default: the scale of the matches is the mesh's size as much as its depth, and where the network gets the size
    wrong (it shrinks the real assets by 2-7%), the fit moves the mesh in depth to make up for it (docs/network.md,
    "Depth from the scale of the matches")."""
    depth_every_frame: bool = False
    """With ``depth``, also fit the depth of the frames whose rigid correction was not kept (from the frame as the
    network gave it): off, the pose correction's own default; on, the refinement's depth start
    (:mod:`refine.depth`), which runs on frames already corrected, where few corrections are kept."""
    depth_median: int = 5
    """Frames (odd) of the running median over the frames with a depth fit."""
    depth_sigma: float = 4.0
    """Standard deviation in frames of the Gaussian that smooths the depth shifts over all frames (0: none)."""
    depth_max: float = 0.05
    """A frame's depth fit is dropped when, after ``depth_anchor``'s correction, it moves the mesh by more than
    this fraction of its distance from the camera (5%: 0.11 at the default camera's distance of 2.2)."""
    depth_anchor: int = 3
    """The median of the depth fits of frames 1 to this one is taken for the network's own error of size, not
    motion (the object hardly moves in depth in its first frames), and taken off every fit (0: none; a clip of at
    most this many frames after frame 0 is thus never moved in depth)."""
    smooth: float = 1.5
    """Standard deviation in frames of the Gaussian that smooths the frames' rigid corrections over time (rotations
    as unit quaternions, shifts as vectors; a frame left as the network gave it counts as no correction; 0: none).
    Each frame is matched on its own, and its correction is off by a few degrees in either direction from frame to
    frame, where the true motion is smooth (docs/network.md, "Smoothing the corrections over time")."""
    silhouette_slack: float = 0.1
    """A correction is kept only where the share of the mesh's vertices that project onto the background (off
    the frame's foreground mask, dilated by one pixel at ``size``) rises by at most this much over the network's
    frame; 1 turns the check off."""
    seed: int = 0
    """Seed of the choice of points."""

    def __post_init__(self):
        check_integer_fields(self, {"size": (16, 4096), "patch": (3, 63), "radius": (1, 64), "points": (3, 100_000),
                                    "min_matches": (3, 100_000), "rounds": (1, 100), "iterations": (1, 100),
                                    "depth_median": (1, 999), "depth_anchor": (0, 100_000),
                                    "seed": (0, 2**63 - 1)}, lambda name: f"pose correction {name}")
        for name in ("patch", "depth_median"):
            if getattr(self, name) % 2 == 0:
                raise InputError(f"pose correction {name} must be odd, got {getattr(self, name)}")
        if self.loss not in LOSSES:
            raise InputError(f"pose correction loss must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        for name in ("warp", "carry", "depth", "depth_every_frame"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"pose correction {name} must be true or false, got {getattr(self, name)!r}")
        for name, lo, hi in (("min_ncc", -1.0, 1.0), ("min_texture", 0.0, math.inf), ("min_gain", 0.0, 1.0),
                             ("robust_px", 1e-6, math.inf), ("support_px", 1e-6, math.inf), ("depth_sigma", 0.0, 1e4),
                             ("depth_max", 0.0, 0.5), ("smooth", 0.0, 1e4),
                             ("silhouette_slack", 0.0, 1.0)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
                raise InputError(f"pose correction {name} must be a number in [{lo}, {hi}], got {value!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _patch_norms(image: torch.Tensor, patch: int, pixels: np.ndarray) -> torch.Tensor:
    """Norm of the zero-mean patch (zero-padded, over all its values) around each of ``pixels`` (flat indices [M]
    into H W) of ``image`` [3, H, W]: how textured it is. -> [M]."""
    half, width = patch // 2, image.shape[2]
    padded = F.pad(image, (half, half, half, half))
    offsets = torch.arange(patch)
    rows = torch.from_numpy(pixels // width)[None, :] + offsets[:, None]  # [patch, M]
    cols = torch.from_numpy(pixels % width)[None, :] + offsets[:, None]
    p = padded[:, rows[:, None, :], cols[None, :, :]].reshape(3 * patch * patch, len(pixels))  # [3, ky, kx, M]
    return (p - p.mean(0, keepdim=True)).norm(dim=0)


def _dot_products(templates: torch.Tensor, padded: torch.Tensor, box: tuple[int, int, int, int]) -> torch.Tensor:
    """The dot products of every template [N, 3, p, p] with the patch centred on every pixel in ``box`` of an
    image zero-padded by p // 2 on each side (``padded`` [3, H + p - 1, W + p - 1]) -> [N, y1 - y0, x1 - x0],
    pixel-major in memory ([y, x, N])."""
    x0, x1, y0, y1 = box
    patch = templates.shape[-1]
    region = padded[None, :, y0:y1 + patch - 1, x0:x1 + patch - 1]
    # channels last (the dot products pixel-major): the same numbers, about 10% faster here
    return F.conv2d(region.contiguous(memory_format=torch.channels_last),
                    templates.contiguous(memory_format=torch.channels_last))[0]


def _patch_spreads(padded: torch.Tensor, box: tuple[int, int, int, int], patch: int) -> torch.Tensor:
    """The norms of the zero-mean values of the ``patch``-pixel patch centred on every pixel in ``box`` of the
    zero-padded image ``padded`` (:func:`_dot_products`'s), at least 1e-6 -> [y1 - y0, x1 - x0]. Each pixel's is the
    same number whatever the box."""
    x0, x1, y0, y1 = box
    # the patches' sums and sums of squares as running sums along rows, then columns, in float64 (the variance is a
    # difference of the two: float32 would lose most of a plain patch's digits); 5-10 times faster here than two
    # convolutions with one filter of ones
    values = padded[:, y0:y1 + patch - 1, x0:x1 + patch - 1].double()
    sums = torch.stack([values.sum(0), (values * values).sum(0)])  # [2, y1 - y0 + patch - 1, x1 - x0 + patch - 1]
    total, squares = sums.unfold(2, patch, 1).sum(-1).unfold(1, patch, 1).sum(-1)
    spread = (squares - total * total / (3 * patch * patch)).clamp_min(0).sqrt().to(padded.dtype)
    return spread.clamp_min(1e-6)


def _padded(image: torch.Tensor, patch: int) -> torch.Tensor:
    """``image`` [3, H, W] zero-padded by ``patch // 2`` on each side."""
    half = patch // 2
    return F.pad(image, (half, half, half, half))


def _correlation_parts(templates: torch.Tensor, image: torch.Tensor,
                       box: tuple[int, int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_correlations` as its numerator and denominator: the dot products of every template with every
    patch in ``box`` [N, y1 - y0, x1 - x0], and the norms of the patches' zero-mean values [y1 - y0, x1 - x0]
    (at least 1e-6). :func:`_best_in_window` divides only the windows it looks at."""
    padded = _padded(image, templates.shape[-1])
    return _dot_products(templates, padded, box), _patch_spreads(padded, box, templates.shape[-1])


def _correlations(templates: torch.Tensor, image: torch.Tensor, box: tuple[int, int, int, int]) -> torch.Tensor:
    """Normalised cross-correlation of every template [N, 3, p, p] (zero-mean, unit-norm) with the patch
    (zero-padded) centred on every pixel inside ``box`` (column and row ranges [x0, x1) x [y0, y1)) of
    ``image`` [3, H, W] -> [N, y1 - y0, x1 - x0]."""
    dots, spread = _correlation_parts(templates, image, box)
    return dots / spread


def _best_in_window(ncc: torch.Tensor, box: tuple[int, int, int, int], centres: np.ndarray, radius: int,
                    spread: torch.Tensor | None = None,
                    bounds: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """For each template, the pixel within ``radius`` of its centre (column, row; clipped to ``bounds``, default
    ``box``, the part of the image that ``ncc`` covers) where :func:`_correlations`'s ``ncc`` peaks, and the peak
    (with ``spread``, ``ncc`` and ``spread`` are :func:`_correlation_parts`'s). The clipped windows must lie in
    ``box``. -> (pixels [N, 2], ncc [N])."""
    x0, x1, y0, y1 = box
    b0, b1, c0, c1 = bounds or box
    offsets = np.arange(-radius, radius + 1)
    cx = np.clip(centres[:, :1] + offsets, b0, b1 - 1) - x0  # [N, side], in numpy: 1.3-2 times faster than torch here
    cy = np.clip(centres[:, 1:] + offsets, c0, c1 - 1) - y0
    n, side, rows = len(centres), 2 * radius + 1, np.arange(len(centres))
    at = ((cy * (x1 - x0))[:, :, None] + cx[:, None, :]).reshape(n, -1)  # the windows' pixels in the box, [N, side side]
    flat = ncc.permute(1, 2, 0).numpy().reshape(-1)  # pixel-major (a view where ncc is _dot_products' own array)
    window = np.take(flat, at * n + rows[:, None])
    if spread is not None:
        window /= np.take(spread.numpy().reshape(-1), at)  # (a slice of a larger spread: reshape copies it)
    k = window.argmax(1)
    return np.stack([cx[rows, k % side] + x0, cy[rows, k // side] + y0], -1), window[rows, k]


_SLACK = 3
"""Pixels added on each side of the box that the correlations cover, so that the later rounds' windows (the
projections moved by the fits) rarely leave it: with 3, 5 of 504 frames of the second held-out set needed more
(measured with one box per frame, before :data:`SEARCH_GROUPS`)."""


SEARCH_GROUPS = 4
"""The templates are matched in this many groups of nearby points (:func:`_spatial_groups`), each group's
correlations over the box of its own windows only: the boxes of a group's windows are smaller than the box of
all of them. On the rendered held-out clip, 4 groups compute 0.43 of the correlations of one box for all, and
their correlations take about 30% less time (52 against 75 ms a call of :func:`correct_poses`; 6 and 8 groups are no
faster). A convolution of a subset of the templates over a sub-box gives the same bits as over the whole for the
default patch (7; also 5, 9, 11 and 15 checked), so the output is the same to the bit; with 3-pixel patches oneDNN's
numbers differ by about 1e-6 (docs/network.md, "Correlations in groups of nearby points")."""


def _spatial_groups(points: np.ndarray, count: int) -> list[np.ndarray]:
    """``points`` [N, 2] split into at most ``count`` groups of nearby points: each group is halved at its median
    along its wider axis until there are ``count`` of them (fewer when the groups run out of points). -> sorted index
    arrays, a partition of range(N)."""
    groups = [np.arange(len(points))]
    while len(groups) < count:
        split = [i for i, g in enumerate(groups) if len(g) > 1][:count - len(groups)]
        if not split:
            break
        halves = []
        for i, g in enumerate(groups):
            if i not in split:
                halves.append(g)
                continue
            spans = points[g].max(0) - points[g].min(0)
            order = g[np.argsort(points[g, int(np.argmax(spans))], kind="stable")]
            halves += [np.sort(order[:len(g) // 2]), np.sort(order[len(g) // 2:])]
        groups = halves
    return groups


class _Cover:
    """The correlations of some templates, computed over as little of the frame as their searches need.

    The windows are clipped to ``bounds`` (the box they may reach). The correlations cover first only the box of the
    windows around ``centres`` [M, 2] (any number of windows per template) and :data:`_SLACK` pixels more, and grow
    (within ``bounds``) when a window leaves them, at a later round's moved projections: the peaks are those of
    correlations over all of ``bounds`` (the same output to the bit)."""

    def __init__(self, templates: torch.Tensor, padded: torch.Tensor, spread: torch.Tensor,
                 bounds: tuple[int, int, int, int], centres: np.ndarray, radius: int):
        """``padded``: the image zero-padded (:func:`_padded`); ``spread``: its :func:`_patch_spreads` over
        ``bounds``."""
        self.templates, self.padded, self.spread, self.bounds, self.radius = templates, padded, spread, bounds, radius
        self.box = self.parts = self._windows = None
        self._cover(centres)

    def _cover(self, centres: np.ndarray) -> tuple[int, int, int, int]:
        """Correlations over a box that holds the (clipped) windows around ``centres``. -> the windows' extent
        (lowest and highest column and row that they reach, before clipping)."""
        b0, b1, c0, c1 = self.bounds
        r = self.radius
        # plain ints: cheaper than numpy here
        (lx, ly), (hx, hy) = (centres.min(0) - r).tolist(), (centres.max(0) + r).tolist()
        extent = (lx, hx, ly, hy)
        box = self.box
        clip = lambda value, low, high: min(max(value, low), high)
        if box is not None and (clip(lx, b0, b1 - 1) >= box[0] and clip(hx, b0, b1 - 1) < box[1]
                                and clip(ly, c0, c1 - 1) >= box[2] and clip(hy, c0, c1 - 1) < box[3]):
            return extent
        lx, hx = clip(lx - _SLACK, b0, b1 - 1), clip(hx + _SLACK, b0, b1 - 1)
        ly, hy = clip(ly - _SLACK, c0, c1 - 1), clip(hy + _SLACK, c0, c1 - 1)
        if box is not None:
            lx, hx, ly, hy = min(lx, box[0]), max(hx, box[1] - 1), min(ly, box[2]), max(hy, box[3] - 1)
        self.box = (lx, hx + 1, ly, hy + 1)
        x0, x1, y0, y1 = self.box
        self.parts = (_dot_products(self.templates, self.padded, self.box),
                      self.spread[y0 - c0:y1 - c0, x0 - b0:x1 - b0])
        self._windows = None
        return extent

    def best(self, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`_best_in_window` of the templates at ``centres`` [N, 2] (pixels, column and row)."""
        lx, hx, ly, hy = self._cover(centres)
        r = self.radius
        b0, b1, c0, c1 = self.bounds
        if lx < b0 or ly < c0 or hx >= b1 or hy >= c1:  # some window clipped by the bounds
            return _best_in_window(self.parts[0], self.box, centres, r, self.parts[1], self.bounds)
        # no window clipped: the correlations divided once for the whole box (pixel-major, [y, x, N]), and each
        # window read from them as a view of all windows (the same values, about 3 times faster than gathering and
        # dividing each window's)
        side = 2 * r + 1
        if self._windows is None:
            dots, spread = self.parts
            ncc = (dots.permute(1, 2, 0) / spread[:, :, None]).numpy()
            self._windows = np.lib.stride_tricks.sliding_window_view(ncc, (side, side), axis=(0, 1))
        rows = np.arange(len(centres))
        window = self._windows[centres[:, 1] - r - self.box[2], centres[:, 0] - r - self.box[0], rows]
        window = window.reshape(len(centres), -1)  # [N, side side]: row-major (row, column) offsets
        k = window.argmax(1)
        return np.stack([centres[:, 0] + k % side - r, centres[:, 1] + k // side - r], -1), window[rows, k]


class _Search:
    """The correlations of a frame's templates [N, 3, p, p] in ``image``, searched in windows of ``radius`` clipped to
    ``bounds``, in :data:`SEARCH_GROUPS` groups of nearby points (:func:`_spatial_groups` of the mean of each
    template's first windows ``centres`` [S N, 2], S starts one after the other), each a :class:`_Cover`."""

    def __init__(self, templates: torch.Tensor, image: torch.Tensor, bounds: tuple[int, int, int, int],
                 centres: np.ndarray, radius: int, groups: int = SEARCH_GROUPS):
        per = centres.reshape(-1, len(templates), 2)  # [S, N, 2]
        self.groups = _spatial_groups(per.mean(0), groups)
        padded = _padded(image, templates.shape[-1])
        spread = _patch_spreads(padded, bounds, templates.shape[-1])  # once for all groups
        self.covers = [_Cover(templates[g].contiguous(), padded, spread, bounds, per[:, g].reshape(-1, 2), radius)
                       for g in self.groups]
        self.dtype = spread.numpy().dtype  # the correlations' (the image's)

    def best(self, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`_best_in_window` of the templates at ``centres`` [N, 2] (pixels, column and row): for each template,
        the best pixel [N, 2] in its window and its correlation [N]."""
        pixels, scores = np.empty((len(centres), 2), np.int64), np.empty(len(centres), self.dtype)
        for g, cover in zip(self.groups, self.covers):
            pixels[g], scores[g] = cover.best(centres[g])
        return pixels, scores


def _skew(a: np.ndarray) -> np.ndarray:
    z = np.zeros(len(a))
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], -1), np.stack([a[:, 2], z, -a[:, 0]], -1),
                     np.stack([-a[:, 1], a[:, 0], z], -1)], 1)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """The rotation by the vector ``w`` [3] (axis times angle, radians): I + sin(t) K + (1 - cos(t)) K^2, K the skew
    matrix of the unit axis (K^2 = k k^T - I), written out: this runs once a Gauss-Newton step."""
    x, y, z = np.asarray(w, np.float64).tolist()
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-12:
        return np.eye(3)
    x, y, z = x / theta, y / theta, z / theta
    s, c = math.sin(theta), 1.0 - math.cos(theta)
    return np.array([[1.0 - c * (y * y + z * z), c * x * y - s * z, c * x * z + s * y],
                     [c * x * y + s * z, 1.0 - c * (x * x + z * z), c * y * z - s * x],
                     [c * x * z - s * y, c * y * z + s * x, 1.0 - c * (x * x + y * y)]])


@functools.lru_cache(maxsize=32)
def _axes(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """``camera``'s axes (right, up, forward) as the rows of [3, 3] (world -> camera), and [3, 9]: a x b_k =
    a @ skew(b_k) for the axes b_k side by side. Found once per camera: the correction asks many times a frame."""
    basis = np.stack(camera.basis())
    basis.flags.writeable = False
    crosses = np.concatenate(list(_skew(basis)), 1)
    crosses.flags.writeable = False
    return basis, crosses


def _best_rotation(ref: np.ndarray, target: np.ndarray, ref_centre: np.ndarray | None = None,
                   target_centre: np.ndarray | None = None) -> np.ndarray:
    """The rotation that best maps ``ref`` [N, 3] onto ``target`` [..., N, 3] about their centroids (Procrustes; the
    formula of :func:`regularizers.arap.rotation_from_covariance`, in numpy: a few 3x3 matrices cost less there).
    The centroids (``ref.mean(0)``, ``target.mean(-2)``) may be given where they are known. -> [..., 3, 3]."""
    a = ref - (ref.mean(0) if ref_centre is None else ref_centre)
    b = target - (target.mean(-2, keepdims=True) if target_centre is None else target_centre[..., None, :])
    u, _, vh = np.linalg.svd(a.T @ b + 1e-12 * np.eye(3))
    v, ut = np.swapaxes(vh, -1, -2), np.swapaxes(u, -1, -2)
    det = np.linalg.det(v @ ut)
    d = np.ones(det.shape + (3,))
    d[..., 2] = np.sign(det) + (det == 0)
    return v @ (d[..., :, None] * ut)


def _robust_cost(r: np.ndarray, scale: float, loss: str) -> float:
    """Sum of the robust loss of the distances ``r`` [N]."""
    if loss == "cauchy":
        return float((0.5 * scale * scale * np.log1p((r / scale) ** 2)).sum())
    return float(np.where(r < scale, 0.5 * r * r, scale * (r - 0.5 * scale)).sum())


def _robust_weights(r: np.ndarray, scale: float, loss: str) -> np.ndarray:
    """The iteratively reweighted least-squares weights of :func:`_robust_cost`: its derivative over r, divided by r."""
    if loss == "cauchy":
        return 1.0 / (1.0 + (r / scale) ** 2)
    return np.where(r < scale, 1.0, scale / np.maximum(r, 1e-12))


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents orthogonal to each unit normal [N, 3] and to each other (zeros for a zero normal)."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    first = np.cross(normals, helper)
    first /= np.maximum(np.linalg.norm(first, axis=1, keepdims=True), 1e-12)
    return first, np.cross(normals, first)


def warped_templates(image0: torch.Tensor, camera: Camera, points: np.ndarray, tangents: tuple[np.ndarray, np.ndarray],
                     moved: np.ndarray | None, patch: int) -> torch.Tensor:
    """The ``patch``-pixel square of frame 0 (``image0`` [3, H, W], seen by ``camera``) around each surface point
    [N, 3], resampled (bilinear, zeros outside) as frame t would show it: a pixel step in frame t maps back to
    frame 0 by the local linear map of the surface's tangent plane under the rigid motion from ``points`` to
    ``moved`` [N, 3] (the frame's current estimate; None: unwarped). Each is centred on its point's exact
    projection, zero-mean and unit-norm over its values. -> [N, 3, patch, patch]."""
    n = len(points)
    eps = 1e-3
    steps = np.stack([points, points + eps * tangents[0], points + eps * tangents[1]])
    project = _projector(camera)
    uv0 = project(steps)
    jac = np.broadcast_to(np.eye(2), (n, 2, 2))
    if moved is not None:
        rot = _best_rotation(points, moved)
        uvt = project((steps - points.mean(0)) @ rot.T + moved.mean(0))
        a0 = np.stack([uv0[1] - uv0[0], uv0[2] - uv0[0]], -1) / eps  # [N, 2, 2]: tangent -> frame-0 pixels
        at = np.stack([uvt[1] - uvt[0], uvt[2] - uvt[0]], -1) / eps  # tangent -> frame-t pixels
        # seen edge-on in either frame, the map is unreliable: such a point keeps its unwarped patch
        ok = np.abs(np.linalg.det(at)) > 0.05 * np.abs(np.linalg.det(a0))
        inverse = np.linalg.inv(np.where(ok[:, None, None], at, np.eye(2)))
        jac = np.where(ok[:, None, None], a0 @ inverse, jac)
    half = patch // 2
    offsets = np.arange(-half, half + 1, dtype=np.float64)
    grid = np.stack(np.meshgrid(offsets, offsets, indexing="xy"), -1).reshape(-1, 2)  # [p p, (column, row)]
    where = uv0[0][:, None, :] + (jac @ grid.T).transpose(0, 2, 1)  # [N, p p, 2] frame-0 pixels
    height, width = image0.shape[1:]
    g = torch.from_numpy(np.stack([where[..., 0] / width * 2 - 1, where[..., 1] / height * 2 - 1], -1)).to(image0.dtype)
    values = F.grid_sample(image0[None], g.view(1, n, patch * patch, 2), mode="bilinear", padding_mode="zeros",
                           align_corners=False)[0]  # [3, N, p p]
    t = values.permute(1, 0, 2).reshape(n, -1)
    t = t - t.mean(1, keepdim=True)
    return (t / t.norm(dim=1, keepdim=True).clamp_min(1e-6)).view(n, 3, patch, patch).contiguous()


def _pixels(cam: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels (column, row) of points in ``camera``'s coordinates (right, up, forward) [..., 3] -> [..., 2]."""
    f = camera.focal_px
    out = np.empty((*cam.shape[:-1], 2), cam.dtype)  # written in place: this runs every Gauss-Newton step
    np.add(0.5 * camera.width, f * cam[..., 0] / cam[..., 2], out=out[..., 0])
    np.subtract(0.5 * camera.height, f * cam[..., 1] / cam[..., 2], out=out[..., 1])
    return out


def _projector(camera: Camera):
    """``camera``'s projection of world points [..., 3] to pixels [..., 2] (:meth:`Camera.project`'s, in numpy, its
    axes found once: this step projects a few hundred points many times a frame)."""
    basis = _axes(camera)[0]  # world -> camera axes
    pos = np.asarray(camera.position, np.float64)
    return lambda points: _pixels((points - pos) @ basis.T, camera)


def fit_correction(points: np.ndarray, targets: np.ndarray, centre: np.ndarray, camera: Camera, iterations: int = 6,
                   robust_px: float = 2.0, loss: str = "cauchy") -> tuple[np.ndarray, np.ndarray, float, float]:
    """The rigid correction (rotation R about ``centre``, translation t across the camera's axis) that moves
    ``points`` [N, 3] so that they project onto ``targets`` [N, 2] (pixels of ``camera``), by iteratively
    reweighted Gauss-Newton on the robust reprojection error (``loss`` of scale ``robust_px``). Returns (R, t,
    cost before, cost after)."""
    basis, crosses = _axes(camera)  # world -> camera axes (right, up, forward); for the Jacobian's cross products
    across = basis[:2].T  # [3, 2]: the translation's two directions
    f = camera.focal_px
    offset = (centre - np.asarray(camera.position)) @ basis.T  # the centre in camera coordinates
    rel0 = points - centre
    n = len(points)

    def project(rot, shift):
        a = rel0 @ rot.T
        cam = a @ basis.T + (offset + basis @ shift)
        return a, cam, _pixels(cam, camera)

    rot, shift = np.eye(3), np.zeros(3)
    _, _, uv = project(rot, shift)
    before = _robust_cost(np.linalg.norm(uv - targets, axis=1), robust_px, loss)
    jac = np.zeros((n, 2, 5))
    damping = 1e-9 * np.eye(5)
    for _ in range(iterations):
        a, cam, uv = project(rot, shift)
        r = uv - targets  # [N, 2]
        g = f / cam[:, 2]  # d(u, v) / d(camera coordinates): [[g, 0, -g x / z], [0, -g, g y / z]]
        gx, gy = g * cam[:, 0] / cam[:, 2], g * cam[:, 1] / cam[:, 2]
        c = (a @ crosses).reshape(-1, 3, 3)  # [N, k, 3]: a x b_k
        # rotation (left: d(uv)/d(omega) = a x d(uv)/d(world)), shift (across: right and up)
        np.subtract(g[:, None] * c[:, 0], gx[:, None] * c[:, 2], out=jac[:, 0, :3])
        np.subtract(gy[:, None] * c[:, 2], g[:, None] * c[:, 1], out=jac[:, 1, :3])
        jac[:, 0, 3], jac[:, 1, 4] = g, -g
        w = _robust_weights(np.sqrt(r[:, 0] ** 2 + r[:, 1] ** 2), robust_px, loss)
        j2 = jac.reshape(-1, 5)
        wj = (jac * w[:, None, None]).reshape(-1, 5)
        step = -np.linalg.solve(j2.T @ wj + damping, wj.T @ r.reshape(-1))
        rot = _rodrigues(step[:3]) @ rot
        shift = shift + across @ step[3:]
    _, _, uv = project(rot, shift)
    return rot, shift, before, _robust_cost(np.linalg.norm(uv - targets, axis=1), robust_px, loss)


def fit_depth(points: np.ndarray, targets: np.ndarray, centre: np.ndarray, camera: Camera, iterations: int = 10,
              robust_px: float = 2.0, loss: str = "cauchy") -> tuple[float, float, float]:
    """The shift along the camera's line of sight to ``centre`` (``alpha`` times ``centre`` minus the camera's
    position: the depth scales by 1 + alpha, the image position of ``centre`` stays) that moves ``points`` [N, 3] so
    that they project onto ``targets`` [N, 2] (pixels of ``camera``), by iteratively reweighted Gauss-Newton on the
    robust reprojection error, from no shift. Returns (alpha, cost before, cost after); alpha is 0 where no step
    lowered the cost."""
    basis = np.stack(camera.basis())  # world -> camera axes
    f = camera.focal_px
    pos = np.asarray(camera.position)
    cam0 = (points - pos) @ basis.T
    dcam = basis @ (centre - pos)  # d(camera coordinates) / d alpha, the same for every point

    def project(alpha):
        cam = cam0 + alpha * dcam
        uv = _pixels(cam, camera)
        return cam, uv

    def cost(uv):
        return _robust_cost(np.linalg.norm(uv - targets, axis=1), robust_px, loss)

    before = best = cost(project(0.0)[1])
    alpha = best_alpha = 0.0
    for _ in range(iterations):
        cam, uv = project(alpha)
        r = uv - targets
        x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
        jac = np.stack([f * (dcam[0] * z - x * dcam[2]) / z ** 2, -f * (dcam[1] * z - y * dcam[2]) / z ** 2], -1)
        w = _robust_weights(np.linalg.norm(r, axis=1), robust_px, loss)[:, None]
        alpha = alpha - float((w * jac * r).sum() / max((w * jac * jac).sum(), 1e-12))
        now = cost(project(alpha)[1])
        if now < best:
            best, best_alpha = now, alpha
    return best_alpha, before, best


def _smoothed_depths(fitted: dict[int, float], count: int, median: int, sigma: float) -> np.ndarray:
    """The depth shifts ``fitted`` {frame: shift}, as a running median of ``median`` (odd; fewer fits: the
    largest odd window they fill) over the frames that have one, placed in ``count`` frames (0 elsewhere and at
    frame 0), then smoothed by a Gaussian of ``sigma`` frames. -> [count]."""
    from scipy.ndimage import gaussian_filter1d, median_filter

    out = np.zeros(count)
    if not fitted:
        return out
    frames = np.array(sorted(fitted))
    values = np.array([fitted[t] for t in frames])
    median = min(median, len(values) - 1 + len(values) % 2)  # the largest odd window that fits
    if median > 1:
        values = median_filter(values, median, mode="nearest")
    out[frames] = values
    if sigma > 0:
        out = gaussian_filter1d(out, sigma, mode="nearest")
    out[0] = 0.0
    return out


def _smoothed_corrections(positions: np.ndarray, corrections: dict[int, tuple[np.ndarray, np.ndarray]],
                          sigma: float) -> np.ndarray:
    """``positions`` [T, V, 3], whose frames t carry the rigid ``corrections`` {t: (rotation R about the network's
    centroid, centroid shift s)} (the other frames none), with each correction replaced by the Gaussian average
    (``sigma`` frames) of all frames' corrections: unit quaternions (of one sign) and shifts averaged, the
    quaternion normalised. Frame 0 stays. Applied to the corrected frame about its centroid, as R' R^T."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.spatial.transform import Rotation

    count = len(positions)
    rotations = np.broadcast_to(np.eye(3), (count, 3, 3)).copy()
    shifts = np.zeros((count, 3))
    for t, (rot, shift) in corrections.items():
        rotations[t], shifts[t] = rot, shift
    quats = Rotation.from_matrix(rotations).as_quat()  # (x, y, z, w)
    quats *= np.where(quats[:, 3:] < 0, -1.0, 1.0)  # corrections are far from a half turn: one sign, w >= 0
    quats = gaussian_filter1d(quats, sigma, axis=0, mode="nearest")
    smoothed = Rotation.from_quat(quats / np.linalg.norm(quats, axis=1, keepdims=True)).as_matrix()
    shifts_smoothed = gaussian_filter1d(shifts, sigma, axis=0, mode="nearest")
    out = np.array(positions, copy=True)
    for t in range(1, count):
        frame = positions[t].astype(np.float64)
        centroid = frame.mean(0)
        delta = smoothed[t] @ rotations[t].T
        out[t] = (frame - centroid) @ delta.T + centroid - shifts[t] + shifts_smoothed[t]
    return out


def correct_poses(frames: np.ndarray, vertices: np.ndarray, faces: np.ndarray, positions: np.ndarray, camera: Camera,
                  config: PoseCorrection = PoseCorrection(), masks: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """``positions`` [T, V, 3] (frame 0 = ``vertices``, the reference) with each later frame's rigid motion
    corrected against ``frames`` [T, H, W, 3] in [0, 1], seen by ``camera`` (any resolution of the frames'
    aspect), with the foreground ``masks`` [T, H, W] in [0, 1] (default: the frames' non-black pixels, the input
    contract's background). Returns (positions, report: the frames corrected, the mean number of matches of the
    fits kept, the frames whose carried start was kept, and the corrections refused because they moved the mesh
    off the silhouette)."""
    from render.io.mesh import vertex_normals

    c = config
    frames = np.asarray(frames, np.float32)
    out = np.array(positions, np.float32, copy=True)
    if frames.ndim != 4 or frames.shape[-1] != 3 or out.ndim != 3 or len(frames) != len(out):
        raise InputError(f"pose correction needs frames [T, H, W, 3] for positions [T, V, 3], got frames "
                         f"{tuple(frames.shape)} and positions {tuple(out.shape)}")
    t_count, height, width = frames.shape[:3]
    if abs(width * camera.height - height * camera.width) > 0.01 * width * camera.height:
        raise InputError(f"pose correction: frames of {width}x{height} do not have the camera's aspect "
                         f"({camera.width}x{camera.height})")
    if masks is not None:
        masks = np.asarray(masks, np.float32)
        if masks.shape != frames.shape[:3]:
            raise InputError(f"pose correction needs masks [T, H, W] of the frames' size {tuple(frames.shape[:3])}, "
                             f"got {tuple(masks.shape)}")
    report = {"frames_corrected": 0, "frames": t_count - 1, "matches_mean": 0.0, "frames_carried": 0,
              "frames_off_silhouette": 0, "frames_depth": 0, "depth_mean_abs": 0.0}
    if t_count < 2:
        return out, report
    scale = min(1.0, c.size / max(height, width))
    h, w = max(1, round(height * scale)), max(1, round(width * scale))
    video = torch.from_numpy(frames).permute(0, 3, 1, 2)
    if (h, w) != (height, width):
        video = F.interpolate(video, size=(h, w), mode="area")
    cam = camera.resized(w, h)
    half = c.patch // 2
    check = c.silhouette_slack < 1
    if check:  # foreground at the matching size: any coverage, dilated by a pixel (a mesh that fits projects inside it)
        fg = torch.from_numpy(masks)[:, None] if masks is not None else (video.amax(1, keepdim=True) > 0.05).float()
        if tuple(fg.shape[-2:]) != (h, w):
            fg = F.interpolate(fg, size=(h, w), mode="area")
        foreground = F.max_pool2d((fg > 0.01).float(), 3, stride=1, padding=1)[:, 0].numpy() > 0.5  # [T, h, w]

    # points that frame 0 shows (facing the camera, in front in a z-buffer of 2-pixel cells) and textured
    v = np.asarray(vertices, np.float64)
    normals = vertex_normals(v, np.asarray(faces))
    uv, depth = (x.numpy() for x in cam.project(torch.from_numpy(v)))
    seen = visible_vertices(v, normals, uv, depth, cam.position, w, h, margin=half, facing=0.3)
    pix0 = np.floor(uv).astype(np.int64)
    flat0 = np.clip(pix0[:, 1], 0, h - 1) * w + np.clip(pix0[:, 0], 0, w - 1)
    shown = np.nonzero(seen)[0]
    chosen = shown[_patch_norms(video[0], c.patch, flat0[shown]).numpy() > c.min_texture]
    if len(chosen) < c.min_matches:
        return out, report
    if len(chosen) > c.points:
        chosen = np.sort(np.random.default_rng(c.seed).choice(chosen, c.points, replace=False))
    points = v[chosen]
    rest_normals = normals[chosen]
    tangents = tangent_frames(rest_normals)
    fixed = None if c.warp else warped_templates(video[0], cam, points, tangents, None, c.patch)
    pos = np.asarray(cam.position)
    project = _projector(cam)

    def matches(frame, search):
        """The points as ``frame`` [V, 3] places them, their projections, their matches (the centre of the
        best pixel near the projection) and which matches count."""
        q = frame[chosen]
        still = ((rest_normals @ _best_rotation(points, q).T) * (pos - q)).sum(1) > 0  # still facing the camera
        proj = project(q)
        px, ncc = search.best(np.floor(proj).astype(np.int64))
        return q, proj, px + 0.5, still & (ncc > c.min_ncc)

    def fit_rounds(frame, search, centre=None):
        """Match-and-fit rounds from ``frame`` (its centroid ``centre``, if known), each kept only where it lowers the
        cost by ``min_gain``. -> (frame, the match counts of the fits kept, the frame's matches when the last round
        found them)."""
        kept = []
        for _ in range(c.rounds):
            found = matches(frame, search)
            q, _, target, ok = found
            if ok.sum() < c.min_matches:
                break
            centre = frame.mean(0) if centre is None else centre
            rot_c, shift, before, after = fit_correction(q[ok], target[ok], centre, cam, c.iterations, c.robust_px,
                                                         c.loss)
            if not after < (1 - c.min_gain) * before:
                break
            frame = (frame - centre) @ rot_c.T + centre + shift
            kept.append(int(ok.sum()))
            found = centre = None
        return frame, kept, found

    def unsupported(rounds, search):
        """Mean squared distance of the points from their matches in the frame of :func:`fit_rounds`'s
        ``rounds``, each capped at ``support_px`` (a point without a match counts as capped): lower is a pose that
        more points support."""
        _, proj, target, ok = rounds[2] if rounds[2] is not None else matches(rounds[0], search)
        d2 = np.minimum(((proj - target) ** 2).sum(1), c.support_px ** 2)
        return float(np.where(ok, d2, c.support_px ** 2).mean())

    def off_silhouette(frame, t):
        """Share of the mesh's vertices (in ``frame`` [V, 3]) that project off frame t's foreground."""
        p = np.floor(project(frame)).astype(np.int64)
        inside = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        on = np.zeros(len(p), bool)
        on[inside] = foreground[t][p[inside, 1], p[inside, 0]]
        return 1.0 - float(on.mean())

    matches_total = fits = 0
    depths = {}  # frame -> (fitted shift along the line of sight to its centroid, its distance), world units
    corrections = {}  # frame -> (rotation about the network's centroid, centroid shift) of the kept correction
    previous = None  # the previous frame's kept correction (rotation about the centroid, centroid shift)
    for t in range(1, t_count):
        net = np.asarray(out[t], np.float64)
        net_centre = net.mean(0)  # (a mean over the rows of [V, 3] costs as much as a transform of the mesh here)
        starts = [net]
        if c.carry and previous is not None:
            starts.append((net - net_centre) @ previous[0].T + net_centre + previous[1])
        # the searches are clipped to the box the windows can reach from either start, with a margin of a second
        # radius for the later rounds' moves; the correlations (with the patches warped by the latest estimate,
        # the carried one when there is one) cover first the first round's windows, and grow where later ones go
        reach = np.concatenate([project(f[chosen]) for f in starts])
        margin = 2 * c.radius
        box = (int(np.clip(np.floor(reach[:, 0].min()) - margin, 0, w - 1)), int(np.clip(np.ceil(reach[:, 0].max()) + margin, 1, w)),
               int(np.clip(np.floor(reach[:, 1].min()) - margin, 0, h - 1)), int(np.clip(np.ceil(reach[:, 1].max()) + margin, 1, h)))
        templates = fixed if fixed is not None else warped_templates(video[0], cam, points, tangents,
                                                                      starts[-1][chosen], c.patch)
        search = _Search(templates, video[t], box, np.floor(reach).astype(np.int64), c.radius)
        own = fit_rounds(net, search, net_centre)
        candidates = [own] if own[1] else []  # (frame, kept fits), the preferred one first
        if len(starts) > 1:
            carried = fit_rounds(starts[1], search)
            if unsupported(carried, search) < (1 - c.min_gain) * unsupported(own, search):
                candidates.insert(0, carried)
        if candidates and check:
            # a rigid correction that moves the mesh off the object's silhouette fitted the matches of a bend or
            # of a repeated texture, not the frame's pose
            limit = off_silhouette(net, t) + c.silhouette_slack
            fitting = [cand for cand in candidates if off_silhouette(cand[0], t) <= limit]
            report["frames_off_silhouette"] += not fitting
            candidates = fitting
        previous = None
        if candidates:
            frame, kept, _ = candidates[0]
            out[t] = frame
            report["frames_corrected"] += 1
            report["frames_carried"] += frame is not own[0]
            matches_total, fits = matches_total + sum(kept), fits + len(kept)
            frame_centre = frame.mean(0)
            rotation = _best_rotation(net, frame, net_centre, frame_centre)
            previous = corrections[t] = (rotation, frame_centre - net_centre)
        if c.depth and (candidates or c.depth_every_frame):  # the scale of the matches of the frame: its depth
            frame = out[t].astype(np.float64)
            q, _, target, ok = matches(frame, search)
            if ok.sum() >= c.min_matches:
                centre = frame.mean(0)
                alpha, before, after = fit_depth(q[ok], target[ok], centre, cam, robust_px=c.robust_px, loss=c.loss)
                if after < before:
                    distance = float(np.linalg.norm(centre - pos))
                    depths[t] = (alpha * distance, distance)
    report["matches_mean"] = matches_total / max(fits, 1)
    if c.smooth > 0 and corrections:
        out = _smoothed_corrections(out, corrections, c.smooth)
    early = [depths[t][0] for t in sorted(depths) if t <= c.depth_anchor]
    # the first frames hardly move in depth: what their fits find is the network's error of size
    bias = float(np.median(early)) if early else 0.0
    depths = {t: d - bias for t, (d, distance) in depths.items() if abs(d - bias) <= c.depth_max * distance}
    if depths:
        shifts = _smoothed_depths(depths, t_count, c.depth_median, c.depth_sigma)
        for t in range(1, t_count):
            ray = out[t].mean(0).astype(np.float64) - pos
            out[t] = out[t] + (shifts[t] * ray / np.linalg.norm(ray)).astype(np.float32)
        report["frames_depth"] = len(depths)
        report["depth_mean_abs"] = float(np.abs(shifts[1:]).mean())
    return out, report
