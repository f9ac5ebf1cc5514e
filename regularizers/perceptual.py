"""A perceptual distance in the LPIPS manner, with a pluggable feature backbone.

LPIPS (Zhang et al. 2018, eq. 1): d(x, y) = sum_l 1/(H_l W_l) sum_hw || w_l * (f_l(x)_hw - f_l(y)_hw) ||^2, with
f_l unit-normalised along channels. The default backbone here needs no downloaded weights: a fixed
multi-scale filter bank (colour-opponent channels; Gaussian first and second derivatives at three
octaves, rectified), so the metric works offline and is deterministic. A learned backbone plugs in
through :class:`FeatureBackbone`: :meth:`LPIPS.from_files` builds real LPIPS (VGG-16 features at relu1_2,
relu2_2, relu3_3, relu4_3 and relu5_3, LPIPS's input scaling and its learned per-channel weights) from
weight files a user has locally; nothing is downloaded.
"""

from __future__ import annotations

import math
from pathlib import Path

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


# --- real LPIPS / VGG-16 from local weights --------------------------------------------------------------
VGG16_STAGES = ((64, 2), (128, 2), (256, 3), (512, 3), (512, 3))
"""(channels, convolutions) of VGG-16's five stages; each stage but the last ends in a 2x2 max-pool."""
LPIPS_SHIFT = (-0.030, -0.088, -0.188)
LPIPS_SCALE = (0.458, 0.448, 0.450)
"""LPIPS's ScalingLayer constants, applied to images mapped to [-1, 1]."""


class VGGBackbone(FeatureBackbone):
    """VGG-16 ``features`` with torchvision's module indices (so its state dict loads as is); returns the
    ReLU output at the end of every stage. ``stages`` can be shrunk for tests."""

    def __init__(self, stages=VGG16_STAGES, lpips_scaling: bool = True):
        super().__init__()
        layers, taps, channels = [], [], 3
        for s, (width, convs) in enumerate(stages):
            if s > 0:
                layers.append(torch.nn.MaxPool2d(2, 2))
            for _ in range(convs):
                layers += [torch.nn.Conv2d(channels, width, 3, padding=1), torch.nn.ReLU(inplace=False)]
                channels = width
            taps.append(len(layers) - 1)
        self.features = torch.nn.Sequential(*layers)
        self.taps = set(taps)
        self.channels = [w for w, _ in stages]
        self.lpips_scaling = lpips_scaling
        self.register_buffer("shift", torch.tensor(LPIPS_SHIFT)[None, :, None, None])
        self.register_buffer("scale", torch.tensor(LPIPS_SCALE)[None, :, None, None])

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = (images * 2 - 1 - self.shift) / self.scale if self.lpips_scaling else images
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.taps:
                out.append(x)
        return out


def _load_state(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    return state.get("state_dict", state) if isinstance(state, dict) else state


def load_vgg16(path: str | Path, stages=VGG16_STAGES) -> VGGBackbone:
    """VGG-16 features from a local torchvision-layout state dict (``features.N.weight``; a full
    ``vgg16-*.pth`` with classifier keys works too). Loaded with ``weights_only=True`` or safetensors."""
    state = _load_state(path)
    model = VGGBackbone(stages)
    features = {k: v for k, v in state.items() if k.startswith("features.")}
    missing, unexpected = model.load_state_dict(features, strict=False)
    missing = [m for m in missing if m not in ("shift", "scale")]
    if missing or not features:
        raise ValueError(f"{path} is not a VGG-16 features state dict (missing {missing[:3]})")
    return model.eval().requires_grad_(False)


def load_lpips_weights(path: str | Path, channels: list[int]) -> list[torch.Tensor]:
    """LPIPS's learned per-channel weights (``lin{l}.model.1.weight`` [1, C_l, 1, 1], the layout of the
    LPIPS package's ``vgg.pth``) -> list of [C_l] tensors."""
    state = _load_state(path)
    weights = []
    for layer, c in enumerate(channels):
        key = next((k for k in (f"lin{layer}.model.1.weight", f"lin{layer}.weight") if k in state), None)
        if key is None:
            raise ValueError(f"{path} has no LPIPS weights for layer {layer}")
        w = state[key].reshape(-1).float()
        if w.numel() != c:
            raise ValueError(f"{path}: layer {layer} has {w.numel()} weights, the backbone has {c} channels")
        weights.append(w)
    return weights


class LPIPS(torch.nn.Module):
    """LPIPS distance from local weights: ``LPIPS(vgg_path, lin_path)``; without ``lin_path`` the
    channels are weighted uniformly (the "baseline" variant of the LPIPS paper)."""

    def __init__(self, backbone: FeatureBackbone, layer_weights: list[torch.Tensor] | None = None):
        super().__init__()
        self.backbone = backbone
        self.layer_weights = layer_weights

    @classmethod
    def from_files(cls, vgg_path: str | Path, lin_path: str | Path | None = None, stages=VGG16_STAGES) -> "LPIPS":
        backbone = load_vgg16(vgg_path, stages)
        weights = load_lpips_weights(lin_path, backbone.channels) if lin_path else None
        return cls(backbone, weights)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return perceptual_distance(x, y, self.backbone, self.layer_weights)


_NONLINEAR = (torch.nn.GELU, torch.nn.ReLU)


class ConvStackBackbone(FeatureBackbone):
    """The activations after each nonlinearity of a frozen convolutional stack (for example the feed-forward
    network's own image encoder, :func:`network_encoder_backbone`)."""

    def __init__(self, layers: torch.nn.Sequential):
        super().__init__()
        self.layers = layers.eval()
        for p in self.layers.parameters():
            p.requires_grad_(False)
        if not any(isinstance(m, _NONLINEAR) for m in layers):
            raise ValueError("the convolutional stack has no nonlinearity to take features after")

    def train(self, mode: bool = True):
        super().train(mode)
        self.layers.eval()  # frozen
        return self

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        features, x = [], images
        for layer in self.layers:
            x = layer(x)
            if isinstance(layer, _NONLINEAR):
                features.append(x)
        return features


def network_encoder_backbone(checkpoint: str | Path | None = None) -> ConvStackBackbone:
    """The convolutional image encoder of a feed-forward checkpoint (default: motion_shaded), frozen."""
    from feedforward.checkpoint import load_model
    from feedforward.predict import SHADED_CHECKPOINT

    model, _ = load_model(checkpoint or SHADED_CHECKPOINT)
    encoder = getattr(model.image_encoder, "net", None)
    if not isinstance(encoder, torch.nn.Sequential):
        raise ValueError(f"{checkpoint or SHADED_CHECKPOINT} has no convolutional image encoder "
                         f"({model.config.image_encoder})")
    return ConvStackBackbone(encoder)


PERCEPTUAL_SPECS = "'filterbank', 'network[:CHECKPOINT]' or 'lpips:VGG_PATH[,LIN_PATH]'"


def parse_perceptual_spec(spec: str) -> tuple[str, list[str]]:
    """``(kind, files)`` of a backbone spec (:func:`perceptual_from_spec`): kind ``filterbank``, ``network`` or
    ``lpips``, and the files it names by position (``lpips``: VGG, then LIN; ``network``: the checkpoint; an
    empty string where one is left out). An unknown spec is a ValueError."""
    if spec in ("filterbank", "network"):
        return spec, []
    if spec.startswith("network:"):
        return "network", [spec[len("network:"):]]
    if spec.startswith("lpips:"):
        return "lpips", spec[len("lpips:"):].split(",")
    raise ValueError(f"unknown perceptual backbone {spec!r}: use {PERCEPTUAL_SPECS}")


def perceptual_from_spec(spec: str | None) -> torch.nn.Module:
    """A per-image distance module [B, 3, H, W] x 2 -> [B] from a short spec: ``filterbank`` (default),
    ``network[:CHECKPOINT]`` (the feed-forward network's image encoder, default motion_shaded) or
    ``lpips:VGG_PATH[,LIN_PATH]``."""
    kind, files = parse_perceptual_spec(spec or "filterbank")
    if kind == "filterbank":
        return LPIPS(FilterBankBackbone())
    if kind == "network":
        return LPIPS(network_encoder_backbone(files[0] if files and files[0] else None))
    return LPIPS.from_files(files[0], files[1] if len(files) > 1 and files[1] else None)
