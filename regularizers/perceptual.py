"""A perceptual distance in the LPIPS manner, with a pluggable feature backbone.

LPIPS (Zhang et al. 2018, eq. 1): d(x, y) = sum_l 1/(H_l W_l) sum_hw || w_l * (f_l(x)_hw - f_l(y)_hw) ||^2, with
f_l unit-normalised along channels. The default backbone here needs no downloaded weights: a fixed
multi-scale filter bank (colour-opponent channels; Gaussian first and second derivatives at three
octaves, rectified), so the metric works offline and is deterministic. A learned backbone (LPIPS/VGG
weights a user has locally) plugs in through :class:`FeatureBackbone`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


class FeatureBackbone(torch.nn.Module):
    """Maps images [B, 3, H, W] in [0, 1] to a list of feature maps [B, C_l, H_l, W_l]."""

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:  # pragma: no cover - interface
        raise NotImplementedError


def _gaussian_derivative_kernels(sigma: float) -> torch.Tensor:
    radius = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    g = torch.exp(-x ** 2 / (2 * sigma ** 2))
    g = g / g.sum()
    dg = -x / sigma ** 2 * g
    ddg = (x ** 2 / sigma ** 4 - 1 / sigma ** 2) * g
    kernels = [torch.outer(g, dg), torch.outer(dg, g), torch.outer(g, ddg), torch.outer(ddg, g), torch.outer(dg, dg)]
    return torch.stack([k - k.mean() for k in kernels]).float()[:, None]  # zero DC: texture, not brightness


class FilterBankBackbone(FeatureBackbone):
    """Colour-opponent Gaussian-derivative responses at three octaves (no learned weights)."""

    def __init__(self, octaves: int = 3, sigma: float = 1.0):
        super().__init__()
        self.octaves = octaves
        opponent = torch.tensor([[1 / 3, 1 / 3, 1 / 3], [0.5, -0.5, 0.0], [0.25, 0.25, -0.5]])
        self.register_buffer("opponent", opponent[:, :, None, None])
        self.register_buffer("kernels", _gaussian_derivative_kernels(sigma))

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = F.conv2d(images, self.opponent)
        features = []
        pad = self.kernels.shape[-1] // 2
        for octave in range(self.octaves):
            b, c, h, w = x.shape
            responses = F.conv2d(F.pad(x.reshape(b * c, 1, h, w), [pad] * 4, mode="replicate"), self.kernels)
            responses = responses.reshape(b, c * self.kernels.shape[0], h, w)
            features.append(torch.cat([x, responses.abs()], dim=1))
            if octave + 1 < self.octaves:
                x = F.avg_pool2d(x, 2)
        return features


def _normalize(features: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
    return features / torch.sqrt((features ** 2).sum(dim=1, keepdim=True) + eps)


def perceptual_distance(x: torch.Tensor, y: torch.Tensor, backbone: FeatureBackbone | None = None,
                        layer_weights: list[torch.Tensor] | None = None) -> torch.Tensor:
    """LPIPS-style distance per image. Shape: x, y [B, 3, H, W] in [0, 1] -> [B].

    ``layer_weights[l]`` ([C_l], non-negative) weighs channels of layer l (LPIPS's learned ``w_l``);
    default: uniform 1 / C_l.
    """
    if x.shape != y.shape or x.ndim != 4 or x.shape[1] != 3:
        raise ValueError(f"images must both have shape [B, 3, H, W], got {tuple(x.shape)} and {tuple(y.shape)}")
    backbone = backbone or _default_backbone(x.device)
    fx, fy = backbone(x), backbone(y)
    total = x.new_zeros(x.shape[0])
    for layer, (a, b) in enumerate(zip(fx, fy)):
        diff = (_normalize(a) - _normalize(b)) ** 2
        w = (layer_weights[layer] if layer_weights is not None else
             torch.full((a.shape[1],), 1.0 / a.shape[1], device=a.device, dtype=a.dtype))
        total = total + (diff * w[None, :, None, None]).sum(dim=1).mean(dim=(1, 2))
    return total


_BACKBONES: dict = {}


def _default_backbone(device) -> FeatureBackbone:
    key = str(device)
    if key not in _BACKBONES:
        _BACKBONES[key] = FilterBankBackbone().to(device).eval()
    return _BACKBONES[key]


class PerceptualLoss(torch.nn.Module):
    """Module form of :func:`perceptual_distance` (mean over the batch)."""

    def __init__(self, backbone: FeatureBackbone | None = None):
        super().__init__()
        self.backbone = backbone or FilterBankBackbone()

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return perceptual_distance(x, y, self.backbone).mean()
