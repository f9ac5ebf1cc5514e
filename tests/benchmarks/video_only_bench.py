"""Video-only input end to end on benchmark clips: no mesh, the clip composited onto a gradient background.

    .venv/bin/python tests/benchmarks/video_only_bench.py [--cases hexapod-walk-11,quadruped-gallop-21] [--iters 200] \
        [--refine-args="--crease 0"]

For each case the front-view clip is composited onto a smooth colour gradient, written as an mp4 and run
through ``refine`` with no ``--mesh`` (masks estimated, mesh inflated from frame 0). Printed per case:
the mask IoU against the renderer's true coverage, and for static (the inflated mesh repeated), raw and
refined: CD and F-score with the "w/o mesh" protocol (frame 0 aligned by similarity ICP, the transform
applied to every frame) and the silhouette IoU on the three views the input never saw.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="hexapod-walk-11,quadruped-gallop-21")
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--samples", type=int, default=20_000)
    parser.add_argument("--refine-args", default="", help="more options of the refine command, e.g. '--crease 0' "
                                                         "(the plain graph, the default before 2026-12-15)")
    args = parser.parse_args()

    from feedforward import metrics
    from refine import benchmark as B
    from refine.cli import main as refine_main
    from render.camera import default_camera, orthogonal_views, save_cameras
    from render.io.export import load_npz
    from render.io.video import write_video
    from render.renderer import RenderConfig, Renderer

    wanted = [c.strip() for c in args.cases.split(",") if c.strip()]
    for name, build in B.cases(256, None, only=wanted):
        case = build()
        t, h, w, _ = case.video.shape
        y, x = np.mgrid[0:h, 0:w] / max(h, w)
        background = np.stack([0.35 + 0.4 * x, 0.55 - 0.25 * y, 0.45 + 0.2 * x * y], axis=-1)
        composite = np.clip(case.video + background[None] * (1 - case.masks[..., None]), 0, 1)
        with tempfile.TemporaryDirectory() as tmp:
            video = Path(tmp) / "clip.mp4"
            write_video(video, composite, 24.0)
            out = Path(tmp) / "out"
            # the default camera given explicitly: no crop, so the inflated mesh lives in the ground
            # truth's normalised space and the unseen views are comparable
            save_cameras(Path(tmp) / "camera.json", [default_camera(w, h)])
            rc = refine_main([str(video), "--out", str(out), "--iters", str(args.iters), "--quiet",
                              "--no-compare-video", "--camera", str(Path(tmp) / "camera.json"), "--masks", "estimate",
                              *args.refine_args.split()])
            assert rc == 0
            report = json.loads((out / "report.json").read_text())
            raw, refined = (load_npz(out / f"{n}.npz") for n in ("raw", "refined"))
        from refine.masks import estimate_masks

        masks = estimate_masks(composite).masks
        mask_iou = float(np.mean([metrics.silhouette_iou(masks[i], case.masks[i]) for i in range(t)]))
        gt = case.gt.vertices
        unseen = orthogonal_views(default_camera(128, 128))[1:]
        gt_renderer = Renderer(case.gt.faces, case.gt.colors, RenderConfig(spp=4))
        renderer = Renderer(raw.faces, raw.colors, RenderConfig(spp=4))
        gt_alpha = {i: gt_renderer.render_numpy(gt[i], unseen, seed=i)[1] for i in range(0, t, 2)}
        rows = {}
        for label, seq in (("static", np.repeat(raw.vertices[:1], t, 0)), ("raw", raw.vertices),
                           ("refined", refined.vertices)):
            ch = metrics.sequence_chamfer(seq, raw.faces, gt, case.gt.faces, samples=args.samples, align=True)
            ious = []
            for i in range(0, t, 2):
                _, a = renderer.render_numpy(seq[i], unseen, seed=i)
                ious += [metrics.silhouette_iou(a[0, c], gt_alpha[i][0, c]) for c in range(len(unseen))]
            rows[label] = {"cd": float(ch["cd"].mean()), "fscore": float(ch["fscore"].mean()),
                           "iou_unseen": float(np.mean(ious))}
        print(json.dumps({"case": name, "frames": t, "inflated_vertices": int(raw.vertices.shape[1]),
                          "mask_iou": round(mask_iou, 4), "masks": report["inputs"]["masks"][0]["source"],
                          "seconds": round(report["timings"]["total_s"], 1),
                          **{k: {m: round(v, 4) for m, v in r.items()} for k, r in rows.items()}}))


if __name__ == "__main__":
    main()
