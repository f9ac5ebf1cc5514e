"""The depth of the refinement's start (refine/depth.py): the two cues, their agreement, and the start step of
the refiner, on a rendered textured ellipsoid."""

import numpy as np
import pytest
import trimesh

from refine import depth as D
from refine.optimize import RefineConfig, Refiner, View, scaled_camera
from render.camera import default_camera
from render.errors import InputError
from render.renderer import RenderConfig, Renderer

SIZE = 128


def _ellipsoid(offsets_z):
    """A textured ellipsoid moved along z (towards the default camera) by ``offsets_z`` per frame, rendered from the
    front: (rest vertices, faces, colours, true frames, video, masks, camera)."""
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    v = np.asarray(m.vertices, np.float64) * [1.3, 0.8, 1.0]
    f = np.asarray(m.faces, np.int32)
    rng = np.random.default_rng(3)  # smooth noise, no period that a search window could mistake
    noise = sum(np.sin(v @ rng.normal(size=(3, 3)) * rng.uniform(6, 14) + rng.uniform(0, 6.3, 3)) for _ in range(4))
    colors = np.clip(0.5 + 0.25 * noise, 0.05, 1).astype(np.float32)
    gt = np.stack([v + [0.0, 0.0, z] for z in offsets_z]).astype(np.float32)
    cam = default_camera(SIZE, SIZE)
    rgb, alpha = Renderer(f, colors, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    return v.astype(np.float32), f, colors, gt, rgb[:, 0], alpha[:, 0], cam


def test_agreement_takes_the_smaller_shift_of_the_same_sign():
    a = np.array([0.0, 0.05, -0.03, 0.02, -0.04, 0.0])
    b = np.array([0.1, 0.02, -0.06, -0.01, 0.0, 0.0])
    np.testing.assert_allclose(D.agreed(a, b), [0.0, 0.02, -0.03, 0.0, 0.0, 0.0])


def test_rays_point_from_the_camera_to_each_centroid():
    cam = default_camera(SIZE, SIZE)
    frames = np.zeros((2, 4, 3))
    frames[1] += [0.5, 0.0, 0.0]
    r = D.rays(frames, cam)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0)
    np.testing.assert_allclose(r[0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(np.cross(r[1], frames[1].mean(0) - np.asarray(cam.position)), 0, atol=1e-12)


@pytest.mark.parametrize("shift", [0.1, -0.07])
def test_silhouette_search_finds_a_shift_along_the_line_of_sight(shift):
    """Start frames at rest, masks of the same mesh moved by ``shift`` along the ray: the coarse-to-fine search
    finds the shift within its fine step (a constant shift survives the smoothing)."""
    v, f, colors, _, _, _, cam = _ellipsoid([0.0] * 5)
    frames = np.repeat(v[None], 5, 0)
    directions = D.rays(frames, cam)
    small = scaled_camera(cam, 128)
    renderer = Renderer(f, colors, RenderConfig(spp=4))
    _, alpha = renderer.render_numpy((frames + shift * directions[:, None]).astype(np.float32), small, seed=2)
    found = D.silhouette_shifts(renderer, frames, directions, small, alpha[:, 0], np.arange(5))
    np.testing.assert_allclose(found, shift, atol=0.011)
    # frame 0 not searched: it counts as no shift in the smoothing, and stays
    found = D.silhouette_shifts(renderer, frames, directions, small, alpha[:, 0], np.arange(1, 5))
    assert found[0] == 0.0 and np.all(np.diff(found) * np.sign(shift) > 0) and abs(found[-1] - shift) < 0.01


def test_grids_stay_within_the_search():
    coarse = D._grid(0.0, D.COARSE, D.SEARCH)
    assert len(coarse) == 9 and coarse.min() == pytest.approx(-D.SEARCH) and coarse.max() == pytest.approx(D.SEARCH)
    fine = D._grid(0.2, D.FINE, D.COARSE - D.FINE)
    assert fine.max() <= D.SEARCH + 1e-9 and len(fine) == 5  # 0.16 .. 0.20


def _start(offsets_z, config=RefineConfig(start_depth=True), views=1):
    v, f, colors, gt, video, masks, cam = _ellipsoid(offsets_z)
    raw = np.repeat(v[None], len(gt), 0)  # a network that saw no motion
    refiner = Refiner(v, f, colors, config)
    start, info = refiner.choose_start(raw, [View(cam, video, masks)] * views, np.arange(1, len(gt)))
    return raw, gt, start, info


def test_an_approach_that_both_cues_see_moves_the_start_towards_the_camera():
    """The ellipsoid still for its first frames (the matches' cue takes their fits for the network's error of
    size), then coming nearer: both cues see it, the start moves towards the camera where they agree and its
    depth error falls by more than half; frame 0 stays."""
    offsets = [0.0, 0.0, 0.0, 0.0, 0.03, 0.06, 0.09, 0.1, 0.1]
    raw, gt, start, info = _start(offsets)
    report = info["depth"]
    assert info["start"] == "raw" and report["frames"] == 8 and report["frames_moved"] >= 4
    np.testing.assert_array_equal(start[0], raw[0])
    moved = start.mean(1)[:, 2] - raw.mean(1)[:, 2]
    assert np.all(moved >= -1e-6)  # never away from the camera
    error = lambda p: np.abs(p.mean(1)[:, 2] - gt.mean(1)[:, 2]).sum()
    assert error(start) < 0.5 * error(raw)
    shape = lambda p: p - p.mean(1, keepdims=True)  # each frame only moves
    np.testing.assert_allclose(shape(start), shape(raw), atol=1e-5)


def test_a_still_object_and_the_off_switches_leave_the_start_alone():
    """Nothing to find: no frame moves. Off by default, with two views (they see depth themselves) and in
    retarget mode there is no search at all."""
    raw, _, start, info = _start([0.0] * 5)
    assert info["depth"]["frames_moved"] == 0
    np.testing.assert_array_equal(start, raw)
    offsets = [0.0, 0.0, 0.0, 0.05, 0.1]
    for config, views in ((RefineConfig(), 1), (RefineConfig(start_depth=True), 2),
                          (RefineConfig(start_depth=True, mode="retarget"), 1)):
        raw, _, start, info = _start(offsets, config, views)
        assert "depth" not in info
        np.testing.assert_array_equal(start, raw)


def test_start_depth_must_be_a_switch():
    with pytest.raises(InputError, match="start_depth"):
        RefineConfig(start_depth="yes")
