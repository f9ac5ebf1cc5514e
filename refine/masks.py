"""Foreground masks for real footage without downloadable models, and the crop the network expects.

:func:`estimate_masks`: a background model, a threshold, morphology, then OpenCV GrabCut per frame.
- Background model: with a static camera and a moving object, the per-pixel temporal median of the clip
  is the empty background plate (textured backgrounds included); with few frames, or when the plate
  still holds the object (it barely moves), a smooth quadratic colour field fitted to the frame's border
  pixels (uniform and gradient backgrounds). The choice is per frame: the model that explains the border
  better wins.
- Foreground = colour distance to the model above an Otsu threshold (at least ``min_threshold``),
  opened and closed, small blobs removed, holes filled; then GrabCut with that mask as its
  initialisation (eroded core = sure foreground, far outside = sure background).
- A mask that is empty or covers almost the whole frame gets a warning (returned; the command prints it).

:func:`crop_to_object`: one square crop for the whole clip around the union of the masks, so that the
object fills the fraction of the frame that the default camera gives the normalised mesh, resized and
composited onto black.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from render.errors import VideoError


@dataclass
class MaskResult:
    masks: np.ndarray
    """[T, H, W] float32 in {0, 1}."""
    warnings: list[str] = field(default_factory=list)
    model: list[str] = field(default_factory=list)
    """Per frame: which background model was used (``plate`` or ``border``)."""


def _border(image: np.ndarray, width: int) -> np.ndarray:
    m = np.zeros(image.shape[:2], bool)
    m[:width], m[-width:], m[:, :width], m[:, -width:] = True, True, True, True
    return m


@functools.lru_cache(maxsize=4)
def _quadratic_basis(h: int, w: int) -> np.ndarray:
    """[H, W, 6]: 1, x, y, x^2, xy, y^2 on the pixel grid (x, y in [-0.5, 0.5]); read-only, shared."""
    ys, xs = np.mgrid[0:h, 0:w]
    x, y = xs / max(1, w - 1) - 0.5, ys / max(1, h - 1) - 0.5
    basis = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)
    basis.flags.writeable = False
    return basis


def border_model(image: np.ndarray, width: int = 4) -> np.ndarray:
    """A quadratic colour field a + b x + c y + d x^2 + e xy + f y^2 fitted (robustly, twice) to the
    border pixels of ``image`` [H, W, 3] float. Returns the background image [H, W, 3]."""
    basis = _quadratic_basis(*image.shape[:2])
    mask = _border(image, width)
    a, b = basis[mask], image[mask]
    coef = np.linalg.lstsq(a, b, rcond=None)[0]
    resid = np.linalg.norm(a @ coef - b, axis=1)
    keep = resid <= np.quantile(resid, 0.8) + 1e-6  # drop the border pixels the object touches
    coef = np.linalg.lstsq(a[keep], b[keep], rcond=None)[0]
    return (basis @ coef).astype(np.float32)


def estimate_masks(frames: np.ndarray, grabcut: bool = True, min_threshold: float = 0.08,
                   grabcut_iters: int = 3) -> MaskResult:
    """Masks for frames [T, H, W, 3] (uint8 or float in [0, 1]) on an unknown static background."""
    f = np.asarray(frames)
    f = f.astype(np.float32) / 255.0 if f.dtype == np.uint8 else f.astype(np.float32)
    if f.ndim != 4 or f.shape[-1] != 3 or len(f) == 0:
        raise VideoError(f"frames must have shape [T, H, W, 3], got {f.shape}")
    t, h, w, _ = f.shape
    picks = np.unique(np.linspace(0, t - 1, min(t, 64)).round().astype(int))  # the plate from <= 64 frames
    plate = np.median(f[picks], axis=0) if t >= 5 else None
    return _estimate(f, plate, grabcut, min_threshold, grabcut_iters)


def _estimate(f: np.ndarray, plate: np.ndarray | None, grabcut: bool, min_threshold: float,
              grabcut_iters: int) -> MaskResult:
    import cv2

    t, h, w, _ = f.shape
    ring = _border(f[0], max(2, min(h, w) // 32))
    result = MaskResult(np.zeros((t, h, w), np.float32))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))  # thin limbs are 2-3 pixels wide
    moving = _motion_box(f) if t >= 3 else None
    for i in range(t):
        image = f[i]
        candidates = {"border": border_model(image)}
        if plate is not None:
            candidates["plate"] = plate
        # the model that explains the frame's border best (the object rarely covers the border)
        dists = {k: np.linalg.norm(candidates[k] - image, axis=-1) for k in candidates}
        errors = {k: float(np.median(d[ring])) for k, d in dists.items()}
        name = min(errors, key=errors.get)
        dist = dists[name]
        # threshold: well above the model's error on the border (noise, compression), and Otsu's split
        # when the object is large enough for it to be meaningful
        noise = float(np.quantile(dist[ring], 0.95))
        d8 = np.clip(dist / max(float(dist.max()), 1e-6) * 255, 0, 255).astype(np.uint8)
        otsu = cv2.threshold(d8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)[0] / 255 * float(dist.max())
        threshold = max(min_threshold, 2.0 * noise, min(otsu, 0.25))
        mask = (dist > threshold).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
        mask = _keep_large_components(mask)
        if grabcut and mask.mean() < 0.003 and moving is not None:
            # the model missed the object (a textured background it covers in most frames): GrabCut from
            # the box where the clip changes over time
            mask = _grabcut_rect(image, moving, grabcut_iters)
            name += "+motion box"
        elif grabcut and 0.001 < mask.mean() < 0.95:
            refined = _grabcut(image, mask, grabcut_iters, sure=dist > 2 * threshold)
            # GrabCut's colour models can be fooled by a textured background: keep its answer only when it
            # refines the boundary rather than redrawing the mask
            inter, union = np.logical_and(refined, mask).sum(), np.logical_or(refined, mask).sum()
            if union and inter / union > 0.8:
                mask = refined
        result.masks[i] = mask
        result.model.append(name)
        coverage = float(mask.mean())
        if coverage < 0.002:
            result.warnings.append(f"frame {i}: the foreground mask is empty; is the object in view?")
        elif coverage > 0.9:
            result.warnings.append(f"frame {i}: the foreground mask covers {coverage:.0%} of the frame; "
                                   "the background was not recognised")
    return result


def _motion_box(frames: np.ndarray, threshold: float = 0.08) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) around the pixels whose colour changes over the clip, grown by 15%; None if nothing moves."""
    spread = (frames.max(axis=0) - frames.min(axis=0)).max(axis=-1)
    ys, xs = np.nonzero(spread > threshold)
    if len(xs) < 16:
        return None
    h, w = spread.shape
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    gx, gy = int(0.15 * (x1 - x0)) + 2, int(0.15 * (y1 - y0)) + 2
    x0, y0, x1, y1 = max(0, x0 - gx), max(0, y0 - gy), min(w, x1 + gx), min(h, y1 + gy)
    return int(x0), int(y0), int(x1 - x0), int(y1 - y0)


def _grabcut_rect(image: np.ndarray, box: tuple[int, int, int, int], iters: int) -> np.ndarray:
    import cv2

    gc = np.zeros(image.shape[:2], np.uint8)
    bgr = np.ascontiguousarray((np.clip(image[..., ::-1], 0, 1) * 255).astype(np.uint8))
    try:
        cv2.grabCut(bgr, gc, box, np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64), max(iters, 5),
                    cv2.GC_INIT_WITH_RECT)
    except cv2.error:
        return np.zeros(image.shape[:2], np.uint8)
    return _keep_large_components(((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).astype(np.uint8))


def _keep_large_components(mask: np.ndarray, fraction: float = 0.05) -> np.ndarray:
    """Drop blobs smaller than ``fraction`` of the largest; fill holes."""
    import cv2

    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        return mask
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= fraction * areas.max()) + 1
    out = np.isin(labels, keep).astype(np.uint8)
    # fill holes: background pixels not connected to the border
    inv = (1 - out).astype(np.uint8)
    count, labels = cv2.connectedComponents(inv, connectivity=4)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    holes = ~np.isin(labels, edge) & (inv > 0)
    out[holes] = 1
    return out


def _grabcut(image: np.ndarray, mask: np.ndarray, iters: int, sure: np.ndarray | None = None) -> np.ndarray:
    import cv2

    r = max(2, int(round(0.02 * max(mask.shape))))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    sure_fg = cv2.erode(mask, kernel)
    maybe = cv2.dilate(mask, kernel)
    gc = np.full(mask.shape, cv2.GC_BGD, np.uint8)
    gc[maybe > 0] = cv2.GC_PR_BGD
    gc[mask > 0] = cv2.GC_PR_FGD
    gc[sure_fg > 0] = cv2.GC_FGD
    if sure is not None:
        gc[(mask > 0) & sure] = cv2.GC_FGD  # far from the background model: certainly the object
    bgr = np.ascontiguousarray((np.clip(image[..., ::-1], 0, 1) * 255).astype(np.uint8))
    try:
        cv2.grabCut(bgr, gc, None, np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64), iters,
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return mask  # GrabCut refuses masks without both classes: keep the threshold mask
    out = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).astype(np.uint8)
    return out if out.any() else mask


@dataclass
class Crop:
    x0: int
    y0: int
    side: int
    """The square crop in source pixels (may extend past the frame: padded with black)."""
    size: int
    """Output side in pixels."""

    def to_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "side": self.side, "size": self.size}


DEFAULT_FILL = 0.6
"""Fraction of the crop's side taken by the object's larger bounding-box side: the default camera (40
degrees at distance 2.2) sees 1.6 units across at the origin, so a normalised mesh whose largest extent
(1) faces the camera spans about 0.62 of the frame."""


def crop_to_object(frames: np.ndarray, masks: np.ndarray, size: int, fill: float = DEFAULT_FILL
                   ) -> tuple[np.ndarray, np.ndarray, Crop]:
    """One square crop around the union of the masks over the clip, resized to ``size`` and composited
    onto black. Shape: frames [T, H, W, 3] float, masks [T, H, W] -> ([T, size, size, 3], [T, size, size], Crop)."""
    import cv2

    union = masks.max(axis=0) > 0.5
    if not union.any():
        raise VideoError("every foreground mask is empty: nothing to crop")
    ys, xs = np.nonzero(union)
    cx, cy = (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2
    extent = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    side = max(8, int(np.ceil(extent / fill)))
    x0, y0 = int(round(cx - side / 2)), int(round(cy - side / 2))
    crop = Crop(x0, y0, side, int(size))
    t, h, w = masks.shape
    out_rgb = np.zeros((t, size, size, 3), np.float32)
    out_mask = np.zeros((t, size, size), np.float32)
    # affine map of the crop square onto the output, black outside the frame
    m = np.array([[size / side, 0, -x0 * size / side], [0, size / side, -y0 * size / side]], np.float32)
    for i in range(t):
        composite = frames[i] * masks[i][..., None]
        out_rgb[i] = cv2.warpAffine(composite.astype(np.float32), m, (size, size), flags=cv2.INTER_AREA,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out_mask[i] = cv2.warpAffine(masks[i].astype(np.float32), m, (size, size), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.clip(out_rgb, 0, 1), np.clip(out_mask, 0, 1), crop
