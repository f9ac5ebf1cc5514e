"""Optical flow of the input video, for the refinement's flow term (``RefineConfig.w_flow``).

The silhouette says where the object's outline is, not how the inside moves: two legs that overlap in the view,
or an arm rising past the end of the silhouette's basin, give it no gradient towards the truth. The video's own
frame-to-frame motion might. On the benchmark's sticking cases, the flow between consecutive input frames (DIS, at
the refinement's size) is about half as far from the true image motion of the stuck parts as the refined frames'
own motion is. But it is too slow: on these smoothly coloured parts it measures 0.33-0.87 of the true motion, and
the term made the benchmark worse at every weight tried, so it is off by default (docs/refinement.md, "An
optical-flow term").

The flow is OpenCV's DIS (dense inverse search: Kroeger et al., ECCV 2016) on the frames' grey levels, forward
and backward; a pixel counts where the two agree (forward-backward consistency) and where the object, its mask
shrunk by a few pixels, covers it in both frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from render.errors import InputError


MIN_SIDE = 16
"""Shortest frame side the flow is computed at."""


@dataclass(frozen=True)
class VideoFlow:
    """flow [T - 1, H, W, 2]: pixel (x, y) of frame t moves by flow[t, y, x] = (du, dv) to frame t + 1 (u = column,
    v = row); valid [T - 1, H, W]: 1 where the flow is trusted, else 0."""

    flow: np.ndarray
    valid: np.ndarray


def video_flow(frames: np.ndarray, masks: np.ndarray, consistency_px: float = 0.5, border_px: int = 3) -> VideoFlow:
    """Flow between consecutive ``frames`` [T, H, W, 3] in [0, 1] with their foreground ``masks`` [T, H, W];
    trusted where forward and backward flow agree within ``consistency_px`` and the masks, shrunk by ``border_px``,
    cover both ends (near the outline the flow is smoothed with the plain background's, and the silhouette term
    already holds the outline). Both distances are in pixels of these frames."""
    import cv2

    frames = np.asarray(frames, np.float32)
    masks = np.asarray(masks, np.float32)
    if frames.ndim != 4 or frames.shape[-1] != 3 or masks.shape != frames.shape[:3]:
        raise InputError(f"optical flow needs frames [T, H, W, 3] and masks [T, H, W], got {tuple(frames.shape)} and "
                         f"{tuple(masks.shape)}")
    t, h, w = frames.shape[:3]
    if min(h, w) < MIN_SIDE:  # (OpenCV's DIS fails or crashes on smaller sides)
        raise InputError(f"optical flow needs frames of at least {MIN_SIDE}x{MIN_SIDE} pixels, got {w}x{h}")
    grey = [cv2.cvtColor(np.round(np.clip(np.nan_to_num(f), 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
            for f in frames]
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    flow = np.zeros((max(t - 1, 0), h, w, 2), np.float32)
    valid = np.zeros((max(t - 1, 0), h, w), np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    if border_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * border_px + 1, 2 * border_px + 1))
        masks = np.stack([cv2.erode((m > 0.5).astype(np.uint8), kernel) for m in masks]).astype(np.float32)
    for i in range(t - 1):
        forward = dis.calc(grey[i], grey[i + 1], None)
        backward = dis.calc(grey[i + 1], grey[i], None)
        finite = np.isfinite(forward).all(-1)
        forward, backward = np.nan_to_num(forward), np.nan_to_num(backward)
        mx, my = xs + forward[..., 0], ys + forward[..., 1]
        back = cv2.remap(backward, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        covered = cv2.remap(masks[i + 1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        agree = np.linalg.norm(forward + back, axis=-1) < consistency_px
        inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
        flow[i] = forward
        valid[i] = (finite & agree & inside & (masks[i] > 0.5) & (covered > 0.5)).astype(np.float32)
    return VideoFlow(flow, valid)


def resized_flow(flow: VideoFlow, width: int, height: int) -> VideoFlow:
    """``flow`` brought to ``width`` x ``height`` pixels: each pixel the mean of the flow it covers (area averaging),
    in the new size's pixels; ``valid`` the share of it that was trusted."""
    import torch

    t, h, w = flow.valid.shape
    if (h, w) == (height, width):
        return flow
    both = torch.as_tensor(np.concatenate([flow.flow * flow.valid[..., None], flow.valid[..., None]], -1))
    both = torch.nn.functional.interpolate(both.permute(0, 3, 1, 2), size=(height, width), mode="area")
    both = both.permute(0, 2, 3, 1).numpy()
    share = both[..., 2]
    scale = np.array([width / w, height / h], np.float32)
    moved = np.where(share[..., None] > 0, both[..., :2] / np.maximum(share[..., None], 1e-12), 0.0) * scale
    return VideoFlow(moved.astype(np.float32), share.astype(np.float32))
