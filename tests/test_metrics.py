"""Metrics against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from feedforward import metrics
from regularizers.perceptual import FilterBankBackbone, perceptual_distance


def test_chamfer_of_known_point_sets():
    a = np.array([[0.0, 0, 0]])
    b = np.array([[1.0, 0, 0], [0, 2, 0]])
    cd, f = metrics.chamfer_fscore(a, b, threshold=0.5)
    assert cd == pytest.approx(1.0 + (1.0 + 2.0) / 2)  # a->b: 1; b->a: (1 + 2) / 2
    assert f == 0.0  # nothing within the threshold: P = R = 0


def test_fscore_edge_cases():
    a = np.random.default_rng(0).random((100, 3))
    assert metrics.chamfer_fscore(a, a) == (0.0, 1.0)
    # half of b is near a (recall 0.5), all of a is near b (precision 1): F = 2 * 1 * 0.5 / 1.5
    b = np.concatenate([a + 0.001, a + 10])
    _, f = metrics.chamfer_fscore(a, b, threshold=0.02)
    assert f == pytest.approx(2 / 3)
    with pytest.raises(ValueError):
        metrics.chamfer_fscore(a[:0], a)


def test_iou_of_known_masks():
    p = np.zeros((4, 4))
    g = np.zeros((4, 4))
    p[0:2, 0:2] = 1
    g[1:3, 1:3] = 1
    assert metrics.silhouette_iou(p, g) == pytest.approx(1 / 7)
    assert metrics.silhouette_iou(np.zeros((3, 3)), np.zeros((3, 3))) == 1.0
    assert metrics.silhouette_iou(p, np.zeros((4, 4))) == 0.0
    assert metrics.silhouette_iou(torch.tensor(p * 0.6), torch.tensor(p)) == 1.0  # thresholded at 0.5


def test_rec_mse_of_a_known_offset():
    rng = np.random.default_rng(1)
    gt = rng.random((5, 50, 3)) * 4.0  # extent about 4: metrics work in the normalised cube
    scale = 1.0 / np.ptp(gt[0], axis=0).max()
    offset = np.array([0.3, -0.4, 0.0]) / scale  # 0.5 in cube units
    out = metrics.trajectory_errors(gt + offset, gt)
    assert out["traj_l2"] == pytest.approx(0.5)
    assert out["rec_mse"] == pytest.approx(0.25)
    assert metrics.trajectory_errors(gt, gt) == {"traj_l2": 0.0, "rec_mse": 0.0}


def test_psnr():
    a = np.zeros((8, 8, 3))
    assert metrics.psnr(a + 0.1, a) == pytest.approx(20.0)
    assert metrics.psnr(a, a) == 100.0


def test_sequence_chamfer_protocol_is_scale_free_and_aligns():
    s = trimesh.creation.icosphere(2)
    v, f = np.asarray(s.vertices) * [1.0, 0.7, 0.4], np.asarray(s.faces)
    v = v + 0.3 * np.exp(-8 * ((v - [0.6, 0.4, 0]) ** 2).sum(1))[:, None]  # a bump: no symmetry for ICP to confuse
    gt = np.stack([v, v * [1.2, 1, 1]])
    same = metrics.sequence_chamfer(gt, f, gt, f, samples=4000, seed=3)
    scaled = metrics.sequence_chamfer(gt * 7 + 3, f, gt * 7 + 3, f, samples=4000, seed=3)
    np.testing.assert_allclose(same["cd"], scaled["cd"], rtol=1e-6)
    assert same["cd"].max() < 0.08 and same["fscore"].min() > 0.25  # sampling noise only (4000 samples)
    # a prediction off by a similarity transform: far without alignment, close with it
    rot = trimesh.transformations.rotation_matrix(0.4, [0, 1, 0])[:3, :3]
    moved = 1.3 * gt @ rot.T + [0.2, 0.1, 0]
    far = metrics.sequence_chamfer(moved, f, gt, f, samples=4000, seed=3)
    near = metrics.sequence_chamfer(moved, f, gt, f, samples=4000, seed=3, align=True)
    assert far["cd"].mean() > 4 * near["cd"].mean()
    assert near["cd"].mean() < 1.3 * same["cd"].mean()


def test_similarity_icp_recovers_a_known_transform():
    pts = np.random.default_rng(2).random((500, 3)) * [1, 2, 3]
    rot = trimesh.transformations.rotation_matrix(0.3, [1, 1, 0])[:3, :3]
    target = 0.7 * pts @ rot.T + [0.1, -0.2, 0.3]
    s, r, t = metrics.similarity_icp(pts, target)
    assert s == pytest.approx(0.7, abs=1e-3)
    np.testing.assert_allclose(r, rot, atol=1e-3)


def test_sample_points_lie_on_the_surface():
    s = trimesh.creation.box()
    pts = metrics.sample_points(np.asarray(s.vertices), np.asarray(s.faces), 2000, np.random.default_rng(0))
    assert np.allclose(np.abs(pts).max(axis=1), 0.5)  # on the faces of the unit box


def test_perceptual_distance():
    rng = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 32, 32, generator=rng)
    assert torch.allclose(perceptual_distance(x, x), torch.zeros(2))
    noisy = (x + 0.05 * torch.randn(2, 3, 32, 32, generator=rng)).clamp(0, 1)
    very = (x + 0.3 * torch.randn(2, 3, 32, 32, generator=rng)).clamp(0, 1)
    d1, d2 = perceptual_distance(x, noisy), perceptual_distance(x, very)
    assert (d1 > 0).all() and (d2 > d1).all()
    assert torch.allclose(perceptual_distance(x, noisy), perceptual_distance(noisy, x))
    assert len(FilterBankBackbone()(x)) == 3
    with pytest.raises(ValueError):
        perceptual_distance(x, x[:, :2])
    a = np.random.default_rng(0).random((4, 16, 16, 3))
    assert metrics.perceptual(a, a) == pytest.approx(0.0, abs=1e-7)
    assert math.isfinite(metrics.perceptual(a, a[::-1]))
