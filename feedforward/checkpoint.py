"""Checkpoints in safetensors (never pickles): weights, the network config and, for resuming, the optimiser.

``model.safetensors`` holds the weights with the config (and any extra JSON) in its metadata;
``optimizer.safetensors`` holds the optimiser's tensors with its non-tensor state as JSON metadata.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from render.errors import InputError
from render.io.atomic import atomic_path

from .model import MotionNetwork, NetworkConfig


FROZEN_PREFIX = "image_encoder.backbone."


def save_model(path: str | Path, model: MotionNetwork, extra: dict | None = None) -> None:
    # a frozen DINOv2 backbone is the user's own file (config.dinov2_path), not part of the checkpoint
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()
             if not k.startswith(FROZEN_PREFIX)}
    metadata = {"config": json.dumps(model.config.to_dict()), "extra": json.dumps(extra or {})}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata=metadata)


def read_metadata(path: str | Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    return {k: json.loads(v) for k, v in meta.items()}


def checkpoint_files(path: str | Path) -> list[str]:
    """The files a checkpoint's network reads: the checkpoint and, for a frozen DINOv2 image encoder, the
    user's weights that its config names (``dinov2_path``); the checkpoint alone where its metadata cannot
    be read (loading it then says why). For the output checks, which must never replace an input."""
    files = [str(path)]
    try:
        config = read_metadata(path).get("config", {})
    except Exception:
        return files
    dinov2 = config.get("dinov2_path") if isinstance(config, dict) else None
    return files + [dinov2] if isinstance(dinov2, str) and dinov2 else files


def load_model(path: str | Path, device: str = "cpu") -> tuple[MotionNetwork, dict]:
    """The network a checkpoint describes, with its weights, and the checkpoint's extra metadata."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint not found: {path}")
    try:
        meta = read_metadata(path)
        config = NetworkConfig.from_dict(meta["config"])
        model = MotionNetwork(config)
        missing, unexpected = model.load_state_dict(load_file(str(path), device=device), strict=False)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"cannot read checkpoint {path}: {type(exc).__name__}: {exc}") from None
    if unexpected or [k for k in missing if not k.startswith(FROZEN_PREFIX)]:
        raise InputError(f"checkpoint {path} does not match its config (missing {missing[:3]}, unexpected {unexpected[:3]})")
    return model.to(device).eval(), meta.get("extra", {})


def save_optimizer(path: str | Path, optimizer: torch.optim.Optimizer, extra: dict) -> None:
    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for pid, pstate in state["state"].items():
        for name, value in pstate.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{name}"] = value
    metadata = {"param_groups": json.dumps(state["param_groups"]), "scalars": json.dumps(scalars),
                "extra": json.dumps(extra)}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def load_optimizer(path: str | Path, optimizer: torch.optim.Optimizer) -> dict:
    meta = read_metadata(path)
    tensors = load_file(str(path))
    state: dict = {}
    for key, value in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    for key, value in meta["scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    return meta["extra"]
