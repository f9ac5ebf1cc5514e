"""``render-demo``: render an animated mesh from the input view and the three other orthogonal views.

The project's main job until the network and the refinement land: it exercises mesh and animation
loading, normalisation, the renderer's forward path and every export of the output contract that exists.

    render-demo examples/wiggle.glb --out out/demo
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .camera import Camera, default_camera, load_cameras, orthogonal_views
from .console import OneLineParser, make_console, progress, run_cli
from .errors import CameraError, InputError, MeshError
from .io.atomic import atomic_dir, check_output_dir
from .io.export import load_npz, save_npz, write_morph_glb
from .io.gltf import GltfAsset
from .io.mesh import MeshSequence, Normalization, load_mesh
from .io.video import label as _label, write_video

VIEW_NAMES = ("input (front)", "right", "back", "left")


@dataclass
class DemoConfig:
    input: str
    """Animated .glb/.gltf, an npz sequence, or a static mesh (rendered as one frame)."""
    out: str = "out/demo"
    """Output folder (written atomically)."""
    clip: str | None = None
    """glTF animation clip, by name or index (default: the first)."""
    fps: float = 24.0
    """Frame rate at which a glTF clip is sampled."""
    size: int = 256
    """Width and height of each rendered view in pixels."""
    spp: int = 8
    """Samples per pixel."""
    camera: str | None = None
    """Camera JSON in the input mesh's coordinates (default: the documented default camera)."""
    max_frames: int = 1000
    """Refuse clips longer than this."""
    variant: str | None = None
    """Mitsuba variant override (llvm_ad_rgb, cuda_ad_rgb, auto)."""
    overwrite: bool = False
    """Replace an existing output folder."""
    quiet: bool = False
    """No progress bars."""


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="render-demo", description=__doc__.split("\n\n")[0],
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("input", help="animated .glb/.gltf, npz sequence, or static mesh")
    parser.add_argument("--out", default=DemoConfig.out, help="output folder (written atomically)")
    parser.add_argument("--clip", default=None, help="glTF animation clip, by name or index (default: first)")
    parser.add_argument("--fps", type=float, default=DemoConfig.fps, help="sampling rate for glTF clips")
    parser.add_argument("--size", type=int, default=DemoConfig.size, help="view width and height in pixels")
    parser.add_argument("--spp", type=int, default=DemoConfig.spp, help="samples per pixel")
    parser.add_argument("--camera", default=None, help="camera JSON in the input mesh's coordinates")
    parser.add_argument("--max-frames", type=int, default=DemoConfig.max_frames, help="refuse longer clips")
    parser.add_argument("--variant", default=None, help="Mitsuba variant: llvm_ad_rgb, cuda_ad_rgb or auto")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def load_sequence(path: Path, clip: str | None, fps: float, max_frames: int) -> MeshSequence:
    suffix = path.suffix.lower()
    if not path.exists():
        raise MeshError(f"input not found: {path}")
    asset = GltfAsset(path) if suffix in (".glb", ".gltf") else None
    if suffix == ".npz":
        sequence = load_npz(path)
    elif asset is not None and asset.clip_names():
        start, end = asset.clip_duration(clip)
        if (end - start) * fps + 1 > max_frames:
            raise InputError(f"clip is {end - start:.1f} s, more than {max_frames} frames at {fps} fps")
        sequence = asset.animate(clip, fps)
    else:
        mesh = asset.rest_mesh() if asset is not None else load_mesh(path)
        sequence = MeshSequence(mesh.vertices[None], mesh.faces, fps, mesh.colors, name=mesh.name)
    if sequence.num_frames > max_frames:
        raise InputError(f"{path} has {sequence.num_frames} frames, more than --max-frames {max_frames}")
    return sequence


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = DemoConfig(**{k.replace("-", "_"): v for k, v in vars(args).items()})
    if not (16 <= config.size <= 2048):
        raise InputError(f"--size must lie in [16, 2048], got {config.size}")
    if not (1 <= config.spp <= 1024):
        raise InputError(f"--spp must lie in [1, 1024], got {config.spp}")
    if not (1 <= config.fps <= 240):  # (below 1 a clip became one frame of a 24 fps video, unlike its config)
        raise InputError(f"--fps must lie in [1, 240], got {config.fps}")
    if not 1 <= config.max_frames <= 100_000:
        raise InputError(f"--max-frames must lie in [1, 100000], got {config.max_frames}")
    check_output_dir(config.out, config.overwrite, [config.input, config.camera])  # before any work
    console = make_console(config.quiet)
    timings = {}
    t0 = time.perf_counter()
    sequence = load_sequence(Path(config.input), config.clip, config.fps, config.max_frames)
    timings["load_s"] = time.perf_counter() - t0

    normalization = Normalization.fit(sequence.vertices[0])
    if config.camera:
        cameras = load_cameras(config.camera)
        if len(cameras) != 1:
            raise CameraError("render-demo takes one camera; the other views are derived from it")
        camera = cameras[0].transformed(normalization.scale,
                                        -np.asarray(normalization.center) * normalization.scale)
        camera = Camera(**{**camera.to_dict(), "width": config.size, "height": config.size})
    else:
        camera = default_camera(config.size, config.size)
    views = orthogonal_views(camera)

    from .renderer import RenderConfig, Renderer

    renderer = Renderer(sequence.faces, sequence.colors, RenderConfig(spp=config.spp, variant=config.variant))
    normalized = normalization.apply(sequence.vertices)

    with atomic_dir(config.out, overwrite=config.overwrite, inputs=[config.input, config.camera]) as tmp:
        t0 = time.perf_counter()
        frames = []
        with progress(console, config.quiet) as track:
            for t in track(range(sequence.num_frames), sequence.num_frames, "rendering"):
                rgb, _ = renderer.render_numpy(normalized[t], views)
                frames.append(np.concatenate([_label(rgb[0, c], VIEW_NAMES[c]) for c in range(len(views))], axis=1))
        timings["render_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_video(tmp / "views.mp4", frames, sequence.fps)
        save_npz(tmp / "sequence.npz", sequence)
        write_morph_glb(tmp / "animation.glb", sequence)
        timings["export_s"] = time.perf_counter() - t0
        report = {"config": asdict(config), "camera": camera.to_dict(), "frames": sequence.num_frames,
                  "vertices": int(sequence.vertices.shape[1]), "faces": int(len(sequence.faces)),
                  "fps": sequence.fps, "normalization": asdict(normalization), "timings": timings,
                  "variant": renderer.mi.variant()}
        (tmp / "config.json").write_text(json.dumps(report, indent=2, default=float))
    console.print(f"wrote {config.out}: {sequence.num_frames} frames x {len(views)} views "
                  f"({timings['render_s']:.1f} s rendering)")
    return 0


def entrypoint() -> None:
    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entrypoint()
