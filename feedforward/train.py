"""Training of the Motion 3-to-4 network on the project's synthetic clips.

MSE on tracked surface-point positions (fixed barycentric coordinates per face across frames); AdamW
(lr 4e-4, betas 0.9/0.95, weight decay 0.05), cosine schedule with linear warm-up, gradient clipping at
1.0, bf16 autocast where the hardware has it (CUDA with bf16); resumable safetensors checkpoints with
their config. Scale-out: run under ``torchrun`` and it uses DistributedDataParallel (gloo on the CPU,
NCCL on GPUs).

    mesh4d-train --out out/train --steps 3000
    torchrun --nproc_per_node 2 -m feedforward.train --out out/train-ddp --steps 10
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from regularizers.arap import rotation_from_covariance
from render.camera import default_camera
from render.errors import InputError, check_integer_fields
from render.io.atomic import atomic_path, check_creatable

from .checkpoint import load_model, load_optimizer, save_model, save_optimizer
from .data.clips import ClipCache, ClipConfig, TrainingSample, WindowDataset, collate, training_config
from .model import MotionNetwork, NetworkConfig

VALIDATION_SEED_OFFSET = 500_000
"""Validation clips: training families, seeds between the benchmark's (< 500k) and training's (>= 1M)."""


@dataclass
class TrainConfig:
    out: str = "out/train"
    """Folder for checkpoints, the log and the curve."""
    steps: int = 3000
    """Optimiser steps."""
    batch: int = 4
    """Windows per step (per process under DDP)."""
    lr: float = 4e-4
    """Peak learning rate."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas."""
    weight_decay: float = 0.05
    """AdamW weight decay."""
    warmup: int = 100
    """Linear warm-up steps before the cosine decay."""
    clip_grad: float = 1.0
    """Gradient-norm clipping."""
    window: int = 12
    """Frames per training window."""
    strides: tuple[int, ...] = (1, 2, 4)
    """Temporal strides of the windows."""
    tracked_points: int = 512
    """Supervised points per window (decoder queries)."""
    clips: int = 400
    """Training clips (cached on disk, generated on first use)."""
    validation_clips: int = 16
    """Held-out validation clips (training families, separate seeds)."""
    cache: str = "out/cache"
    """Clip cache folder."""
    clip_size: int = 128
    """Rendered size of cached training clips."""
    pose_loss: float = 0.0
    """Weight of an auxiliary loss on the pose head (needs --net-global-motion true): the tracked points moved
    by the predicted rigid motion of each frame, against the same points moved by their best-fit rigid motion
    (Procrustes on the tracked points), so the pose head is taught the frame's rigid motion directly rather
    than only through the per-vertex positions. 0 turns it off."""
    shading: float = 0.0
    """Probability that a training window's input frames are drawn with a random Lambertian light and light
    colour (feedforward.data.clips.shade_frames; the training clips are then cached with their normals, under
    other names). Validation stays unlit, on the plain clips."""
    validate_every: int = 250
    """Steps between validations and checkpoints."""
    seed: int = 0
    """Seed of initialisation and window sampling."""
    workers: int = 1
    """DataLoader worker processes."""
    resume: bool = True
    """Continue from OUT/last.safetensors when present."""
    init: str = ""
    """Start from this checkpoint's weights (fine-tuning: a fresh optimiser and schedule; its network must be
    the one the --net-* options give). Ignored when the run resumes from OUT/last.safetensors."""
    bf16: str = "auto"
    """bf16 autocast: auto (CUDA with bf16 only), on, off."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """The network."""

    def __post_init__(self):
        bounds = {"steps": (1, 10**8), "batch": (1, 4096), "warmup": (0, 10**8), "window": (2, 1024),
                  "tracked_points": (1, 10**6), "clips": (1, 10**6), "validation_clips": (1, 10**5),
                  "clip_size": (16, 1024), "validate_every": (1, 10**8), "seed": (0, 2**31 - 1), "workers": (0, 64)}
        check_integer_fields(self, bounds, lambda name: f"--{name.replace('_', '-')}")
        for name in ("lr", "weight_decay", "clip_grad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0) or (name == "clip_grad" and value == 0):
                raise InputError(f"--{name.replace('_', '-')} must be finite and "
                                 f"{'> 0' if name == 'clip_grad' else '>= 0'}, got {value}")
        if not (math.isfinite(self.pose_loss) and self.pose_loss >= 0):
            raise InputError(f"--pose-loss must be finite and >= 0, got {self.pose_loss}")
        if self.pose_loss > 0 and not self.network.global_motion:
            raise InputError("--pose-loss needs --net-global-motion true (it trains the pose head)")
        if not (math.isfinite(self.shading) and 0 <= self.shading <= 1):
            raise InputError(f"--shading must lie in [0, 1], got {self.shading}")
        if not all(0 <= b < 1 for b in self.betas):
            raise InputError(f"betas must lie in [0, 1), got {self.betas}")
        if not self.strides or any(int(s) < 1 for s in self.strides):
            raise InputError(f"strides must be integers >= 1, got {self.strides}")
        if self.bf16 not in ("auto", "on", "off"):
            raise InputError(f"--bf16 must be auto, on or off, got {self.bf16!r}")


def lr_at(step: int, config: TrainConfig) -> float:
    if step < config.warmup:
        return config.lr * (step + 1) / config.warmup
    progress = (step - config.warmup) / max(1, config.steps - config.warmup)
    return config.lr * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def batch_inputs(batch: TrainingSample, config: NetworkConfig, device) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Network inputs and targets of a batch: shape-encoder points, decoder queries (the tracked points at
    the window's first frame) with their frame-0 projections, and the tracked positions to predict."""
    points = batch.points.to(device)                  # [B, L, N, 3]
    normals, colors = batch.normals.to(device), batch.colors.to(device)
    ref = points[:, 0]
    camera = default_camera(config.image_size, config.image_size)
    uv, _ = camera.project(ref)
    uv = torch.stack([uv[..., 0] / camera.width * 2 - 1, uv[..., 1] / camera.height * 2 - 1], dim=-1)
    n_shape = min(config.points, ref.shape[1])
    inputs = [batch.video.to(device), ref[:, :n_shape], normals[:, :n_shape], colors[:, :n_shape], ref, normals,
              colors, uv]
    return inputs, points


def rec_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Squared L2 distance averaged over frames and points (the paper's Rec MSE)."""
    return ((pred - target) ** 2).sum(-1).mean()


def rigid_targets(points: torch.Tensor) -> torch.Tensor:
    """The window's first-frame points moved by each frame's best-fit rigid motion (orthogonal Procrustes
    about the centroids: R (x - c_0) + c_t). Shape: [B, L, N, 3] -> [B, L, N, 3]; no gradient."""
    with torch.no_grad():
        points = points.float()
        ref = points[:, :1]
        c_ref, c_t = ref.mean(2, keepdim=True), points.mean(2, keepdim=True)
        cov = ((ref - c_ref)[..., :, None] * (points - c_t)[..., None, :]).sum(2)  # [B, L, 3, 3]
        rot = rotation_from_covariance(cov, 1e-12)
        return (ref - c_ref) @ rot.transpose(-1, -2) + c_t


def pose_mse(pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor], ref: torch.Tensor,
             target: torch.Tensor) -> torch.Tensor:
    """Squared distance between the points ``ref`` [B, N, 3] moved by the network's pose (rotations [B, T,
    3, 3], translations [B, T, 3] about centroid [B, 3]) and ``target`` [B, T, N, 3], averaged."""
    rot, trans, centre = pose
    local = ref.to(centre.dtype)[:, None] - centre[:, None, None]
    moved = local @ rot.transpose(-1, -2) + (centre[:, None] + trans)[:, :, None]
    return ((moved - target) ** 2).sum(-1).mean()


def _distributed() -> tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def validate(model: MotionNetwork | None, paths: list[Path], config: TrainConfig, device) -> float:
    """Mean Rec MSE over one fixed window per validation clip; ``model=None`` scores the static baseline
    (every frame is the window's first)."""
    ds = WindowDataset(paths, points=config.tracked_points, length=config.window, strides=config.strides,
                       seed=12345)
    if model is not None:
        model.eval()
    losses = []
    with torch.no_grad():
        for i in range(len(ds)):
            inputs, target = batch_inputs(collate([ds[i]]), config.network, device)
            pred = target[:, :1].expand_as(target) if model is None else model(*inputs)
            losses.append(float(rec_mse(pred, target)))
    if model is not None:
        model.train()
    return float(np.mean(losses))


def plot_curve(log_path: str | Path, png_path: str | Path, static: float | None = None) -> None:
    """The training curve: training loss (raw and a 50-step running mean), validation Rec MSE and the static
    baseline's, on a log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    steps = np.array([r["step"] for r in rows])
    loss = np.array([r["loss"] for r in rows])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, loss, color="0.8", lw=0.5, label="training loss")
    if len(loss) >= 50:
        ax.plot(steps[49:], np.convolve(loss, np.ones(50) / 50, mode="valid"), color="0.4", label="training loss, 50-step mean")
    val = [(r["step"], r["val_rec_mse"]) for r in rows if "val_rec_mse" in r]
    if val:
        ax.plot(*zip(*val), "o-", color="C0", label="validation Rec MSE")
    if static is not None:
        ax.axhline(static, color="C3", ls="--", label="validation, static baseline")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("Rec MSE")
    ax.legend()
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


class _Skip(torch.utils.data.Sampler):
    """``sampler``'s indices from the ``skip``-th on (drawing indices only: no window is loaded)."""

    def __init__(self, sampler, skip: int):
        self.sampler, self.skip = sampler, skip

    def __iter__(self):
        it = iter(self.sampler)
        for _ in range(self.skip):
            next(it)
        return it

    def __len__(self) -> int:
        return len(self.sampler) - self.skip


def _check_same_network(found: NetworkConfig, wanted: NetworkConfig, where, what: str = "") -> None:
    if found != wanted:
        changed = sorted(k for k, v in wanted.to_dict().items() if found.to_dict()[k] != v)
        raise InputError(f"{where} holds {what}another network ({', '.join(changed)} differ); "
                         "give the same --net-* options" + (" or another --out" if what else ""))


def train(config: TrainConfig, log=print) -> Path:
    """Train (or resume) and return the folder with ``last.safetensors`` and ``best.safetensors``."""
    rank, world = _distributed()
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))) if torch.cuda.is_available() else torch.device("cpu")
    torch.manual_seed(config.seed)
    out = Path(config.out)
    check_creatable(out, "--out")  # both before either is created: a bad one leaves no empty folder behind
    check_creatable(config.cache, "--cache")
    resuming = config.resume and (out / "last.safetensors").is_file() and (out / "optimizer.safetensors").is_file()
    start = None
    if config.init and not resuming:  # checked before any clip is rendered
        start, _ = load_model(config.init, device=str(device))
        _check_same_network(start.config, config.network, config.init)
    out.mkdir(parents=True, exist_ok=True)
    cache = ClipCache(config.cache, ClipConfig(size=config.clip_size, views=1, normals=config.shading > 0))
    # every rank renders its share of the cache first, then all of them see every clip
    for i in range(rank, config.clips, world):
        cache.get(training_config(i))
    if world > 1:
        dist.barrier()
    paths = [cache.path(training_config(i)) for i in range(config.clips)]
    val_cache = ClipCache(config.cache, ClipConfig(size=config.clip_size, views=1))  # unlit: no normals needed
    val_paths = [val_cache.get(training_config(i, offset=VALIDATION_SEED_OFFSET))
                 for i in range(config.validation_clips)] if rank == 0 else []

    static = validate(None, val_paths, config, device) if rank == 0 else None
    model = MotionNetwork(config.network).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
    step, best, history = 0, math.inf, []
    if resuming:
        state, _ = load_model(out / "last.safetensors", device=str(device))
        _check_same_network(state.config, config.network, out, "a run of ")
        model.load_state_dict(state.state_dict())
        extra = load_optimizer(out / "optimizer.safetensors", optimizer)
        step, best, history = extra["step"], extra["best"], extra["history"]
        log(f"resumed at step {step}")
    elif start is not None:
        model.load_state_dict(start.state_dict())
        log(f"initialised from {config.init}")
    ddp = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    dataset = WindowDataset(paths, points=config.tracked_points, length=config.window, strides=config.strides,
                            samples_per_clip=10_000, seed=config.seed + 7919 * rank, shading=config.shading)
    # a resumed run skips the windows the steps before it drew, so it sees what an uninterrupted run would
    sampler = _Skip(torch.utils.data.RandomSampler(dataset, replacement=True, num_samples=10**9,
                                                   generator=torch.Generator().manual_seed(config.seed + rank)),
                    step * config.batch)
    loader = iter(torch.utils.data.DataLoader(dataset, batch_size=config.batch, sampler=sampler, collate_fn=collate,
                                              num_workers=config.workers, persistent_workers=config.workers > 0))
    use_bf16 = config.bf16 == "on" or (config.bf16 == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported())
    t0 = time.perf_counter()
    model.train()
    while step < config.steps:
        batch = next(loader)
        inputs, target = batch_inputs(batch, config.network, device)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, config)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
            pred, pose = ddp(*inputs, return_pose=True)
        loss = rec_mse(pred.float(), target)
        extra = {}
        if config.pose_loss > 0:  # "loss" is then the sum; both terms are logged beside it
            extra["rec_mse"] = loss
            extra["pose_loss"] = pose_mse(pose, inputs[4], rigid_targets(target))
            loss = loss + config.pose_loss * extra["pose_loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), config.clip_grad))
        optimizer.step()
        step += 1
        record = {"step": step, "loss": float(loss.detach()), "lr": lr_at(step - 1, config), "grad_norm": grad_norm,
                  "seconds": time.perf_counter() - t0} | {k: float(v.detach()) for k, v in extra.items()}
        if rank == 0 and (step % config.validate_every == 0 or step == config.steps):
            record["val_rec_mse"] = validate(model, val_paths, config, device)
            history.append(record)
            meta = {"step": step, "train": asdict(config) | {"network": config.network.to_dict()},
                    "val_rec_mse": record["val_rec_mse"], "val_static_rec_mse": static}
            save_model(out / "last.safetensors", model, meta)
            if record["val_rec_mse"] < best:
                best = record["val_rec_mse"]
                save_model(out / "best.safetensors", model, meta)
            save_optimizer(out / "optimizer.safetensors", optimizer, {"step": step, "best": best, "history": history})
            log(f"step {step}: loss {record['loss']:.5f}, val Rec MSE {record['val_rec_mse']:.5f} "
                f"(static {static:.5f}), {record['seconds']:.0f} s")
        if rank == 0:
            with open(out / "log.jsonl", "a") as fh:
                fh.write(json.dumps(record) + "\n")
            if "val_rec_mse" in record:
                plot_curve(out / "log.jsonl", out / "curve.png", static)
    if world > 1:
        dist.barrier()
    return out



def _parser(prog: str = "mesh4d-train", description: str | None = None):
    from render.console import OneLineParser, add_dataclass_options as _add_fields

    p = OneLineParser(prog=prog, description=description or "Train the Motion 3-to-4 network on synthetic clips.")
    _add_fields(p, TrainConfig, skip=("network", "strides", "betas"))
    _add_fields(p, NetworkConfig, prefix="net-")
    return p


def config_from_args(argv: list[str], prog: str = "mesh4d-train", description: str | None = None) -> TrainConfig:
    """The training config of command-line options (``prog`` and ``description`` name the command in
    ``--help`` and errors)."""
    args = vars(_parser(prog, description).parse_args(argv))
    network = NetworkConfig(**{k[4:]: v for k, v in args.items() if k.startswith("net_")})
    return TrainConfig(**{k: v for k, v in args.items() if not k.startswith("net_")}, network=network)


def main(argv: list[str]) -> int:
    config = config_from_args(argv)
    out = train(config)
    if dist.is_initialized():
        dist.destroy_process_group()
    print(f"checkpoints in {out}")
    return 0


def entrypoint() -> None:
    from render.console import run_cli

    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entrypoint()
