"""The benchmark every quality claim is measured on.

A fixed, seeded evaluation set, disjoint from training (seeds below ``TRAIN_SEED_OFFSET``; held-out shape
families ``hexapod``/``torus`` and motion families ``gallop``/``ripple`` never appear in training): the
held-out shapes, the held-out motions, the sticking subset, short (<= 32 frames) and long (> 128 frames)
sequences, plus every clip of the real assets in ../shared/assets (Fox: Survey, Walk, Run; Parrot),
rendered by the project. Input = the front view; the reference mesh is the ground truth's frame 0.

Metrics (feedforward.metrics) per asset and method, aggregated per subset: trajectory L2 and Rec MSE;
CD and F-score (Motion 3-to-4 protocol); silhouette IoU, PSNR and perceptual distance on the three views
the input never saw; silhouette IoU on the input view against the input masks (what a refinement can
see: a high input IoU with a low unseen IoU is view inconsistency). Methods: ``static`` (frame 0
repeated); later stages register theirs in ``METHODS``.

    mesh4d-benchmark --out out/benchmark            # prints the markdown table, writes JSON and a plot
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from feedforward import metrics
from feedforward.data.clips import TRAIN_SEED_OFFSET, ClipConfig, render_clip
from feedforward.data.procedural import AssetConfig, generate
from render.camera import default_camera, orthogonal_views
from render.console import OneLineParser, make_console, progress, run_cli
from render.errors import InputError
from render.io.atomic import atomic_dir, check_output_dir
from render.io.mesh import MeshSequence, Normalization

REAL_CLIPS = (("Fox.glb", "Survey"), ("Fox.glb", "Walk"), ("Fox.glb", "Run"), ("Parrot.glb", None))
DEFAULT_ASSETS_DIR = Path(__file__).resolve().parents[2] / "shared" / "assets"


@dataclass
class BenchmarkCase:
    """One evaluation asset. ``gt`` is normalised by its frame 0 ([-0.5, 0.5] cube); ``video``/``masks`` are
    the input (front) view [T, H, W, 3] / [T, H, W] in [0, 1]; ``stuck`` [V] marks stuck parts."""

    name: str
    subsets: list[str]
    gt: MeshSequence
    video: np.ndarray
    masks: np.ndarray
    stuck: np.ndarray
    source: str = "procedural"
    config: dict = field(default_factory=dict)
    unseen_renders: dict = field(default_factory=dict, repr=False)
    """(size, seed) -> ground-truth renders of the unseen views, shared by every method evaluated."""


def evaluation_configs(long_frames: int = 160, short_frames: int = 32) -> list[tuple[AssetConfig, list[str]]]:
    """The procedural part of the evaluation set: (config, subsets)."""
    assert long_frames > 128 and short_frames <= 32
    S, L = short_frames, long_frames
    items = [
        (AssetConfig(11, "hexapod", "walk", S, yaw_deg=30), ["held_out_shape", "short"]),
        (AssetConfig(12, "hexapod", "random", L, yaw_deg=60), ["held_out_shape", "long"]),
        (AssetConfig(13, "torus", "bend", S, resolution=96), ["held_out_shape", "short"]),
        (AssetConfig(14, "torus", "wave", S, texture="checker"), ["held_out_shape", "short"]),
        (AssetConfig(21, "quadruped", "gallop", S, yaw_deg=90, texture="stripes"), ["held_out_motion", "short"]),
        (AssetConfig(22, "winged", "gallop", L, yaw_deg=20), ["held_out_motion", "long"]),
        (AssetConfig(23, "blob", "ripple", S, texture="noise"), ["held_out_motion", "short"]),
        (AssetConfig(24, "ellipsoid", "ripple", S), ["held_out_motion", "short"]),
        (AssetConfig(31, "legs_together", "walk", S, yaw_deg=90), ["sticking", "short"]),
        (AssetConfig(32, "arms_against_torso", "swing", S), ["sticking", "short"]),
        (AssetConfig(33, "folded_wings", "flap", S), ["sticking", "short"]),
    ]
    for config, _ in items:
        assert config.seed < TRAIN_SEED_OFFSET
    return items


def procedural_case(config: AssetConfig, subsets: list[str], size: int) -> BenchmarkCase:
    asset = generate(config)
    clip = render_clip(asset, ClipConfig(size=size, views=1))
    return BenchmarkCase(asset.sequence.name, subsets, asset.sequence, clip.frames[:, 0] / 255.0,
                         clip.masks[:, 0] / 255.0, asset.stuck, "procedural", asdict(config))


def real_case(path: Path, clip: str | None, size: int, fps: float = 30.0) -> BenchmarkCase:
    from render.io.gltf import load_animation
    from render.renderer import RenderConfig, Renderer

    seq = load_animation(path, clip, fps)
    norm = Normalization.fit(seq.vertices[0])
    gt = MeshSequence(norm.apply(seq.vertices), seq.faces, seq.fps, seq.colors, name=f"{path.stem}-{seq.name}")
    renderer = Renderer(gt.faces, gt.colors, RenderConfig(spp=4))
    rgb, alpha = renderer.render_numpy(gt.vertices, default_camera(size, size))
    return BenchmarkCase(gt.name, ["real", "short" if gt.num_frames <= 32 else ("long" if gt.num_frames > 128 else "medium")],
                         gt, rgb[:, 0], alpha[:, 0], np.zeros(gt.vertices.shape[1], bool), "real",
                         {"file": path.name, "clip": seq.name, "fps": fps})


SHADING_LIGHT = np.array([-0.5, 0.7, 1.0]) / np.linalg.norm([-0.5, 0.7, 1.0])
"""Towards the light of :func:`shade_input`, in world space (above and to the left of the input camera, which
looks along -Z from +Z)."""


def shade_input(case: BenchmarkCase, ambient: float = 0.3, gain=(1.0, 0.85, 0.7)) -> None:
    """Replace the case's input view by one drawn with Lambertian shading per frame (``ambient`` + (1 -
    ``ambient``) max(0, n . l), light :data:`SHADING_LIGHT`) and a colour ``gain`` (default a warm light),
    which the refinement's unlit renders cannot reproduce, as in camera footage; the masks stay. Records the
    settings in ``case.config["input_shading"]``."""
    from feedforward.data.clips import lambertian
    from render.io.mesh import vertex_normals
    from render.renderer import RenderConfig, Renderer

    gt, size, tint = case.gt, case.video.shape[1], np.asarray(gain, np.float32)
    renderer = Renderer(gt.faces, gt.colors, RenderConfig(spp=4))
    seed = renderer.next_seed()  # every frame the sample pattern of a fresh renderer's first call
    frames = []
    for t in range(gt.num_frames):
        lit = lambertian(vertex_normals(gt.vertices[t], gt.faces), SHADING_LIGHT, ambient)
        colors = np.clip(gt.colors * lit[:, None] * tint, 0.0, 1.0)
        rgb, _ = renderer.render_numpy(gt.vertices[t], default_camera(size, size), seed=seed,
                                       colors=colors.astype(np.float32))
        frames.append(rgb[0, 0])
    case.video = np.stack(frames)
    shading = {"ambient": float(ambient), "gain": [float(g) for g in np.asarray(gain, float)]}
    case.config = {**case.config, "input_shading": shading}


def static_method(case: BenchmarkCase) -> np.ndarray:
    """The static-mesh baseline: the reference (frame 0) repeated for every frame."""
    return np.repeat(case.gt.vertices[:1], case.gt.num_frames, axis=0)


_PREDICTORS: dict = {}


def raw_method(case: BenchmarkCase) -> np.ndarray:
    """The feed-forward network (the shipped checkpoint, or the one :func:`run` was given) on the input view."""
    from feedforward.predict import SHIPPED_CHECKPOINT, MotionPredictor

    if "raw" not in _PREDICTORS:
        _PREDICTORS["raw"] = MotionPredictor.from_checkpoint(SHIPPED_CHECKPOINT)
    gt = case.gt
    return _PREDICTORS["raw"].predict_normalized(case.video, gt.vertices[0], gt.faces, gt.colors)


def refine_method(overrides: dict | None = None) -> Callable[[BenchmarkCase], np.ndarray]:
    """Raw feed-forward frames refined against the input view (default :class:`RefineConfig`, or with
    ``overrides``: the variants that chose the defaults)."""

    def method(case: BenchmarkCase) -> np.ndarray:
        from render.camera import default_camera

        from .optimize import RefineConfig, Refiner, View

        raw = raw_method(case)
        gt = case.gt
        refiner = Refiner(gt.vertices[0], gt.faces, gt.colors, RefineConfig(**(overrides or {})))
        size = case.video.shape[1]
        result = refiner.refine(raw, [View(default_camera(size, size), case.video, case.masks)])
        judged = result.start if result.start != {"start": "raw"} else None  # only a judged or static start
        method.last_info = {k: v for k, v in (("stages", result.stages), ("start", judged)) if v} or None
        return result.vertices

    method.overrides = dict(overrides or {})
    method.last_info = None
    return method


_KEY4_X4 = {"keyframe_every": 4, "lr": 0.01, "lr_rotation": 0.05}
"""Keyframed corrections with the old learning rates (docs/refinement.md, "More optimisation power")."""

def _measured(overrides: dict) -> Callable[[BenchmarkCase], np.ndarray]:
    """A variant measured before the colour render lost its edge derivative by default (2026-12-20): with it."""
    return refine_method({"color_boundary": True, **overrides})


def _plain(overrides: dict) -> Callable[[BenchmarkCase], np.ndarray]:
    """A variant measured before crease 20 became the default (2026-12-15): the plain geodesic graph."""
    return _measured({"crease": 0.0, **overrides})


def _variant(overrides: dict) -> Callable[[BenchmarkCase], np.ndarray]:
    """A measured variant: the escalation off (the variants were measured before it became the default,
    and escalating an already wider variant would widen it twice) and the plain graph (before the crease)."""
    return _plain({"escalate_iou": 0.0, **overrides})


METHODS: dict[str, Callable[[BenchmarkCase], np.ndarray]] = {
    "static": static_method, "raw": raw_method, "refined": refine_method(),
    "refined_plain": _plain({}),
    "refined_no_escalation": _variant({}),
    "refined_start_auto": _plain({"start": "auto"}),
    "refined_size256": _plain({"size": 256}),
    "refined_size256_start_auto": _plain({"size": 256, "start": "auto"}),
    "refined_nodes64_start_auto": _plain({"nodes": 64, "start": "auto"}),
    "refined_blur0": _plain({"silhouette_blur": "0"}),
    "refined_blur02": _plain({"silhouette_blur": "0,2"}),
    "refined_blur0_start_static": _plain({"silhouette_blur": "0", "start": "static"}),
    "refined_arap003": _plain({"w_arap": 0.03}),
    "refined_arap001": _plain({"w_arap": 0.01}),
    "refined_arap_robust002": _plain({"arap_robust": 0.02}),
    "refined_arap_robust01": _plain({"arap_robust": 0.1}),
    "refined_depth10": _plain({"w_depth": 10.0}),
    "refined_depth1": _plain({"w_depth": 1.0}),
    "refined_depth10_start": _plain({"w_depth": 10.0, "depth_reference": "start"}),
    "refined_centroid_depth10": _plain({"w_centroid_depth": 10.0}),
    "refined_centroid_depth100": _plain({"w_centroid_depth": 100.0}),
    "refined_pixel1": _plain({"w_pixel": 1.0}),
    "refined_pixel1_first": _plain({"w_pixel": 1.0, "escalate_w_pixel": 0.0}),
    "refined_color_boundary": _measured({}),
    "refined_crease20": _measured({"crease": 20.0}),
    "refined_pixel1_first_crease20": _measured({"w_pixel": 1.0, "escalate_w_pixel": 0.0, "crease": 20.0}),
    "refined_chroma1_first": _plain({"w_pixel": 1.0, "pixel_kind": "chroma", "escalate_w_pixel": 0.0}),
    "refined_crease10_both": _measured({"crease": 10.0, "escalate_crease": -1.0}),
    "refined_euclidean": _variant({"geodesic": False}),
    "refined_raw_anchor": _variant({"anchor": "raw"}),
    "refined_lr_x2": _variant({"lr": 0.005, "lr_rotation": 0.025}),
    "refined_lr_x4": _variant({"lr": 0.01, "lr_rotation": 0.05}),
    "refined_key4": _variant({"keyframe_every": 4}),
    "refined_key4_depth1": _variant({"keyframe_every": 4, "w_depth": 1.0}),
    "refined_key4_lr_x4": _variant(_KEY4_X4),
    "refined_key4_lr_x4_depth1": _variant({**_KEY4_X4, "w_depth": 1.0}),
    "refined_key4_lr_x4_depth10": _variant({**_KEY4_X4, "w_depth": 10.0}),
    "refined_key4_lr_x4_blur16": _variant({**_KEY4_X4, "silhouette_blur": "0,2,6,16"}),
    "refined_key4_lr_x4_sil": _variant({**_KEY4_X4, "w_perceptual": 0.0}),
    "refined_chamfer1": _variant({"w_chamfer": 1.0}),
    "refined_chamfer5": _variant({"w_chamfer": 5.0}),
    "refined_chamfer50": _variant({"w_chamfer": 50.0}),
    "refined_flow003": refine_method({"w_flow": 0.03}),
    "refined_flow01": refine_method({"w_flow": 0.1}),
    "refined_flow03": refine_method({"w_flow": 0.3}),
    "refined_flow1": refine_method({"w_flow": 1.0}),
    "refined_start_depth": refine_method({"start_depth": True}),
    "refined_start_swing": refine_method({"start_swing": True}),
    "refined_wide_reg": _variant({"regularized_frames": 16}),
    "refined_silhouette_only": _variant({"w_perceptual": 0.0}),
    "refined_ssim": _variant({"w_perceptual": 0.0, "w_ssim": 0.05}),
    "refined_pixel": _variant({"w_perceptual": 0.0, "w_pixel": 0.05}),
}
"""Method name -> function from a case to predicted vertices [T, V, 3] in the case's normalised space."""


def evaluate(case: BenchmarkCase, pred: np.ndarray, size: int, samples: int, seed: int = 0) -> dict:
    """All metrics of one prediction against one case."""
    from render.renderer import RenderConfig, Renderer

    gt = case.gt.vertices
    if pred.shape != gt.shape:
        raise InputError(f"{case.name}: prediction has shape {pred.shape}, expected {gt.shape}")
    result = metrics.trajectory_errors(pred, gt)
    result["edge_distortion"] = metrics.edge_length_distortion(gt[0], pred, case.gt.faces)
    if case.stuck.any():
        result.update({f"stuck_{k}": v for k, v in metrics.trajectory_errors(pred[:, case.stuck], gt[:, case.stuck]).items()})
    chamfer = metrics.sequence_chamfer(pred, case.gt.faces, gt, case.gt.faces, samples=samples, seed=seed)
    result["cd"], result["fscore"] = float(chamfer["cd"].mean()), float(chamfer["fscore"].mean())
    front = default_camera(size, size)
    unseen = orthogonal_views(front)[1:]
    renderer = Renderer(case.gt.faces, case.gt.colors, RenderConfig(spp=4, seed=seed))
    if (size, seed) not in case.unseen_renders:
        case.unseen_renders[(size, seed)] = [renderer.render_numpy(gt[t], unseen, seed=seed + t) for t in range(len(gt))]
    ious, psnrs, percs, input_ious = [], [], [], []
    for t in range(len(gt)):
        if case.masks.shape[1:] == (size, size):
            input_ious.append(metrics.silhouette_iou(renderer.render_numpy(pred[t], [front], seed=seed + t)[1][0, 0],
                                                     case.masks[t]))
        p_rgb, p_a = renderer.render_numpy(pred[t], unseen, seed=seed + t)
        g_rgb, g_a = case.unseen_renders[(size, seed)][t]
        for c in range(len(unseen)):
            ious.append(metrics.silhouette_iou(p_a[0, c], g_a[0, c]))
            psnrs.append(metrics.psnr(p_rgb[0, c], g_rgb[0, c]))
        percs.append(metrics.perceptual(p_rgb[0], g_rgb[0]))
    result.update(iou_unseen=float(np.mean(ious)), psnr_unseen=float(np.mean(psnrs)),
                  perceptual_unseen=float(np.mean(percs)))
    if input_ious:
        result["iou_input"] = float(np.mean(input_ious))
    return result


COLUMNS = (("edge_distortion", "edge distortion"), ("traj_l2", "traj L2"), ("rec_mse", "Rec MSE"), ("cd", "CD"), ("fscore", "F-score"),
           ("stuck_traj_l2", "stuck traj L2"), ("iou_input", "IoU (input)"), ("iou_unseen", "IoU (unseen)"), ("psnr_unseen", "PSNR (unseen)"), ("perceptual_unseen", "perceptual (unseen)"))


def markdown_table(rows: list[dict]) -> str:
    header = "| asset | subsets | frames | vertices | method | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [header, "|" + "---|" * (5 + len(COLUMNS))]
    for r in rows:
        values = " | ".join(_fmt(r["metrics"].get(k, float("nan"))) for k, _ in COLUMNS)
        lines.append(f"| {r['asset']} | {', '.join(r['subsets'])} | {r['frames']} | {r['vertices']:,} | {r['method']} | {values} |")
    lines += ["", "| aggregate | method | assets | " + " | ".join(c[1] for c in COLUMNS) + " |",
              "|" + "---|" * (3 + len(COLUMNS))]
    for name, method, count, means in aggregates(rows):
        lines.append(f"| {name} | {method} | {count} | " + " | ".join(_fmt(means[k]) for k, _ in COLUMNS) + " |")
    return "\n".join(lines)


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "-"
    return f"{x:.4f}" if abs(x) < 10 else f"{x:.2f}"


def aggregates(rows: list[dict]):
    groups = {"all procedural": lambda r: r["source"] == "procedural",
              "held-out (shape + motion)": lambda r: bool({"held_out_shape", "held_out_motion"} & set(r["subsets"])),
              "sticking": lambda r: "sticking" in r["subsets"], "short (<= 32)": lambda r: "short" in r["subsets"],
              "long (> 128)": lambda r: "long" in r["subsets"], "real assets": lambda r: r["source"] == "real"}
    for method in dict.fromkeys(r["method"] for r in rows):
        for name, keep in groups.items():
            chosen = [r for r in rows if r["method"] == method and keep(r)]
            if chosen:
                yield name, method, len(chosen), {k: _mean([r["metrics"].get(k, np.nan) for r in chosen]) for k, _ in COLUMNS}


def _mean(values: list[float]) -> float:
    values = [v for v in values if np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    assets = list(dict.fromkeys(r["asset"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, key, label in ((axes[0], "cd", "Chamfer distance (lower is better)"),
                           (axes[1], "iou_unseen", "silhouette IoU on unseen views (higher is better)")):
        width = 0.8 / len(methods)
        for m, method in enumerate(methods):
            values = [next(r["metrics"][key] for r in rows if r["asset"] == a and r["method"] == method) for a in assets]
            ax.bar(np.arange(len(assets)) + m * width, values, width, label=method)
        ax.set_xticks(np.arange(len(assets)) + 0.4 - width / 2, assets, rotation=70, ha="right", fontsize=7)
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cases(size: int, assets_dir: Path | None, quick: bool = False,
          only: list[str] | None = None) -> list[tuple[str, Callable[[], BenchmarkCase]]]:
    """Lazy case builders (name, builder): building one renders it. ``only``: keep the cases whose name
    contains one of these strings."""
    out = []
    configs = evaluation_configs(long_frames=130 if quick else 160, short_frames=6 if quick else 32)
    if quick:
        configs = [(AssetConfig(c.seed, c.family, c.motion, 6 if "short" in s else 130, resolution=32), s)
                   for c, s in configs[:1] + configs[8:9]]
    for config, subsets in configs:
        out.append((f"{config.family}-{config.motion}-{config.seed}",
                    lambda c=config, s=subsets: procedural_case(c, s, size)))
    if assets_dir is not None and not quick:
        for file, clip in REAL_CLIPS:
            if (assets_dir / file).is_file():
                out.append((f"{file}:{clip}", lambda f=file, c=clip: real_case(assets_dir / f, c, size)))
    if only:
        out = [(n, b) for n, b in out if any(o in n for o in only)]
        if not out:
            raise InputError(f"no benchmark case matches {', '.join(only)}")
    return out


def run(methods: list[str], out: Path, size: int = 256, samples: int = metrics.CHAMFER_SAMPLES,
        assets_dir: Path | None = DEFAULT_ASSETS_DIR, quick: bool = False, overwrite: bool = False,
        quiet: bool = False, only: list[str] | None = None, checkpoint: str | Path | None = None,
        shaded: bool = False, pose_correction: bool = True, pose_depth: bool = False) -> list[dict]:
    """Every method on every case (or the ``only`` ones); ``checkpoint``: the network that ``raw`` and the
    refined methods start from (default the shipped one) for this run only, recorded (path and SHA-256) in
    each of their rows and in the summary; ``shaded``: the input views drawn by :func:`shade_input`;
    ``pose_correction``: the network's frames corrected by :mod:`feedforward.pose` (default settings, as the
    product does; False: the network alone; ``pose_depth``: with its depth fit), recorded in the summary."""
    from feedforward.checkpoint import checkpoint_files
    from feedforward.predict import SHIPPED_CHECKPOINT

    # before any case: an OUT holding the network's files or the assets is refused
    inputs = [*checkpoint_files(checkpoint or SHIPPED_CHECKPOINT), assets_dir]
    check_output_dir(out, overwrite, inputs)
    if not methods:
        raise InputError(f"no method given; available: {', '.join(METHODS)}")
    if pose_depth and not pose_correction:
        raise InputError("--pose-depth is part of the pose correction, which --no-pose-correction turns off")
    if not 1 <= samples <= 10**7:
        raise InputError(f"samples must lie in [1, 10000000], got {samples}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise InputError(f"unknown method(s) {', '.join(unknown)}; available: {', '.join(METHODS)}")
    from feedforward.predict import MotionPredictor

    previous = _PREDICTORS.pop("raw", None)
    try:
        from feedforward.predict import DEFAULT_POSE_CORRECTION

        # a bad file is an InputError here, before any case runs
        correction = replace(DEFAULT_POSE_CORRECTION, depth=pose_depth) if pose_correction else None
        _PREDICTORS["raw"] = MotionPredictor.from_checkpoint(checkpoint or SHIPPED_CHECKPOINT,
                                                             pose_correction=correction)
        return _run(methods, out, size, samples, assets_dir, quick, overwrite, quiet, only, checkpoint, shaded,
                    inputs)
    finally:
        _PREDICTORS.pop("raw", None)
        if previous is not None:
            _PREDICTORS["raw"] = previous


def _checkpoint_record(path: str | Path) -> dict:
    import hashlib

    return {"path": str(path), "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]}


def _run(methods, out, size, samples, assets_dir, quick, overwrite, quiet, only, checkpoint, shaded,
         inputs) -> list[dict]:
    record = _checkpoint_record(checkpoint) if checkpoint is not None else None
    console = make_console(quiet)
    rows = []
    with atomic_dir(out, overwrite=overwrite, inputs=inputs) as tmp:
        builders = cases(size, assets_dir, quick, only)
        with progress(console, quiet) as track:
            for name, build in track(builders, len(builders), "benchmark"):
                case = build()
                if shaded:
                    shade_input(case)
                for method in methods:
                    t0 = time.perf_counter()
                    pred = np.asarray(METHODS[method](case), np.float32)
                    seconds = time.perf_counter() - t0
                    row = {"asset": case.name, "subsets": case.subsets, "source": case.source,
                           "frames": case.gt.num_frames, "vertices": int(case.gt.vertices.shape[1]),
                           "method": method, "method_seconds": seconds, "config": case.config,
                           "metrics": evaluate(case, pred, size, samples)}
                    if record is not None and method != "static":
                        row["checkpoint"] = record
                    if getattr(METHODS[method], "last_info", None):
                        row["refine"] = METHODS[method].last_info  # e.g. escalation stages
                    rows.append(row)
                    (tmp / method).mkdir(exist_ok=True)
                    (tmp / method / f"{case.name.replace(':', '_')}.json").write_text(json.dumps(row, indent=1))
        table = markdown_table(rows)
        (tmp / "table.md").write_text(table + "\n")
        summary = {"rows": rows, "size": size, "samples": samples, "input": "shaded" if shaded else "unlit"}
        summary |= {"checkpoint": record} if record else {}
        correction = _PREDICTORS["raw"].pose_correction  # the settings of the predictor that ran
        summary["pose_correction"] = correction.to_dict() if correction is not None else None
        summary["interpolate"] = _PREDICTORS["raw"].interpolate  # decoded neighbours an interpolated vertex needs
        (tmp / "summary.json").write_text(json.dumps(summary, indent=1))
        plot(rows, tmp / "plot.png")
    print(table)
    return rows


def main(argv: list[str]) -> int:
    parser = OneLineParser(prog="mesh4d-benchmark", description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", default="static", help=f"comma-separated, from: {', '.join(METHODS)}")
    parser.add_argument("--out", default="out/benchmark", help="output folder (JSON per asset and method, plot)")
    parser.add_argument("--size", type=int, default=256, help="render size of the views")
    parser.add_argument("--samples", type=int, default=metrics.CHAMFER_SAMPLES, help="surface samples for CD")
    parser.add_argument("--assets", default=None, help=f"folder of the real assets (default: {DEFAULT_ASSETS_DIR} "
                                                       "where it exists)")
    parser.add_argument("--quick", action="store_true", help="two tiny cases (for tests)")
    parser.add_argument("--cases", default="", help="comma-separated substrings: run only the matching cases")
    from feedforward.predict import SHIPPED_CHECKPOINT

    parser.add_argument("--checkpoint", default=None, help="network checkpoint that raw and the refined methods start "
                        f"from (default: feedforward/checkpoints/{SHIPPED_CHECKPOINT.name})")
    parser.add_argument("--shaded-input", action="store_true",
                        help="draw the input views with Lambertian shading and a warm light (ambient 0.3, gain 1, 0.85, "
                             "0.7) instead of unlit, as camera footage is: for judging colour terms")
    parser.add_argument("--pose-correction", action=argparse.BooleanOptionalAction, default=True,
                        help="correct each frame's rigid motion after the network by matching frame-0 patches "
                             "(feedforward/pose.py; default settings; on by default, as in the refine command)")
    parser.add_argument("--pose-depth", action="store_true",
                        help="with the pose correction, also fit each frame's depth to the scale of its matches "
                             "(PoseCorrection.depth; off by default, as in the refine command)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.assets is not None and not Path(args.assets).is_dir():
        raise InputError(f"--assets folder not found: {args.assets}")
    assets = Path(args.assets) if args.assets is not None else DEFAULT_ASSETS_DIR if DEFAULT_ASSETS_DIR.is_dir() else None
    if assets is None and not args.quick:
        make_console(args.quiet).print(f"note: no real assets at {DEFAULT_ASSETS_DIR}: only the procedural cases run")
    run([m.strip() for m in args.methods.split(",") if m.strip()], Path(args.out), args.size, args.samples,
        assets, args.quick, args.overwrite, args.quiet,
        [c.strip() for c in args.cases.split(",") if c.strip()] or None, args.checkpoint, args.shaded_input,
        args.pose_correction, args.pose_depth)
    return 0


def entrypoint() -> None:
    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entrypoint()
