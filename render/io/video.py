"""Video in (PyAV, image folders) and out (browser-playable H.264 mp4).

Frames stream one at a time (:func:`iter_frames`), so a long video is never held in memory unless the
caller collects it (:func:`read_video`). Each frame comes with a foreground mask: the alpha channel where
the source has one (PNG with alpha, alpha video codecs), otherwise the non-black pixels, since input
videos show the object on black (DESIGN.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..errors import VideoError
from .atomic import atomic_path

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".webm", ".mkv", ".m4v")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
DEFAULT_FOLDER_FPS = 30.0
"""Frame rate assumed for image folders unless the caller gives one."""
BLACK_THRESHOLD = 0.04
"""A pixel whose brightest channel exceeds this is foreground when the source has no alpha."""
MAX_SIDE = 8192
"""Largest accepted frame side (input or requested)."""


@dataclass
class Frame:
    """One decoded frame. Shape: rgb [H, W, 3] float32 in [0, 1] on black; mask [H, W] float32 in [0, 1]."""

    index: int
    time: float
    rgb: np.ndarray
    mask: np.ndarray


@dataclass
class VideoInfo:
    num_frames: int | None
    """Frame count (None when the container does not tell and the video was not decoded)."""
    fps: float
    width: int
    height: int
    has_alpha: bool


@dataclass
class Video:
    """A fully decoded clip. Shape: frames [T, H, W, 3] float32, masks [T, H, W] float32."""

    frames: np.ndarray
    masks: np.ndarray
    fps: float

    @property
    def num_frames(self) -> int:
        return len(self.frames)


def _image_files(folder: Path) -> list[Path]:
    from natsort import natsorted

    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return natsorted(files, key=lambda p: p.name)


def _check_source(path: Path) -> None:
    if not path.exists():
        raise VideoError(f"video not found: {path}")
    if path.is_dir():
        if not _image_files(path):
            raise VideoError(f"image folder {path} holds no frames ({', '.join(IMAGE_SUFFIXES)})")
    elif path.suffix.lower() not in VIDEO_SUFFIXES + IMAGE_SUFFIXES:
        raise VideoError(f"unsupported video format {path.suffix or '(none)'} for {path}; "
                         f"use {', '.join(VIDEO_SUFFIXES)} or a folder of images")


def _av_open(path: Path):
    import av

    try:
        container = av.open(str(path))
    except Exception as exc:  # av raises FFmpeg error subclasses, OSError, ValueError, ...
        raise VideoError(f"cannot read video {path}: {exc}") from None
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path} has no video stream")
    return container


def _alpha_format(stream) -> bool:
    fmt = (stream.codec_context.pix_fmt or "").lower()
    return fmt.startswith(("yuva", "rgba", "bgra", "argb", "abgr", "gbrap", "ya", "pal8"))


def probe_video(path: str | Path, fps: float | None = None) -> VideoInfo:
    """Frame count, rate and size without decoding the whole video."""
    path = Path(path)
    _check_source(path)
    if path.is_dir() or path.suffix.lower() in IMAGE_SUFFIXES:
        files = _image_files(path) if path.is_dir() else [path]
        rgb, mask, alpha = _load_image(files[0])
        return VideoInfo(len(files), float(fps or DEFAULT_FOLDER_FPS), rgb.shape[1], rgb.shape[0], alpha)
    container = _av_open(path)
    try:
        stream = container.streams.video[0]
        rate = float(stream.average_rate or stream.guessed_rate or 0) or DEFAULT_FOLDER_FPS
        count = stream.frames or None
        return VideoInfo(count, rate, stream.codec_context.width, stream.codec_context.height, _alpha_format(stream))
    finally:
        container.close()


def _load_image(file: Path) -> tuple[np.ndarray, np.ndarray | None, bool]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(file) as im:
            im.load()
            has_alpha = im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
            arr = np.asarray(im.convert("RGBA" if has_alpha else "RGB"), np.float32) / 255.0
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise VideoError(f"cannot read image {file}: {exc}") from None
    if has_alpha:
        return arr[..., :3], arr[..., 3], True
    return arr, None, False


def _raw_frames(path: Path, folder_fps: float) -> Iterator[tuple[float, np.ndarray, np.ndarray | None]]:
    """(time, rgb, alpha or None) for every source frame."""
    if path.is_dir() or path.suffix.lower() in IMAGE_SUFFIXES:
        files = _image_files(path) if path.is_dir() else [path]
        for i, file in enumerate(files):
            rgb, alpha, _ = _load_image(file)
            yield i / folder_fps, rgb, alpha
        return
    container = _av_open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        alpha = _alpha_format(stream)
        rate = float(stream.average_rate or stream.guessed_rate or 0) or DEFAULT_FOLDER_FPS
        try:
            for i, frame in enumerate(container.decode(stream)):
                t = frame.time if frame.time is not None else i / rate
                if alpha:
                    arr = frame.to_ndarray(format="rgba").astype(np.float32) / 255.0
                    yield t, arr[..., :3], arr[..., 3]
                else:
                    yield t, frame.to_ndarray(format="rgb24").astype(np.float32) / 255.0, None
        except VideoError:
            raise
        except Exception as exc:
            raise VideoError(f"cannot decode video {path}: {exc}") from None
    finally:
        container.close()


def fit_to_size(image: np.ndarray, width: int, height: int, resample: str = "lanczos") -> np.ndarray:
    """Resize to fit inside width x height keeping the aspect ratio, centred on black. Shape [H, W(, C)]."""
    from PIL import Image

    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    scale = min(width / w, height / h)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    filt = Image.Resampling.LANCZOS if resample == "lanczos" else Image.Resampling.BILINEAR
    channels = [image] if image.ndim == 2 else [image[..., c] for c in range(image.shape[2])]
    resized = [np.asarray(Image.fromarray(c.astype(np.float32), mode="F").resize((nw, nh), filt)) for c in channels]
    out_small = resized[0] if image.ndim == 2 else np.stack(resized, -1)
    out = np.zeros((height, width) + image.shape[2:], np.float32)
    y0, x0 = (height - nh) // 2, (width - nw) // 2
    out[y0:y0 + nh, x0:x0 + nw] = np.clip(out_small, 0.0, 1.0)
    return out


def iter_frames(path: str | Path, size: tuple[int, int] | None = None, fps: float | None = None,
                folder_fps: float = DEFAULT_FOLDER_FPS, black_threshold: float = BLACK_THRESHOLD,
                max_frames: int | None = None, require_foreground: bool = True) -> Iterator[Frame]:
    """Decode frames one at a time.

    Args:
        path: a video file, a single image, or a folder of images (natural sort order).
        size: (width, height) to resample to (aspect kept, padded with black); None keeps the source size.
        fps: output frame rate; frames are picked by nearest timestamp. None keeps every source frame.
        folder_fps: frame rate of an image folder.
        black_threshold: mask threshold on the brightest channel when the source has no alpha.
        max_frames: stop after this many output frames.
        require_foreground: raise :class:`VideoError` when frame 0's mask is empty.
    """
    path = Path(path)
    _check_source(path)
    if size is not None:
        width, height = size
        if not (1 <= int(width) <= MAX_SIDE and 1 <= int(height) <= MAX_SIDE):
            raise VideoError(f"requested frame size {width}x{height} is outside [1, {MAX_SIDE}]")
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise VideoError(f"requested fps must be positive, got {fps}")
    if not (math.isfinite(folder_fps) and folder_fps > 0):
        raise VideoError(f"folder fps must be positive, got {folder_fps}")

    def make(index, t, rgb, alpha) -> Frame:
        if rgb.shape[0] > MAX_SIDE or rgb.shape[1] > MAX_SIDE:
            raise VideoError(f"{path}: frame size {rgb.shape[1]}x{rgb.shape[0]} exceeds {MAX_SIDE}")
        if alpha is not None:
            mask = alpha
            rgb = rgb * alpha[..., None]  # composite onto black
        else:
            mask = (rgb.max(axis=-1) > black_threshold).astype(np.float32)
        if size is not None:
            rgb = fit_to_size(rgb, int(size[0]), int(size[1]))
            mask = fit_to_size(mask, int(size[0]), int(size[1]), resample="bilinear")
        if index == 0 and require_foreground and mask.max() <= 0.5:
            raise VideoError(f"{path}: frame 0 has an empty foreground mask (expected the object on black "
                             "or an alpha channel)")
        return Frame(index, float(t), np.ascontiguousarray(rgb, np.float32), np.ascontiguousarray(mask, np.float32))

    emitted = 0
    source = _raw_frames(path, folder_fps)
    if fps is None:
        for t, rgb, alpha in source:
            if max_frames is not None and emitted >= max_frames:
                return
            yield make(emitted, t, rgb, alpha)
            emitted += 1
    else:
        previous = None
        start = None
        for t, rgb, alpha in source:
            if start is None:
                start = t
            t = t - start
            # emit every output time that lies before this source frame, from the nearer of the two
            while previous is not None and emitted / fps <= t:
                target = emitted / fps
                pick = previous if abs(previous[0] - target) <= abs(t - target) else (t, rgb, alpha)
                if max_frames is not None and emitted >= max_frames:
                    return
                yield make(emitted, target, pick[1], pick[2])
                emitted += 1
            previous = (t, rgb, alpha)
        if previous is not None:
            last_time = previous[0]
            # frames up to the last source timestamp (at least one)
            while emitted == 0 or emitted / fps <= last_time + 1e-9:
                if max_frames is not None and emitted >= max_frames:
                    return
                yield make(emitted, emitted / fps, previous[1], previous[2])
                emitted += 1
    if emitted == 0:
        raise VideoError(f"{path} contains no frames")


def read_video(path: str | Path, size: tuple[int, int] | None = None, fps: float | None = None,
               max_frames: int = 10_000, **kwargs) -> Video:
    """Decode a whole clip into memory (see :func:`iter_frames` for the arguments)."""
    frames, masks, times = [], [], []
    for frame in iter_frames(path, size=size, fps=fps, max_frames=max_frames + 1, **kwargs):
        if frame.index >= max_frames:
            raise VideoError(f"{path} has more than {max_frames} frames; stream it with iter_frames instead")
        frames.append(frame.rgb)
        masks.append(frame.mask)
        times.append(frame.time)
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise VideoError(f"{path}: frames differ in size ({sorted(shapes)}); pass a size to resample them")
    if fps is None:
        path = Path(path)
        if path.is_dir():
            fps = kwargs.get("folder_fps", DEFAULT_FOLDER_FPS)
        else:
            fps = probe_video(path, kwargs.get("folder_fps")).fps
    return Video(np.stack(frames), np.stack(masks), float(fps))


def _to_uint8(frame: np.ndarray) -> np.ndarray:
    arr = np.asarray(frame)
    if arr.dtype != np.uint8:
        if not np.isfinite(arr).all():
            raise VideoError("cannot encode a frame with NaN or infinite values")
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise VideoError(f"frames must have shape [H, W, 3], got {arr.shape}")
    return np.ascontiguousarray(arr[..., :3])


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float, crf: int = 18,
                overwrite: bool = True) -> int:
    """Encode frames (float in [0, 1] or uint8, [H, W, 3]) as an H.264 yuv420p mp4 that browsers play.

    Odd sizes are padded to even ones; the ``moov`` atom goes first (faststart) so playback can begin
    before the download ends. Written atomically. Returns the number of frames written.
    """
    import av

    if not (math.isfinite(fps) and fps > 0):
        raise VideoError(f"fps must be positive, got {fps}")
    rate = Fraction(fps).limit_denominator(1001)
    count = 0
    with atomic_path(path, overwrite=overwrite) as tmp:
        container = av.open(str(tmp), mode="w", format="mp4", options={"movflags": "+faststart"})
        try:
            stream = None
            for frame in frames:
                arr = _to_uint8(frame)
                if stream is None:
                    h, w = arr.shape[:2]
                    stream = container.add_stream("libx264", rate=rate)
                    stream.width, stream.height = w + w % 2, h + h % 2
                    stream.pix_fmt = "yuv420p"
                    stream.options = {"crf": str(crf), "preset": "medium", "profile": "high"}
                if arr.shape[0] % 2 or arr.shape[1] % 2:
                    arr = np.pad(arr, ((0, arr.shape[0] % 2), (0, arr.shape[1] % 2), (0, 0)))
                if arr.shape[:2] != (stream.height, stream.width):
                    raise VideoError(f"frame {count} has size {arr.shape[1]}x{arr.shape[0]}, "
                                     f"expected {stream.width}x{stream.height}")
                for packet in stream.encode(av.VideoFrame.from_ndarray(arr, format="rgb24")):
                    container.mux(packet)
                count += 1
            if stream is None:
                raise VideoError("no frames to write")
            for packet in stream.encode():
                container.mux(packet)
        finally:
            container.close()
    return count


def label(image: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``image`` ([H, W, 3], float in [0, 1] or uint8) as uint8 with ``text`` in its top-left corner."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(_to_uint8(image))
    ImageDraw.Draw(im).text((6, 4), text, fill=(255, 255, 255))
    return np.asarray(im)
