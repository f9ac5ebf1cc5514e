"""Pose correction after the network (feedforward/pose.py): the rigid fit, the patch matching, and the whole
step on a rendered turning sphere, through the predictor and the benchmark."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from feedforward.model import MotionNetwork, NetworkConfig
from feedforward.pose import (PoseCorrection, _Search, _axes, _best_in_window, _best_rotation as best_rotation,
                              _correlation_parts, _correlations, _patch_norms, _projector, _robust_cost,
                              _robust_weights, _rodrigues, _smoothed_corrections, _smoothed_depths, _spatial_groups,
                              correct_poses, fit_correction, fit_depth, tangent_frames, warped_templates)
from feedforward.predict import MotionPredictor
from regularizers.arap import rotation_from_covariance
from render.camera import default_camera
from render.errors import InputError

SIZE = 128


def _project(camera, points):
    return camera.project(torch.as_tensor(points, dtype=torch.float64))[0].numpy()


def _angle(rot):
    return math.degrees(math.acos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))


def _best_rotation(ref, target):
    a, b = ref - ref.mean(0), target - target.mean(0)
    return rotation_from_covariance(torch.from_numpy((a.T @ b).astype(np.float64)), 1e-12).numpy()


def test_numpy_projection_and_rotation_are_the_cameras_and_the_regularizers():
    """The correction's own numpy forms of Camera.project and of the Procrustes rotation give their numbers."""
    rng = np.random.default_rng(0)
    camera = default_camera(96, 64)
    points = rng.normal(0, 0.3, (50, 3))
    np.testing.assert_allclose(_projector(camera)(points), _project(camera, points), rtol=0, atol=1e-12)
    assert _projector(camera)(points.reshape(5, 10, 3)).shape == (5, 10, 2)
    turn = _rodrigues(np.array([0.3, -0.5, 0.2]))
    mirror = np.diag([1.0, 1.0, -1.0])  # a reflection: the best rotation is not it
    for target in (points @ turn.T + 0.1 * rng.normal(size=(50, 3)), points @ mirror.T, points[:1].repeat(50, 0)):
        rot = best_rotation(points, target)
        np.testing.assert_allclose(rot, _best_rotation(points, target), rtol=0, atol=1e-10)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) > 0
    np.testing.assert_allclose(best_rotation(points, points @ turn.T), turn, atol=1e-10)
    np.testing.assert_allclose(best_rotation(points, points[:1].repeat(50, 0)), np.eye(3), atol=1e-10)


def test_rotation_vector_and_camera_axes_written_out():
    """_rodrigues is the matrix exponential of the skew matrix (also for tiny and zero angles), and _axes' products
    are the cross products with the camera's axes that the fit's Jacobian needs."""
    from scipy.linalg import expm

    def skew(w):
        return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])

    for w in ([0.3, -0.5, 0.2], [1e-7, 0.0, -2e-7], [0.0, 0.0, 0.0], [0.0, 3.0, 0.1]):
        np.testing.assert_allclose(_rodrigues(np.array(w)), expm(skew(w)), rtol=0, atol=1e-12)
    camera = default_camera(96, 64)
    basis, crosses = _axes(camera)
    np.testing.assert_array_equal(basis, np.stack(camera.basis()))
    a = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose((a @ crosses).reshape(-1, 3, 3), np.cross(a[:, None], basis[None]), rtol=0, atol=1e-12)
    assert _axes(default_camera(96, 64)) is _axes(camera)  # found once per camera


def test_windows_divide_only_what_they_look_at():
    """Matching on the correlations' numerator and denominator gives the peaks and scores of the correlations
    themselves, whether the dot products lie pixel-major (as computed) or template-major, at windows clipped by
    the box too; the textures gathered at some pixels are those of the whole image."""
    gen = torch.Generator().manual_seed(1)
    image = torch.rand(3, 30, 40, generator=gen)
    templates = torch.randn(6, 3, 5, 5, generator=gen)
    templates = templates - templates.mean((1, 2, 3), keepdim=True)
    templates = templates / templates.flatten(1).norm(dim=1)[:, None, None, None]
    box = (3, 37, 2, 27)
    ncc = _correlations(templates, image, box)
    dots, spread = _correlation_parts(templates, image, box)
    assert dots.permute(1, 2, 0).is_contiguous()
    np.testing.assert_array_equal(dots / spread, ncc)
    centres = np.array([[10, 10], [3, 2], [36, 26], [20, 5], [0, 29], [25, 15]])  # corners and past them
    for radius in (1, 4):
        want = _best_in_window(ncc, box, centres, radius)
        for parts in ((dots, spread), (dots.contiguous(), spread)):
            got = _best_in_window(parts[0], box, centres, radius, parts[1])
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
    # the search covers first only its windows' boxes (one per group of nearby templates, and a slack), grows where
    # later windows leave them, and finds the peaks of the correlations over all of its bounds, windows clipped to
    # those bounds (the windows inside the bounds read from a view of the divided correlations, the others
    # gathered: both the same)
    for radius, groups in ((1, 1), (4, 1), (1, 4), (4, 4), (4, 6)):
        search = _Search(templates, image, box, centres[:1] + np.arange(6)[:, None], radius, groups)
        assert len(search.covers) == groups
        first = [cover.box for cover in search.covers]
        for b in first:
            assert b[1] - b[0] < box[1] - box[0] and b[3] - b[2] < box[3] - box[2]
        line = centres[:1] + np.arange(6)[:, None]
        for moved in (line, centres, centres + 1, centres[:1] + 2 * np.arange(6)[:, None]):
            got = search.best(moved)
            want = _best_in_window(ncc, box, moved, radius)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_allclose(got[1], want[1], rtol=1e-6)
        assert [cover.box for cover in search.covers] != first
    pixels = np.array([0, 39, 40 * 15 + 7, 30 * 40 - 1, 40 * 29])
    unfolded = torch.nn.functional.unfold(image[None], 7, padding=3)[0]  # every pixel's patch, [3 7 7, H W]
    whole = (unfolded - unfolded.mean(0, keepdim=True)).norm(dim=0)
    np.testing.assert_allclose(_patch_norms(image, 7, pixels), whole[pixels], rtol=1e-6, atol=0)
    assert _patch_norms(image, 7, pixels[:0]).shape == (0,)


def test_spatial_groups_split_nearby_points():
    """The groups partition the points into halves of halves, each group's points on one side of the median along
    its wider axis; with fewer points than groups, one point a group."""
    rng = np.random.default_rng(3)
    points = np.concatenate([rng.uniform([0, 0], [10, 4], (40, 2)), rng.uniform([20, 0], [30, 4], (40, 2))])
    for count in (1, 2, 3, 4, 8):
        groups = _spatial_groups(points, count)
        assert len(groups) == count
        np.testing.assert_array_equal(np.sort(np.concatenate(groups)), np.arange(len(points)))
        assert max(map(len, groups)) - min(map(len, groups)) <= len(points) // 4
        for g in groups:
            assert (np.diff(g) > 0).all()
    left, right = _spatial_groups(points, 2)  # wider along x: split at the median column, the gap between the halves
    np.testing.assert_array_equal(left, np.arange(40))
    np.testing.assert_array_equal(right, np.arange(40, 80))
    fine = _spatial_groups(points, 4)
    for g in fine:
        assert (points[g, 0] < 15).all() or (points[g, 0] > 15).all()
    assert [len(g) for g in _spatial_groups(points[:3], 8)] == [1, 1, 1]


@pytest.mark.parametrize("loss", ["cauchy", "huber"])
def test_robust_weights_are_the_derivative_of_the_cost(loss):
    """Iteratively reweighted least squares needs w(r) r = d cost / d r (central differences)."""
    r = np.array([0.05, 0.7, 1.9, 2.1, 6.0, 40.0])
    eps = 1e-6
    slope = np.array([(_robust_cost(np.array([x + eps]), 2.0, loss) - _robust_cost(np.array([x - eps]), 2.0, loss))
                      / (2 * eps) for x in r])
    np.testing.assert_allclose(_robust_weights(r, 2.0, loss) * r, slope, rtol=1e-6)


@pytest.mark.parametrize("outliers, loss", [(0.0, "cauchy"), (0.2, "cauchy"), (0.2, "huber")])
def test_fit_recovers_a_rigid_correction_from_its_projections(outliers, loss):
    """Exact projections of moved points give back the rotation and the image-plane translation; the robust
    cost keeps a fifth of wild matches from pulling it away."""
    rng = np.random.default_rng(0)
    cam = default_camera(128, 128)
    points = rng.uniform(-0.4, 0.4, (300, 3))
    centre = points.mean(0)
    rot = _rodrigues(np.array([0.12, -0.2, 0.07]))
    right, up, _ = cam.basis()
    shift = 0.03 * right - 0.02 * up
    targets = _project(cam, (points - centre) @ rot.T + centre + shift)
    bad = rng.random(len(points)) < outliers
    targets[bad] += rng.uniform(-15, 15, (int(bad.sum()), 2))
    got_rot, got_shift, before, after = fit_correction(points, targets, centre, cam, iterations=8, loss=loss)
    assert after < (1e-6 if outliers == 0 else 0.5) * before
    assert _angle(got_rot @ rot.T) < (1e-4 if outliers == 0 else 0.3)
    assert np.linalg.norm(got_shift - shift) < (1e-6 if outliers == 0 else 2e-3)
    assert abs(np.dot(got_shift, cam.basis()[2])) < 1e-12  # never along the camera's axis


@pytest.mark.parametrize("outliers, loss", [(0.0, "cauchy"), (0.2, "cauchy"), (0.2, "huber")])
def test_depth_fit_recovers_a_shift_along_the_line_of_sight(outliers, loss):
    """Exact projections of points moved along the line of sight to their centre give back the shift (the
    centre's image position does not move); a fifth of wild matches does not pull it far."""
    rng = np.random.default_rng(1)
    cam = default_camera(128, 128)
    points = rng.uniform(-0.4, 0.4, (300, 3))
    centre = points.mean(0)
    ray = centre - np.asarray(cam.position)
    alpha = -0.025  # 2.5% nearer: the object looks 2.6% larger
    targets = _project(cam, points + alpha * ray)
    bad = rng.random(len(points)) < outliers
    targets[bad] += rng.uniform(-15, 15, (int(bad.sum()), 2))
    got, before, after = fit_depth(points, targets, centre, cam, loss=loss)
    assert abs(got - alpha) < (1e-8 if outliers == 0 else 1e-3 if loss == "cauchy" else 2e-3)  # huber: less robust
    at_truth = _robust_cost(np.linalg.norm(_project(cam, points + alpha * ray) - targets, axis=1), 2.0, loss)
    assert after < before and after <= at_truth + 1e-6  # no worse than the true shift, outliers and all


def test_depth_fit_keeps_no_step_that_does_not_lower_the_cost():
    """From exact projections no step is taken; on matches that no depth explains, the result is never worse
    than no shift, and a shift is returned only with a lower cost."""
    rng = np.random.default_rng(2)
    cam = default_camera(128, 128)
    points = rng.uniform(-0.4, 0.4, (50, 3))
    assert fit_depth(points, _project(cam, points), points.mean(0), cam) == (0.0, 0.0, 0.0)
    for seed in range(20):
        targets = _project(cam, points) + np.random.default_rng(seed).normal(0, 4, (50, 2))
        alpha, before, after = fit_depth(points, targets, points.mean(0), cam, iterations=3)
        assert after <= before and (alpha == 0) == (after == before)


def test_depth_shifts_are_smoothed_over_time():
    """A running median over the frames with a fit removes a lone wild one; frames without a fit count as no
    shift; the Gaussian then spreads the shifts over neighbouring frames; frame 0 never moves."""
    fitted = {1: 0.02, 2: 0.02, 3: 0.5, 4: 0.02, 5: 0.02}
    np.testing.assert_allclose(_smoothed_depths(fitted, 8, 5, 0.0), [0, 0.02, 0.02, 0.02, 0.02, 0.02, 0, 0])
    np.testing.assert_allclose(_smoothed_depths(fitted, 8, 1, 0.0), [0, 0.02, 0.02, 0.5, 0.02, 0.02, 0, 0])
    smooth = _smoothed_depths(fitted, 8, 5, 1.0)
    assert smooth[0] == 0 and 0 < smooth[6] < smooth[5] < 0.02 and np.all(smooth[1:] <= 0.02 + 1e-12)
    np.testing.assert_array_equal(_smoothed_depths({}, 5, 5, 4.0), np.zeros(5))
    # fewer fits than the window: the largest odd window they fill still removes the wild one
    np.testing.assert_allclose(_smoothed_depths({1: 0.02, 2: 0.5, 3: 0.02}, 5, 5, 0.0), [0, 0.02, 0.02, 0.02, 0])


def _corrected(net, corrections):
    """The network's frames ``net`` [T, V, 3] with the rigid ``corrections`` {t: (R about the centroid, shift)}."""
    out = net.copy()
    for t, (rot, shift) in corrections.items():
        c = net[t].mean(0)
        out[t] = (net[t] - c) @ rot.T + c + shift
    return out


def test_corrections_are_smoothed_over_time():
    """A correction that jitters from frame to frame about a steady one is pulled to the steady one; a steady
    correction stays, away from frame 0 (which is the reference, so its correction is none); each frame stays
    rigid; a frame without a correction gets part of its neighbours'; frame 0 stays."""
    rng = np.random.default_rng(0)
    count = 16
    net = rng.normal(0, 0.3, (1, 60, 3)) + np.linspace(0, 0.2, count)[:, None, None]  # a mesh drifting
    axis = np.array([0.0, 1.0, 0.0])
    steady = {t: (_rodrigues(0.2 * axis), np.array([0.01, 0.0, 0.0])) for t in range(1, count)}
    truth = _corrected(net, steady)
    smoothed = _smoothed_corrections(truth, steady, 1.5)
    np.testing.assert_allclose(smoothed[6:], truth[6:], atol=1e-4)
    assert np.abs(smoothed[1] - truth[1]).max() > 0.01  # frame 1 is pulled towards frame 0's (no correction)
    jitter = {t: (_rodrigues((0.2 + 0.06 * (-1) ** t) * axis), np.array([0.01 + 0.004 * (-1) ** t, 0, 0]))
              for t in range(1, count)}
    out = _smoothed_corrections(_corrected(net, jitter), jitter, 1.5)
    np.testing.assert_array_equal(out[0], net[0])
    err = lambda x: np.abs(x[6:12] - truth[6:12]).max()  # away from both ends
    assert err(out) < 0.01 * err(_corrected(net, jitter))
    d = lambda x: np.linalg.norm(x[:, None] - x[None], axis=-1)
    for t in range(1, count):
        np.testing.assert_allclose(d(out[t]), d(net[t]), atol=1e-9)
    # frame 10 left as the network gave it, among corrected frames: pulled part of the way
    gap = {t: v for t, v in steady.items() if t != 10}
    out = _smoothed_corrections(_corrected(net, gap), gap, 1.5)
    moved = np.linalg.norm(out[10].mean(0) - net[10].mean(0))
    assert 0.3 * 0.01 < moved < 0.01


def test_matching_finds_a_shifted_patch_under_a_change_of_brightness():
    image = torch.rand(3, 40, 50, generator=torch.Generator().manual_seed(0))
    moved = torch.roll(image, shifts=(3, -4), dims=(1, 2)) * 0.6 + 0.2  # content moves 3 down, 4 left
    half = 3
    centres = np.array([[20, 15], [30, 22], [12, 25]])
    templates = []
    for x, y in centres:
        p = image[:, y - half:y + half + 1, x - half:x + half + 1]
        p = p - p.mean()
        templates.append(p / p.norm())
    box = (0, 50, 0, 40)
    ncc = _correlations(torch.stack(templates), moved, box)
    pixels, score = _best_in_window(ncc, box, centres, radius=6)
    np.testing.assert_array_equal(pixels, centres + [-4, 3])
    np.testing.assert_allclose(score, 1.0, atol=1e-5)
    # a search window too small to reach the true place finds something worse
    _, short = _best_in_window(ncc, box, centres, radius=2)
    assert (short < 0.9).all()


def test_warped_patches_match_a_turned_surface_better_than_frame_0_patches():
    """Patches of frame 0 warped by the true motion of a turned ellipsoid correlate with that frame better
    than unwarped ones, at the points' true projections; warped by no motion they are the unwarped ones."""
    v, f, _, gt, frames, cam = _turning_sphere([0, 35])
    from render.io.mesh import vertex_normals

    normals = vertex_normals(v, f)
    uv, _ = cam.project(torch.from_numpy(gt[1]))
    toward = (normals @ _rodrigues(np.array([0.0, math.radians(35), 0.0])).T)[:, 2] > 0.6  # well seen in both frames
    toward &= normals[:, 2] > 0.6
    ids = np.nonzero(toward)[0][::7]
    image0, image1 = (torch.from_numpy(frames[i]).permute(2, 0, 1) for i in (0, 1))
    tangents = tangent_frames(normals[ids])
    plain = warped_templates(image0, cam, v[ids], tangents, None, 7)
    np.testing.assert_allclose(warped_templates(image0, cam, v[ids], tangents, v[ids], 7), plain, atol=1e-5)
    warped = warped_templates(image0, cam, v[ids], tangents, gt[1][ids], 7)
    centres = np.floor(uv.numpy()[ids]).astype(np.int64)
    box = (0, SIZE, 0, SIZE)

    def score(templates):
        ncc = _correlations(templates, image1, box)
        return float(ncc[torch.arange(len(ids)), torch.from_numpy(centres[:, 1]), torch.from_numpy(centres[:, 0])].mean())

    assert len(ids) > 20
    assert 1 - score(warped) < 0.25 * (1 - score(plain))  # the mismatch left by the turn falls fourfold


def _turning_sphere(angles_deg, textured=True, drift=0.0, approach=0.0):
    """A textured ellipsoid turning about the vertical axis (and drifting right, and towards the camera), rendered
    from the front."""
    from render.renderer import RenderConfig, Renderer

    m = trimesh.creation.icosphere(subdivisions=4, radius=0.35)
    v = np.asarray(m.vertices, np.float64) * [1.3, 0.8, 1.0]  # an ellipsoid: the turn shows in depth too
    f = np.asarray(m.faces, np.int32)
    if textured:  # smooth noise, no period that a search window could mistake
        rng = np.random.default_rng(3)
        noise = sum(np.sin(v @ rng.normal(size=(3, 3)) * rng.uniform(6, 14) + rng.uniform(0, 6.3, 3)) for _ in range(4))
        colors = np.clip(0.5 + 0.25 * noise, 0.05, 1)
    else:
        colors = np.full_like(v, 0.6)
    gt = np.stack([v @ _rodrigues(np.array([0.0, math.radians(a), 0.0])).T + [drift * i, 0, approach * i]
                   for i, a in enumerate(angles_deg)])
    cam = default_camera(SIZE, SIZE)
    rgb, _ = Renderer(f, colors.astype(np.float32), RenderConfig(spp=8)).render_numpy(gt.astype(np.float32), cam, seed=1)
    return v, f, colors, gt, rgb[:, 0], cam


def test_correction_recovers_the_turn_that_a_static_prediction_misses():
    v, f, _, gt, frames, cam = _turning_sphere([0, 5, 10, 15])
    static = np.repeat(v[None], len(gt), 0).astype(np.float32)
    out, report = correct_poses(frames, v, f, static, cam)
    assert report["frames_corrected"] == 3 and report["matches_mean"] > 50
    np.testing.assert_array_equal(out[0], static[0])  # frame 0 is the reference
    for t in range(1, len(gt)):
        truth = _best_rotation(v, gt[t])
        assert _angle(_best_rotation(v, out[t]) @ truth.T) < 0.5 * _angle(truth)
        # each frame moves rigidly: the prediction's shape is kept
        d = lambda x: np.linalg.norm(x[::50, None] - x[None, ::50], axis=-1)
        np.testing.assert_allclose(d(out[t]), d(static[t]), atol=1e-4)
    err = lambda p: np.mean(np.sum((p - gt) ** 2, -1))
    assert err(out) < 0.2 * err(static)


def test_depth_fit_follows_an_approach_that_the_rigid_correction_misses():
    """An ellipsoid turning by 2 degrees and coming 0.015 nearer the camera each frame, a network that predicts no
    motion: the rigid correction (the default) never moves the mesh along the camera's axis; with the depth fit
    each frame's depth is found within a quarter of the approach (a turn's error is taken for part of the scale:
    with 4 degrees a frame, the fifth frame's fit finds 62%), and smoothed over time it still takes most of the
    error away. A fit beyond ``depth_max`` is dropped; ``depth_anchor`` takes the first frames' fits for the
    network's error of size."""
    step = 0.015
    v, f, _, gt, frames, cam = _turning_sphere([0, 2, 4, 6, 8, 10], approach=step)
    static = np.repeat(v[None], len(gt), 0).astype(np.float32)
    depth_of = lambda out: out.mean(1)[1:, 2]
    rigid, report = correct_poses(frames, v, f, static, cam)
    assert report["frames_corrected"] == 5 and report["frames_depth"] == 0
    np.testing.assert_allclose(gt.mean(1)[1:, 2] - depth_of(rigid), step * np.arange(1, 6), atol=2e-3)
    each_frame = PoseCorrection(depth=True, depth_median=1, depth_sigma=0.0, depth_anchor=0)
    each, report = correct_poses(frames, v, f, static, cam, each_frame)
    assert report["frames_depth"] == 5
    assert np.all(np.abs(depth_of(each) - gt.mean(1)[1:, 2]) < 0.25 * step * np.arange(1, 6))
    err = lambda p: np.mean(np.sum((p - gt) ** 2, -1))
    assert err(each) < 0.5 * err(rigid)
    smoothed, report = correct_poses(frames, v, f, static, cam, PoseCorrection(depth=True, depth_anchor=0))
    assert np.abs(depth_of(smoothed) - gt.mean(1)[1:, 2]).mean() < 0.4 * np.abs(depth_of(rigid) - gt.mean(1)[1:, 2]).mean()
    assert report["depth_mean_abs"] > 0.5 * step * 3
    # a bound below the smallest fit (0.015 of the distance of 2.2 is 0.7%) drops every fit: the rigid result
    capped, report = correct_poses(frames, v, f, static, cam, PoseCorrection(depth=True, depth_max=0.004, depth_anchor=0))
    assert report["frames_depth"] == 0
    np.testing.assert_array_equal(capped, rigid)
    # anchored on frames 1-3, the median of their fits is taken off every frame: the mesh moves the same less
    anchored, _ = correct_poses(frames, v, f, static, cam, replace(each_frame, depth_anchor=3))
    less = depth_of(each) - depth_of(anchored)
    np.testing.assert_allclose(less, np.median(depth_of(each)[:3] - depth_of(rigid)[:3]), atol=2e-4)


def test_depth_of_frames_without_a_kept_correction_is_fitted_only_on_request():
    """An ellipsoid that only comes nearer: no rigid correction explains that, so none is kept, and by default no
    frame gets a depth fit; with ``depth_every_frame`` every frame does, and the depth error falls by more than
    half (the refinement's depth start runs the correction on frames already corrected)."""
    v, f, _, gt, frames, cam = _turning_sphere([0] * 6, approach=0.015)
    static = np.repeat(v[None], len(gt), 0).astype(np.float32)
    error = lambda out: np.abs(out.mean(1)[:, 2] - gt.mean(1)[:, 2]).mean()
    settings = PoseCorrection(depth=True, depth_anchor=0)
    plain, report = correct_poses(frames, v, f, static, cam, settings)
    assert report["frames_corrected"] == 0 and report["frames_depth"] == 0
    np.testing.assert_array_equal(plain, static)
    every, report = correct_poses(frames, v, f, static, cam, replace(settings, depth_every_frame=True))
    assert report["frames_corrected"] == 0 and report["frames_depth"] == 5
    assert error(every) < 0.5 * error(static)


def test_carrying_the_previous_correction_follows_a_turn_too_far_for_one_search():
    """A network that predicts no motion at all, on an ellipsoid turning by 12 degrees a frame: from the
    network's frame alone the later frames are out of reach of the search; started from the previous frame's
    correction, the turn is followed to the end."""
    angles = [0, 12, 24, 36, 48, 60]
    v, f, _, gt, frames, cam = _turning_sphere(angles)
    static = np.repeat(v[None], len(gt), 0).astype(np.float32)
    alone, _ = correct_poses(frames, v, f, static, cam, PoseCorrection(carry=False))
    carried, report = correct_poses(frames, v, f, static, cam)
    assert report["frames_carried"] >= 2
    error = lambda out, t: _angle(_best_rotation(v, out[t]) @ _best_rotation(v, gt[t]).T)
    assert max(error(carried, t) for t in range(1, 6)) < 0.1 * angles[5]
    assert error(alone, 5) > 0.5 * angles[5]  # alone, the last frame is lost


def test_a_correction_that_moves_the_mesh_off_the_silhouette_is_refused():
    """The correction follows a drifting, turning ellipsoid. Given masks that keep the object where the network
    left it (so that following the drift leaves the silhouette), the frames that would move too far off it keep
    the network's frame; without masks the frames' non-black pixels are the foreground, and the same
    corrections pass."""
    from render.renderer import RenderConfig, Renderer

    v, f, colors, gt, frames, cam = _turning_sphere([0, 4, 8, 12], drift=0.04)
    static = np.repeat(v[None], len(gt), 0).astype(np.float32)
    own, report = correct_poses(frames, v, f, static, cam, PoseCorrection())
    assert report["frames_corrected"] == 3 and report["frames_off_silhouette"] == 0
    explicit, _ = correct_poses(frames, v, f, static, cam, PoseCorrection(),
                                masks=(frames.max(-1) > 0.05).astype(np.float32))
    np.testing.assert_array_equal(explicit, own)  # the default masks are the non-black pixels
    rgb, _ = Renderer(f, colors.astype(np.float32), RenderConfig(spp=8)).render_numpy(static, cam, seed=1)
    still = (rgb[:, 0].max(-1) > 0.05).astype(np.float32)  # the silhouette of the network's (static) frames
    assert still.shape == frames.shape[:3]
    # without the smoothing over time, a refused frame is the network's own
    out, report = correct_poses(frames, v, f, static, cam, PoseCorrection(smooth=0.0), masks=still)
    refused = [t for t in range(1, 4) if np.array_equal(out[t], static[t])]
    assert report["frames_off_silhouette"] == len(refused) >= 2
    assert report["frames_corrected"] == 3 - len(refused)
    # with it (the default), a refused frame gets a share of its neighbours' corrections, less than they have
    smoothed, _ = correct_poses(frames, v, f, static, cam, PoseCorrection(), masks=still)
    moved = lambda x, t: np.linalg.norm(x[t] - static[t], axis=1).mean()
    kept = [t for t in range(1, 4) if t not in refused]
    assert kept and 0 < max(moved(smoothed, t) for t in refused) < 0.5 * max(moved(out, t) for t in kept)
    loose, report = correct_poses(frames, v, f, static, cam, PoseCorrection(silhouette_slack=1.0), masks=still)
    np.testing.assert_array_equal(loose, own)  # slack 1: no check
    assert report["frames_off_silhouette"] == 0


def test_correction_leaves_a_still_or_plain_video_alone():
    v, f, _, gt, frames, cam = _turning_sphere([0, 0, 0])
    static = np.repeat(v[None], len(gt), 0).astype(np.float32)
    out, report = correct_poses(frames, v, f, static, cam)
    assert report["frames_corrected"] == 0
    np.testing.assert_array_equal(out, static)
    # nothing to match on a plain surface: the network's frames stand
    v, f, _, gt, frames, cam = _turning_sphere([0, 10, 20], textured=False)
    static = np.repeat(v[None], len(gt), 0).astype(np.float32)
    out, report = correct_poses(frames, v, f, static, cam)
    assert report["frames_corrected"] == 0
    np.testing.assert_array_equal(out, static)
    # nor on a mesh of which frame 0 shows no vertex (it lies outside the view)
    v, f, _, gt, frames, cam = _turning_sphere([0, 10, 20])
    v = v + [5.0, 0.0, 0.0]
    static = np.repeat(v[None], len(gt), 0).astype(np.float32)
    out, report = correct_poses(frames, v, f, static, cam)
    assert report["frames_corrected"] == 0
    np.testing.assert_array_equal(out, static)


def test_predictor_applies_the_correction_on_the_frames_it_is_given():
    """A freshly initialised network predicts the rest pose (zero-initialised heads); with the correction the
    predictor follows the turn, matched on the full-size frames while the network sees its own size."""
    v, f, colors, gt, frames, cam = _turning_sphere([0, 6, 12])
    torch.manual_seed(0)
    model = MotionNetwork(NetworkConfig(width=32, heads=2, shape_tokens=8, shape_layers=1, blocks=1, points=64,
                                        fourier_freqs=4, image_size=32, patch=8))
    plain = MotionPredictor(model).predict_normalized(frames, v, f, colors)
    predictor = MotionPredictor(model, pose_correction=PoseCorrection())
    small = torch.nn.functional.interpolate(torch.from_numpy(frames).permute(0, 3, 1, 2), size=(32, 32),
                                            mode="area").permute(0, 2, 3, 1).numpy()
    out = predictor.predict_normalized(small, v, f, colors, default_camera(32, 32), pose_frames=frames)
    assert predictor.pose_report["frames_corrected"] == 2
    err = lambda p: np.mean(np.sum((p - gt) ** 2, -1))
    assert err(out) < 0.3 * err(plain)


@pytest.mark.parametrize("depth", [False, True])
def test_benchmark_records_the_correction(tmp_path, depth):
    from refine import benchmark as B

    rows = B.run(["raw"], tmp_path / "b", size=40, samples=2000, assets_dir=None, quick=True, quiet=True,
                 pose_correction=True, pose_depth=depth)
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["pose_correction"] == PoseCorrection(depth=depth).to_dict()
    assert all(np.isfinite(r["metrics"]["rec_mse"]) for r in rows)


def test_benchmark_refuses_a_depth_fit_without_the_correction(tmp_path):
    from refine import benchmark as B

    with pytest.raises(InputError, match="pose-depth is part of the pose correction"):
        B.run(["raw"], tmp_path / "b", size=40, assets_dir=None, quick=True, quiet=True, pose_correction=False,
              pose_depth=True)
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("field, value, message", [("patch", 6, "patch must be odd"), ("radius", 0, "radius"),
                                                   ("min_gain", 1.5, "min_gain"), ("min_ncc", float("nan"), "min_ncc"),
                                                   ("size", True, "size"), ("loss", "l2", "loss must be one of"),
                                                   ("warp", "yes", "warp must be true or false"),
                                                   ("carry", 1, "carry must be true or false"),
                                                   ("support_px", 0.0, "support_px"),
                                                   ("silhouette_slack", 1.5, "silhouette_slack"),
                                                   ("depth", "on", "depth must be true or false"),
                                                   ("depth_every_frame", 1, "depth_every_frame must be true or false"),
                                                   ("depth_median", 4, "depth_median must be odd"),
                                                   ("depth_median", 0, "depth_median"),
                                                   ("depth_sigma", -1.0, "depth_sigma"),
                                                   ("depth_max", 0.6, "depth_max"),
                                                   ("depth_anchor", -1, "depth_anchor"),
                                                   ("smooth", -0.5, "smooth"), ("smooth", float("inf"), "smooth")])
def test_bad_settings_are_refused(field, value, message):
    with pytest.raises(InputError, match=message):
        PoseCorrection(**{field: value})


def test_frames_that_do_not_fit_the_positions_or_the_camera_are_refused():
    v = np.zeros((4, 3), np.float32)
    with pytest.raises(InputError, match="frames"):
        correct_poses(np.zeros((3, 16, 16, 3)), v, np.array([[0, 1, 2]]), np.zeros((2, 4, 3)), default_camera(16, 16))
    with pytest.raises(InputError, match="aspect"):
        correct_poses(np.zeros((2, 16, 32, 3)), v, np.array([[0, 1, 2]]), np.zeros((2, 4, 3)), default_camera(16, 16))
    with pytest.raises(InputError, match="masks"):
        correct_poses(np.zeros((2, 16, 16, 3)), v, np.array([[0, 1, 2]]), np.zeros((2, 4, 3)), default_camera(16, 16),
                      masks=np.zeros((2, 8, 8)))


def test_predictor_matches_on_a_wide_view_with_its_own_camera():
    """The network sees a square image; the correction matches on the input's own wide frames and camera."""
    from render.renderer import RenderConfig, Renderer

    v, f, colors, gt, _, _ = _turning_sphere([0, 8])
    wide = default_camera(128, 80)
    rgb, _ = Renderer(f, colors.astype(np.float32), RenderConfig(spp=8)).render_numpy(gt.astype(np.float32), wide, seed=1)
    torch.manual_seed(0)
    model = MotionNetwork(NetworkConfig(width=32, heads=2, shape_tokens=8, shape_layers=1, blocks=1, points=64,
                                        fourier_freqs=4, image_size=32, patch=8))
    predictor = MotionPredictor(model, pose_correction=PoseCorrection())
    square = np.zeros((2, 32, 32, 3), np.float32)
    with pytest.raises(InputError, match="aspect"):  # the network's square camera does not fit wide frames
        predictor.predict_normalized(square, v, f, colors, default_camera(32, 32), pose_frames=rgb[:, 0])
    out = predictor.predict_normalized(square, v, f, colors, default_camera(32, 32), pose_frames=rgb[:, 0], pose_camera=wide)
    assert predictor.pose_report["frames_corrected"] == 1
    truth = _best_rotation(v, gt[1])
    assert _angle(_best_rotation(v, out[1]) @ truth.T) < 0.5 * _angle(truth)
