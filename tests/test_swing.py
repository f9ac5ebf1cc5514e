"""Swung parts in the refinement's start (refine/swing.py): the parts of the graph's tree, the swing, the search
and the start step of the refiner, on a rendered body with a stick beside it (two separate parts)."""

import numpy as np
import pytest
import trimesh

from refine import swing as S
from refine.graph import graph_weights
from refine.optimize import RefineConfig, Refiner, View, scaled_camera
from render.camera import default_camera
from render.errors import InputError
from render.renderer import RenderConfig, Renderer

SIZE = 64
TOP = np.array([0.0, -0.22, 0.0])
"""The stick's top, where it turns in the test's true motion."""


def _body_and_stick():
    """A ball (radius 0.25) and a stick hanging just below it, not joined (as a stuck part): vertices, faces,
    colours (the ball light, the stick dark) and which vertices are the stick's."""
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.25)
    stick = trimesh.creation.box((0.06, 0.3, 0.06))
    stick = stick.subdivide().subdivide()
    sv = np.asarray(stick.vertices) + TOP + [0.0, -0.16, 0.0]
    v = np.concatenate([np.asarray(ball.vertices), sv])
    f = np.concatenate([np.asarray(ball.faces), np.asarray(stick.faces) + len(ball.vertices)]).astype(np.int32)
    is_stick = np.arange(len(v)) >= len(ball.vertices)
    colors = np.where(is_stick[:, None], [0.2, 0.3, 0.8], [0.9, 0.8, 0.6]).astype(np.float32)
    return v, f, colors, is_stick


def _turned(v, is_stick, degrees):
    """The stick turned about its top in the image plane of the default camera (about z)."""
    a = np.radians(degrees)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    out = v.copy()
    out[is_stick] = (v[is_stick] - TOP) @ rot.T + TOP
    return out


def _stick_part(v, f, is_stick):
    parts = S.kinematic_parts(v, f, graph_weights(v, f, 16, 4, crease=20.0), crease=20.0)
    full = [p for p in parts if set(p.members[p.weight > 0.99]) >= set(np.flatnonzero(is_stick))]
    return parts, full


def test_the_stick_is_a_part_and_the_ball_is_not_in_it():
    v, f, _, is_stick = _body_and_stick()
    parts, full = _stick_part(v, f, is_stick)
    assert full, "no part holds the whole stick"
    for p in parts:
        assert np.all((p.weight > 0) & (p.weight <= 1 + 1e-6)) and len(p.joint) >= 1
        assert S.MIN_MASS * len(v) <= p.weight.sum() <= S.MAX_MASS * len(v)
    stick = min(full, key=lambda p: p.weight.sum())
    assert not np.any(~is_stick[stick.members])  # the ball does not turn with it
    # a separate part hangs from the nearest node of the ball: its joint lies on the ball, near the stick's top
    assert np.linalg.norm(v[stick.joint].mean(0) - TOP) < 0.1


def test_a_swing_turns_each_vertex_by_its_weight():
    v, f, _, is_stick = _body_and_stick()
    part = S.Part(np.flatnonzero(is_stick), np.ones(is_stick.sum()), np.flatnonzero(is_stick)[:1])
    np.testing.assert_allclose(S.swung(v, part, 0.0, np.array([0.0, 0.0, 1.0])), v)
    turned = S.swung(v, part, np.radians(30), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_array_equal(turned[~is_stick], v[~is_stick])
    joint = v[part.joint].mean(0)
    d = lambda x: np.linalg.norm(x[is_stick] - joint, axis=1)
    np.testing.assert_allclose(d(turned), d(v))  # rigid about the joint
    half = S.Part(part.members, np.full(len(part.members), 0.5), part.joint)
    np.testing.assert_allclose(S.swung(v, half, np.radians(30), np.array([0.0, 0.0, 1.0])),
                               S.swung(v, part, np.radians(15), np.array([0.0, 0.0, 1.0])))


def _refiner_start(degrees, config=RefineConfig(start_swing=True, size=SIZE), views=1):
    """The refiner's start for a network that left the stick hanging, against ``views`` copies of the frames where
    it swung by ``degrees`` (frame 0 at rest)."""
    v, f, colors, is_stick = _body_and_stick()
    gt = np.stack([v] + [_turned(v, is_stick, d) for d in degrees]).astype(np.float32)
    cam = default_camera(128, 128)
    rgb, alpha = Renderer(f, colors, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    raw = np.repeat(v[None], len(gt), 0).astype(np.float32)
    refiner = Refiner(v.astype(np.float32), f, colors, config)
    start, info = refiner.choose_start(raw, [View(cam, rgb[:, 0], alpha[:, 0])] * views, np.arange(1, len(gt)))
    return raw, gt, start, info, is_stick


def test_the_start_swings_the_stick_towards_the_frames():
    """The stick swung by 25 and -35 degrees in the frames: the search turns it so that its error falls by more than
    half in both, and the ball moves little (parts of it swing too where that fits a little better); frame 0 is not
    searched."""
    raw, gt, start, info, is_stick = _refiner_start([25.0, -35.0])
    report = info["swing"]
    assert report["frames"] == 2 and report["frames_moved"] == 2 and report["swings"] >= 2 and report["parts"] >= 1
    np.testing.assert_array_equal(start[0], raw[0])
    for t in (1, 2):
        error = lambda p: np.linalg.norm(p[t, is_stick] - gt[t, is_stick], axis=1).mean()
        assert error(start) < 0.5 * error(raw), t
        assert np.linalg.norm(start[t, ~is_stick] - raw[t, ~is_stick], axis=1).mean() < 0.02


def test_several_views_are_searched_together():
    """Two copies of the one view (each its own sample pattern): the stick is found as with one."""
    raw, gt, start, info, is_stick = _refiner_start([25.0], views=2)
    assert info["swing"]["frames_moved"] == 1
    error = lambda p: np.linalg.norm(p[1, is_stick] - gt[1, is_stick], axis=1).mean()
    assert error(start) < 0.5 * error(raw)


def test_a_still_stick_and_the_off_switches_leave_the_start_alone():
    raw, _, start, info, _ = _refiner_start([0.0])
    assert info["swing"]["frames_moved"] == 0
    np.testing.assert_array_equal(start, raw)
    for config in (RefineConfig(size=SIZE), RefineConfig(start_swing=True, size=SIZE, mode="retarget")):
        raw, _, start, info, _ = _refiner_start([30.0], config)
        assert "swing" not in info
        np.testing.assert_array_equal(start, raw)


def test_start_swing_must_be_a_switch():
    with pytest.raises(InputError, match="start_swing"):
        RefineConfig(start_swing=1)
