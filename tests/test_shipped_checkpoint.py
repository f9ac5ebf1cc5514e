"""The shipped checkpoint: beats the static baseline on a held-out clip; windows join without jumps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from feedforward.checkpoint import load_model
from feedforward.model import MotionNetwork
from feedforward.predict import MotionPredictor


@pytest.fixture(scope="module")
def held_out_case():
    from feedforward.data.procedural import AssetConfig
    from refine.benchmark import procedural_case

    # seed 41 is in neither the benchmark (11-33) nor training (>= 1,000,000); hexapod is a held-out family
    return procedural_case(AssetConfig(41, "hexapod", "walk", 24, resolution=40, yaw_deg=30), ["held_out_shape"], 96)


def _raw_and_static(case, checkpoint, pose_correction=None):
    """Rec MSE of a checkpoint's raw prediction (the network alone, or with ``pose_correction``) and of the
    static baseline on ``case``."""
    from feedforward import metrics
    from refine.benchmark import static_method

    gt = case.gt.vertices
    predictor = MotionPredictor.from_checkpoint(checkpoint, pose_correction=pose_correction)
    raw = predictor.predict_normalized(case.video, gt[0], case.gt.faces, case.gt.colors)
    return (metrics.trajectory_errors(raw, gt)["rec_mse"], metrics.trajectory_errors(static_method(case), gt)["rec_mse"],
            predictor.model.config)


@pytest.mark.parametrize("name", ["SHIPPED_CHECKPOINT", "SHADED_CHECKPOINT", "SMALL_CHECKPOINT"])
def test_shipped_checkpoint_beats_the_static_baseline_on_a_held_out_clip(held_out_case, name):
    import feedforward.predict as P

    raw, static, _ = _raw_and_static(held_out_case, getattr(P, name))
    # the networks alone, measured: default (motion_rigid) 0.0078, motion_shaded (the default from 2026-12-18 to
    # 2026-12-20) 0.01089, motion_small 0.01098, static 0.01270
    assert raw < static, (raw, static)


def test_default_feed_forward_stage_beats_the_static_baseline_by_a_third_on_a_held_out_clip(held_out_case):
    """What the product runs by default (MotionPredictor.from_checkpoint(): the shipped network and the pose
    correction), against the static baseline on the held-out hexapod walk."""
    import feedforward.predict as P

    assert P.SHIPPED_CHECKPOINT == P.RIGID_CHECKPOINT and P.DEFAULT_POSE_CORRECTION is not None  # since 2026-12-20
    assert P.MotionPredictor.from_checkpoint().pose_correction is P.DEFAULT_POSE_CORRECTION
    raw, static, _ = _raw_and_static(held_out_case, P.SHIPPED_CHECKPOINT, P.DEFAULT_POSE_CORRECTION)
    assert raw < 0.7 * static, (raw, static)  # measured: 0.00773 against 0.01270 (the network alone 0.00777)


def test_pose_checkpoint_beats_the_static_baseline_by_a_fifth_on_a_held_out_clip(held_out_case):
    from feedforward.predict import POSE_CHECKPOINT

    raw, static, config = _raw_and_static(held_out_case, POSE_CHECKPOINT)
    assert config.global_motion and config.silhouette_moments
    assert raw < 0.8 * static, (raw, static)  # measured: 0.0081 against 0.0127 (docs/network.md)


def test_rigid_loss_checkpoint_beats_the_static_baseline_by_a_fifth_on_a_held_out_clip(held_out_case):
    from feedforward.predict import RIGID_CHECKPOINT

    raw, static, config = _raw_and_static(held_out_case, RIGID_CHECKPOINT)
    assert config.global_motion and config.silhouette_moments and not config.pose_depth
    assert raw < 0.8 * static, (raw, static)  # measured: 0.0078 against 0.0127 (docs/network.md)


def test_shaded_checkpoint_beats_the_static_baseline_and_the_unlit_trained_one_on_a_shaded_held_out_clip(held_out_case):
    """The checkpoint trained with shading augmentation, on the held-out clip drawn with the benchmark's
    Lambertian light: below the static baseline and below motion_small (the same recipe trained on unlit renders)."""
    from copy import deepcopy

    from feedforward.predict import SHADED_CHECKPOINT, SMALL_CHECKPOINT
    from refine.benchmark import shade_input

    case = deepcopy(held_out_case)
    shade_input(case)
    raw, static, _ = _raw_and_static(case, SHADED_CHECKPOINT)
    unlit_trained, _, _ = _raw_and_static(case, SMALL_CHECKPOINT)
    assert raw < static and raw < unlit_trained, (raw, static, unlit_trained)  # measured: 0.0112, 0.0127, 0.0114


def test_trained_windows_join_without_jumps(held_out_case):
    from feedforward.predict import SHIPPED_CHECKPOINT

    model, _ = load_model(SHIPPED_CHECKPOINT)
    case = held_out_case
    args = (case.video, case.gt.vertices[0], case.gt.faces, case.gt.colors)
    whole = MotionPredictor(model).predict_normalized(*args)
    windowed_model = MotionNetwork(replace(model.config, window=9, window_stride=8))
    windowed_model.load_state_dict(model.state_dict())
    windowed = MotionPredictor(windowed_model).predict_normalized(*args)  # seams after frames 8 and 16
    step = np.linalg.norm(np.diff(windowed, axis=0), axis=-1).mean(axis=1)  # [T - 1]
    seams = step[[7, 15]]  # frame 8 -> 9 and 16 -> 17 cross a seam
    inside = np.delete(step, [7, 15])
    assert seams.max() < 3 * np.median(inside) + 1e-3, (seams, np.median(inside))
    motion = np.linalg.norm(whole - whole[:1], axis=-1).mean()
    assert np.linalg.norm(windowed - whole, axis=-1).mean() < 0.5 * motion + 1e-4


def test_documented_commands_reproduce_the_shipped_checkpoints():
    """docs/network.md's `mesh4d-train ... && cp OUT/best.safetensors CKPT` blocks give the network and the
    training settings stored in each shipped checkpoint (so the documented command is the one that made it)."""
    import re
    import shlex
    from dataclasses import asdict
    from pathlib import Path

    from feedforward import train as T
    from feedforward.checkpoint import read_metadata
    from feedforward.model import NetworkConfig

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "network.md").read_text()
    # a block ends at its fence: one without a `cp` line (a run not shipped) is skipped
    blocks = re.findall(r"```sh\n(\.venv/bin/mesh4d-train (?:(?!```).)*?)\ncp (\S+) (\S+)\n```", doc, re.S)
    shipped = {Path(dst).name for _, _, dst in blocks}
    assert {"motion_small.safetensors", "motion_pose.safetensors", "motion_shaded.safetensors",
            "motion_rigid.safetensors"} <= shipped, shipped
    for command, src, dst in blocks:
        config = T.config_from_args(shlex.split(command.replace("\\\n", " "))[1:])
        assert src == f"{config.out}/best.safetensors", (src, config.out)
        stored = read_metadata(root / dst)["extra"]["train"]
        assert NetworkConfig.from_dict(stored.pop("network")) == config.network, dst
        settings = asdict(config)
        differ = {k: (settings[k], v) for k, v in stored.items()
                  if k not in ("out", "resume") and k in settings and settings[k] != (tuple(v) if isinstance(v, list) else v)}
        assert not differ, (dst, differ)


def test_pose_correction_lowers_the_rigid_checkpoints_error_on_a_turning_held_out_clip():
    """The winged gallop (a held-out motion; seed 41 is not a benchmark case) turns as it runs, which the
    network hardly reads (docs/network.md, "Pose correction"); the correction takes up part of it."""
    from feedforward import metrics
    from feedforward.data.procedural import AssetConfig
    from feedforward.pose import PoseCorrection
    from feedforward.predict import RIGID_CHECKPOINT
    from refine.benchmark import procedural_case, static_method

    case = procedural_case(AssetConfig(41, "winged", "gallop", 24, resolution=40, yaw_deg=30), ["held_out_motion"], 96)
    gt = case.gt.vertices
    error = lambda pred: metrics.trajectory_errors(pred, gt)["rec_mse"]
    plain = MotionPredictor.from_checkpoint(RIGID_CHECKPOINT, pose_correction=None)
    corrected = MotionPredictor(plain.model, pose_correction=PoseCorrection())
    args = (case.video, gt[0], case.gt.faces, case.gt.colors)
    raw, fixed = error(plain.predict_normalized(*args)), error(corrected.predict_normalized(*args))
    # measured: 0.00344 corrected, 0.00450 without, static 0.00626
    assert fixed < 0.85 * raw and fixed < 0.6 * error(static_method(case)), (fixed, raw)
    assert corrected.pose_report["frames_corrected"] > 10
