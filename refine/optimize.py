"""Test-time refinement: corrections on top of the feed-forward frames, optimised through the renderer.

Everything here lives in the reference mesh's normalised space ([-0.5, 0.5] cube), like the network. The
correction model is :class:`refine.graph.DeformationGraph` (geodesic node weights plus per-vertex
residuals). Each iteration renders a mini-batch of frames from every input view and minimises

    w_sil * silhouette + w_perc * perceptual (+ w_pix * pixel (L1 or chroma), w_ssim * SSIM)   image terms
  + w_arap * ARAP(rest -> frame) + w_arap_t * ARAP(frame t-1 -> t)                  rigidity ("ARAP rotation")
  + w_vel * velocity + w_acc * acceleration + w_lap * Laplacian(correction)         smoothness
  + w_prior * |frame - raw|^2                                                       feed-forward prior
  + w_depth * (correction . view ray)^2 + w_chamfer * 2D chamfer(projection, mask)  optional (off)
  + w_centroid_depth * (mean correction . centroid's view ray)^2                   optional (off)
  + w_flow * robust(projected motion t -> t+1 - the video's optical flow)            optional (off)

with Adam (or VectorAdam), a cosine learning-rate schedule, a curriculum that unlocks frames in order, a divergence
guard (a non-finite loss, or a smoothed loss that keeps rising, restores the best iterate and halves the
learning rate) and early stopping. In ``retarget`` mode (the mesh is not the object in the video) the
image terms are off and the stage only makes the raw motion rigid and smooth.

A mesh whose file splits vertices at seams (flat shading, UV seams) is refined as one surface: the graph,
ARAP and the Laplacian use the welded mesh (:func:`render.io.mesh.weld`), the renderer draws the file's
faces and colours, and the duplicates of a point get one position in every frame.
"""

from __future__ import annotations

import contextlib
import copy
import math
import sys
import time
from pathlib import Path
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import numpy as np
import torch

from regularizers.arap import ARAPLoss
from regularizers.losses import (acceleration, chromaticity_loss, flow_loss, laplacian_smoothness, mask_distance,
                                 multiscale_silhouette_loss, pixel_loss, prior_deviation, projected_silhouette_chamfer,
                                 ssim_loss, uniform_laplacian, velocity)
from regularizers.perceptual import PERCEPTUAL_SPECS, parse_perceptual_spec, perceptual_from_spec
from render.camera import Camera, visible_vertices
from render.errors import InputError
from render.io.mesh import vertex_normals, weld

from .graph import DeformationGraph, GraphWeights, graph_weights
from .vector_adam import VectorAdam


LONG_CLIP_FRAMES = 64
"""Clips longer than this get ``AUTO_REGULARIZED_FRAMES`` regularised-only frames per step by default."""
AUTO_REGULARIZED_FRAMES = 16
METRIC_SIZE = 256
"""Longer side, in pixels, at which the input-view fit is judged (escalation; the benchmark's size)."""
FLOW_SIZE = 512
"""Longer side, in pixels, up to which the flow term's optical flow is computed (at most the input's own size)."""


def _set_deterministic(mode: bool, warn_only: bool) -> None:
    """``torch.use_deterministic_algorithms`` without its import of ``torch._inductor`` (1.9-2.8 s here, to set a flag
    of the compiler, which this project never runs): torch's own switch of the eager operations, and the public call
    where the compiler is loaded already (its flag is then set too) or the switch is missing (another torch)."""
    switch = getattr(torch._C, "_set_deterministic_algorithms", None)
    if switch is None or "torch._inductor" in sys.modules:
        torch.use_deterministic_algorithms(mode, warn_only=warn_only)
    else:
        switch(mode, warn_only=warn_only)


@contextlib.contextmanager
def deterministic_torch(on: bool):
    """torch's deterministic algorithms while refining (with two CPU threads, ``index_add`` and the
    backward of indexing, in the graph fit and the losses, sum in a varying order); the previous setting
    afterwards."""
    if not on:
        yield
        return
    before, warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    _set_deterministic(True, warn_only=True)
    try:
        yield
    finally:
        _set_deterministic(before, warn_only=warn)


@dataclass
class RefineConfig:
    iters: int = 200
    """Optimisation steps (0: no refinement)."""
    size: int = 128
    """Render resolution (the longer side) of the image losses."""
    frames_per_iter: int = 4
    """Frames rendered per step (a mini-batch)."""
    spp: int = 2
    """Forward samples per pixel of the refinement renders."""
    color_boundary: bool = False
    """The colour render's boundary (edge) derivative (render.renderer.RenderConfig.color_boundary). Off, the
    default since 2026-12-20: the image terms on colour take only the interior derivative, the outline's
    gradient comes from the silhouette term alone, and a step costs about a third less; on the benchmark's
    15 cases the refined mean CD was 0.0813 against 0.0810 with it (docs/refinement.md, "The colour render
    without its edge derivative")."""
    nodes: int = 32
    """Deformation-graph nodes (fewer: larger, more rigid parts; chosen by measurement, docs/refinement.md)."""
    node_neighbors: int = 4
    """Nodes driving each vertex."""
    geodesic: bool = True
    """Geodesic (surface) node weights; False: Euclidean (ties parts that touch at rest)."""
    crease: float = 20.0
    """Geodesic distances of the first run's graph lengthened across concave creases by the factor
    1 + crease * (the valley's dihedral angle, radians), so that a part meshed together with another where
    they touch (an arm fused to the torso) takes its weights from its own nodes (refine.graph.edge_graph);
    0: plain surface distance, the default before 2026-12-15 (docs/refinement.md, "Parts fused where they
    touch" and "Crease 20, the default")."""
    residuals: bool = True
    """Per-vertex residuals on top of the graph."""
    keyframe_every: int = 0
    """Node corrections on keyframes this many frames apart, linearly interpolated between (every step
    then moves the frames near the rendered ones too); 0: one correction per frame."""
    anchor: str = "rest"
    """``rest``: the graph deforms the rest mesh, starting from node-wise rigid fits to the raw frames;
    ``raw``: it deforms the raw frames themselves (see :class:`refine.graph.DeformationGraph`)."""
    lr: float = 0.0025
    """Adam learning rate of node translations (normalised units). Small on purpose: Adam takes steps of
    about this size even where one view gives no signal (depth), so a large rate drifts (docs/refinement.md)."""
    lr_rotation: float = 0.0125
    """Adam learning rate of node rotations (radians)."""
    lr_residual: float = 0.0002
    """Adam learning rate of per-vertex residuals."""
    optimizer: str = "adam"
    """``adam`` (per-coordinate) or ``vector_adam`` (one second moment per 3-vector: a weak gradient
    component, such as depth seen from one camera, takes a small step; refine/vector_adam.py)."""
    w_silhouette: float = 1.0
    """Weight of the silhouette loss."""
    silhouette_kind: str = "mse"
    """Silhouette loss: mse (of coverage) or iou (1 - soft IoU)."""
    silhouette_blur: str = "0,2,6"
    """Gaussian blur sigmas (pixels at --size, comma-separated) of the multi-scale silhouette loss."""
    w_perceptual: float = 0.05
    """Weight of the perceptual (LPIPS-form) distance to the input frames."""
    perceptual: str = "filterbank"
    """Perceptual backbone: ``filterbank`` (offline default), ``network[:CHECKPOINT]`` (the feed-forward network's
    image encoder; default the shipped checkpoint) or ``lpips:VGG_PATH[,LIN_PATH]``."""
    w_pixel: float = 0.0
    """Weight of the pixel loss."""
    pixel_kind: str = "l1"
    """The pixel loss: ``l1`` (colour against the albedo render, which has no lighting) or ``chroma`` (L1 of
    white-balanced chromaticity, regularizers.losses.chromaticity_loss: not biased by shading or a tinted
    light; on shaded input better on one case of four and worse on two: docs/refinement.md, "The
    pixel term and creases together, and shaded input")."""
    w_ssim: float = 0.0
    """Weight of the SSIM loss (kornia, (1 - SSIM) / 2)."""
    w_arap: float = 0.1
    """Weight of ARAP against the rest pose (cotangent weights, Procrustes rotations)."""
    arap_robust: float = 0.0
    """Robust ARAP (``regularizers.arap.arap_energy``): each vertex's one-ring costs c log(1 + x / c) of its
    relative energy x instead of x, with c this value (against the rest pose and, with ``w_arap_temporal``,
    between frames); 0: the plain energy."""
    w_arap_temporal: float = 0.0
    """Weight of ARAP between consecutive frames."""
    w_velocity: float = 0.0
    """Weight of the squared vertex velocity."""
    w_acceleration: float = 0.5
    """Weight of the squared vertex acceleration."""
    w_laplacian: float = 1.0
    """Weight of the Laplacian smoothness of the correction (refined - raw)."""
    w_prior: float = 0.0
    """Weight of the squared distance to the feed-forward (raw) frames (to the static mesh with ``start=static``)."""
    w_chamfer: float = 0.0
    """Weight of the two-sided 2D chamfer between the projected vertices and the input silhouette (a
    long-range silhouette term: a target region far from every part still pulls the nearest vertices)."""
    w_depth: float = 0.0
    """Weight of the squared correction along each vertex's view ray, the direction one camera cannot see
    (with several views, the smallest over the views: a heuristic), measured from ``depth_reference``.
    Applies to the rendered frames."""
    w_centroid_depth: float = 0.0
    """Weight of the squared mean correction along the view ray through the frame's centroid (with several
    views, the smallest over the views), measured from ``depth_reference``: the whole object coming nearer or
    going away, which one view confuses with growing or shrinking, while parts may still move in depth
    relative to each other. Applies to the rendered frames."""
    w_flow: float = 0.0
    """Weight of the optical-flow term (``regularizers.losses.flow_loss``): each vertex seen in frames t and t + 1
    should move in the image as the input video's optical flow there (``refine.flow``: DIS, trusted where forward
    and backward flow agree, on the object in both frames), under a Cauchy loss of scale ``flow_scale_px``. It sees
    motion inside the silhouette (parts that overlap in the view) and follows a part frame by frame beyond the
    silhouette's basin. Applies to the consecutive pairs among the evaluated frames. Off: on the benchmark's
    procedural cases it made the result worse at every weight tried, as the flow of their smoothly coloured parts
    is a fraction of their true motion (docs/refinement.md, "An optical-flow term")."""
    flow_scale_px: float = 1.0
    """Scale of the flow term's Cauchy loss, in pixels at the refinement size."""
    depth_reference: str = "raw"
    """What the depth terms (``w_depth``, ``w_centroid_depth``) measure the correction from: ``raw`` (the
    network's frames; the static mesh with ``start=static``) or ``start`` (the optimisation's starting point,
    with ``anchor=rest`` the node-wise rigid fits: only the optimiser's own movement along the rays is
    penalised, not the rigid fit's)."""
    regularized_frames: int = -1
    """Extra frames per step that get only the regularisers (ARAP, smoothness, prior), no rendering: cheap
    coverage of every frame on long clips (0: the regularisers see only the rendered mini-batch; -1, auto:
    16 on clips longer than 64 frames, else 0; measured in docs/refinement.md)."""
    start: str = "raw"
    """What the refinement starts from: ``raw`` (the network's frames), ``static`` (the reference mesh, frame 0
    of the raw frames, in every frame) or ``auto``: the static start where, on the input views, it fits the silhouettes better
    than the raw frames by more than ``start_margin`` (mean IoU at 256 px over the refined frames), else the
    raw frames. Whatever the start, the Laplacian, prior and depth terms measure the correction from it
    (and the divergence guard's last resort gives it back). On the
    real clips the shipped network's frames fit the input view worse than not moving at all, but starting
    from the static mesh there did not help (docs/refinement.md, "The start"), so ``raw`` is the default."""
    start_margin: float = 0.0
    """IoU by which the static start must beat the raw frames to be chosen (``start="auto"``)."""
    start_depth: bool = False
    """Move each frame of a raw start along the line of sight where the silhouette and the scale of the matches
    agree on its depth, by the smaller of their two shifts (:mod:`refine.depth`; one input view only: several see
    depth themselves; 17 renders a frame, 4-18 s on a 32-frame clip). Off by default: on the benchmark it takes the
    mean CD from 0.0803 to 0.0758 (the quadruped from 0.0990 to 0.0711), but on a held-out clip that is not a
    benchmark case (torus bend, seed 113) it takes the refined CD from 0.0659 to 0.0820, worse than raw's 0.0741
    (docs/refinement.md, "The start's depth")."""
    start_swing: bool = False
    """Swing the parts of each frame of the start in the input view's image plane where that fits the views
    better: the parts are subtrees of a tree over the graph's nodes, each turned about its joint by the best of six
    angles, kept where the silhouettes and colours fit better (:mod:`refine.swing`; after ``start_depth``; up to 4 s
    a frame on 6k vertices). Off by default: on the benchmark it takes the refined trajectory error of the stuck
    legs from 0.0957 to 0.0834 (raw 0.0960) and of the arms from 0.1798 to 0.1399, but the mean CD of twelve cases
    from 0.0821 to 0.0855 (docs/refinement.md, "Swung parts in the start")."""
    escalate_iou: float = 0.85
    """Escalation: when the refined frames' input-view silhouette IoU (at 256 px, mean over the refined
    frames and views) stays below this, refine again from the same start with more reach (node
    corrections on keyframes ``escalate_keyframe_every`` apart, learning rates times ``escalate_lr_scale``)
    and keep that result only if its IoU is higher by at least ``escalate_margin``. More reach fixes a
    visible part that the default cannot reach (a large gain in fit) and overfits an ambiguous one (little
    or no gain); chosen and validated on the benchmark, docs/refinement.md. 0: never."""
    escalate_margin: float = 0.02
    """Input-view IoU gain the escalated result needs to be kept."""
    escalate_keyframe_every: int = 4
    """Keyframe spacing of the escalated refinement."""
    escalate_lr_scale: float = 4.0
    """Learning-rate factor of the escalated refinement (translations and rotations)."""
    escalate_trial: float = 0.4
    """Fraction of the escalated run's steps after which its input-view IoU must be within
    ``escalate_trial_slack`` of the first run's, or the escalated run stops there and is not kept (on the
    benchmark, one that ends up rejected is far below by then, one that ends up kept close or above:
    docs/refinement.md); 0: always run it to the end."""
    escalate_trial_slack: float = 0.1
    """How far below the first run's input IoU the escalated run may be at the trial check."""
    escalate_attempts: int = 2
    """Escalated runs tried, each from the raw frames with its own seed, while each is stopped at its trial
    check (which wider run a clip gets can depend on its seed: on Parrot two of four seeds ended in a worse
    basin, each far below at the trial check; docs/refinement.md); 1: one attempt."""
    escalate_w_depth: float = 0.0
    """Depth-term weight of the escalated refinement (-1: the same as ``w_depth``; default 0: the wider run
    may move in depth, which a wing flap seen from the front needs; docs/refinement.md)."""
    escalate_w_pixel: float = -1.0
    """Pixel-term weight of the escalated refinement (-1, the default: the same as ``w_pixel``)."""
    escalate_crease: float = 0.0
    """``crease`` of the escalated refinement (-1: the same as ``crease``; default 0: plain surface distance,
    docs/refinement.md, "Parts fused where they touch")."""
    curriculum: float = 0.3
    """Fraction of the iterations over which frames are unlocked in order (0: all from the start)."""
    check_every: int = 10
    """Iterations between guard/early-stopping checks."""
    divergence_patience: int = 4
    """Checks of a rising smoothed loss before the guard restores the best iterate."""
    early_stop_patience: int = 0
    """Checks without improvement before stopping early (0: never)."""
    refine_frame0: bool = False
    """Also correct frame 0 (off: frame 0 stays the reference mesh, the output contract)."""
    mode: str = "reconstruct"
    """``reconstruct`` (the mesh is the object in the video) or ``retarget`` (no image terms)."""
    seed: int = 0
    deterministic: bool = True
    """Bitwise the same result for the same input and seed (LLVM backend): the renderer's gradient replays each on
    one Dr.Jit thread (several sum the vertex gradients in a varying order), shared with ``replay_helpers``, and
    torch's deterministic algorithms. Off: the replays on every thread of this process, no faster since the helpers
    (the speed benchmark: 92.3 s against 92.1 s; before them 101 s against 124 s), and results vary in the last bits
    from run to run, which an escalation decision can amplify (docs/refinement.md, "Reproducible runs")."""
    replay_helpers: int = -1
    """With ``deterministic``, helper processes that replay a share of each step's frames beside this one, each on
    one thread: the same bits, a quarter less time on two cores (the speed benchmark: 81-85 s against 106-114 s),
    about 0.5 GB each (render.replay; -1: one per core but one, at most 3; 0: none)."""
    variant: str | None = None
    """Mitsuba variant override."""

    def __post_init__(self):
        for name in ("iters", "frames_per_iter", "spp", "nodes", "node_neighbors", "keyframe_every", "regularized_frames",
                     "escalate_keyframe_every", "escalate_attempts", "check_every", "divergence_patience",
                     "early_stop_patience", "seed", "replay_helpers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise InputError(f"{name} must be an integer, got {value!r}")
        if self.iters < 0 or self.iters > 100_000:
            raise InputError(f"iters must lie in [0, 100000], got {self.iters}")
        if not 16 <= self.size <= 1024:
            raise InputError(f"refinement size must lie in [16, 1024], got {self.size}")
        if self.frames_per_iter < 1 or self.spp < 1 or self.nodes < 1 or self.node_neighbors < 1:
            raise InputError("frames_per_iter, spp, nodes and node_neighbors must be >= 1")
        if self.frames_per_iter > 1024 or self.spp > 1024 or self.nodes > 4096:
            raise InputError(f"frames_per_iter and spp must be <= 1024 and nodes <= 4096, got {self.frames_per_iter}, "
                             f"{self.spp} and {self.nodes}")
        if self.node_neighbors > 64:  # more than the nodes is fine: the missing neighbours get zero weight
            raise InputError(f"node_neighbors must be <= 64, got {self.node_neighbors}")
        if not 1 <= self.check_every <= 100_000 or self.divergence_patience < 1 or self.early_stop_patience < 0:
            raise InputError(f"check_every must lie in [1, 100000], divergence_patience be >= 1 and early_stop_patience "
                             f">= 0, got {self.check_every}, {self.divergence_patience} and {self.early_stop_patience}")
        if not -1 <= self.replay_helpers <= 256:
            raise InputError(f"replay_helpers must lie in [-1, 256] (-1: one per core but one), got {self.replay_helpers}")
        if not 0 <= self.seed <= 2**31 - 11:  # the escalation's attempts take seed + 0..9
            raise InputError(f"seed must lie in [0, 2^31 - 11], got {self.seed}")
        if self.anchor not in ("rest", "raw"):
            raise InputError(f"anchor must be 'rest' or 'raw', got {self.anchor!r}")
        if not 0 <= self.keyframe_every <= 100_000 or not 0 <= self.escalate_keyframe_every <= 100_000:
            raise InputError(f"keyframe_every and escalate_keyframe_every must be in [0, 100000], got "
                             f"{self.keyframe_every} and {self.escalate_keyframe_every}")
        if not 0 <= self.escalate_iou <= 1 or not 0 <= self.escalate_margin <= 1:
            raise InputError(f"escalate_iou and escalate_margin must lie in [0, 1], got {self.escalate_iou} "
                             f"and {self.escalate_margin}")
        if not (math.isfinite(self.escalate_lr_scale) and 0 < self.escalate_lr_scale <= 100):
            raise InputError(f"escalate_lr_scale must lie in (0, 100], got {self.escalate_lr_scale}")
        if not 0 <= self.escalate_trial <= 1 or not 0 <= self.escalate_trial_slack <= 1:
            raise InputError(f"escalate_trial and escalate_trial_slack must lie in [0, 1], got {self.escalate_trial} "
                             f"and {self.escalate_trial_slack}")
        for own in ("w_depth", "w_pixel"):
            value = getattr(self, f"escalate_{own}")
            if not (value == -1 or (math.isfinite(value) and value >= 0)):
                raise InputError(f"escalate_{own} must be -1 (as {own}) or finite and >= 0, got {value}")
        if not 1 <= self.escalate_attempts <= 10:
            raise InputError(f"escalate_attempts must lie in [1, 10], got {self.escalate_attempts}")
        if not (math.isfinite(self.crease) and 0 <= self.crease <= 1000):
            raise InputError(f"crease must lie in [0, 1000], got {self.crease}")
        escalate_crease_ok = math.isfinite(self.escalate_crease) and 0 <= self.escalate_crease <= 1000
        if not (self.escalate_crease == -1 or escalate_crease_ok):
            raise InputError(f"escalate_crease must be -1 (as crease) or in [0, 1000], got {self.escalate_crease}")
        if not -1 <= self.regularized_frames <= 100_000:
            raise InputError(f"regularized_frames must be -1 (auto) or in [0, 100000], got {self.regularized_frames}")
        if self.mode not in ("reconstruct", "retarget"):
            raise InputError(f"mode must be 'reconstruct' or 'retarget', got {self.mode!r}")
        try:
            sigmas = self.blur_sigmas
        except ValueError:
            raise InputError(f"silhouette_blur must be comma-separated numbers, got {self.silhouette_blur!r}") from None
        if not sigmas or any(not (0 <= x <= 64) for x in sigmas):
            raise InputError(f"silhouette_blur sigmas must lie in [0, 64], got {self.silhouette_blur!r}")
        try:
            _, paths = parse_perceptual_spec(str(self.perceptual))
        except ValueError:
            raise InputError(f"perceptual must be {PERCEPTUAL_SPECS}, got {str(self.perceptual)!r}") from None
        for path in filter(None, paths):
            if not Path(path).is_file():
                raise InputError(f"perceptual weights not found: {path}")
        if self.start not in ("raw", "static", "auto"):
            raise InputError(f"start must be 'raw', 'static' or 'auto', got {self.start!r}")
        if not 0 <= self.curriculum <= 1:
            raise InputError(f"curriculum must lie in [0, 1] (a fraction of the iterations), got {self.curriculum}")
        if not 0 <= self.start_margin <= 1:
            raise InputError(f"start_margin must lie in [0, 1], got {self.start_margin}")
        if not isinstance(self.start_depth, bool):
            raise InputError(f"start_depth must be true or false, got {self.start_depth!r}")
        if not isinstance(self.start_swing, bool):
            raise InputError(f"start_swing must be true or false, got {self.start_swing!r}")
        if self.depth_reference not in ("raw", "start"):
            raise InputError(f"depth_reference must be 'raw' or 'start', got {self.depth_reference!r}")
        if self.optimizer not in ("adam", "vector_adam"):
            raise InputError(f"optimizer must be 'adam' or 'vector_adam', got {self.optimizer!r}")
        if self.pixel_kind not in ("l1", "chroma"):
            raise InputError(f"pixel_kind must be 'l1' or 'chroma', got {self.pixel_kind!r}")
        if self.silhouette_kind not in ("mse", "iou"):
            raise InputError(f"silhouette_kind must be 'mse' or 'iou', got {self.silhouette_kind!r}")
        if not (math.isfinite(self.flow_scale_px) and 0 < self.flow_scale_px <= 1000):
            raise InputError(f"flow_scale_px must lie in (0, 1000], got {self.flow_scale_px}")
        for name, value in asdict(self).items():
            if (name.startswith(("w_", "lr")) or name == "arap_robust") and not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be finite and >= 0, got {value}")

    def render_config(self):
        """The renderer's settings (:class:`render.renderer.RenderConfig`) for this refinement."""
        from render.renderer import RenderConfig

        return RenderConfig(spp=self.spp, seed=self.seed, variant=self.variant, color_boundary=self.color_boundary,
                            threads=1 if self.deterministic else None,
                            replay_helpers=None if self.replay_helpers < 0 else self.replay_helpers)

    def extra_frames(self, num_frames: int) -> int:
        """Regularised-only frames per step for a clip of ``num_frames`` (resolves ``regularized_frames=-1``)."""
        wanted = self.regularized_frames if self.regularized_frames >= 0 else (
            AUTO_REGULARIZED_FRAMES if num_frames > LONG_CLIP_FRAMES else 0)
        return min(wanted, max(0, num_frames - self.frames_per_iter))  # no more than the frames outside a batch

    def escalated(self) -> "RefineConfig":
        """The escalated (wider) run's settings: keyframed node corrections, learning rates scaled, its own
        depth-term and pixel-term weights and crease factor, and no further escalation."""
        own = {name: getattr(self, name) if getattr(self, f"escalate_{name}") < 0 else getattr(self, f"escalate_{name}")
               for name in ("w_depth", "w_pixel", "crease")}  # -1: the first run's value
        return replace(self, keyframe_every=self.escalate_keyframe_every, lr=self.lr * self.escalate_lr_scale,
                       lr_rotation=self.lr_rotation * self.escalate_lr_scale, escalate_iou=0.0, **own)

    @property
    def blur_sigmas(self) -> list[float]:
        """``silhouette_blur`` parsed (raises ValueError on text that is not numbers)."""
        return [float(x) for x in str(self.silhouette_blur).split(",") if x.strip()]


def scaled_camera(camera: Camera, size: int) -> Camera:
    """``camera`` resized so that its longer side is ``size`` pixels (aspect kept, at least 8 pixels)."""
    scale = size / max(camera.width, camera.height)
    return camera.resized(max(8, round(camera.width * scale)), max(8, round(camera.height * scale)))


@dataclass
class View:
    """One input view: a camera in the normalised space and its frames [T, H, W, 3] / masks [T, H, W] in [0, 1]."""

    camera: Camera
    frames: np.ndarray
    masks: np.ndarray


@dataclass
class RefineResult:
    vertices: np.ndarray
    """[T, V, 3] refined frames (normalised space)."""
    history: list[dict] = field(default_factory=list)
    """Per iteration: the loss terms and the total."""
    best_iter: int = 0
    restores: int = 0
    stopped: str = "iterations"
    seconds: float = 0.0
    stages: list[dict] = field(default_factory=list)
    """With escalation: per refinement run, its settings, input-view IoU and whether it was kept."""
    start: dict = field(default_factory=dict)
    """Which start was used (``start``: raw or static) and, where it was judged (``start="auto"``), the
    input-view IoU of each (``raw_iou``, ``static_iou``)."""


def _resize(images: np.ndarray, width: int, height: int) -> np.ndarray:
    """[T, H, W, C] or [T, H, W] float -> resized with area averaging (torch)."""
    x = torch.as_tensor(np.asarray(images, np.float32))
    squeeze = x.ndim == 3
    if squeeze:
        x = x[..., None]
    if x.shape[1:3] != (height, width):
        x = torch.nn.functional.interpolate(x.permute(0, 3, 1, 2), size=(height, width), mode="area").permute(0, 2, 3, 1)
    return (x[..., 0] if squeeze else x).contiguous().numpy()


class Refiner:
    """Refines raw frames of one mesh against one or more views. See the module docstring."""

    def __init__(self, rest: np.ndarray, faces: np.ndarray, colors: np.ndarray, config: RefineConfig | None = None):
        self.config = config or RefineConfig()
        self.rest = np.asarray(rest, np.float32)
        self.faces = np.asarray(faces, np.int32)
        self.colors = np.asarray(colors, np.float32)
        # neighbours come from the welded surface (seams split vertices in most files); the renderer draws the
        # file's own faces and colours, and results are expanded back to the file's vertices
        self.weld = weld(self.rest, self.faces)
        self._rest = self.rest[self.weld.first]
        self._index = None if self.weld.identity else torch.as_tensor(self.weld.index)
        self.arap = ARAPLoss(self._rest, self.weld.faces, robust=self.config.arap_robust)
        self.laplacian = uniform_laplacian(self.weld.faces, len(self._rest))
        self._graphs: dict[float, GraphWeights] = {}
        self.weights = self.graph_weights(self.config.crease)
        self._renderer = None
        self._perceptual = None
        self._sigmas = self.config.blur_sigmas

    def graph_weights(self, crease: float) -> GraphWeights:
        """The deformation graph's nodes and weights on the welded rest mesh for a ``crease`` value (the first
        and the escalated run may differ; built once each)."""
        if crease not in self._graphs:
            self._graphs[crease] = graph_weights(self._rest, self.weld.faces, self.config.nodes,
                                                 self.config.node_neighbors, geodesic=self.config.geodesic,
                                                 crease=crease)
        return self._graphs[crease]

    def deformation_graph(self, raw: np.ndarray, config: RefineConfig | None = None) -> DeformationGraph:
        """A fresh deformation graph of ``config`` (default: the refiner's) on the welded frames ``raw``
        [T, W, 3], its corrections zero: with ``anchor="rest"`` its frames are the node-wise rigid fits to
        ``raw``, the start of every refinement run."""
        cfg = config or self.config
        return DeformationGraph(self.graph_weights(cfg.crease), len(raw), len(self._rest), cfg.residuals, cfg.anchor,
                                self._rest, raw, cfg.keyframe_every)

    @property
    def renderer(self):
        if self._renderer is None:
            from render.renderer import Renderer

            self._renderer = Renderer(self.faces, self.colors, self.config.render_config())
        return self._renderer

    def _targets(self, views: list[View], num_frames: int):
        """Cameras resized to the refinement size (aspect kept) and targets as torch tensors."""
        out = []
        for view in views:
            if len(view.frames) != num_frames or len(view.masks) != num_frames:
                raise InputError(f"a view has {len(view.frames)} frames, the raw sequence {num_frames}")
            camera = scaled_camera(view.camera, self.config.size)
            w, h = camera.width, camera.height
            masks = _resize(view.masks, w, h)
            distance = torch.as_tensor(mask_distance(masks)) if self.config.w_chamfer > 0 else None
            frames = _resize(view.frames, w, h)
            flow = None
            if self.config.w_flow > 0:
                from .flow import MIN_SIDE, resized_flow, video_flow

                # at the input's own size (up to FLOW_SIZE): the flow of 256-pixel frames, brought to 128, is about
                # 30% nearer the true image motion than the flow of the 128-pixel frames
                size = min(FLOW_SIZE, max(view.frames.shape[1:3])) / max(view.frames.shape[1:3])
                fw, fh = (max(MIN_SIDE, round(view.frames.shape[2] * size)),
                          max(MIN_SIDE, round(view.frames.shape[1] * size)))
                found = resized_flow(video_flow(_resize(view.frames, fw, fh), _resize(view.masks, fw, fh)), w, h)
                flow = (torch.as_tensor(found.flow), torch.as_tensor(found.valid))
            out.append((camera, torch.as_tensor(frames), torch.as_tensor(masks), distance, flow))
        sizes = {(c.width, c.height) for c, *_ in out}
        if len(sizes) > 1:
            raise InputError(f"input views must share an aspect ratio, got sizes {sorted(sizes)}")
        return out

    def prepare(self, views: list[View], num_frames: int) -> list:
        """The image targets of ``views`` at the refinement size (none in retarget mode or without views),
        loading the perceptual backbone when the image terms need it."""
        cfg = self.config
        if cfg.mode != "reconstruct" or not views:
            return []
        targets = self._targets(views, num_frames)
        if cfg.w_perceptual > 0 and self._perceptual is None:
            try:
                self._perceptual = perceptual_from_spec(cfg.perceptual).eval()
            except (OSError, ValueError, RuntimeError) as exc:
                raise InputError(f"cannot load the perceptual backbone {cfg.perceptual!r}: {exc}") from None
        return targets

    def refine(self, raw: np.ndarray, views: list[View], callback: Callable[[int, dict], None] | None = None) -> RefineResult:
        """Shape: raw [T, V, 3] (normalised space) -> :class:`RefineResult`. Vertices that share a position
        in the rest mesh (seams) share one position in every frame of the result; where the result is the raw
        frames (no iterations, or a run that diverged from the start), that is the mean of their raw positions."""
        raw = np.asarray(raw, np.float32)
        if raw.ndim != 3 or raw.shape[1:] != self.rest.shape:
            raise InputError(f"raw frames must have shape [T, {len(self.rest)}, 3], got {raw.shape}")
        if not np.isfinite(raw).all():
            raise InputError("raw frames contain NaN or infinite values")
        if views and self.config.iters > 0 and self.config.mode == "reconstruct":
            from render import replay

            # the replay helpers start while the graph and the start are made
            replay.start(self.renderer.config, frames=self.config.frames_per_iter, variant=self.renderer.mi.variant())
        with deterministic_torch(self.config.deterministic):
            result = self._refine(self.weld.reduce(raw), views, callback)
        result.vertices = self.weld.expand(result.vertices)
        return result

    def _refine(self, raw: np.ndarray, views: list[View], callback: Callable[[int, dict], None] | None) -> RefineResult:
        """The refinement on the welded vertices. Shape: raw [T, W, 3] -> result with [T, W, 3]."""
        cfg = self.config
        start = time.perf_counter()
        num_frames = len(raw)
        trainable = np.arange(num_frames) if cfg.refine_frame0 else np.arange(1, num_frames)
        if cfg.iters == 0 or len(trainable) == 0:
            return RefineResult(raw.copy(), stopped="nothing to refine" if cfg.iters else "iterations")
        targets = self.prepare(views, num_frames)
        raw, start_info = self._choose_start(raw, views if targets else [], trainable)
        result = self._optimize(raw, targets, trainable, callback)
        if not (targets and cfg.escalate_iou > 0):
            result.start, result.seconds = start_info, time.perf_counter() - start  # with the start's judgement
            return result
        iou = self._input_iou(result.vertices, views, trainable)
        stages = [{"keyframe_every": cfg.keyframe_every, "lr_scale": 1.0, "w_depth": cfg.w_depth, "w_pixel": cfg.w_pixel,
                   "crease": cfg.crease, "input_iou": iou, "kept": True}]
        for attempt in range(cfg.escalate_attempts if iou < cfg.escalate_iou else 0):
            # each attempt its own seed (the mini-batch order; the renderer's samples move on with its call
            # counter): which basin the wider run lands in can depend on it
            wider = replace(cfg.escalated(), seed=cfg.seed + attempt)

            def tagged(it: int, record: dict, stage: int = len(stages)) -> None:
                record["stage"] = stage  # the history shows which run a step belongs to
                if callback is not None:
                    callback(it, record)

            trial = {}

            def check(steps: int, frames: np.ndarray, trial: dict = trial) -> bool:
                trial.update(steps=steps, input_iou=self._input_iou(frames, views, trainable, seed=cfg.seed))
                return trial["input_iou"] < iou - cfg.escalate_trial_slack  # far below the first run: stop

            probe = ({max(1, round(cfg.escalate_trial * wider.iters))}, check) if cfg.escalate_trial > 0 else None
            self.config = wider
            try:
                second = self._optimize(raw, targets, trainable, tagged, probe)
            finally:
                self.config = cfg
            stopped_early = second.stopped == "trial"
            iou2 = trial["input_iou"] if stopped_early else self._input_iou(second.vertices, views, trainable)
            keep = not stopped_early and iou2 >= iou + cfg.escalate_margin
            stages.append({"keyframe_every": wider.keyframe_every, "lr_scale": cfg.escalate_lr_scale,
                           "w_depth": wider.w_depth, "w_pixel": wider.w_pixel, "crease": wider.crease,
                           "input_iou": iou2, "kept": keep,
                           "seed": wider.seed, **({"trial": trial} if trial else {}), "stopped_at_trial": stopped_early})
            if keep:
                stages[0]["kept"] = False
                second.history = result.history + second.history
                second.restores += result.restores
                result = second
            if not stopped_early:
                break  # judged at its end (kept or not): no further attempt
        result.stages = stages
        result.start = start_info
        result.seconds = time.perf_counter() - start
        return result

    def choose_start(self, raw: np.ndarray, views: list[View], frames: np.ndarray) -> tuple[np.ndarray, dict]:
        """The frames the refinement starts from (``RefineConfig.start``) and what decided it. ``views``: the
        input views (empty: nothing to judge by, so ``auto`` keeps the raw frames). Shape: raw [T, V, 3]."""
        start, info = self._choose_start(self.weld.reduce(np.asarray(raw, np.float32)), views, frames)
        return self.weld.expand(start), info

    def _choose_start(self, raw: np.ndarray, views: list[View], frames: np.ndarray) -> tuple[np.ndarray, dict]:
        """:meth:`choose_start` on the welded vertices."""
        cfg = self.config
        if cfg.start == "static" or (cfg.start == "auto" and views):
            info: dict = {}
            if cfg.start == "auto":
                static = np.broadcast_to(raw[0], raw.shape)  # frame 0 is the reference, as given (after any alignment)
                info = {"raw_iou": self._input_iou(raw, views, frames), "static_iou": self._input_iou(static, views, frames)}
                if info["static_iou"] <= info["raw_iou"] + cfg.start_margin:
                    return raw, {"start": "raw", **info}
            start = raw.copy()
            start[frames] = raw[0]  # frames outside ``frames`` (frame 0 unless refined) stay as given
            return start, {"start": "static", **info}
        info = {"start": "raw"}
        if cfg.start_depth and cfg.mode == "reconstruct" and len(views) == 1:
            offsets, info["depth"] = self._depth_offsets(raw, views[0], frames)
            raw = raw + offsets[:, None]
        if cfg.start_swing and cfg.mode == "reconstruct" and views:
            raw, info["swing"] = self._swung(raw, views, frames)
        return raw, info

    def _swung(self, raw: np.ndarray, views: list[View], frames: np.ndarray) -> tuple[np.ndarray, dict]:
        """:func:`refine.swing.swing_start` on the welded ``raw`` [T, W, 3], its parts from the first run's graph,
        against ``views`` at the refinement's size: the swung frames [T, W, 3] and the report."""
        from .swing import kinematic_parts, swing_start

        cfg = self.config
        parts = kinematic_parts(self._rest, self.weld.faces, self.graph_weights(cfg.crease), cfg.crease)
        cameras = [scaled_camera(view.camera, cfg.size) for view in views]
        videos = [_resize(view.frames, c.width, c.height) for view, c in zip(views, cameras)]
        masks = [_resize(view.masks, c.width, c.height) for view, c in zip(views, cameras)]
        return swing_start(self.renderer, raw, parts, cameras, videos, masks, frames, cfg.seed, self.weld.expand)

    def _depth_offsets(self, raw: np.ndarray, view: View, frames: np.ndarray) -> tuple[np.ndarray, dict]:
        """:func:`refine.depth.depth_start` on the node-wise rigid fits to the welded ``raw`` [T, W, 3] (what the
        optimisation starts from) seen by ``view``: the offsets [T, 3] of ``frames`` and the report."""
        from .depth import depth_start

        fits = self.weld.expand(self._frames(self.deformation_graph(raw), raw, frames))
        small = scaled_camera(view.camera, self.config.size)
        return depth_start(self.renderer, view.frames, view.masks, _resize(view.masks, small.width, small.height),
                           self.rest, self.faces, fits, view.camera, small, frames, self.config.seed)

    def _input_iou(self, vertices: np.ndarray, views: list[View], frames: np.ndarray, seed: int | None = None) -> float:
        """:meth:`input_iou` of welded frames [T, W, 3]."""
        return self.input_iou(self.weld.expand(vertices), views, frames, seed)

    def input_iou(self, vertices: np.ndarray, views: list[View], frames: np.ndarray, seed: int | None = None) -> float:
        """Mean silhouette IoU (thresholds 0.5) of ``vertices`` [T, V, 3] against the views' masks over
        ``frames`` and every view, at ``METRIC_SIZE`` px on the longer side whatever the input or refinement
        size: what the refinement can judge without ground truth."""
        from feedforward.metrics import silhouette_iou

        ious = []
        for view in views:
            camera = scaled_camera(view.camera, METRIC_SIZE)
            for chunk in np.array_split(frames, max(1, len(frames) // 16)):
                _, alpha = self.renderer.render_numpy(vertices[chunk], camera, spp=4,
                                                      seed=self.config.seed if seed is None else seed)
                masks = _resize(view.masks[chunk], camera.width, camera.height)
                ious += [silhouette_iou(alpha[i, 0], masks[i]) for i in range(len(chunk))]
        return float(np.mean(ious))

    def _optimize(self, raw: np.ndarray, targets, trainable: np.ndarray,
                  callback: Callable[[int, dict], None] | None,
                  probe: tuple[set[int], Callable[[int, np.ndarray], bool]] | None = None) -> RefineResult:
        """One refinement run of ``self.config`` from the raw frames, on the welded vertices (raw [T, W, 3],
        result [T, W, 3]; ``Refiner.weld``). ``probe``: after each of the given step counts,
        ``fn(steps, frames [T, W, 3])`` sees the current frames and returns True to stop."""
        cfg = self.config
        start = time.perf_counter()
        num_frames = len(raw)
        torch.manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        model = self.deformation_graph(raw, cfg)
        raw_t = torch.as_tensor(raw)
        depth_ref = raw_t
        if (cfg.w_depth > 0 or cfg.w_centroid_depth > 0) and cfg.depth_reference == "start":
            depth_ref = torch.as_tensor(self._frames(model, raw, np.arange(num_frames)))
        groups = [{"params": [model.translation], "lr": cfg.lr}, {"params": [model.rotation], "lr": cfg.lr_rotation}]
        if model.residual is not None:
            groups.append({"params": [model.residual], "lr": cfg.lr_residual})
        optimizer = VectorAdam(groups) if cfg.optimizer == "vector_adam" else torch.optim.Adam(groups)
        base_lrs = [g["lr"] for g in groups]
        extra_frames = cfg.extra_frames(num_frames)
        lr_scale = 1.0

        history: list[dict] = []
        best = (math.inf, 0, copy.deepcopy(model.state_dict()))
        ema, rising, restores, stall = None, 0, 0, 0
        stopped = "iterations"
        for it in range(cfg.iters):
            # cosine schedule (to 10%), times the guard's reductions
            cos = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * it / max(1, cfg.iters)))
            for g, base in zip(optimizer.param_groups, base_lrs):
                g["lr"] = base * cos * lr_scale
            unlocked = trainable
            if cfg.curriculum > 0:
                frac = min(1.0, (it + 1) / max(1.0, cfg.curriculum * cfg.iters))
                unlocked = trainable[:max(min(cfg.frames_per_iter, len(trainable)), int(math.ceil(frac * len(trainable))))]
            batch = np.sort(rng.choice(unlocked, size=min(cfg.frames_per_iter, len(unlocked)), replace=False))
            regularized = batch
            if extra_frames > 0:
                rest_frames = np.setdiff1d(unlocked, batch)
                extra = rng.choice(rest_frames, size=min(extra_frames, len(rest_frames)), replace=False)
                regularized = np.union1d(batch, extra)
            terms = self._loss_terms(model, raw_t, batch, targets, num_frames, regularized, depth_ref)
            total = sum(terms[k] * w for k, w in self._weights().items() if k in terms)
            record = {k: float(v.detach()) for k, v in terms.items()}
            record["total"] = float(total.detach()) if torch.is_tensor(total) else float(total)
            optimizer.zero_grad(set_to_none=True)
            finite = math.isfinite(record["total"])
            if finite:
                total.backward()
                finite = all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
            if not finite:
                model.load_state_dict(best[2])
                lr_scale *= 0.5
                restores += 1
                record["event"] = "non-finite loss: restored best iterate"
                history.append(record)
                if restores > 5:
                    stopped = "diverged"
                    break
                continue
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            history.append(record)
            if callback is not None:
                callback(it, record)
            if probe is not None and it + 1 in probe[0]:
                if probe[1](it + 1, self._frames(model, raw, trainable)):
                    stopped = "trial"
                    break
            ema = record["total"] if ema is None else 0.8 * ema + 0.2 * record["total"]
            if (it + 1) % cfg.check_every == 0:
                # only a fully unlocked curriculum gives comparable losses
                comparable = len(unlocked) == len(trainable)
                if comparable and (not math.isfinite(best[0]) or ema < best[0] - max(1e-3 * best[0], 1e-9)):
                    best, rising, stall = (ema, it, copy.deepcopy(model.state_dict())), 0, 0
                elif comparable:
                    stall += 1
                    rising = rising + 1 if ema > best[0] * 1.05 else 0
                    if rising >= cfg.divergence_patience:
                        model.load_state_dict(best[2])
                        lr_scale *= 0.5
                        restores += 1
                        rising = 0
                        history[-1]["event"] = "loss kept rising: restored best iterate"
                    if cfg.early_stop_patience and stall >= cfg.early_stop_patience:
                        stopped = "early stop"
                        break
        if math.isfinite(best[0]) and ema is not None and ema > best[0] * 1.05:
            model.load_state_dict(best[2])  # end on the best checked iterate when the last one is clearly worse
        if stopped == "diverged" and not math.isfinite(best[0]):
            # no finite iterate was ever checked: give the raw frames back untouched
            return RefineResult(raw.copy(), history, 0, restores, stopped, time.perf_counter() - start)
        return RefineResult(self._frames(model, raw, trainable), history, best[1], restores, stopped,
                            time.perf_counter() - start)

    @staticmethod
    def _frames(model: DeformationGraph, raw: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """All frames [T, W, 3] (welded vertices): the model's at ``frames`` (without gradients, 16 at a time),
        raw elsewhere."""
        out = raw.copy()
        raw_t = torch.as_tensor(raw)
        with torch.no_grad():
            for chunk in np.array_split(frames, max(1, len(frames) // 16)):
                ids = torch.as_tensor(chunk)
                out[chunk] = model(raw_t[ids], ids).numpy()
        return out

    def _flow_term(self, frames: torch.Tensor, ids: np.ndarray, pairs: torch.Tensor, targets) -> torch.Tensor:
        """:func:`regularizers.losses.flow_loss` over the pairs (i, i + 1) of consecutive frames among ``frames``
        [F, W, 3] (frame numbers ``ids``), averaged over the views that carry a flow."""
        values = []
        with torch.no_grad():  # the frames' points and normals, for the views' visibility tests
            surfaces = {}
            for i in sorted({int(j) for j in pairs} | {int(j) + 1 for j in pairs}):
                points = frames[i].double().numpy()
                surfaces[i] = (points, vertex_normals(points, self.weld.faces))
        for camera, _, _, _, flow in targets:
            if flow is None:
                continue
            visible = _visible_pairs(surfaces, camera, pairs)
            uv_a, _ = camera.project(frames[pairs])
            uv_b, _ = camera.project(frames[pairs + 1])
            at = torch.as_tensor(ids)[pairs]
            values.append(flow_loss(uv_a, uv_b, flow[0][at], flow[1][at], visible, self.config.flow_scale_px))
        return torch.stack(values).mean() if values else frames.sum() * 0

    def _weights(self) -> dict[str, float]:
        c = self.config
        return {"silhouette": c.w_silhouette, "perceptual": c.w_perceptual, "pixel": c.w_pixel, "ssim": c.w_ssim,
                "arap": c.w_arap, "arap_temporal": c.w_arap_temporal, "velocity": c.w_velocity,
                "acceleration": c.w_acceleration, "laplacian": c.w_laplacian, "prior": c.w_prior,
                "depth": c.w_depth, "centroid_depth": c.w_centroid_depth, "chamfer": c.w_chamfer, "flow": c.w_flow}

    def _loss_terms(self, model: DeformationGraph, raw: torch.Tensor, batch: np.ndarray, targets, num_frames: int,
                    regularized: np.ndarray | None = None, depth_ref: torch.Tensor | None = None):
        """Image terms on the rendered ``batch``; regularisers on ``regularized`` (a superset; default the batch)."""
        cfg = self.config
        regularized = batch if regularized is None else regularized
        # those frames plus their temporal neighbours (for velocity/acceleration); frame 0 is fixed unless refined
        ids = np.unique(np.clip(np.concatenate([regularized - 1, regularized, regularized + 1]), 0, num_frames - 1))
        ids_t = torch.as_tensor(ids)
        frames = model(raw[ids_t], ids_t)
        if not cfg.refine_frame0 and ids[0] == 0:
            frames = torch.cat([raw[:1], frames[1:]])
        where = {int(f): i for i, f in enumerate(ids)}
        b = torch.as_tensor([where[int(f)] for f in batch])
        current = frames[b]
        reg = frames[torch.as_tensor([where[int(f)] for f in regularized])]
        reg_raw = raw[torch.as_tensor(regularized)]
        terms = {}
        w = self._weights()
        if targets:
            sil, perc, pix, ssim, chamfer = [], [], [], [], []
            bt = torch.as_tensor(batch)
            for camera, rgb_target, mask_target, distance, _ in targets:
                out = self.renderer.render(current if self._index is None else current[:, self._index], [camera])
                rgb, alpha = out.rgb[:, 0], out.alpha[:, 0]
                sil.append(multiscale_silhouette_loss(alpha, mask_target[bt], self._sigmas, cfg.silhouette_kind))
                if w["perceptual"] > 0:
                    perc.append(self._perceptual(rgb.permute(0, 3, 1, 2), rgb_target[bt].permute(0, 3, 1, 2)).mean())
                if w["pixel"] > 0:
                    pix.append(chromaticity_loss(rgb, alpha, rgb_target[bt], mask_target[bt])
                               if cfg.pixel_kind == "chroma" else pixel_loss(rgb, rgb_target[bt]))
                if w["ssim"] > 0:
                    ssim.append(ssim_loss(rgb, rgb_target[bt]))
                if w["chamfer"] > 0:
                    uv, _ = camera.project(current)
                    chamfer.append(projected_silhouette_chamfer(uv, mask_target[bt], distance[bt]))
            terms["silhouette"] = torch.stack(sil).mean()
            ref = (raw if depth_ref is None else depth_ref)[bt]
            cameras = [camera for camera, *_ in targets]
            if w["depth"] > 0:
                terms["depth"] = _along_rays(current - ref, ref, cameras)
            if w["centroid_depth"] > 0:
                terms["centroid_depth"] = _centroid_along_rays(current - ref, ref, cameras)
            for name, values in (("perceptual", perc), ("pixel", pix), ("ssim", ssim), ("chamfer", chamfer)):
                if values:
                    terms[name] = torch.stack(values).mean()
        consecutive = torch.as_tensor(np.flatnonzero(np.diff(ids) == 1))
        if targets and w["flow"] > 0 and len(consecutive):
            terms["flow"] = self._flow_term(frames, ids, consecutive, targets)
        if w["arap"] > 0:
            terms["arap"] = self.arap(reg)
        if w["arap_temporal"] > 0 and len(consecutive):
            # only pairs of frames t, t + 1 (the evaluated frames can have gaps)
            terms["arap_temporal"] = self.arap(frames, against="previous", pairs=consecutive)
        if w["velocity"] > 0:
            terms["velocity"] = _windowed(velocity, frames, ids, regularized, 1)
        if w["acceleration"] > 0:
            terms["acceleration"] = _windowed(acceleration, frames, ids, regularized, 2)
        if w["laplacian"] > 0:
            terms["laplacian"] = laplacian_smoothness(reg - reg_raw, self.laplacian)
        if w["prior"] > 0:
            terms["prior"] = prior_deviation(reg, reg_raw)
        return terms


def _visible_pairs(surfaces: dict[int, tuple[np.ndarray, np.ndarray]], camera: Camera, pairs: torch.Tensor) -> torch.Tensor:
    """Which vertices ``camera`` sees in both frames of each pair (i, i + 1) (indices ``pairs`` [P] into the
    evaluated frames), from each frame's points and vertex normals ``surfaces[i]`` ([V, 3] each) -> bool [P, V]."""
    seen = {}
    for i, (points, normals) in surfaces.items():
        uv, depth = (x.numpy() for x in camera.project(torch.from_numpy(points)))
        seen[i] = visible_vertices(points, normals, uv, depth, camera.position, camera.width, camera.height)
    return torch.as_tensor(np.stack([seen[int(j)] & seen[int(j) + 1] for j in pairs]))


def _along_rays(correction: torch.Tensor, points: torch.Tensor, cameras: list[Camera]) -> torch.Tensor:
    """Mean squared component of ``correction`` [B, V, 3] along the view rays through ``points`` [B, V, 3],
    per vertex the smallest over the ``cameras``. With one view this is exactly the unseen direction; with
    several it is a heuristic: a correction along another view's image plane is free, but one between the
    rays (which triangulation would see) is still partly penalised."""
    parts = []
    for camera in cameras:
        ray = points.detach() - torch.as_tensor(camera.position, dtype=points.dtype, device=points.device)
        ray = ray / ray.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        parts.append((correction * ray).sum(-1) ** 2)
    return torch.stack(parts).min(0).values.mean()


def _centroid_along_rays(correction: torch.Tensor, points: torch.Tensor, cameras: list[Camera]) -> torch.Tensor:
    """Mean over the frames of the squared mean correction [B, V, 3] along the view ray through the centroid
    of ``points`` [B, V, 3] (the smallest over the ``cameras``): zero for parts that move in depth against
    each other, the whole depth for a uniform shift."""
    return _along_rays(correction.mean(1, keepdim=True), points.mean(1, keepdim=True), cameras)


def _windowed(fn, frames: torch.Tensor, ids: np.ndarray, batch: np.ndarray, order: int) -> torch.Tensor:
    """A temporal term on each batch frame's window (f - 1, f, f + 1) of the evaluated frames ``ids``
    (sorted frame numbers), averaged over the batch."""
    values = []
    pos = {int(f): i for i, f in enumerate(ids)}
    for f in batch:
        window = [f - 1, f, f + 1]
        window = [x for x in window if x in pos]
        if len(window) > order:
            values.append(fn(frames[torch.as_tensor([pos[x] for x in window])]))
    if not values:
        return frames.sum() * 0
    return torch.stack(values).mean()
