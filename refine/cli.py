"""``refine``: from a video of a moving object and its reference mesh to an animated mesh.

    refine VIDEO --mesh MESH [--iters 200] [--out OUT] [--camera CAM.json]   # feed-forward + refinement
    refine VIDEO --mesh MESH --iters 0                                       # fast mode: feed-forward only
    refine VIDEO_A VIDEO_B --mesh MESH --camera CAMS.json                    # multi-view (one camera per video)
    refine VIDEO                                                             # no mesh: inflated from frame 0
    refine compare OUT_A [OUT_B]                                             # compare outputs

OUT gets raw.npz, raw.glb, refined.npz, refined.glb (absent with --iters 0), compare.mp4, report.json,
report.md and loss.png; vertices are in the mesh's own coordinates and vertex order. Frame 0 of the video
must show the mesh's pose; without --camera the default camera applies (README.md). The video shows the
object on black or carries an alpha channel; for other footage, --masks estimate (the default, auto,
does so when the frame border is not black) finds the object with a background model and GrabCut.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# the standard library and render's light modules only: numpy, torch and the rest are imported where they are used,
# after run_cli has set up Ctrl-C (render.interrupts)
from render.console import OneLineParser, add_dataclass_options, make_console, run_cli
from render.errors import InputError

_REFINE_SKIP = ("variant",)


def build_parser() -> argparse.ArgumentParser:
    from .optimize import RefineConfig
    from .pipeline import CommandConfig

    parser = OneLineParser(prog="refine", description=__doc__.split("\n\n")[0],
                           epilog="Run 'refine compare --help' for the comparison. " + __doc__.split("\n\n")[2],
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("videos", nargs="+", metavar="VIDEO",
                        help="input video (mp4/mov/webm/..., an image, or a folder of images); several with --camera")
    parser.add_argument("--mesh", default=None,
                        help="reference mesh in frame 0's pose (.glb, .gltf, .obj, .ply); without it, a mesh is made "
                             "from frame 0 (silhouette inflation, or --mesh-generator) and written as reference.ply")
    add_dataclass_options(parser, CommandConfig, group="output and input options", flags=True)
    add_dataclass_options(parser, RefineConfig, skip=_REFINE_SKIP, group="refinement options", flags=True)
    parser.add_argument("--variant", default=None, help="Mitsuba variant: llvm_ad_rgb, cuda_ad_rgb or auto")
    return parser


def build_compare_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="refine compare",
                           description="Compare the outputs of refine runs: with one OUT, its raw against its refined "
                                       "result; with two, their final results (refined, else raw).")
    parser.add_argument("outputs", nargs="+", metavar="OUT", help="one or two output folders of refine")
    parser.add_argument("--json", default=None, help="also write the comparison as JSON to this file")
    return parser


def _final(out: Path) -> tuple[str, Path]:
    for name in ("refined", "raw"):
        if (out / f"{name}.npz").is_file():
            return name, out / f"{name}.npz"
    raise InputError(f"{out} holds neither refined.npz nor raw.npz (not a refine output?)")


def _report(out: Path) -> dict:
    path = out / "report.json"
    if not path.is_file():
        raise InputError(f"{out} has no report.json (not a refine output?)")
    try:
        report = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None
    ok = (isinstance(report, dict) and isinstance(report.get("metrics"), dict)
          and isinstance(report.get("timings"), dict) and isinstance(report.get("refine"), dict)
          and "iters" in report["refine"])
    if not ok:
        raise InputError(f"{path} is not a refine report (it lacks metrics, timings or refine.iters)")
    return report


def compare(outputs: list[str]) -> dict:
    """The comparison behind ``refine compare``: per entry the input-view metrics and timings, and the
    mean / max vertex distance between the two sequences (in the mesh's units)."""
    import numpy as np

    from render.io.export import load_npz

    paths = [Path(p) for p in outputs]
    for p in paths:
        if not p.is_dir():
            raise InputError(f"output folder not found: {p}")
    if len(paths) == 1:
        report = _report(paths[0])
        entries = [(f"{paths[0]}:{name}", paths[0] / f"{name}.npz", report["metrics"].get(name), report)
                   for name in ("raw", "refined") if (paths[0] / f"{name}.npz").is_file()]
        if len(entries) < 2:
            raise InputError(f"{paths[0]} has no refined result (made with --iters 0); give two outputs")
    elif len(paths) == 2:
        entries = []
        for p in paths:
            report = _report(p)
            name, npz = _final(p)
            entries.append((f"{p}:{name}", npz, report["metrics"].get(name), report))
    else:
        raise InputError("refine compare takes one or two output folders")
    a, b = (load_npz(e[1]) for e in entries)
    if a.vertices.shape != b.vertices.shape:
        raise InputError(f"the outputs differ in shape: {a.vertices.shape} and {b.vertices.shape}")
    dist = np.linalg.norm(a.vertices - b.vertices, axis=-1)
    extent = float(np.ptp(a.vertices[0], axis=0).max()) or 1.0
    return {"entries": [{"name": e[0], "metrics": e[2], "total_s": e[3]["timings"].get("total_s"),
                         "iters": e[3]["refine"]["iters"]} for e in entries],
            "mean_distance": float(dist.mean()), "max_distance": float(dist.max()),
            "mean_distance_rel_extent": float(dist.mean()) / extent}


def compare_main(argv: list[str]) -> int:
    args = build_compare_parser().parse_args(argv)
    if args.json:  # checked before anything is read or printed
        target = Path(args.json).absolute().resolve()
        if target.is_dir():
            raise InputError(f"--json {args.json} is a folder; give a file name")
        for out in args.outputs:
            if Path(out).absolute().resolve() in target.parents and target.exists():
                raise InputError(f"--json {args.json} would replace a file of the compared output {out}; "
                                 "give a new file name")
        if not target.parent.is_dir():
            raise InputError(f"--json {args.json}: folder {target.parent} does not exist")
    result = compare(args.outputs)
    console = make_console()
    console.print("| output | iters | input-view IoU | input-view perceptual | total s |")
    console.print("|---|---|---|---|---|")
    for e in result["entries"]:
        m = e["metrics"] or {}
        console.print(f"| {e['name']} | {e['iters']} | {m.get('input_iou', float('nan')):.4f} | "
                      f"{m.get('input_perceptual', float('nan')):.4f} | {e['total_s'] or 0:.1f} |")
    console.print(f"vertex distance between them: mean {result['mean_distance']:.5g} "
                  f"({100 * result['mean_distance_rel_extent']:.2f}% of the mesh's extent), max {result['max_distance']:.5g}")
    if args.json:
        from render.io.atomic import atomic_path

        with atomic_path(args.json) as tmp:
            tmp.write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


def main(argv: list[str]) -> int:
    if argv and argv[0] == "compare":
        return compare_main(argv[1:])
    from .optimize import RefineConfig
    from .pipeline import CommandConfig, run

    args = vars(build_parser().parse_args(argv))
    videos, mesh = args.pop("videos"), args.pop("mesh")
    command = CommandConfig(**{k: args.pop(k) for k in list(args) if k in CommandConfig.__dataclass_fields__})
    rcfg = RefineConfig(**args)
    for path in videos:
        if not Path(path).exists():
            raise InputError(f"video not found: {path}")
    console = make_console(command.quiet)
    report = run(videos, mesh, command, rcfg, console)
    line = f"wrote {command.out}: {report['frames']} frames, {report['vertices']:,} vertices"
    for name, m in report["metrics"].items():
        line += f"; {name} input-view IoU {m['input_iou']:.3f}"
    console.print(line + f" ({report['timings']['total_s']:.1f} s)", soft_wrap=True)
    return 0


def entrypoint() -> None:
    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entrypoint()
