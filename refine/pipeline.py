"""The end-to-end job behind the ``refine`` command, as a Python API.

    from refine.pipeline import CommandConfig, run
    from refine.optimize import RefineConfig
    report = run(["clip.mp4"], "mesh.glb", CommandConfig(out="out/clip"), RefineConfig(iters=200))

Stages: decode the video(s) -> load and normalise the mesh -> (optional) align the mesh to frame 0 ->
feed-forward prediction (raw) -> refinement through the renderer (refined; skipped with ``iters=0``) ->
exports (npz, morph-target glb, optional OBJ sequence and PC2 cache), compare.mp4, report.json/md. All
outputs are in the input mesh's coordinates and vertex order, and OUT is written atomically.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from render.camera import Camera, default_camera, load_cameras, orthogonal_views
from render.console import make_console, progress
from render.errors import CameraError, InputError, VideoError
from render.io.atomic import atomic_dir, check_output_dir
from render.io.export import save_npz, write_morph_glb
from render.io.mesh import Mesh, MeshSequence, Normalization, load_mesh
from render.io.video import iter_frames, label as _label, write_video
from regularizers.perceptual import parse_perceptual_spec

from .align import Similarity, align_to_frame0, frame0_iou
from .optimize import RefineConfig, Refiner, View, _resize, scaled_camera

DEFAULT_SIZE = 256


@dataclass
class CommandConfig:
    out: str = "out/refine"
    """Output folder (written atomically; an existing one is kept unless --overwrite)."""
    camera: str | None = None
    """Camera JSON in the input mesh's coordinates: one camera, or a list with one video per camera."""
    fps: float = 0.0
    """Resample the video(s) to this frame rate (0: keep every source frame)."""
    max_frames: int = 1000
    """Refuse videos with more frames than this."""
    decode_size: int = DEFAULT_SIZE
    """Frame size (pixels, square) for the default camera; with --camera, the camera's size is used."""
    checkpoint: str | None = None
    """Network checkpoint (.safetensors; default: feedforward/checkpoints/motion_rigid.safetensors)."""
    pose_correction: str = "auto"
    """After the network, correct each frame's rigid motion by matching frame-0 patches of the input video (feedforward/pose.py; docs/network.md, "Pose correction"): auto (on, except with --mode retarget), on, off."""
    pose_depth: bool = False
    """With the pose correction, also move each frame along the line of sight to fit the scale of its matches (off by default: better on the procedural benchmark, worse on the real assets, where the network gets the mesh's size wrong; docs/network.md, "Depth from the scale of the matches")."""
    decode_all: bool = False
    """Decode every vertex with the network (default: a mesh of 2,000 vertices or more has about half of its vertices interpolated from their decoded neighbours, which is as accurate and about twice as fast; docs/network.md, "Decoding half the vertices")."""
    align: str = "auto"
    """Similarity alignment of the mesh to frame 0: auto (when the frame-0 IoU is below --align-iou), on, off."""
    align_iou: float = 0.6
    """Frame-0 silhouette IoU below which --align auto aligns."""
    masks: str = "auto"
    """Foreground masks: video (the alpha channel, else the non-black pixels), estimate (background model + GrabCut, for real footage; crops around the object when no --camera is given), auto (estimate when the frame border is not black)."""
    mesh_generator: str | None = None
    """Without --mesh: an external image-to-3D generator, a command with {image} and {output} or python:module:function (default: silhouette inflation of frame 0)."""
    export_obj: bool = False
    """Also write an OBJ sequence (obj/frame_NNNN.obj)."""
    export_pc2: bool = False
    """Also write PC2 point caches (raw.pc2, refined.pc2) for Blender's Mesh Cache modifier."""
    compare_video: bool = True
    """Write compare.mp4."""
    max_memory_gb: float = 8.0
    """Refuse jobs whose estimated peak memory exceeds this."""
    overwrite: bool = False
    """Replace an existing output folder."""
    quiet: bool = False
    """No progress bars or messages."""

    def __post_init__(self):
        if self.align not in ("auto", "on", "off"):
            raise InputError(f"--align must be auto, on or off, got {self.align!r}")
        if self.pose_correction not in ("auto", "on", "off"):
            raise InputError(f"--pose-correction must be auto, on or off, got {self.pose_correction!r}")
        if not (self.fps == 0 or (math.isfinite(self.fps) and 0 < self.fps <= 240)):
            raise InputError(f"--fps must be 0 or lie in (0, 240], got {self.fps}")
        if not 1 <= self.max_frames <= 100_000:
            raise InputError(f"--max-frames must lie in [1, 100000], got {self.max_frames}")
        if not 16 <= self.decode_size <= 2048:
            raise InputError(f"--decode-size must lie in [16, 2048], got {self.decode_size}")
        if self.masks not in ("auto", "video", "estimate"):
            raise InputError(f"--masks must be auto, video or estimate, got {self.masks!r}")
        if not 0 <= self.align_iou <= 1:
            raise InputError(f"--align-iou must lie in [0, 1], got {self.align_iou}")
        if not (math.isfinite(self.max_memory_gb) and self.max_memory_gb > 0):
            raise InputError(f"--max-memory-gb must be positive, got {self.max_memory_gb}")


def estimate_memory_gb(frames: int, vertices: int, size: int, refine_size: int, iters: int,
                       extra_frames: int = 0, helpers: int = 0) -> float:
    """Peak resident memory of a job, from measured figures: about 0.6 GB of libraries and renderer, the
    network (about 2.8 GB per 256-frame window at the shipped width, measured 3.2 GB at 300 frames),
    per-frame vertex arrays (raw, refined, mesh-coordinate copies, and with refinement the residuals,
    their gradients and Adam's two moments: about 14 copies of [T, V, 3] float32), the decoded frames, and
    about 9 kB per vertex for the graph fit, ARAP and the scene (measured: 3.07 GB peak for 203,522
    vertices and 14 frames, where the terms before it give 1.2 GB), and about 600 bytes per vertex for each
    regularised-only frame per step (measured: +0.40 GB for 16 frames at 40,962 vertices); and with refinement
    about 0.45 GB and 500 bytes per vertex for each of ``helpers`` gradient-replay helper processes
    (:mod:`render.replay`; measured: 0.37 GB at 2,562 vertices, 0.42 GB at 163,842)."""
    window = min(frames, 256)
    per_vertex_frame = 12 * (14 if iters > 0 else 6)
    video = frames * (size * size * 4 + refine_size * refine_size * 16)
    return (0.6e9 + 2.8e9 * window / 256 * min(1.0, vertices / 4096 + 0.1) + frames * vertices * per_vertex_frame
            + video + 9e3 * vertices + (600 * vertices * extra_frames + helpers * (0.45e9 + 500 * vertices)
                                        if iters > 0 else 0)) / 1e9


def _replay_helpers(rcfg: RefineConfig) -> int:
    """The gradient-replay helpers a refinement of ``rcfg`` starts (:mod:`render.replay`): none without image terms
    or on a GPU; at most one fewer than the frames a step renders."""
    from render import replay

    if rcfg.iters == 0 or rcfg.mode != "reconstruct":
        return 0
    return replay.helper_count(rcfg.render_config(), frames=rcfg.frames_per_iter)


FULL_MASK = 0.99
"""A frame-0 mask that covers more of the frame than this is refused: the video has no background to separate
the object from (a review found a grey clip taken whole as the object, the mesh scaled 7.4 times to fill it)."""


def camera_sight(vertices: np.ndarray, camera: Camera) -> tuple[float, int]:
    """How ``camera`` sees the mesh ``vertices`` [V, 3]: the width in pixels of the mesh's bounding sphere at its
    distance, and how many vertices lie in front of it inside its image."""
    import torch

    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    distance = float(np.linalg.norm((lo + hi) / 2 - np.asarray(camera.position)))
    wide = math.inf if distance == 0 else camera.focal_px * float(np.linalg.norm(hi - lo)) / distance
    uv, depth = (x.numpy() for x in camera.project(torch.from_numpy(v)))
    inside = ((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0)
              & (uv[:, 1] < camera.height))
    return wide, int(inside.sum())


def _decode(path: Path, size: tuple[int, int], fps: float, max_frames: int, track,
            allow_empty: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Stream-decode one video into uint8 frames [T, H, W, 3] and masks [T, H, W]."""
    from render.io.video import probe_video

    info = probe_video(path, fps or None)
    total = min(info.num_frames or max_frames, max_frames) if not fps else None
    frames, masks = [], []
    for frame in track(iter_frames(path, size=size, fps=fps or None, max_frames=max_frames + 1,
                                   require_foreground=not allow_empty), total,
                       f"decoding {path.name}"):
        if frame.index >= max_frames:
            raise VideoError(f"{path} has more than --max-frames {max_frames} frames")
        frames.append(_as_uint8(frame.rgb))
        masks.append(_as_uint8(frame.mask))
    return np.stack(frames), np.stack(masks), float(fps or info.fps)


def _as_float(images: np.ndarray) -> np.ndarray:
    return images.astype(np.float32) / 255.0


def _as_uint8(values: np.ndarray) -> np.ndarray:
    """Floats in [0, 1] (clipped) -> rounded uint8, the inverse of :func:`_as_float`."""
    return (np.clip(values, 0, 1) * 255 + 0.5).astype(np.uint8)


def _resized_float(images: np.ndarray, width: int, height: int, chunk: int = 64) -> np.ndarray:
    """uint8 [T, H, W(, 3)] -> float32 in [0, 1] at (width, height), in chunks (long videos)."""
    return np.concatenate([_resize(_as_float(images[i:i + chunk]), width, height) for i in range(0, len(images), chunk)])


def write_pc2(path: Path, vertices: np.ndarray, fps: float) -> None:
    """A PC2 point cache (Blender's Mesh Cache modifier): the 32-byte header ``POINTCACHE2\\0``, version 1,
    point count, start frame, sampling interval, sample count; then float32 xyz per point per sample."""
    t, v, _ = vertices.shape
    header = b"POINTCACHE2\0" + np.array([1, v], "<i4").tobytes() + np.array([0.0, 1.0], "<f4").tobytes() \
        + np.array([t], "<i4").tobytes()
    path.write_bytes(header + np.ascontiguousarray(vertices, "<f4").tobytes())


def read_pc2(path: Path) -> np.ndarray:
    data = Path(path).read_bytes()
    if data[:12] != b"POINTCACHE2\0":
        raise InputError(f"{path} is not a PC2 file")
    v = int(np.frombuffer(data[16:20], "<i4")[0])
    t = int(np.frombuffer(data[28:32], "<i4")[0])
    return np.frombuffer(data[32:], "<f4").reshape(t, v, 3)


def image_metrics(renderer, vertices: np.ndarray, views: list[View], seed: int = 0) -> dict:
    """What a user can judge without ground truth: input-view silhouette IoU and perceptual distance,
    averaged over frames and views (normalised-space vertices [T, V, 3])."""
    from feedforward.metrics import perceptual, silhouette_iou

    ious, percs = [], []
    for view in views:
        for t in range(len(vertices)):
            rgb, alpha = renderer.render_numpy(vertices[t], view.camera, seed=seed + t)
            ious.append(silhouette_iou(alpha[0, 0], view.masks[t]))
            percs.append(perceptual(rgb[0, 0], view.frames[t]))
    return {"input_iou": float(np.mean(ious)), "input_perceptual": float(np.mean(percs))}


def _loss_plot(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    keys = [k for k in history[0] if k != "event"] if history else []
    for key in keys:
        values = np.array([h.get(key, np.nan) for h in history], float)
        ax.plot(values, label=key, lw=2 if key == "total" else 1)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_title("refinement loss terms (unweighted) and weighted total", fontsize=9)
    ax.legend(fontsize=6, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _report_md(report: dict) -> str:
    mesh_name = Path(report["inputs"]["mesh"]).name if report["inputs"]["mesh"] else f"a mesh {report['inputs']['mesh_source']} from frame 0"
    lines = [f"# refine report: {Path(report['inputs']['videos'][0]).name} + {mesh_name}", "",
             f"{report['frames']} frames, {report['vertices']:,} vertices, {report['fps']:g} fps; "
             f"{report['refine']['iters']} refinement iterations ({report['refinement'].get('stopped', 'skipped')}).", ""]
    if report.get("points", report["vertices"]) < report["vertices"]:
        lines += [f"The mesh file splits its vertices at seams: {report['vertices']:,} vertices on {report['points']:,} "
                  "points, refined as one surface; the vertices of a point move together.", ""]
    lines += ["| output | input-view silhouette IoU (higher is better) | input-view perceptual distance (lower is better) |",
              "|---|---|---|"]
    for name, m in report["metrics"].items():
        lines.append(f"| {name} | {m['input_iou']:.4f} | {m['input_perceptual']:.4f} |")
    lines += ["", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k.removesuffix('_s')} | {v:.1f} |" for k, v in report["timings"].items()]
    if report.get("alignment", {}).get("applied"):
        a = report["alignment"]
        lines += ["", f"The mesh was aligned to frame 0 (IoU {a['iou_before']:.3f} -> {a['iou_after']:.3f})."]
    begin = report["refinement"].get("start") or {}
    if "static_iou" in begin:
        lines += ["", f"Start: the {begin['start']} frames (input-view IoU of the network's frames "
                  f"{begin['raw_iou']:.3f}, of the reference mesh left static {begin['static_iou']:.3f}; --start)."]
    if "depth" in begin:
        d = begin["depth"]
        lines += ["", f"Start's depth: {d['frames_moved']} of {d['frames']} frames moved along the line of sight, where "
                  f"the silhouette and the matches agree (mean shift {d['mean_abs']:.4f} in the normalised space, "
                  f"{d['seconds']:.1f} s; --start-depth)."]
    if "swing" in begin:
        d = begin["swing"]
        lines += ["", f"Start's parts: {d['swings']} swings of {d['parts']} parts kept in {d['frames_moved']} of "
                  f"{d['frames']} frames, where the input views fit better ({d['seconds']:.1f} s; --start-swing)."]
    stages = report["refinement"].get("stages") or []
    if len(stages) > 1:
        first, second = stages[0], stages[1]
        lines += ["", f"Escalation: the input-view IoU after refinement was {first['input_iou']:.3f}, below "
                  f"--escalate-iou; a wider run with keyframes every {second['keyframe_every']} frames and "
                  f"learning rates x{second['lr_scale']:g}, depth-term weight {second.get('w_depth', 0):g} "
                  f"(first run {first.get('w_depth', 0):g}), was tried {len(stages) - 1} time(s) "
                  "(--escalate-attempts, each with its own seed):"]
        for k, stage in enumerate(stages[1:], 1):
            lines.append(f"- attempt {k}"
                         + (f" (seed {stage['seed']})" if "seed" in stage else "") + ": "
                         + (f"stopped after {stage['trial']['steps']} steps (--escalate-trial) at "
                            f"{stage['input_iou']:.3f}, more than --escalate-trial-slack below the first run."
                            if stage.get("stopped_at_trial") else
                            f"reached {stage['input_iou']:.3f}, "
                            + ("kept." if stage["kept"] else "not enough of a gain.")))
        if first["kept"]:
            lines += ["", "The first run was kept."]
    elif stages:
        lines += ["", f"No escalation: the input-view IoU after refinement was {stages[0]['input_iou']:.3f}."]
    if report["refinement"].get("history_len"):
        lines += ["", "![loss curve](loss.png)"]
    lines += ["", "These metrics compare renders with the input video only; they say nothing about the views the "
              "video never showed (see compare.mp4)."]
    return "\n".join(lines) + "\n"


@dataclass
class Inputs:
    mesh: Mesh
    views: list[tuple[Camera | None, np.ndarray, np.ndarray]] = field(default_factory=list)
    """(camera in mesh coordinates or None for the default, uint8 frames, uint8 masks) per video."""
    fps: float = 30.0
    mesh_source: str = "file"
    masks: list[dict] = field(default_factory=list)
    """Per video: how its masks were made (and the crop, warnings)."""


def _black_background(frames: np.ndarray, threshold: int = 10) -> bool:
    """Whether the frames' borders are (mostly) black, as the product expects of rendered or matted input."""
    ring = np.concatenate([frames[:, :2].reshape(-1, 3), frames[:, -2:].reshape(-1, 3),
                           frames[:, :, :2].reshape(-1, 3), frames[:, :, -2:].reshape(-1, 3)])
    return float((ring.max(axis=1) > threshold).mean()) < 0.2


def _prepare_masks(frames: np.ndarray, masks: np.ndarray, mode: str, crop_size: int | None, console):
    """Estimated masks (background model + GrabCut) and, without a camera, the crop the network expects."""
    from .masks import crop_to_object, estimate_masks

    if mode == "video" or (mode == "auto" and _black_background(frames)):
        return frames, masks, {"source": "video"}
    result = estimate_masks(frames)
    for warning in result.warnings[:3]:
        console.print(f"warning: {warning}")
    if len(result.warnings) > 3:
        console.print(f"warning: {len(result.warnings) - 3} more frames have suspicious masks")
    rgb = _as_float(frames) * result.masks[..., None]
    info = {"source": "estimated", "warnings": result.warnings, "background_model": sorted(set(result.model))}
    m = result.masks
    if crop_size is not None:
        rgb, m, crop = crop_to_object(rgb, m, crop_size)
        info["crop"] = crop.to_dict()
    return _as_uint8(rgb), _as_uint8(m), info


def load_inputs(videos: list[str], mesh_path: str | None, config: CommandConfig, track, console=None) -> Inputs:
    console = console or make_console(True)
    if not videos:
        raise InputError("give at least one video")
    if config.camera:
        cameras = load_cameras(config.camera)
        if len(cameras) != len(videos):
            raise CameraError(f"{config.camera} has {len(cameras)} camera(s) for {len(videos)} video(s); "
                              "give one camera per video")
    else:
        if len(videos) > 1:
            raise CameraError("several videos need --camera with one camera per video")
        cameras = [None]
    mesh = load_mesh(mesh_path) if mesh_path else None
    views, fps, mask_info = [], None, []
    for path, camera in zip(videos, cameras):
        path = Path(path)
        size = (camera.width, camera.height) if camera else (config.decode_size, config.decode_size)
        frames, masks, rate = _decode(path, size, config.fps, config.max_frames, track, config.masks != "video")
        frames, masks, info = _prepare_masks(frames, masks, config.masks, None if camera else config.decode_size, console)
        if not masks[0].any():
            raise VideoError(f"{path}: frame 0 has an empty foreground mask")
        covered = float(np.mean(masks[0] > 127))  # (masks are uint8 here)
        if covered > FULL_MASK:  # no background to tell the object from: every pixel would count as the object
            raise VideoError(f"{path}: frame 0's foreground mask covers {100 * covered:.1f}% of the frame (no black "
                             f"background, or an alpha channel that is opaque everywhere); use --masks estimate")
        if views and len(frames) != len(views[0][1]):
            raise VideoError(f"{path} has {len(frames)} frames, {videos[0]} has {len(views[0][1])}; "
                             "multi-view videos must be synchronised")
        fps = fps or rate
        views.append((camera, frames, masks))
        mask_info.append(info)
    source = "file"
    if mesh is None:
        camera0, frames0, masks0 = views[0]
        cam = camera0 or default_camera(frames0.shape[2], frames0.shape[1])
        rgb0, mask0 = _as_float(frames0[0]), _as_float(masks0[0])
        if config.mesh_generator:
            from .inflate import generate_mesh

            mesh, source = generate_mesh(config.mesh_generator, rgb0, mask0), "generator"
        else:
            from .inflate import inflate_silhouette

            mesh, source = inflate_silhouette(mask0, rgb0, cam), "inflated"
            if camera0 is None:
                # the inflated mesh lives in the default camera's space: hand that camera on with it
                views[0] = (cam, frames0, masks0)
    return Inputs(mesh, views, fps, source, mask_info)


def run(videos: list[str], mesh_path: str | None, config: CommandConfig | None = None, refine_config: RefineConfig | None = None,
        console=None) -> dict:
    """Run the whole job and write ``config.out``. Returns the report (also written as report.json)."""
    import torch

    torch.set_flush_denormal(True)  # see render.console.run_cli: denormals slow the image losses ~10x
    config = config or CommandConfig()
    rcfg = refine_config or RefineConfig()
    if config.pose_correction == "on" and rcfg.mode == "retarget":
        raise InputError("--pose-correction matches the mesh's own points in the video; with --mode retarget the "
                         "mesh is another object")
    correct = config.pose_correction == "on" or (config.pose_correction == "auto" and rcfg.mode != "retarget")
    if config.pose_depth and not correct:
        raise InputError("--pose-depth is part of the pose correction, which is off here (--pose-correction off, or "
                         "auto with --mode retarget)")
    console = console or make_console(config.quiet)
    out = Path(config.out)
    from feedforward.checkpoint import checkpoint_files
    from feedforward.predict import SHIPPED_CHECKPOINT

    _, perceptual_paths = parse_perceptual_spec(str(rcfg.perceptual))
    networks = [config.checkpoint or SHIPPED_CHECKPOINT, *perceptual_paths]  # lpips weights: their path alone
    inputs_used = [*videos, mesh_path, config.camera, *(f for path in networks if path for f in checkpoint_files(path))]
    check_output_dir(out, config.overwrite, inputs_used)  # before any work: refused early, inputs never replaced
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[f"{name}_s"] = now - clock
        clock = now

    with progress(console, config.quiet) as track:
        inputs = load_inputs(videos, mesh_path, config, track, console)
        mesh = inputs.mesh
        num_frames, num_vertices = len(inputs.views[0][1]), mesh.num_vertices
        side = max(inputs.views[0][1].shape[1:3])
        extra_frames = rcfg.extra_frames(num_frames)
        need = estimate_memory_gb(num_frames, num_vertices, side, rcfg.size, rcfg.iters, extra_frames,
                                  _replay_helpers(rcfg))
        if need > config.max_memory_gb:
            raise InputError(f"this job needs about {need:.1f} GB ({num_frames} frames x {num_vertices:,} vertices), "
                             f"more than --max-memory-gb {config.max_memory_gb:g}; use fewer frames (--fps, a "
                             "shorter clip) or a decimated mesh")
        lap("decode")

        for i, (camera, _, _) in enumerate(inputs.views):  # the cameras of --camera, at the refinement's size
            wide = camera_sight(mesh.vertices, scaled_camera(camera, rcfg.size))[0] if camera else math.inf
            if not wide >= 1:  # a camera too far to see the mesh: nothing to fit, or to align
                raise CameraError(f"camera {i} is so far from the mesh that it would be under a pixel wide in its "
                                  f"image; check --camera (its position is in the mesh's coordinates)")
        norm = Normalization.fit(mesh.vertices)
        rest = norm.apply(mesh.vertices).astype(np.float32)
        views: list[View] = []
        for camera, frames, masks in inputs.views:
            cam = (camera.transformed(norm.scale, -np.asarray(norm.center) * norm.scale) if camera
                   else default_camera(frames.shape[2], frames.shape[1]))
            cam = scaled_camera(cam, rcfg.size)
            w, h = cam.width, cam.height
            views.append(View(cam, _resized_float(frames, w, h), _resized_float(masks, w, h)))
        refiner = Refiner(rest, mesh.faces, mesh.colors, rcfg)
        renderer = refiner.renderer

        # optional first step: similarity alignment of the mesh to frame 0
        alignment = {"mode": config.align, "applied": False}
        similarity = Similarity()
        if config.align != "off":
            before = frame0_iou(renderer, rest, views[0].camera, views[0].masks[0])
            alignment["iou_before"] = before
            if config.align == "on" or before < config.align_iou:
                sim, after = align_to_frame0(renderer, rest, views[0].camera, views[0].masks[0], seed=rcfg.seed)
                alignment.update(iou_after=after, transform=sim.to_dict())
                if after > before:
                    similarity, alignment["applied"] = sim, True
                    if after < config.align_iou:
                        console.print(f"warning: frame 0 matches the mesh poorly even after alignment "
                                      f"(silhouette IoU {after:.2f}); check the mesh, the camera and the masks")
            lap("align")
        aligned = similarity.apply(rest)
        for i, view in enumerate(views):
            if not camera_sight(aligned, view.camera)[1]:
                hint = "" if i or config.align == "on" else " or --align on"
                raise CameraError(f"camera {i} sees none of the mesh (no vertex lies in front of it inside its "
                                  f"image); check --camera{hint}")

        # feed-forward prediction (the input view: the first video)
        from feedforward.predict import DEFAULT_INTERPOLATE, DEFAULT_POSE_CORRECTION, MotionPredictor

        settings = replace(DEFAULT_POSE_CORRECTION, depth=config.pose_depth)
        predictor = MotionPredictor.from_checkpoint(config.checkpoint or SHIPPED_CHECKPOINT,
                                                    pose_correction=settings if correct else None,
                                                    interpolate=None if config.decode_all else DEFAULT_INTERPOLATE)
        predictor.seed = rcfg.seed
        image = predictor.model.config.image_size
        _, frames0, _ = inputs.views[0]
        net_cam = views[0].camera.resized(image, image)
        net_frames = _resized_float(frames0, image, image)
        raw = predictor.predict_normalized(net_frames, aligned, mesh.faces, mesh.colors, net_cam, track=track,
                                           pose_frames=views[0].frames, pose_camera=views[0].camera,
                                           pose_masks=views[0].masks)
        lap("predict")

        # refinement
        refinement: dict = {"stopped": "skipped (--iters 0)"}
        refined = None
        if rcfg.iters > 0:
            bars: dict = {}

            def step(it: int, record: dict) -> None:
                stage = record.get("stage", 0)  # 1, 2, ...: the escalation's attempts (RefineConfig.escalate_iou)
                if stage not in bars:
                    label = ("refining" if stage == 0 else "refining again, more reach"
                             + (f" (attempt {stage})" if stage > 1 else ""))
                    bars[stage] = iter(track(range(rcfg.iters), rcfg.iters, label))
                next(bars[stage], None)

            result = refiner.refine(raw, views, callback=step)
            for steps in bars.values():  # finish the bars when refinement stopped early
                for _ in steps:
                    pass
            refined = result.vertices
            refinement = {"stopped": result.stopped, "best_iter": result.best_iter, "restores": result.restores,
                          "seconds": result.seconds, "history_len": len(result.history), "stages": result.stages,
                          "start": result.start,
                          "history": result.history}
        lap("refine")

        metrics = {"raw": image_metrics(renderer, raw, views, rcfg.seed)}
        if refined is not None:
            metrics["refined"] = image_metrics(renderer, refined, views, rcfg.seed)
        lap("metrics")

        def to_mesh(vertices: np.ndarray) -> np.ndarray:
            v = norm.invert(similarity.invert(vertices)).astype(np.float32)
            v[0] = mesh.vertices  # frame 0 is the reference mesh (the output contract)
            return v

        sequences = {"raw": MeshSequence(to_mesh(raw), mesh.faces, inputs.fps, mesh.colors, name="raw")}
        if refined is not None:
            sequences["refined"] = MeshSequence(to_mesh(refined), mesh.faces, inputs.fps, mesh.colors, name="refined")

        report = {
            "inputs": {"videos": [str(v) for v in videos], "mesh": str(mesh_path) if mesh_path else None,
                       "camera": config.camera, "mesh_source": inputs.mesh_source, "masks": inputs.masks},
            "command": asdict(config), "refine": {**asdict(rcfg), "regularized_frames_used": extra_frames},
            "frames": num_frames, "vertices": num_vertices, "faces": int(len(mesh.faces)),
            "points": int(len(refiner.weld.first)), "fps": inputs.fps,
            "normalization": asdict(norm), "alignment": alignment,
            "cameras": [v.camera.to_dict() for v in views], "network_camera": net_cam.to_dict(),
            "checkpoint": str(config.checkpoint or SHIPPED_CHECKPOINT), "pose_correction": predictor.pose_report,
            "decoding": predictor.decode_report,
            "pose_settings": predictor.pose_correction.to_dict() if predictor.pose_correction is not None else None,
            "metrics": metrics,
            "refinement": refinement, "timings": timings, "memory_estimate_gb": need,
            "environment": {"python": platform.python_version(), "variant": renderer.mi.variant(),
                            "cpus": os.cpu_count()},
        }
        with atomic_dir(out, overwrite=config.overwrite, inputs=inputs_used) as tmp:
            if inputs.mesh_source != "file":
                _write_reference(tmp / "reference.ply", mesh)
            steps = ["npz", "glb"] + (["obj"] if config.export_obj else []) + (["pc2"] if config.export_pc2 else []) \
                + (["compare.mp4"] if config.compare_video else []) + ["report"]
            for step in track(steps, len(steps), "exporting"):
                if step == "npz":
                    for name, seq in sequences.items():
                        save_npz(tmp / f"{name}.npz", seq)
                elif step == "glb":
                    for name, seq in sequences.items():
                        write_morph_glb(tmp / f"{name}.glb", seq)
                elif step == "obj":
                    _write_obj_sequence(tmp / "obj", sequences.get("refined", sequences["raw"]))
                elif step == "pc2":
                    for name, seq in sequences.items():
                        write_pc2(tmp / f"{name}.pc2", seq.vertices, seq.fps)
                elif step == "compare.mp4":
                    _compare_video(tmp / "compare.mp4", renderer, inputs, views[0].camera, raw, refined, side)
                else:
                    lap("export")
                    report["timings"]["total_s"] = sum(v for k, v in timings.items() if k != "total_s")
                    if refinement.get("history_len"):
                        _loss_plot(refinement["history"], tmp / "loss.png")
                    (tmp / "report.json").write_text(json.dumps(report, indent=1, default=float))
                    (tmp / "report.md").write_text(_report_md(report))
    return report


def _write_reference(path: Path, mesh: Mesh) -> None:
    """The reference mesh made from frame 0 (inflated or generated), with its vertex colours."""
    import trimesh

    trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=_as_uint8(mesh.colors), process=False).export(path)


def _write_obj_sequence(folder: Path, sequence: MeshSequence) -> None:
    import trimesh

    folder.mkdir()
    for t, v in enumerate(sequence.vertices):
        trimesh.Trimesh(v, sequence.faces, process=False).export(folder / f"frame_{t:04d}.obj")


def _compare_video(path: Path, renderer, inputs: Inputs, camera: Camera, raw: np.ndarray, refined: np.ndarray | None,
                   side: int) -> None:
    """input | raw | refined | raw and refined from a view the input never showed (+90 degrees)."""
    size = min(side, DEFAULT_SIZE)
    cam = scaled_camera(camera, size)
    unseen = orthogonal_views(cam)[1]
    _, frames, _ = inputs.views[0]

    def panels(t: int):
        row = [_label(_resize(_as_float(frames[t:t + 1]), cam.width, cam.height)[0], "input")]
        rgb, _ = renderer.render_numpy(raw[t], [cam, unseen], seed=t)
        row.append(_label(rgb[0, 0], "raw"))
        if refined is not None:
            rgb2, _ = renderer.render_numpy(refined[t], [cam, unseen], seed=t)
            row.append(_label(rgb2[0, 0], "refined"))
        row.append(_label(rgb[0, 1], "raw, unseen view"))
        if refined is not None:
            row.append(_label(rgb2[0, 1], "refined, unseen view"))
        return np.concatenate(row, axis=1)

    write_video(path, (panels(t) for t in range(len(raw))), inputs.fps)
