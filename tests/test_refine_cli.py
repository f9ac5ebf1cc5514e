"""The ``refine`` command end to end on a tiny case, its exports, ``refine compare`` and every bad-input path."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from refine.cli import compare, main
from refine.pipeline import estimate_memory_gb, read_pc2
from render.camera import Camera, default_camera, save_cameras
from render.console import run_cli
from render.io.export import load_npz
from render.io.mesh import load_mesh
from render.io.video import write_video

SIZE = 48


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A coloured sphere in arbitrary units and position (the mesh), and a 4-frame video of it moving."""
    root = tmp_path_factory.mktemp("tiny")
    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    v = np.asarray(m.vertices, np.float32)
    colors = np.clip(0.5 + 0.5 * v, 0, 1)
    offset = np.array([3.0, -2.0, 5.0], np.float32)
    scale = 7.0
    mesh = trimesh.Trimesh(v * scale + offset, m.faces, vertex_colors=(colors * 255).astype(np.uint8), process=False)
    mesh.export(root / "ball.ply")
    from render.renderer import RenderConfig, Renderer

    renderer = Renderer(np.asarray(m.faces, np.int32), colors.astype(np.float32), RenderConfig(spp=4))
    # normalised space: extent 2 -> 1, so radius 0.5
    frames = np.stack([v * 0.5 + [0.03 * t, 0.0, 0.0] for t in range(4)]).astype(np.float32)
    rgb, _ = renderer.render_numpy(frames, default_camera(SIZE, SIZE), seed=0)
    write_video(root / "ball.mp4", rgb[:, 0], 12.0)
    return root


def _run(argv):
    return run_cli(main, argv)


def test_refine_end_to_end_with_every_export(tiny, tmp_path, monkeypatch):
    import feedforward.predict as P

    seen = []  # the correction gets the input view's own masks, of its frames' size

    def spy(frames, vertices, faces, positions, camera, config, masks=None):
        seen.append((np.shape(frames), np.shape(masks), float(np.max(masks))))
        return correct(frames, vertices, faces, positions, camera, config, masks)

    correct = P.correct_poses
    monkeypatch.setattr(P, "correct_poses", spy)
    out = tmp_path / "out"
    rc = _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "2",
               "--size", "32", "--decode-size", str(SIZE), "--nodes", "8", "--quiet", "--export-obj", "--export-pc2"])
    assert rc == 0
    for name in ("raw.npz", "refined.npz", "raw.glb", "refined.glb", "compare.mp4", "report.json", "report.md",
                 "loss.png", "raw.pc2", "refined.pc2", "obj/frame_0000.obj"):
        assert (out / name).is_file(), name
    mesh = load_mesh(tiny / "ball.ply")
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == 4 and report["refine"]["iters"] == 2
    assert report["refine"]["regularized_frames_used"] == 0  # auto: a short clip
    assert len(report["refinement"]["history"]) == 2
    assert report["command"]["pose_correction"] == "auto" and report["pose_correction"]["frames"] == 3  # it ran
    assert len(seen) == 1 and seen[0][1] == seen[0][0][:3] and seen[0][2] > 0.5
    assert set(report["metrics"]) == {"raw", "refined"}
    for name in ("raw", "refined"):
        seq = load_npz(out / f"{name}.npz")
        assert seq.vertices.shape == (4, mesh.num_vertices, 3) and seq.fps == pytest.approx(12.0)
        assert np.array_equal(seq.vertices[0], mesh.vertices)  # frame 0 is the reference, in its own units
        assert np.array_equal(seq.faces, mesh.faces)
        # the outputs stay in the mesh's coordinates (centre near (3, -2, 5), radius 7)
        assert np.abs(seq.vertices.mean(axis=1) - [3, -2, 5]).max() < 1.5
        from render.io.gltf import load_animation

        glb = load_animation(out / f"{name}.glb", fps=12.0)
        assert np.abs(glb.vertices[:4] - seq.vertices).max() < 1e-3 * 14
        assert np.allclose(read_pc2(out / f"{name}.pc2"), seq.vertices)
    obj = trimesh.load(out / "obj" / "frame_0003.obj", process=False)
    assert np.allclose(obj.vertices, load_npz(out / "refined.npz").vertices[3], atol=1e-5)
    # the existing output is kept without --overwrite
    assert _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "0"]) == 2
    assert (out / "refined.npz").is_file()

    result = compare([str(out)])
    assert [e["name"].split(":")[-1] for e in result["entries"]] == ["raw", "refined"]
    assert result["mean_distance"] >= 0


def test_a_mesh_file_split_at_seams_keeps_its_seams_closed(tiny, tmp_path):
    """The sphere stored as separate triangles (as flat-shaded or UV-seamed files are): the outputs keep the
    file's 960 vertices, the duplicates of each of the 162 points move together, and the report says so."""
    m = trimesh.load(tiny / "ball.ply", process=False)
    soup = trimesh.Trimesh(np.asarray(m.vertices)[m.faces].reshape(-1, 3), np.arange(3 * len(m.faces)).reshape(-1, 3),
                           vertex_colors=np.asarray(m.visual.vertex_colors)[m.faces].reshape(-1, 4), process=False)
    soup.export(tmp_path / "soup.ply")
    out = tmp_path / "out"
    assert _run([str(tiny / "ball.mp4"), "--mesh", str(tmp_path / "soup.ply"), "--out", str(out), "--iters", "2",
                 "--size", "32", "--decode-size", str(SIZE), "--nodes", "8", "--quiet", "--no-compare-video"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert (report["vertices"], report["points"]) == (960, 162)
    assert "960 vertices on 162 points" in (out / "report.md").read_text()
    mesh = load_mesh(tmp_path / "soup.ply")
    same = np.all(mesh.vertices[:, None] == mesh.vertices[None], axis=-1)  # [V, V] duplicates in the file
    for name in ("raw", "refined"):
        v = load_npz(out / f"{name}.npz").vertices
        assert v.shape == (4, 960, 3) and np.array_equal(v[0], mesh.vertices)
        i, j = np.nonzero(same)
        assert np.array_equal(v[:, i], v[:, j])  # no cracks in any frame


def test_escalation_is_reported(tiny, tmp_path):
    out = tmp_path / "out"
    rc = _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "2",
               "--size", "32", "--decode-size", str(SIZE), "--nodes", "8", "--quiet", "--escalate-iou", "1.0",
               "--start", "auto"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    stages = report["refinement"]["stages"]
    assert len(stages) == 2 and stages[1]["keyframe_every"] == 4 and stages[0]["kept"] != stages[1]["kept"]
    assert len(report["refinement"]["history"]) == (4 if stages[1]["kept"] else 2)
    assert "Escalation: the input-view IoU" in (out / "report.md").read_text()
    start = report["refinement"]["start"]  # RefineConfig.start = auto: judged on the input view, reported
    assert start["start"] in ("raw", "static") and 0 <= start["raw_iou"] <= 1 and 0 <= start["static_iou"] <= 1
    assert f"Start: the {start['start']} frames" in (out / "report.md").read_text()


def _start_reported(tiny, tmp_path, flag: str) -> tuple[dict, str]:
    """A short refinement with a start option ``flag``: report.json's start and report.md's text."""
    out = tmp_path / "out"
    assert _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "2",
                 "--size", "32", "--decode-size", str(SIZE), "--nodes", "8", "--quiet", "--no-compare-video",
                 flag]) == 0
    return json.loads((out / "report.json").read_text())["refinement"]["start"], (out / "report.md").read_text()


def test_start_depth_is_reported(tiny, tmp_path):
    start, text = _start_reported(tiny, tmp_path, "--start-depth")
    depth = start["depth"]
    assert depth["frames"] == 3 and 0 <= depth["frames_moved"] <= 3 and depth["mean_abs"] >= 0
    assert f"Start's depth: {depth['frames_moved']} of 3 frames" in text


def test_start_swing_is_reported(tiny, tmp_path):
    start, text = _start_reported(tiny, tmp_path, "--start-swing")
    swing = start["swing"]
    assert swing["frames"] == 3 and 0 <= swing["frames_moved"] <= 3 and swing["parts"] >= 0 and swing["seconds"] >= 0
    assert f"Start's parts: {swing['swings']} swings of {swing['parts']} parts" in text


def test_fast_mode_and_reproducibility(tiny, tmp_path):
    args = [str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--decode-size", str(SIZE),
            "--quiet", "--no-compare-video"]
    assert _run(args + ["--iters", "0", "--out", str(tmp_path / "a")]) == 0
    assert _run(args + ["--iters", "0", "--out", str(tmp_path / "b")]) == 0
    assert not (tmp_path / "a" / "refined.npz").exists() and not (tmp_path / "a" / "compare.mp4").exists()
    a, b = load_npz(tmp_path / "a" / "raw.npz"), load_npz(tmp_path / "b" / "raw.npz")
    assert np.array_equal(a.vertices, b.vertices)  # seeded
    # the fast mode's frames are the shipped network's, which moves the mesh (not the static baseline)
    assert np.abs(a.vertices[1:] - a.vertices[:1]).max() > 1e-4
    assert json.loads((tmp_path / "a" / "report.json").read_text())["checkpoint"].endswith("motion_rigid.safetensors")
    result = compare([str(tmp_path / "a"), str(tmp_path / "b")])
    assert result["mean_distance"] == 0
    with pytest.raises(Exception):
        compare([str(tmp_path / "a")])  # no refined result to compare with
    # refinement is seeded and (by default, --deterministic) bitwise reproducible; another seed differs;
    # --no-deterministic agrees to the last bits (its multithreaded gradient sums vary: ~1e-7 of 14)
    for name, seed, extra in (("c", "0", []), ("d", "0", []), ("e", "5", []), ("f", "0", ["--no-deterministic"])):
        assert _run(args + ["--iters", "3", "--size", "32", "--nodes", "8", "--seed", seed,
                            "--out", str(tmp_path / name)] + extra) == 0
    c, d, e, f = (load_npz(tmp_path / n / "refined.npz").vertices for n in "cdef")
    assert np.array_equal(c, d) and np.abs(c - e).max() > 1e-3
    assert np.abs(c - f).max() < 1e-5 * 14
    report = json.loads((tmp_path / "f" / "report.json").read_text())
    assert json.dumps(report).count('"deterministic": false') == 1  # the setting is reported


def test_one_frame_video(tiny, tmp_path):
    from PIL import Image

    folder = tmp_path / "frames"
    folder.mkdir()
    import av  # noqa: F401  (decoding the mp4's first frame through the project's reader)
    from render.io.video import read_video

    first = read_video(tiny / "ball.mp4").frames[0]
    Image.fromarray((first * 255).astype(np.uint8)).save(folder / "0.png")
    out = tmp_path / "one"
    assert _run([str(folder), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "3", "--quiet",
                 "--decode-size", str(SIZE), "--size", "32"]) == 0
    seq = load_npz(out / "refined.npz")
    assert seq.vertices.shape[0] == 1


def test_auto_alignment_fits_a_mesh_that_does_not_sit_where_the_video_shows_it(tiny, tmp_path):
    mesh = load_mesh(tiny / "ball.ply")
    centre = mesh.vertices.mean(axis=0)
    shift = np.array([6.0, 2.0, 0.0])  # the camera looks past the ball: in its view the mesh sits off the video's
    cam = Camera(position=tuple(centre + shift + [0, 0, 2.2 * 14]), target=tuple(centre + shift), width=SIZE,
                 height=SIZE)
    save_cameras(tmp_path / "cam.json", [cam])
    reports = {}
    for mode in ("auto", "off"):
        out = tmp_path / mode
        assert _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--camera", str(tmp_path / "cam.json"),
                     "--out", str(out), "--iters", "0", "--quiet", "--no-compare-video", "--align", mode]) == 0
        reports[mode] = json.loads((out / "report.json").read_text())["alignment"]
    auto = reports["auto"]
    assert auto["iou_before"] < 0.6 and auto["applied"] and auto["iou_after"] > 0.85, auto
    assert reports["off"] == {"mode": "off", "applied": False}


def test_camera_file_and_multiview(tiny, tmp_path):
    mesh = load_mesh(tiny / "ball.ply")
    centre = mesh.vertices.mean(axis=0)
    # the default camera expressed in the mesh's units: distance 2.2 in the normalised space = 2.2 * 14
    cam = Camera(position=tuple(centre + [0, 0, 2.2 * 14]), target=tuple(centre), width=SIZE, height=SIZE)
    save_cameras(tmp_path / "cam.json", [cam])
    out = tmp_path / "cam"
    assert _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--camera", str(tmp_path / "cam.json"),
                 "--out", str(out), "--iters", "2", "--size", "32", "--quiet", "--no-compare-video"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["alignment"]["iou_before"] > 0.8  # the camera maps the mesh onto the video
    save_cameras(tmp_path / "cams.json", [cam, cam])
    out2 = tmp_path / "multi"
    assert _run([str(tiny / "ball.mp4"), str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--camera",
                 str(tmp_path / "cams.json"), "--out", str(out2), "--iters", "2", "--size", "32", "--quiet",
                 "--no-compare-video"]) == 0
    assert len(json.loads((out2 / "report.json").read_text())["cameras"]) == 2


def test_retarget_fast_mode_skips_the_pose_correction_by_default(tiny, tmp_path):
    """--pose-correction auto matches the mesh's own points in the video: with another object (--mode
    retarget) it does not run; --pose-correction off leaves the network's output alone."""
    for extra, name in (["--mode", "retarget"], "retarget"), (["--pose-correction", "off"], "off"):
        out = tmp_path / name
        assert _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "0",
                     "--decode-size", str(SIZE), "--quiet", "--no-compare-video", *extra]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["pose_correction"] is None and report["pose_settings"] is None


def test_pose_depth_reaches_the_pose_correction(tiny, tmp_path):
    """--pose-depth turns on the correction's depth fit (off by default); the report records the settings."""
    for extra, depth in ([], False), (["--pose-depth"], True):
        out = tmp_path / str(depth)
        assert _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "0",
                     "--decode-size", str(SIZE), "--quiet", "--no-compare-video", *extra]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["pose_settings"]["depth"] is depth
        assert depth or report["pose_correction"]["frames_depth"] == 0


def test_decode_all_decodes_every_vertex(tiny, tmp_path, monkeypatch):
    """By default a mesh of at least INTERPOLATE_MIN_VERTICES vertices (here lowered to the ball's 162) has about
    half of them interpolated; --decode-all decodes every one; the report says how many were decoded."""
    import feedforward.predict as P

    monkeypatch.setattr(P, "INTERPOLATE_MIN_VERTICES", 100)
    for extra, name in ([], "split"), (["--decode-all"], "all"):
        out = tmp_path / name
        assert _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "0",
                     "--decode-size", str(SIZE), "--quiet", "--no-compare-video", *extra]) == 0
        decoding = json.loads((out / "report.json").read_text())["decoding"]
        assert decoding["vertices"] == 162
        assert decoding["decoded"] == 162 if extra else 60 < decoding["decoded"] < 110


BAD = [
    (["missing.mp4", "--mesh", "{mesh}"], "video not found"),
    (["{video}", "--mesh", "missing.ply"], "mesh file not found"),
    (["{video}", "--mesh", "{corrupt}"], "cannot read mesh"),
    (["{corrupt}", "--mesh", "{mesh}"], ""),
    (["{video}", "--mesh", "{mesh}", "--iters", "-3"], "iters"),
    (["{video}", "--mesh", "{mesh}", "--size", "100000"], "size"),
    (["{video}", "--mesh", "{mesh}", "--w-arap", "nan"], "w_arap"),
    (["{video}", "--mesh", "{mesh}", "--align", "sideways"], "align"),
    (["{video}", "--mesh", "{mesh}", "--mode", "dance"], "mode"),
    (["{video}", "--mesh", "{mesh}", "--mode", "retarget", "--pose-correction", "on"], "another object"),
    (["{video}", "--mesh", "{mesh}", "--pose-correction", "sometimes"], "pose-correction must be auto, on or off"),
    (["{video}", "--mesh", "{mesh}", "--pose-correction", "off", "--pose-depth"], "pose-depth is part of the pose"),
    (["{video}", "--mesh", "{mesh}", "--mode", "retarget", "--pose-depth"], "pose-depth is part of the pose"),
    (["{video}", "--mesh", "{mesh}", "--fps", "-1"], "fps"),
    (["{video}", "--mesh", "{mesh}", "--camera", "{corrupt}"], "camera"),
    (["{video}", "--mesh", "{mesh}", "--camera", "{far_cam}"], "under a pixel"),  # once a traceback in alignment
    (["{video}", "--mesh", "{mesh}", "--camera", "{away_cam}", "--align", "off"], "sees none of the mesh"),
    (["{video}", "--mesh", "{mesh}", "--curriculum", "2"], "curriculum"),
    (["{video}", "{video}", "--mesh", "{mesh}"], "camera"),
    (["{video}", "--mesh", "{mesh}", "--max-frames", "2"], "more than --max-frames"),
    (["{video}", "--mesh", "{mesh}", "--max-memory-gb", "0.0001"], "GB"),
    (["{video}", "--mesh", "{mesh}", "--checkpoint", "{corrupt}"], ""),
    (["{video}", "--mesh", "{mesh}", "--perceptual", "alexnet"], "perceptual"),
    (["{video}", "--mesh", "{mesh}", "--silhouette-blur", "a,b"], "silhouette_blur"),
    (["{video}", "--mesh", "{mesh}", "--no-such-option"], "unrecognized"),
    (["{black}", "--mesh", "{mesh}"], "empty foreground"),
    (["{grey}", "--mesh", "{mesh}", "--masks", "video"], "covers 100.0% of the frame"),  # once the object, all of it
    (["{video}", "--mesh", "{nan_mesh}"], ""),
    (["{video}", "--mesh", "{flat}"], "zero area"),
    (["{video}", "--mesh", "{mesh}", "--anchor", "foo"], "anchor"),
    (["{video}", "--mesh", "{mesh}", "--check-every", "0"], "check_every"),
    (["{video}", "--mesh", "{mesh}", "--seed", "-1"], "seed"),
    (["{video}", "--mesh", "{mesh}", "--node-neighbors", "1000"], "node_neighbors"),
    (["{video}", "--mesh", "{mesh}", "--nodes", "100000"], "nodes"),
    (["compare", "{missing_dir}"], "not found"),
    (["compare", "{tmp}"], "report.json"),
    (["compare", "{not_a_report}"], "not a refine report"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[" ".join(a)[:40] for a, _ in BAD])
def test_bad_input_one_line_and_exit_2(tiny, tmp_path, capsys, argv, message):
    corrupt = tmp_path / "corrupt.ply"
    corrupt.write_bytes(b"ply\nformat nonsense\n\x00\x01")
    black = tmp_path / "black"
    black.mkdir()
    from PIL import Image

    Image.fromarray(np.zeros((SIZE, SIZE, 3), np.uint8)).save(black / "0.png")
    grey = tmp_path / "grey"
    grey.mkdir()
    for i in range(2):
        Image.fromarray(np.full((SIZE, SIZE, 3), 128, np.uint8)).save(grey / f"{i}.png")
    nan_mesh = tmp_path / "nan.obj"
    nan_mesh.write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    flat = tmp_path / "flat.obj"  # one triangle on a line
    flat.write_text("v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\n")
    centre = load_mesh(tiny / "ball.ply").vertices.mean(axis=0)
    far_cam, away_cam = tmp_path / "far.json", tmp_path / "away.json"
    save_cameras(far_cam, [Camera(position=tuple(centre + [0, 0, 1e9]), target=tuple(centre), width=SIZE, height=SIZE)])
    save_cameras(away_cam, [Camera(position=tuple(centre + [0, 0, 30.8]), target=tuple(centre + [0, 0, 60]),
                                   width=SIZE, height=SIZE)])  # the default camera's place, looking away
    not_a_report = tmp_path / "other"
    not_a_report.mkdir()
    (not_a_report / "report.json").write_text('{"frames": 3}')
    values = {"mesh": tiny / "ball.ply", "video": tiny / "ball.mp4", "corrupt": corrupt, "black": black,
              "nan_mesh": nan_mesh, "missing_dir": tmp_path / "nope", "tmp": tmp_path, "flat": flat,
              "not_a_report": not_a_report, "far_cam": far_cam, "away_cam": away_cam, "grey": grey}
    args = [a.format(**values) for a in argv]
    out = tmp_path / "out"
    if args[0] != "compare":
        args += ["--out", str(out), "--quiet", "--decode-size", str(SIZE), "--iters", "2"] if "--iters" not in args else \
            ["--out", str(out), "--quiet", "--decode-size", str(SIZE)]
    capsys.readouterr()
    assert _run(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err, err
    assert message.lower() in err.lower()
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]  # no partial output


def test_an_output_folder_holding_an_input_is_refused_before_any_work(tiny, tmp_path, capsys, monkeypatch):
    """--overwrite replaces OUT: an OUT that holds the video, the mesh or the camera file would delete it."""
    folder = tmp_path / "job"
    folder.mkdir()
    video, mesh = folder / "ball.mp4", folder / "ball.ply"
    video.write_bytes((tiny / "ball.mp4").read_bytes())
    mesh.write_bytes((tiny / "ball.ply").read_bytes())
    from refine import pipeline

    monkeypatch.setattr(pipeline, "load_inputs", lambda *a, **k: pytest.fail("the inputs were read"))
    for argv in ([str(video), "--mesh", str(tiny / "ball.ply"), "--out", str(folder)],
                 [str(tiny / "ball.mp4"), "--mesh", str(mesh), "--out", str(folder)],
                 [str(tiny / "ball.mp4"), "--mesh", str(mesh), "--out", str(mesh)]):
        capsys.readouterr()
        assert _run(argv + ["--overwrite", "--quiet", "--iters", "0"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and "\n" not in err and ("holds the input" in err or "not a folder" in err), err
    assert video.read_bytes() == (tiny / "ball.mp4").read_bytes() and mesh.is_file()
    # an output folder beside the inputs is fine
    monkeypatch.undo()
    assert _run([str(video), "--mesh", str(mesh), "--out", str(folder / "out"), "--iters", "0", "--quiet",
                 "--decode-size", str(SIZE), "--no-compare-video"]) == 0


def test_compare_json_never_lands_in_a_compared_output(tiny, tmp_path, capsys):
    out = tmp_path / "fast"
    assert _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "0",
                 "--quiet", "--decode-size", str(SIZE), "--no-compare-video"]) == 0
    report = (out / "report.json").read_bytes()
    for target, message in ((out / "report.json", "would replace a file"), (tmp_path, "is a folder"),
                            (tmp_path / "nope" / "c.json", "does not exist")):
        capsys.readouterr()
        assert _run(["compare", str(out), str(out), "--json", str(target)]) == 2
        captured = capsys.readouterr()
        assert captured.err.strip().startswith("error:") and message in captured.err and "\n" not in captured.err.strip()
        assert not captured.out  # refused before the table
    assert (out / "report.json").read_bytes() == report
    assert _run(["compare", str(out), str(out), "--json", str(tmp_path / "c.json")]) == 0
    assert json.loads((tmp_path / "c.json").read_text())["mean_distance"] == 0.0
    assert _run(["compare", str(out), str(out), "--json", str(out / "compare.json")]) == 0  # a new file: fine


def test_memory_estimate_refuses_absurd_jobs():
    assert estimate_memory_gb(12, 5_000, 256, 128, 200) < 2
    assert estimate_memory_gb(1000, 200_000, 256, 128, 200) > 16
    # the regularised-only frames of long clips add their measured cost
    assert estimate_memory_gb(160, 200_000, 256, 128, 200, 16) > estimate_memory_gb(160, 200_000, 256, 128, 200) + 1.5
    # each gradient-replay helper (render.replay) adds its measured footprint, only when refining
    one = estimate_memory_gb(12, 5_000, 256, 128, 200, helpers=1) - estimate_memory_gb(12, 5_000, 256, 128, 200)
    assert one == pytest.approx(0.45 + 500 * 5_000 / 1e9)
    assert estimate_memory_gb(12, 5_000, 256, 128, 0, helpers=1) == estimate_memory_gb(12, 5_000, 256, 128, 0)


def test_the_memory_estimate_counts_the_helpers_a_refinement_starts():
    from refine.optimize import RefineConfig
    from refine.pipeline import _replay_helpers
    from render import replay
    from render.renderer import RenderConfig

    assert _replay_helpers(RefineConfig()) == replay.helper_count(RenderConfig(threads=1))  # at most 3: below 4 frames
    assert _replay_helpers(RefineConfig(replay_helpers=2)) == 2
    assert _replay_helpers(RefineConfig(replay_helpers=5, frames_per_iter=3)) == 2  # a step replays 3 frames
    for none in (RefineConfig(iters=0, replay_helpers=2), RefineConfig(mode="retarget", replay_helpers=2),
                 RefineConfig(deterministic=False, replay_helpers=2)):
        assert _replay_helpers(none) == 0


def test_help_documents_every_option():
    result = subprocess.run([sys.executable, "-m", "refine.cli", "--help"], capture_output=True, text=True,
                            cwd=Path(__file__).parents[1])
    assert result.returncode == 0
    for option in ("--iters", "--out", "--camera", "--mesh", "--overwrite", "--quiet", "--seed", "--mode",
                   "--perceptual", "--w-arap", "--align", "--export-pc2", "--max-memory-gb"):
        assert option in result.stdout
    assert "(default: 200)" in result.stdout


def test_ctrl_c_leaves_no_output(tiny, tmp_path, monkeypatch, capsys):
    from refine import optimize

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(optimize.Refiner, "refine", interrupted)
    out = tmp_path / "out"
    rc = _run([str(tiny / "ball.mp4"), "--mesh", str(tiny / "ball.ply"), "--out", str(out), "--iters", "2", "--quiet",
               "--decode-size", str(SIZE)])
    assert rc == 130 and "no output" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".out.*"))


def test_report_lists_every_escalation_attempt():
    """report.md names each attempt of the escalation (RefineConfig.escalate_attempts) and its outcome."""
    from refine.pipeline import _report_md

    first = {"keyframe_every": 0, "lr_scale": 1.0, "w_depth": 0.0, "input_iou": 0.62, "kept": False}
    stopped = {"keyframe_every": 4, "lr_scale": 4.0, "w_depth": 0.0, "input_iou": 0.49, "kept": False, "seed": 0,
               "trial": {"steps": 80, "input_iou": 0.49}, "stopped_at_trial": True}
    kept = {**stopped, "input_iou": 0.76, "kept": True, "seed": 1, "trial": {"steps": 80, "input_iou": 0.66},
            "stopped_at_trial": False}
    report = {"inputs": {"mesh": "m.ply", "videos": ["v.mp4"]}, "frames": 36, "vertices": 100, "fps": 30.0,
              "refine": {"iters": 200}, "metrics": {}, "timings": {}, "refinement": {"stages": [first, stopped, kept]}}
    text = _report_md(report)
    assert "was tried 2 time(s)" in text
    assert "- attempt 1 (seed 0): stopped after 80 steps" in text and "- attempt 2 (seed 1): reached 0.760, kept." in text
    assert "The first run was kept." not in text
    report["refinement"]["stages"] = [{**first, "kept": True}, stopped]
    assert "The first run was kept." in _report_md(report)
