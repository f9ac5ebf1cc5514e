"""The DINOv2 image encoder path, on a tiny randomly initialised configuration (no weights download)."""

from __future__ import annotations

import re
from dataclasses import replace

import pytest
import torch

transformers = pytest.importorskip("transformers")

from feedforward.checkpoint import load_model, save_model  # noqa: E402
from feedforward.dinov2 import Dinov2Encoder, load_dinov2  # noqa: E402
from feedforward.model import MotionNetwork, NetworkConfig  # noqa: E402
from render.errors import InputError  # noqa: E402


def tiny_dinov2():
    # 64-wide heads, as in every published DINOv2 (the official layout does not store the head count), and
    # weights large enough that attention is far from uniform, so a wrong head count changes the output
    config = transformers.Dinov2Config(hidden_size=128, num_hidden_layers=2, num_attention_heads=2, patch_size=14,
                                       image_size=56, mlp_ratio=2)
    torch.manual_seed(0)
    model = transformers.Dinov2Model(config).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.3)
    return model


def to_official(model) -> dict:
    """The inverse key mapping, written independently: transformers names -> facebookresearch names."""
    out = {}
    sd = model.state_dict()
    for key, value in sd.items():
        if key == "embeddings.cls_token":
            out["cls_token"] = value
        elif key == "embeddings.position_embeddings":
            out["pos_embed"] = value
        elif key == "embeddings.mask_token":
            out["mask_token"] = value.reshape(1, -1)
        elif key.startswith("embeddings.patch_embeddings.projection."):
            out["patch_embed.proj." + key.split(".")[-1]] = value
        elif key.startswith("layernorm."):
            out["norm." + key.split(".")[-1]] = value
    layers = {int(re.match(r"encoder\.layer\.(\d+)\.", k).group(1)) for k in sd if k.startswith("encoder.layer.")}
    for i in layers:
        p = f"encoder.layer.{i}."
        q = next(n for n in ("attention.attention.query", "attention.q_proj") if f"{p}{n}.weight" in sd)
        k = q.replace("query", "key").replace("q_proj", "k_proj")
        v = q.replace("query", "value").replace("q_proj", "v_proj")
        o = next(n for n in ("attention.output.dense", "attention.o_proj") if f"{p}{n}.weight" in sd)
        for kind in ("weight", "bias"):
            out[f"blocks.{i}.attn.qkv.{kind}"] = torch.cat([sd[f"{p}{n}.{kind}"] for n in (q, k, v)])
            out[f"blocks.{i}.attn.proj.{kind}"] = sd[f"{p}{o}.{kind}"]
            for name in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                out[f"blocks.{i}.{name}.{kind}"] = sd[f"{p}{name}.{kind}"]
        out[f"blocks.{i}.ls1.gamma"] = sd[f"{p}layer_scale1.lambda1"]
        out[f"blocks.{i}.ls2.gamma"] = sd[f"{p}layer_scale2.lambda1"]
    return out


def test_both_weight_formats_load_to_the_same_network(tmp_path):
    reference = tiny_dinov2()
    reference.save_pretrained(tmp_path / "hf")
    torch.save(to_official(reference), tmp_path / "official.pth")
    x = torch.rand(2, 3, 56, 56)
    expected = reference(pixel_values=x).last_hidden_state
    for path in (tmp_path / "hf", tmp_path / "official.pth"):
        loaded = load_dinov2(path).eval()
        assert loaded.config.num_attention_heads == 2
        torch.testing.assert_close(loaded(pixel_values=x).last_hidden_state, expected, atol=1e-4, rtol=1e-4)
    # the check has power: the same weights split into other heads give another output
    other = transformers.Dinov2Model(transformers.Dinov2Config(**(reference.config.to_dict() | {"num_attention_heads": 4})))
    other.load_state_dict(reference.state_dict())
    assert (other.eval()(pixel_values=x).last_hidden_state - expected).abs().max() > 1e-2


def test_network_with_a_frozen_dinov2_encoder(tmp_path):
    tiny_dinov2().save_pretrained(tmp_path / "hf")
    config = NetworkConfig(width=32, heads=2, shape_tokens=8, shape_layers=1, blocks=2, points=32, fourier_freqs=4,
                           image_size=56, image_encoder="dinov2", dinov2_path=str(tmp_path / "hf"))
    model = MotionNetwork(config)
    assert isinstance(model.image_encoder, Dinov2Encoder)
    assert not any(p.requires_grad for p in model.image_encoder.backbone.parameters())
    video = torch.rand(1, 3, 3, 56, 56)
    pts = torch.rand(1, 32, 3) - 0.5
    out = model(video, pts, pts, pts, pts[:, :10], pts[:, :10], pts[:, :10], torch.zeros(1, 10, 2))
    assert out.shape == (1, 3, 10, 3)
    out.sum().backward()
    assert model.image_encoder.proj.weight.grad is not None
    save_model(tmp_path / "m.safetensors", model)
    back, _ = load_model(tmp_path / "m.safetensors")  # the backbone comes from dinov2_path again
    torch.testing.assert_close(back.image_encoder.proj.weight, model.image_encoder.proj.weight)


def test_missing_weights_are_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="DINOv2 weights not found"):
        load_dinov2(tmp_path / "none")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(Exception):
        load_dinov2(tmp_path / "junk.pth")
    replace(NetworkConfig(), image_encoder="dinov2")  # constructing the config needs no weights
