"""Image losses and smoothness regularisers of the refinement (pure torch; kornia for SSIM).

Shapes: images [B, H, W, 3] or masks [B, H, W] in [0, 1]; vertex sequences [T, V, 3].
"""

from __future__ import annotations

import math

import numpy as np
import torch


def silhouette_loss(alpha: torch.Tensor, target: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """``mse``: mean squared coverage difference; ``iou``: 1 - soft IoU (sum ab / sum (a + b - ab)) per image,
    averaged."""
    if alpha.shape != target.shape:
        raise ValueError(f"silhouette shapes differ: {tuple(alpha.shape)} and {tuple(target.shape)}")
    if kind == "mse":
        return ((alpha - target) ** 2).mean()
    if kind == "iou":
        dims = tuple(range(1, alpha.ndim))
        inter = (alpha * target).sum(dims)
        union = (alpha + target - alpha * target).sum(dims).clamp_min(1e-6)
        return (1 - inter / union).mean()
    raise ValueError(f"unknown silhouette loss {kind!r}")


def multiscale_silhouette_loss(alpha: torch.Tensor, target: torch.Tensor, sigmas=(0.0, 2.0, 6.0),
                               kind: str = "mse") -> torch.Tensor:
    """:func:`silhouette_loss` averaged over Gaussian-blurred copies of both masks (``sigmas`` in pixels;
    0 is the sharp mask). Blurring widens the basin: a part that is several pixels away from where the
    video shows it still gets a gradient towards it, which a sharp mask gives only where they overlap."""
    import kornia

    total = alpha.new_zeros(())
    for sigma in sigmas:
        if sigma <= 0:
            total = total + silhouette_loss(alpha, target, kind)
            continue
        k = 2 * int(math.ceil(3 * sigma)) + 1
        blur = lambda m: kornia.filters.gaussian_blur2d(m[:, None], (k, k), (sigma, sigma), border_type="constant")[:, 0]
        total = total + silhouette_loss(blur(alpha), blur(target), kind)
    return total / max(1, len(sigmas))


def mask_distance(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance in pixels from every pixel to the nearest foreground pixel (mask > 0.5).
    Shape: [..., H, W] -> [..., H, W] float32 (an empty mask gives the image diagonal everywhere)."""
    from scipy.ndimage import distance_transform_edt

    mask = np.asarray(mask) > 0.5
    out = np.empty(mask.shape, np.float32)
    flat, res = mask.reshape(-1, *mask.shape[-2:]), out.reshape(-1, *mask.shape[-2:])
    for i, m in enumerate(flat):
        res[i] = distance_transform_edt(~m) if m.any() else math.hypot(*m.shape)
    return out


def projected_silhouette_chamfer(uv: torch.Tensor, mask: torch.Tensor, distance: torch.Tensor,
                                 samples: int = 512, generator: torch.Generator | None = None) -> torch.Tensor:
    """Two-sided 2D chamfer between projected vertices and the target silhouette, in units of the image's
    longer side (squared). A long-range silhouette term: unlike coverage losses, a target region far from
    every rendered part still pulls the nearest vertices towards it.

    - vertices -> mask: the squared distance ``distance`` (from :func:`mask_distance`) at each projected
      vertex, bilinearly interpolated (zero inside the mask);
    - mask -> vertices: for up to ``samples`` random foreground pixels per frame, the squared distance to
      the nearest projected vertex.

    Shape: uv [B, V, 2] pixel coordinates (u = column, v = row, centres at +0.5), mask and distance
    [B, H, W] -> scalar. Occlusion is ignored: the silhouette is the union of all projected geometry.
    Frames with an empty mask are left out (there is nothing to pull towards)."""
    b, h, w = mask.shape
    scale = float(max(h, w))
    filled = (mask > 0.5).flatten(1).any(1)
    if not bool(filled.any()):
        return uv.sum() * 0  # no silhouette anywhere: nothing to pull towards
    uv, mask, distance = uv[filled], mask[filled], distance[filled]  # an empty frame has no target
    grid = torch.stack([uv[..., 0] / w * 2 - 1, uv[..., 1] / h * 2 - 1], -1)[:, :, None]  # [B, V, 1, 2]
    d = torch.nn.functional.grid_sample(distance[:, None].to(uv), grid, mode="bilinear", padding_mode="border",
                                        align_corners=False)[:, 0, :, 0]  # [B, V]
    outside = (d / scale) ** 2
    inside = []
    for i in range(len(uv)):
        pix = torch.nonzero(mask[i] > 0.5)
        if len(pix) > samples:
            pix = pix[torch.randperm(len(pix), generator=generator)[:samples]]
        centres = torch.stack([pix[:, 1], pix[:, 0]], -1).to(uv) + 0.5  # (u, v)
        with torch.no_grad():  # the nearest vertex per sample, in chunks: memory O(samples), not O(samples x V)
            nearest = torch.cat([torch.cdist(chunk, uv[i]).argmin(1) for chunk in centres.split(128)])
        inside.append(((centres - uv[i, nearest]).pow(2).sum(-1) / scale ** 2).mean())
    return outside.mean() + torch.stack(inside).mean()


def pixel_loss(rgb: torch.Tensor, target: torch.Tensor, kind: str = "l1") -> torch.Tensor:
    if kind == "l1":
        return (rgb - target).abs().mean()
    if kind == "l2":
        return ((rgb - target) ** 2).mean()
    raise ValueError(f"unknown pixel loss {kind!r}")


def balanced_chromaticity(rgb: torch.Tensor, weight: torch.Tensor, eps: float = 0.05) -> torch.Tensor:
    """Images [B, H, W, 3] (premultiplied by ``weight`` [B, H, W], the coverage) white-balanced and reduced
    to chromaticity: each channel divided by its coverage-weighted mean (of the premultiplied values, so an
    edge pixel weighs its coverage squared), the colour un-premultiplied,
    x / (x_r + x_g + x_b + eps), then multiplied by the coverage again, so that an edge pixel counts in
    proportion to its coverage (not as a step at the first sample, which made the term fight the
    silhouette). Invariant to a per-channel gain (the light's colour, the camera's white balance) and,
    where bright against ``eps``, to a per-pixel brightness (the Lambertian shading of a white light);
    background stays 0. A channel whose mean is near 0 (a saturated object, a strong tint) is divided by
    at least 1e-3, so noise in it is amplified: the term suits objects with all three channels present."""
    w = weight[..., None]
    mean = (rgb * w).sum((1, 2)) / w.sum((1, 2)).clamp_min(1e-6)  # [B, 3]
    x = rgb / w.clamp_min(1e-2) / mean.clamp_min(1e-3)[:, None, None, :]
    return w * x / (x.sum(-1, keepdim=True) + eps)


def chromaticity_loss(rgb: torch.Tensor, alpha: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                      eps: float = 0.05) -> torch.Tensor:
    """L1 between the white-balanced chromaticities (:func:`balanced_chromaticity`) of a render ``rgb``
    [B, H, W, 3] with coverage ``alpha`` [B, H, W] and a ``target`` with its ``mask``: a colour term that
    shading and a tinted light do not bias, unlike :func:`pixel_loss` against a render without lighting."""
    return (balanced_chromaticity(rgb, alpha, eps) - balanced_chromaticity(target, mask, eps)).abs().mean()


def ssim_loss(rgb: torch.Tensor, target: torch.Tensor, window: int = 7) -> torch.Tensor:
    """(1 - SSIM) / 2, kornia's SSIM with a ``window`` Gaussian window, images [B, H, W, 3]."""
    import kornia

    x, y = rgb.permute(0, 3, 1, 2), target.permute(0, 3, 1, 2)
    return kornia.losses.ssim_loss(x, y, window_size=window)


def velocity(vertices: torch.Tensor) -> torch.Tensor:
    """Mean squared first difference over time. Shape: [T, V, 3] -> scalar (0 for T < 2)."""
    if vertices.shape[0] < 2:
        return vertices.sum() * 0
    return ((vertices[1:] - vertices[:-1]) ** 2).sum(-1).mean()


def acceleration(vertices: torch.Tensor) -> torch.Tensor:
    """Mean squared second difference over time. Shape: [T, V, 3] -> scalar (0 for T < 3)."""
    if vertices.shape[0] < 3:
        return vertices.sum() * 0
    return ((vertices[2:] - 2 * vertices[1:-1] + vertices[:-2]) ** 2).sum(-1).mean()


def uniform_laplacian(faces: np.ndarray, num_vertices: int) -> torch.Tensor:
    """Sparse L = I - D^-1 A over mesh edges (random-walk Laplacian). Shape: [V, V] sparse COO."""
    from .arap import mesh_edges

    e = mesh_edges(faces)
    e = np.concatenate([e, e[:, ::-1]])
    degree = np.bincount(e[:, 0], minlength=num_vertices).astype(np.float64)
    values = -1.0 / np.maximum(degree[e[:, 0]], 1)
    idx = np.concatenate([e.T, np.stack([np.arange(num_vertices)] * 2)], axis=1)
    vals = np.concatenate([values, (degree > 0).astype(np.float64)])
    return torch.sparse_coo_tensor(torch.as_tensor(idx), torch.as_tensor(vals, dtype=torch.float32),
                                   (num_vertices, num_vertices), check_invariants=True).coalesce()


def laplacian_smoothness(field: torch.Tensor, laplacian: torch.Tensor) -> torch.Tensor:
    """Mean squared Laplacian of a per-vertex field (for example a displacement). Shape: [T, V, 3] -> scalar."""
    t, v, c = field.shape
    flat = field.permute(1, 0, 2).reshape(v, t * c)
    return (torch.sparse.mm(laplacian.to(field.dtype), flat) ** 2).sum() / (t * v)


def prior_deviation(vertices: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
    """Mean squared distance from the feed-forward prior. Shape: [T, V, 3] each -> scalar."""
    return ((vertices - prior) ** 2).sum(-1).mean()


# --- thin module forms -------------------------------------------------------------------------------------
class SilhouetteLoss(torch.nn.Module):
    """:func:`multiscale_silhouette_loss` as a module."""

    def __init__(self, sigmas=(0.0, 2.0, 6.0), kind: str = "mse"):
        super().__init__()
        self.sigmas, self.kind = tuple(sigmas), kind

    def forward(self, alpha: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return multiscale_silhouette_loss(alpha, target, self.sigmas, self.kind)


class TemporalSmoothness(torch.nn.Module):
    """``w_velocity * velocity + w_acceleration * acceleration`` of a vertex sequence [T, V, 3]."""

    def __init__(self, w_velocity: float = 0.0, w_acceleration: float = 1.0):
        super().__init__()
        self.w_velocity, self.w_acceleration = w_velocity, w_acceleration

    def forward(self, vertices: torch.Tensor) -> torch.Tensor:
        return self.w_velocity * velocity(vertices) + self.w_acceleration * acceleration(vertices)


class LaplacianSmoothness(torch.nn.Module):
    """:func:`laplacian_smoothness` of a per-vertex field [T, V, 3] on a fixed mesh."""

    def __init__(self, faces: np.ndarray, num_vertices: int):
        super().__init__()
        self.laplacian = uniform_laplacian(faces, num_vertices)

    def forward(self, field: torch.Tensor) -> torch.Tensor:
        return laplacian_smoothness(field, self.laplacian)


class PixelLoss(torch.nn.Module):
    """:func:`pixel_loss` (``l1`` or ``l2``) of images [B, H, W, 3] as a module."""

    def __init__(self, kind: str = "l1"):
        super().__init__()
        self.kind = kind

    def forward(self, rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return pixel_loss(rgb, target, self.kind)


class SSIMLoss(torch.nn.Module):
    """:func:`ssim_loss` of images [B, H, W, 3] as a module."""

    def __init__(self, window: int = 7):
        super().__init__()
        self.window = window

    def forward(self, rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return ssim_loss(rgb, target, self.window)


class PriorDeviation(torch.nn.Module):
    """:func:`prior_deviation` from a fixed feed-forward prior [T, V, 3]."""

    def __init__(self, prior: torch.Tensor):
        super().__init__()
        self.register_buffer("prior", torch.as_tensor(prior))

    def forward(self, vertices: torch.Tensor) -> torch.Tensor:
        return prior_deviation(vertices, self.prior.to(vertices.dtype))


def flow_loss(uv_a: torch.Tensor, uv_b: torch.Tensor, flow: torch.Tensor, valid: torch.Tensor, visible: torch.Tensor,
              scale: float = 1.0) -> torch.Tensor:
    """Robust distance of the projected vertices' motion from the video's optical flow.

    Each vertex's motion from frame a to frame b (``uv_b - uv_a``, pixels) is compared with the flow read at its
    position in frame a (the position where it is read carries no gradient), under a Cauchy loss of scale ``scale``
    pixels: log(1 + |r|^2 / scale^2). The read is the bilinear mean of the trusted pixels only (the flow weighted by
    ``valid``, over the weights), so that a vertex beside untrusted pixels, or the image's border, is not pulled
    towards their flow. Vertices count with weight ``visible`` (seen in both frames) times the bilinear share of
    trusted pixels at their position; the result is the weighted mean (zero when nothing counts).

    Shape: uv_a, uv_b [P, V, 2] (u = column, v = row, pixel centres at +0.5); flow [P, H, W, 2]; valid [P, H, W] in
    [0, 1]; visible [P, V] -> scalar."""
    p, h, w = valid.shape
    with torch.no_grad():
        where = uv_a.detach()
        grid = torch.stack([where[..., 0] / w * 2 - 1, where[..., 1] / h * 2 - 1], -1)[:, :, None].to(flow.dtype)
        trusted = valid.clamp(0, 1)[..., None]
        sampled = torch.nn.functional.grid_sample(torch.cat([flow * trusted, trusted], -1).permute(0, 3, 1, 2), grid,
                                                  mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled[..., 0].permute(0, 2, 1).to(uv_a.dtype)  # [P, V, 3]
        share = sampled[..., 2]
        read = sampled[..., :2] / share.clamp_min(1e-12)[..., None]
        weight = share * visible.to(uv_a.dtype)
    r = uv_b - uv_a - read
    cost = torch.log1p((r ** 2).sum(-1) / scale ** 2)
    total = weight.sum()
    return (cost * weight).sum() / total.clamp_min(1e-12)
