"""Frozen DINOv2 image encoder (the paper's ViT-B/14), from weights a user has locally. No downloads.

Accepted formats: a transformers ``Dinov2Model`` folder (``config.json`` + weights), or a state dict in
the official facebookresearch/dinov2 layout (``.pth`` read with ``weights_only=True``, or
``.safetensors``), whose architecture is read off the tensor shapes and whose keys are mapped onto the
installed transformers' ``Dinov2Model``. Requires the optional ``transformers`` package.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from render.errors import InputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _transformers():
    try:
        from transformers import Dinov2Config, Dinov2Model
    except ImportError as exc:
        raise InputError("the dinov2 image encoder needs the transformers package "
                         "(.venv/bin/pip install 'transformers>=4.40')") from exc
    return Dinov2Config, Dinov2Model


def _read_state(path: Path) -> dict[str, torch.Tensor]:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(str(path), map_location="cpu", weights_only=True)  # never unpickle arbitrary objects
    for key in ("model", "state_dict", "teacher"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
    return {k.removeprefix("backbone.").removeprefix("module."): v for k, v in state.items()}


def official_to_transformers(state: dict[str, torch.Tensor], target_keys: set[str]) -> dict[str, torch.Tensor]:
    """Map official DINOv2 keys onto the installed ``Dinov2Model``'s keys (both transformers layouts)."""
    out = {}
    fused_names = [("attention.attention.query", "attention.attention.key", "attention.attention.value"),
                   ("attention.q_proj", "attention.k_proj", "attention.v_proj")]
    proj_names = ["attention.output.dense", "attention.o_proj"]
    fixed = {"cls_token": "embeddings.cls_token", "pos_embed": "embeddings.position_embeddings",
             "mask_token": "embeddings.mask_token", "register_tokens": "embeddings.register_tokens",
             "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
             "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
             "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias"}
    for key, value in state.items():
        if key in fixed:
            name = fixed[key]
            out[name] = value.reshape(1, -1) if key == "mask_token" else value
            continue
        m = re.match(r"blocks\.(\d+)\.(.+)", key)
        if not m:
            continue
        i, rest = m.group(1), m.group(2)
        prefix = f"encoder.layer.{i}."
        if rest.startswith("attn.qkv."):
            kind = rest.split(".")[-1]
            names = next((n for n in fused_names if f"{prefix}{n[0]}.{kind}" in target_keys), fused_names[-1])
            for part, name in zip(value.chunk(3, dim=0), names):
                out[f"{prefix}{name}.{kind}"] = part
        elif rest.startswith("attn.proj."):
            kind = rest.split(".")[-1]
            name = next((n for n in proj_names if f"{prefix}{n}.{kind}" in target_keys), proj_names[-1])
            out[f"{prefix}{name}.{kind}"] = value
        elif rest.startswith("ls1.gamma"):
            out[f"{prefix}layer_scale1.lambda1"] = value
        elif rest.startswith("ls2.gamma"):
            out[f"{prefix}layer_scale2.lambda1"] = value
        else:  # norm1, norm2, mlp.fc1, mlp.fc2 share their names
            out[prefix + rest] = value
    return out


def load_dinov2(path: str | Path):
    """A ``transformers.Dinov2Model`` with the weights at ``path`` (folder or official state dict). The official
    layout does not store the head count: heads are 64 wide, as in every published DINOv2 (ViT-S/B/L/g: 6, 12,
    16, 24 heads)."""
    Dinov2Config, Dinov2Model = _transformers()
    path = Path(path)
    if not path.exists():
        raise InputError(f"DINOv2 weights not found at {path} (the default image encoder 'conv' needs none)")
    if path.is_dir():
        return Dinov2Model.from_pretrained(str(path), local_files_only=True)
    state = _read_state(path)
    try:
        hidden = state["cls_token"].shape[-1]
        layers = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
        patch = state["patch_embed.proj.weight"].shape[-1]
        grid = int(round(math.sqrt(state["pos_embed"].shape[1] - 1)))
        mlp_ratio = state["blocks.0.mlp.fc1.weight"].shape[0] // hidden
        registers = state["register_tokens"].shape[1] if "register_tokens" in state else 0
    except (KeyError, ValueError, IndexError) as exc:
        raise InputError(f"{path} is not a DINOv2 state dict in the official layout ({exc})") from None
    config = Dinov2Config(hidden_size=hidden, num_hidden_layers=layers, num_attention_heads=max(1, hidden // 64),
                          patch_size=patch, image_size=grid * patch, mlp_ratio=mlp_ratio)
    if registers:
        if not hasattr(config, "num_register_tokens"):
            raise InputError("this transformers version has no DINOv2 register tokens")
        from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

        config = Dinov2WithRegistersConfig(**config.to_dict(), num_register_tokens=registers)
        model = Dinov2WithRegistersModel(config)
    else:
        model = Dinov2Model(config)
    mapped = official_to_transformers(state, set(model.state_dict()))
    missing, unexpected = model.load_state_dict(mapped, strict=False)
    if missing or unexpected:
        raise InputError(f"{path}: DINOv2 weights do not fit (missing {missing[:3]}, unexpected {unexpected[:3]})")
    return model


class Dinov2Encoder(nn.Module):
    """Frozen DINOv2 patch tokens projected to the network width. [B, 3, H, W] in [0, 1] ->
    (tokens [B, P, d], feature map [B, d, h, w])."""

    def __init__(self, config, backbone=None):
        super().__init__()
        self.backbone = backbone if backbone is not None else load_dinov2(config.dinov2_path)
        for p in self.backbone.parameters():
            p.requires_grad_(False)
        self.backbone.eval()
        self.patch = self.backbone.config.patch_size
        self.registers = getattr(self.backbone.config, "num_register_tokens", 0) or 0
        self.proj = nn.Linear(self.backbone.config.hidden_size, config.width)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN)[None, :, None, None], persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD)[None, :, None, None], persistent=False)

    def train(self, mode: bool = True):
        super().train(mode)
        self.backbone.eval()  # frozen: no dropout, whatever the network's mode
        return self

    def forward(self, images: torch.Tensor):
        h, w = images.shape[-2:]
        gh, gw = max(1, h // self.patch), max(1, w // self.patch)
        x = F.interpolate(images, size=(gh * self.patch, gw * self.patch), mode="bilinear", align_corners=False)
        with torch.no_grad():
            hidden = self.backbone(pixel_values=(x - self.mean) / self.std).last_hidden_state
        tokens = self.proj(hidden[:, 1 + self.registers:])
        fmap = tokens.transpose(1, 2).reshape(images.shape[0], -1, gh, gw)
        return tokens, fmap
