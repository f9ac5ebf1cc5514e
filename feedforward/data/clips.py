"""Rendered clips, training samples and the loaders that feed training.

A clip is a procedural asset rendered from the input (front) view and the three other orthogonal views,
on black, with masks. Training samples follow Motion 3-to-4: surface points at fixed barycentric
coordinates per face, tracked across all frames, with normals and colours, in windows of 12 frames with
a random start and a temporal stride of 1, 2 or 4.

Clips are cached on disk as plain ``.npy`` files (memory-mapped on read: a window touches only its own
frames), so training never holds the data set in memory; :class:`StreamingClips` generates clips on the
fly instead when no cache is wanted.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch

from render.camera import default_camera, orthogonal_views
from render.errors import InputError
from render.io.atomic import atomic_dir
from render.io.mesh import vertex_normals

from ..surface import interpolate, sample_surface

from .procedural import (CREATURE_FAMILIES, CREATURE_MOTIONS, HELD_OUT_MOTIONS, HELD_OUT_SHAPES,
                         ORGANIC_FAMILIES, ORGANIC_MOTIONS, STICKING_FAMILIES, TEXTURES, AssetConfig,
                         ProceduralAsset, generate)


@dataclass(frozen=True)
class ClipConfig:
    size: int = 256
    """Rendered width and height in pixels."""
    views: int = 4
    """1: the input view only; 4: input plus the three other orthogonal views."""
    spp: int = 4
    """Samples per pixel."""
    normals: bool = False
    """Also render the input view's surface normals per pixel (for shading augmentation: :func:`shade_frames`)."""


@dataclass
class Clip:
    """Shape: frames [T, C, H, W, 3] uint8, masks [T, C, H, W] uint8 (0..255), view 0 = input view;
    normals [T, H, W, 3] uint8 or None: the input view's world-space normals n as 255 (n + 1) / 2 times the
    coverage (decoded by :func:`shade_frames`)."""

    asset: ProceduralAsset
    frames: np.ndarray
    masks: np.ndarray
    normals: np.ndarray | None = None


def render_clip(asset: ProceduralAsset, config: ClipConfig = ClipConfig()) -> Clip:
    """Render every frame of ``asset`` from the camera family of DESIGN.md (forward-only fast path)."""
    from render.renderer import RenderConfig, Renderer

    seq = asset.sequence
    cameras = orthogonal_views(default_camera(config.size, config.size))[: config.views]
    renderer = Renderer(seq.faces, seq.colors, RenderConfig(spp=config.spp, seed=asset.config.seed))
    frames = np.empty((seq.num_frames, len(cameras), config.size, config.size, 3), np.uint8)
    masks = np.empty((seq.num_frames, len(cameras), config.size, config.size), np.uint8)
    normals = np.empty((seq.num_frames, config.size, config.size, 3), np.uint8) if config.normals else None
    for t in range(seq.num_frames):
        seed = renderer.next_seed()  # the seed render_numpy would draw itself: the frames do not change
        rgb, alpha = renderer.render_numpy(seq.vertices[t], cameras, seed=seed)
        frames[t] = (np.clip(rgb[0], 0, 1) * 255 + 0.5).astype(np.uint8)
        masks[t] = (np.clip(alpha[0], 0, 1) * 255 + 0.5).astype(np.uint8)
        if normals is not None:  # the input view's sample pattern again: the same coverage as its frame and mask
            encoded = (vertex_normals(seq.vertices[t], seq.faces) + 1.0) / 2.0
            rgb, _ = renderer.render_numpy(seq.vertices[t], cameras[:1], seed=seed, colors=encoded)
            normals[t] = (np.clip(rgb[0, 0], 0, 1) * 255 + 0.5).astype(np.uint8)
    return Clip(asset, frames, masks, normals)


# --- shading augmentation ------------------------------------------------------------------------

def random_shading(rng: np.random.Generator) -> dict:
    """A random light for :func:`shade_frames`: a direction in the half space towards the input camera (at
    least 15 degrees above the image plane, so the front is lit), ambient in [0.15, 0.5], and a colour
    gain per channel in [0.6, 1] scaled so its largest channel is 1 (a tinted light)."""
    while True:
        light = rng.normal(size=3)
        light /= np.linalg.norm(light) + 1e-12
        if light[2] > np.sin(np.radians(15)):  # the input camera looks along -Z from +Z
            break
    gain = rng.uniform(0.6, 1.0, size=3)
    return {"light": light, "ambient": float(rng.uniform(0.15, 0.5)), "gain": gain / gain.max()}


def lambertian(normals: np.ndarray, light: np.ndarray, ambient: float) -> np.ndarray:
    """The Lambertian shading factor ambient + (1 - ambient) max(0, n . l) of unit ``normals`` [..., 3] under a
    light towards ``light`` [3]. Shape: [...]."""
    return ambient + (1.0 - ambient) * np.clip(normals @ light, 0.0, 1.0)


def shade_frames(frames: np.ndarray, normals: np.ndarray, masks: np.ndarray, light: np.ndarray, ambient: float,
                 gain: np.ndarray) -> np.ndarray:
    """Unlit frames drawn with Lambertian shading per pixel: colour times :func:`lambertian` times the channel
    ``gain``, with n the pixel's normal decoded from ``normals`` (:class:`Clip`) by its
    coverage ``masks``. The background stays black (both are premultiplied by the coverage).

    Shape: frames [..., H, W, 3] uint8, normals [..., H, W, 3] uint8, masks [..., H, W] uint8 -> frames uint8."""
    coverage = np.asarray(masks, np.float32)[..., None] / 255.0
    n = np.asarray(normals, np.float32) / 255.0 / np.maximum(coverage, 1e-3) * 2.0 - 1.0
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
    lit = lambertian(n, np.asarray(light, np.float32), ambient)[..., None]
    shaded = np.asarray(frames, np.float32) * lit * np.asarray(gain, np.float32)
    return np.clip(shaded + 0.5, 0, 255).astype(np.uint8)


# --- training samples ----------------------------------------------------------------------------

@dataclass
class TrainingSample:
    """One training window. Shape: video [L, 3, H, W] float in [0, 1] (input view), masks [L, H, W],
    points [L, N, 3] (tracked surface points), normals [N, 3] and colors [N, 3] at the window's first
    frame, frame_ids [L] (indices into the clip)."""

    video: torch.Tensor
    masks: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    colors: torch.Tensor
    frame_ids: torch.Tensor


def window_indices(num_frames: int, length: int, strides: Sequence[int], rng: np.random.Generator) -> np.ndarray:
    """A random window of ``length`` frames with a stride drawn from ``strides`` (longest that fits)."""
    usable = [s for s in strides if (length - 1) * s < num_frames] or [1]
    stride = int(rng.choice(usable))
    span = min((length - 1) * stride + 1, num_frames)
    start = int(rng.integers(0, num_frames - span + 1))
    ids = start + stride * np.arange(length)
    return np.minimum(ids, num_frames - 1)  # clips shorter than a window repeat their last frame


def make_sample(frames: np.ndarray, masks: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                colors: np.ndarray, points: int, length: int, strides: Sequence[int],
                rng: np.random.Generator, normal_maps: np.ndarray | None = None,
                shading: float = 0.0) -> TrainingSample:
    """A training window; with ``shading`` > 0 and the clip's ``normal_maps`` (:class:`Clip` ``normals``), the
    window's input frames are drawn with a :func:`random_shading` light with that probability (drawn after the
    window's frames and points, which are then the same with or without the augmentation)."""
    ids = window_indices(len(vertices), length, strides, rng)
    window = np.asarray(vertices[ids], np.float32)
    face_ids, bary = sample_surface(window[0], faces, points, rng)
    tracked = interpolate(window, faces, face_ids, bary)
    normals = interpolate(vertex_normals(window[0], faces)[None], faces, face_ids, bary)[0]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-8)
    point_colors = interpolate(np.asarray(colors)[None], faces, face_ids, bary)[0]
    window_frames = np.ascontiguousarray(frames[ids, 0])
    if shading > 0:
        if normal_maps is None:
            raise InputError("shading augmentation needs clips rendered with normals (ClipConfig(normals=True))")
        if rng.random() < shading:
            window_frames = shade_frames(window_frames, normal_maps[ids], masks[ids, 0], **random_shading(rng))
    video = torch.from_numpy(window_frames).permute(0, 3, 1, 2).float() / 255
    return TrainingSample(video, torch.from_numpy(np.ascontiguousarray(masks[ids, 0])).float() / 255,
                          torch.from_numpy(tracked.astype(np.float32)), torch.from_numpy(normals.astype(np.float32)),
                          torch.from_numpy(point_colors.astype(np.float32)), torch.from_numpy(ids))


# --- the training split --------------------------------------------------------------------------

TRAIN_SHAPES = tuple(f for f in CREATURE_FAMILIES + ORGANIC_FAMILIES if f not in HELD_OUT_SHAPES)
TRAIN_CREATURE_MOTIONS = tuple(m for m in CREATURE_MOTIONS if m not in HELD_OUT_MOTIONS)
TRAIN_ORGANIC_MOTIONS = tuple(m for m in ORGANIC_MOTIONS if m not in HELD_OUT_MOTIONS)
TRAIN_SEED_OFFSET = 1_000_000
"""Training seeds start here; benchmark seeds lie below it, so the two never share an asset."""


def training_config(index: int, frames: tuple[int, int] = (24, 96), offset: int = TRAIN_SEED_OFFSET) -> AssetConfig:
    """The ``index``-th training asset: training shape and motion families only, sticking cases included.
    (Another ``offset`` gives a disjoint in-distribution set, e.g. for validation.)"""
    rng = np.random.default_rng(offset + index)
    family = str(rng.choice(TRAIN_SHAPES + STICKING_FAMILIES, p=None))
    motions = TRAIN_ORGANIC_MOTIONS if family in ORGANIC_FAMILIES else TRAIN_CREATURE_MOTIONS
    return AssetConfig(seed=offset + index, family=family, motion=str(rng.choice(motions)),
                       frames=int(rng.integers(frames[0], frames[1] + 1)), resolution=int(rng.integers(40, 100)),
                       texture=str(rng.choice(TEXTURES)), amplitude=float(rng.uniform(0.6, 1.3)),
                       yaw_deg=float(rng.uniform(0, 360)))


# --- cache and loaders ---------------------------------------------------------------------------

_ARRAYS = ("frames", "masks", "vertices", "faces", "colors", "parts", "stuck")


class ClipCache:
    """Clips on disk under ``root/<asset name>/``, rendered on first request (atomically)."""

    def __init__(self, root: str | Path, clip_config: ClipConfig = ClipConfig()):
        self.root = Path(root)
        self.clip_config = clip_config
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, config: AssetConfig) -> Path:
        """A readable name plus a digest of every field of both configs (resolution, texture, amplitude,
        yaw, spp...), so that a clip made with other settings is never taken for this one."""
        c = self.clip_config
        key = json.dumps({"asset": asdict(config), "clip": asdict(c)}, sort_keys=True)
        digest = hashlib.sha256(key.encode()).hexdigest()[:12]
        return self.root / (f"{config.family}-{config.motion}-{config.seed}-{config.frames}f-{c.size}px-{c.views}v"
                            f"-{digest}" + ("-n" if c.normals else ""))

    def get(self, config: AssetConfig) -> Path:
        path = self.path(config)
        if (path / "meta.json").is_file():
            return path
        clip = render_clip(generate(config), self.clip_config)
        seq = clip.asset.sequence
        arrays = {"frames": clip.frames, "masks": clip.masks, "vertices": seq.vertices, "faces": seq.faces,
                  "colors": seq.colors, "parts": clip.asset.parts, "stuck": clip.asset.stuck}
        if clip.normals is not None:
            arrays["normals"] = clip.normals
        with atomic_dir(path, overwrite=True, own_only=False) as tmp:  # its own cache, marked or older
            for name, value in arrays.items():
                np.save(tmp / f"{name}.npy", value)
            meta = {"asset": asdict(config), "clip": asdict(self.clip_config), "fps": seq.fps,
                    "part_names": clip.asset.part_names}
            (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        return path

    @staticmethod
    def load(path: str | Path) -> dict:
        """Arrays of a cached clip, memory-mapped (nothing is read until indexed)."""
        path = Path(path)
        out = {name: np.load(path / f"{name}.npy", mmap_mode="r") for name in _ARRAYS}
        out["normals"] = np.load(path / "normals.npy", mmap_mode="r") if (path / "normals.npy").is_file() else None
        out["meta"] = json.loads((path / "meta.json").read_text())
        return out


class WindowDataset(torch.utils.data.Dataset):
    """Random training windows from cached clips; item ``i`` of epoch ``e`` is reproducible."""

    def __init__(self, clip_paths: Sequence[str | Path], points: int = 2048, length: int = 12,
                 strides: Sequence[int] = (1, 2, 4), samples_per_clip: int = 1, seed: int = 0, shading: float = 0.0):
        self.clip_paths = [Path(p) for p in clip_paths]
        self.points, self.length, self.strides = points, length, tuple(strides)
        self.samples_per_clip, self.seed, self.epoch = samples_per_clip, seed, 0
        self.shading = shading
        """Probability of a shaded window (:func:`make_sample`; the clips need normals)."""

    def __len__(self) -> int:
        return len(self.clip_paths) * self.samples_per_clip

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __getitem__(self, index: int) -> TrainingSample:
        clip = ClipCache.load(self.clip_paths[index % len(self.clip_paths)])
        rng = np.random.default_rng([self.seed, self.epoch, index])
        return make_sample(clip["frames"], clip["masks"], clip["vertices"], np.asarray(clip["faces"]),
                           clip["colors"], self.points, self.length, self.strides, rng, clip["normals"], self.shading)


class StreamingClips(torch.utils.data.IterableDataset):
    """Endless training windows from freshly generated clips (no disk); workers take disjoint indices."""

    def __init__(self, start: int = 0, points: int = 2048, length: int = 12, strides: Sequence[int] = (1, 2, 4),
                 clip_config: ClipConfig = ClipConfig(views=1), frames: tuple[int, int] = (24, 96),
                 shading: float = 0.0):
        self.start, self.points, self.length, self.strides = start, points, length, tuple(strides)
        self.clip_config, self.frames, self.shading = clip_config, frames, shading
        if shading > 0 and not clip_config.normals:
            self.clip_config = ClipConfig(**{**asdict(clip_config), "normals": True})

    def __iter__(self) -> Iterator[TrainingSample]:
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        index = self.start + worker
        while True:
            config = training_config(index, self.frames)
            clip = render_clip(generate(config), self.clip_config)
            seq = clip.asset.sequence
            rng = np.random.default_rng(config.seed)
            yield make_sample(clip.frames, clip.masks, seq.vertices, seq.faces, seq.colors, self.points,
                              self.length, self.strides, rng, clip.normals, self.shading)
            index += workers


def collate(samples: Sequence[TrainingSample]) -> TrainingSample:
    """Stack samples into a batch (every field gains a leading batch dimension)."""
    fields = TrainingSample.__dataclass_fields__
    return TrainingSample(**{name: torch.stack([getattr(s, name) for s in samples]) for name in fields})
