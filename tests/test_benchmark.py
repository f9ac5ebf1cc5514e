"""The benchmark command on its quick set: outputs, static baseline, bad options."""

from __future__ import annotations

import json

import numpy as np
import pytest

from feedforward import metrics
from feedforward.data.clips import TRAIN_SEED_OFFSET
from refine import benchmark as B
from render.errors import InputError, OutputError


def test_evaluation_set_is_fixed_disjoint_and_covers_every_subset():
    configs = B.evaluation_configs()
    assert all(c.seed < TRAIN_SEED_OFFSET for c, _ in configs)
    subsets = {s for _, ss in configs for s in ss}
    assert {"held_out_shape", "held_out_motion", "sticking", "short", "long"} <= subsets
    assert all(c.frames <= 32 for c, s in configs if "short" in s)
    assert all(c.frames > 128 for c, s in configs if "long" in s)
    assert configs == B.evaluation_configs()


def test_quick_benchmark_writes_table_json_and_plot(tmp_path, capsys):
    out = tmp_path / "bench"
    rows = B.run(["static"], out, size=40, samples=2000, assets_dir=None, quick=True, quiet=True)
    assert len(rows) == 2
    table = capsys.readouterr().out
    assert "| static |" in table and "sticking" in table
    files = sorted(p.name for p in (out / "static").iterdir())
    assert len(files) == 2 and all(f.endswith(".json") for f in files)
    row = json.loads((out / "static" / files[0]).read_text())
    assert {"traj_l2", "rec_mse", "cd", "fscore", "iou_input", "iou_unseen", "psnr_unseen",
            "perceptual_unseen"} <= set(row["metrics"])
    assert (out / "plot.png").stat().st_size > 1000 and (out / "table.md").is_file()
    with pytest.raises(Exception, match="exists"):
        B.run(["static"], out, quick=True, assets_dir=None, quiet=True)


def test_static_baseline_metrics_are_the_motion_itself():
    case = B.procedural_case(*B.evaluation_configs(short_frames=6)[8], size=32)
    pred = B.static_method(case)
    result = B.evaluate(case, pred, size=32, samples=2000)
    gt = case.gt.vertices
    expected = np.linalg.norm(gt - gt[:1], axis=-1).mean()
    assert result["traj_l2"] == pytest.approx(expected, rel=1e-5)
    assert "stuck_traj_l2" in result and result["stuck_traj_l2"] > 0
    perfect = B.evaluate(case, gt.copy(), size=32, samples=2000)
    assert perfect["traj_l2"] == 0 and perfect["iou_unseen"] == 1.0 and perfect["psnr_unseen"] == 100.0
    assert perfect["cd"] < result["cd"]
    # the input view against the input masks (rendered with other samples: equal up to boundary pixels,
    # which are many at 32 px)
    assert perfect["iou_input"] > 0.75 and result["iou_input"] < perfect["iou_input"] - 0.05


def test_benchmark_runs_another_checkpoint_and_names_it(tmp_path, monkeypatch):
    from feedforward.predict import POSE_CHECKPOINT

    shipped = B.run(["raw"], tmp_path / "a", size=40, samples=2000, assets_dir=None, quick=True, quiet=True)
    other = B.run(["static", "raw"], tmp_path / "b", size=40, samples=2000, assets_dir=None, quick=True,
                  quiet=True, checkpoint=POSE_CHECKPOINT)
    assert all("checkpoint" not in r for r in shipped)
    assert [r.get("checkpoint", {}).get("path") for r in other] == [None, str(POSE_CHECKPOINT)] * 2
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert len(summary["checkpoint"]["sha256"]) == 16
    assert [r["metrics"]["rec_mse"] for r in shipped] != [r["metrics"]["rec_mse"] for r in other[1::2]]
    # the choice is for that run only: the next run without one is the shipped network again
    again = B.run(["raw"], tmp_path / "d", size=40, samples=2000, assets_dir=None, quick=True, quiet=True)
    assert [r["metrics"] for r in again] == [r["metrics"] for r in shipped]
    # a missing checkpoint is refused before any case is built
    def no_cases(*args, **kwargs):
        raise AssertionError("cases were built")

    monkeypatch.setattr(B, "cases", no_cases)
    with pytest.raises(InputError, match="checkpoint not found"):
        B.run(["raw"], tmp_path / "c", quick=True, assets_dir=None, quiet=True, checkpoint=tmp_path / "no.safetensors")


def test_unknown_method_is_refused(tmp_path):
    with pytest.raises(InputError, match="unknown method"):
        B.run(["magic"], tmp_path / "x", quick=True, assets_dir=None, quiet=True)
    assert metrics.CHAMFER_SAMPLES == 50_000


@pytest.mark.parametrize("argv,message", [
    (["--methods", ""], "no method given"),
    (["--methods", " , "], "no method given"),
    (["--samples", "-1"], "samples"),
    (["--assets", "/no/such/folder"], "--assets folder not found"),
])
def test_bad_options_are_one_line_errors(tmp_path, capsys, argv, message):
    from render.console import run_cli

    assert run_cli(B.main, argv + ["--out", str(tmp_path / "b"), "--quick", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and "\n" not in err, err
    assert not (tmp_path / "b").exists()


def test_refine_variants_are_valid_configs():
    """Every refinement variant of the benchmark names real RefineConfig fields with valid values."""
    from refine.optimize import RefineConfig

    variants = {name: m.overrides for name, m in B.METHODS.items() if hasattr(m, "overrides")}
    assert {"refined", "refined_euclidean", "refined_lr_x4"} <= set(variants)
    for name, overrides in variants.items():
        cfg = RefineConfig(**overrides)
        assert all(getattr(cfg, k) == v for k, v in overrides.items()), name
    # crease 20 is the default since 2026-12-15; the variants measured before it keep the plain graph
    assert RefineConfig().crease == 20.0 and variants["refined"] == {}
    # variants measured from the current default (the flow term, the start's depth and its parts, 2026-12-21) add only
    # their own settings
    current = {"refined", "refined_flow003", "refined_flow01", "refined_flow03", "refined_flow1", "refined_start_depth",
               "refined_start_swing"}
    for name in current:
        assert set(variants[name]) <= {"w_flow", "start_depth", "start_swing"}, name
    creased = current | {"refined_crease20", "refined_pixel1_first_crease20", "refined_crease10_both",
                         "refined_color_boundary"}
    for name, overrides in variants.items():
        if name not in creased:
            assert overrides.get("crease") == 0.0, name
    # the colour render's edge derivative is off by default since 2026-12-20; every variant was measured with it
    assert RefineConfig().color_boundary is False
    for name, overrides in variants.items():
        assert name in current or overrides.get("color_boundary") is True, name


def test_refine_method_improves_the_input_view_on_a_quick_case():
    """The benchmark's refinement method runs on a case and its renders match the input view better than raw."""
    from feedforward.metrics import silhouette_iou
    from render.camera import default_camera
    from render.renderer import RenderConfig, Renderer

    name, build = B.cases(48, None, quick=True, only=["hexapod"])[0]
    case = build()
    raw = B.raw_method(case)
    refined = B.refine_method({"iters": 30, "size": 48, "nodes": 32, "curriculum": 0.0})(case)
    assert refined.shape == raw.shape and np.array_equal(refined[0], case.gt.vertices[0])
    renderer = Renderer(case.gt.faces, case.gt.colors, RenderConfig(spp=4))
    cam = default_camera(48, 48)
    iou = lambda v: np.mean([silhouette_iou(renderer.render_numpy(v[t], cam, seed=t)[1][0, 0], case.masks[t])
                             for t in range(1, len(v))])
    assert iou(refined) > iou(raw)
    row = B.evaluate(case, refined, 48, 2000)
    assert 0 <= row["edge_distortion"] < 1 and "stuck_traj_l2" not in row
    with pytest.raises(InputError):
        B.cases(48, None, quick=True, only=["no-such-case"])


def test_an_output_folder_holding_the_checkpoint_is_refused(tmp_path):
    out = tmp_path / "bench"
    out.mkdir()
    checkpoint = out / "net.safetensors"
    checkpoint.write_bytes(b"weights")
    with pytest.raises(OutputError, match="holds the input"):
        B.run(["static"], out, quick=True, assets_dir=None, quiet=True, overwrite=True, checkpoint=checkpoint)
    assert checkpoint.read_bytes() == b"weights"


def test_shaded_input_draws_the_input_view_lit_and_keeps_the_masks(tmp_path):
    """--shaded-input: every input frame darker where the surface faces away from the light and tinted
    warm, the background black, the masks unchanged; the run records it."""
    name, build = B.cases(32, None, quick=True)[0]
    case, plain = build(), build()
    B.shade_input(case)
    assert case.video.shape == plain.video.shape and np.array_equal(case.masks, plain.masks)
    near = plain.masks > 0.01  # the object and (sample patterns differ at its edges) two pixels around it
    for axis in (1, 2):
        near = near | np.roll(near, 1, axis) | np.roll(near, -1, axis) | np.roll(near, 2, axis) | np.roll(near, -2, axis)
    assert np.all(case.video[~near] == 0)
    ratio = case.video[plain.masks > 0.99].sum(0) / plain.video[plain.masks > 0.99].sum(0)  # per channel
    assert 0.3 < ratio[0] < 0.95 and ratio[2] < 0.75 * ratio[0]  # darker, and the blue cut by the warm gain
    assert case.config["input_shading"] == {"ambient": 0.3, "gain": [1.0, 0.85, 0.7]}
    out = tmp_path / "bench"
    assert B.main(["--quick", "--shaded-input", "--methods", "static", "--cases", name, "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["input"] == "shaded" and summary["rows"][0]["config"]["input_shading"]["ambient"] == 0.3


def test_an_output_folder_holding_the_checkpoints_dinov2_weights_is_refused(tmp_path):
    """A checkpoint with a frozen DINOv2 encoder reads the user's weights named in its config: those are
    inputs too, in refine and in the benchmark; the checkpoint alone where its metadata is unreadable."""
    import json

    from safetensors.torch import save_file

    from feedforward.checkpoint import checkpoint_files
    from refine.pipeline import CommandConfig, run

    out = tmp_path / "out"
    out.mkdir()
    weights = out / "dinov2.pth"
    weights.write_bytes(b"dinov2")
    checkpoint = tmp_path / "net.safetensors"
    save_file({}, str(checkpoint), metadata={"config": json.dumps({"dinov2_path": str(weights)})})
    assert checkpoint_files(checkpoint) == [str(checkpoint), str(weights)]
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a checkpoint")
    assert checkpoint_files(garbage) == [str(garbage)]
    with pytest.raises(OutputError, match="holds the input"):
        B.run(["static"], out, quick=True, assets_dir=None, quiet=True, overwrite=True, checkpoint=checkpoint)
    with pytest.raises(OutputError, match="holds the input"):
        run([str(tmp_path / "clip.mp4")], None, CommandConfig(out=str(out), overwrite=True, checkpoint=str(checkpoint)))
    assert weights.read_bytes() == b"dinov2"
