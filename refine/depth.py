"""The depth of the refinement's start: each frame moved along the line of sight where two cues agree.

One view sees an object's depth only through its size in the image, and the refinement's image terms hardly
move it there: on the benchmark's procedural walkers most of the refined error is each frame's depth, left as the
network gave it (docs/refinement.md, "Where the refined error is: each frame's depth"). Two cues see it, and each
alone mistakes a change of shape for one of depth (a bend, a wing flap, a mesh the network made too small):

1. the silhouette: the shift along the line of sight to the frame's centroid, in ``[-SEARCH, SEARCH]``, whose
   render fits the frame's mask best (soft IoU; a coarse grid, then a finer one around its best), smoothed over
   time by a running median of ``MEDIAN`` frames and a Gaussian of ``SIGMA`` frames;
2. the matches: the scale of frame-0 patches matched in the frame (:mod:`feedforward.pose` with ``depth``).

A frame is moved only where both agree in sign, by the smaller of the two shifts; elsewhere it stays. On the
benchmark's fifteen cases that left the torus wave, Fox Walk and the blob where they were (the cues never
agree there) and brought the walkers' and wings' starts 11-24% nearer the truth, none more than 3.3% farther.
Refined from it, the benchmark's mean CD fell by 6%, but on a held-out clip outside the benchmark (a bending
torus) both cues took the bend for depth and the refined CD rose by 24%: an option
(``RefineConfig.start_depth``), not the default (docs/refinement.md, "The start's depth").
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy.ndimage import gaussian_filter1d, median_filter

from render.camera import Camera


SEARCH = 0.2
"""Largest shift along the line of sight the silhouette cue tries, either way (normalised units; the default
camera stands 2.2 away)."""
COARSE = 0.05
"""Step of the silhouette cue's first grid."""
FINE = 0.01
"""Step of its second grid, within one coarse step either side of the first grid's best."""
MEDIAN = 5
"""Frames of the running median over the silhouette cue's shifts."""
SIGMA = 2.0
"""Standard deviation in frames of the Gaussian that smooths them after the median."""
SPP = 4
"""Samples per pixel of the silhouette cue's renders."""
CHUNK = 64
"""Meshes per render call."""


def rays(frames: np.ndarray, camera: Camera) -> np.ndarray:
    """Unit vectors [T, 3] from the camera to each frame's centroid. Shape: frames [T, V, 3]."""
    d = np.asarray(frames, np.float64).mean(1) - np.asarray(camera.position, np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def agreed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame, the smaller of two shifts where they agree in sign, else 0."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.where(np.sign(a) == np.sign(b), np.sign(a) * np.minimum(np.abs(a), np.abs(b)), 0.0)


def soft_iou(alpha: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Soft IoU (sum of minima over sum of maxima) of renders [..., H, W] against masks [..., H, W] -> [...]."""
    return np.minimum(alpha, mask).sum((-2, -1)) / np.maximum(np.maximum(alpha, mask).sum((-2, -1)), 1e-9)


def _grid(centre: float, step: float, reach: float) -> np.ndarray:
    """Shifts ``centre + k * step`` within ``reach`` of ``centre`` and within [-SEARCH, SEARCH]."""
    k = int(round(reach / step))
    shifts = centre + step * np.arange(-k, k + 1)
    return shifts[np.abs(shifts) <= SEARCH + 1e-9]


def silhouette_shifts(renderer, frames: np.ndarray, directions: np.ndarray, camera: Camera, masks: np.ndarray,
                      ids: np.ndarray, seed: int = 0) -> np.ndarray:
    """Cue 1: per frame, the shift along ``directions`` [T, 3] whose render of ``frames`` [T, V, 3] (the file's
    vertices) by ``renderer`` through ``camera`` fits ``masks`` [T, H, W] (at the camera's size) best, at the frames
    ``ids``, smoothed over time (0 at the other frames). Returns [T]."""
    count = len(frames)
    best = np.zeros(count)
    found = {int(t): (-np.inf, 0.0) for t in ids}  # frame -> (best IoU, its shift)
    for stage in ("coarse", "fine"):
        jobs = []  # (frame, shift) pairs to render
        for t in found:
            centre = 0.0 if stage == "coarse" else found[t][1]
            grid = _grid(0.0, COARSE, SEARCH) if stage == "coarse" else _grid(centre, FINE, COARSE - FINE)
            jobs += [(t, float(s)) for s in grid if stage == "coarse" or abs(s - centre) > 1e-9]
        for start in range(0, len(jobs), CHUNK):
            chunk = jobs[start:start + CHUNK]
            stack = np.stack([frames[t] + s * directions[t] for t, s in chunk]).astype(np.float32)
            _, alpha = renderer.render_numpy(stack, camera, spp=SPP, seed=seed)
            for (t, s), a in zip(chunk, alpha[:, 0]):
                iou = float(soft_iou(a, masks[t]))
                if iou > found[t][0]:
                    found[t] = (iou, s)
    for t, (_, s) in found.items():
        best[t] = s
    smooth = gaussian_filter1d(median_filter(best, MEDIAN, mode="nearest"), SIGMA, mode="nearest")
    out = np.zeros(count)
    out[list(found)] = smooth[list(found)]
    return out


def matched_shifts(video: np.ndarray, masks: np.ndarray, rest: np.ndarray, faces: np.ndarray, frames: np.ndarray,
                   directions: np.ndarray, camera: Camera) -> np.ndarray:
    """Cue 2: per frame, the shift along ``directions`` [T, 3] of the centroid of ``frames`` [T, V, 3] that the
    pose correction with ``depth`` on every frame (default settings otherwise) makes against ``video``
    [T, H, W, 3] and ``masks`` (``camera`` at the video's size). Returns [T]."""
    from feedforward.pose import correct_poses
    from feedforward.predict import DEFAULT_POSE_CORRECTION

    settings = replace(DEFAULT_POSE_CORRECTION, depth=True, depth_every_frame=True)
    moved, _ = correct_poses(video, rest, faces, frames, camera, settings, masks)
    return ((moved.mean(1) - np.asarray(frames).mean(1)) * directions).sum(1)


def depth_start(renderer, video: np.ndarray, masks: np.ndarray, small_masks: np.ndarray, rest: np.ndarray,
                faces: np.ndarray, frames: np.ndarray, camera: Camera, small_camera: Camera, ids: np.ndarray,
                seed: int = 0) -> tuple[np.ndarray, dict]:
    """The shifts [T, 3] that move each of ``frames`` [T, V, 3] (the file's vertices, the refinement's start) along
    its line of sight where the two cues agree (module docstring), and a report. ``video``, ``masks`` and
    ``camera``: the input view at its own size (the matches); ``small_masks`` and ``small_camera``: at the
    refinement's size (the silhouette). Only the frames ``ids`` move."""
    began = time.perf_counter()
    directions = rays(frames, camera)
    silhouette = silhouette_shifts(renderer, frames, directions, small_camera, small_masks, ids, seed)
    matched = matched_shifts(video, masks, rest, faces, frames, directions, camera)
    shift = np.zeros(len(frames))
    shift[ids] = agreed(silhouette, matched)[ids]
    moved = np.abs(shift[ids]) > 0
    report = {"frames_moved": int(moved.sum()), "frames": int(len(ids)),
              "mean_abs": float(np.abs(shift[ids]).mean()) if len(ids) else 0.0,
              "seconds": time.perf_counter() - began}
    return (shift[:, None] * directions).astype(np.float32), report
