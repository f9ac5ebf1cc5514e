"""Procedural assets: reproducibility, normalisation, skeletons, skinning, motion, sticking cases."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from feedforward.data import procedural as P
from feedforward.data.procedural import AssetConfig, generate


def test_reproducible_from_config():
    c = AssetConfig(5, "quadruped", "walk", 8, resolution=40, texture="stripes")
    a, b = generate(c), generate(c)
    np.testing.assert_array_equal(a.sequence.vertices, b.sequence.vertices)
    np.testing.assert_array_equal(a.sequence.colors, b.sequence.colors)
    other = generate(AssetConfig(6, "quadruped", "walk", 8, resolution=40))
    assert other.sequence.vertices.shape != a.sequence.vertices.shape or not np.allclose(
        other.sequence.vertices, a.sequence.vertices)


@pytest.mark.parametrize("family,motion", [("quadruped", "walk"), ("biped", "swing"), ("serpent", "random"),
                                           ("winged", "flap"), ("hexapod", "gallop"), ("blob", "wave"),
                                           ("ellipsoid", "twist"), ("tentacle", "squash"), ("torus", "ripple"),
                                           ("blob", "bend")])
def test_frame_zero_is_the_normalised_rest_pose(family, motion):
    a = generate(AssetConfig(2, family, motion, 10, resolution=40))
    v = a.sequence.vertices
    lo, hi = v[0].min(0), v[0].max(0)
    assert (hi - lo).max() == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose((hi + lo) / 2, 0, atol=1e-5)
    assert np.isfinite(v).all() and v.shape[0] == 10
    disp = np.linalg.norm(v - v[:1], axis=-1).mean(axis=1)
    assert disp[0] == 0 and disp[1:].max() > 0.01  # it moves
    assert np.abs(v).max() < 1.0  # and stays near the cube


def test_creature_surfaces_are_one_smooth_closed_mesh():
    for family in P.CREATURE_FAMILIES:
        a = generate(AssetConfig(3, family, "walk", 2, resolution=48))
        mesh = trimesh.Trimesh(a.sequence.vertices[0], a.sequence.faces, process=False)
        assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1, family
        assert mesh.volume > 0  # outward-facing
        # smooth: neighbouring face normals mostly agree (boxes would give 90-degree creases)
        angles = mesh.face_adjacency_angles
        assert np.quantile(angles, 0.99) < np.radians(60), family


@pytest.mark.parametrize("family", P.CREATURE_FAMILIES + P.STICKING_FAMILIES)
def test_skeletons_have_2_to_20_bones_and_skinning_respects_them(family):
    for seed in range(6):
        sk = P._creature_skeleton(family, np.random.default_rng(seed))
        assert 2 <= len(sk.bones) <= 20
    v, f = P._mesh_skeleton(sk, 40, 0.04)
    w = P._skin_weights(v, sk, 0.02)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    winner = P._capsule_distances(v, sk).argmin(axis=1)
    for j in np.unique(winner):
        allowed = {j, sk.bones[j].parent, *sk.children(j)}
        used = set(np.nonzero(w[winner == j].max(axis=0) > 0)[0])
        assert used <= allowed  # a vertex is never driven by an unrelated (merely nearby) bone


def test_vertex_counts_span_the_range():
    small = generate(AssetConfig(4, "blob", "wave", 1, resolution=40)).sequence.vertices.shape[1]
    large = generate(AssetConfig(4, "quadruped", "walk", 1, resolution=110)).sequence.vertices.shape[1]
    assert small <= 700 and large >= 10_000


@pytest.mark.parametrize("family,motion", [("legs_together", "walk"), ("arms_against_torso", "swing"),
                                           ("folded_wings", "flap")])
def test_sticking_parts_touch_at_rest_and_separate_in_motion(family, motion):
    from scipy.spatial import cKDTree

    a = generate(AssetConfig(7, family, motion, 24, resolution=64))
    v, stuck = a.sequence.vertices, a.stuck
    assert 0 < stuck.sum() < len(stuck)
    names = np.array(a.part_names)[a.parts]
    left = stuck & (np.char.find(names.astype(str), "_L") >= 0)
    right = stuck & ~left
    other = ~stuck

    # pairs of vertices that are close in the rest pose but lie on different parts
    a_idx, b_idx = (np.nonzero(left)[0], np.nonzero(right)[0]) if family == "legs_together" else \
        (np.nonzero(stuck)[0], np.nonzero(other)[0])
    dist, nearest = cKDTree(v[0, b_idx]).query(v[0, a_idx])
    close = dist < 0.05
    assert close.sum() >= 10  # the parts touch or nearly touch at rest
    pa, pb = a_idx[close], b_idx[nearest[close]]
    apart = np.linalg.norm(v[:, pa] - v[:, pb], axis=-1)  # [T, pairs]
    grown = apart.max(axis=0) - apart[0]
    assert np.quantile(grown, 0.75) > 0.05  # in motion they move apart: moving them together is the failure mode


def test_bad_configs():
    with pytest.raises(ValueError, match="family"):
        AssetConfig(0, "dragon")
    with pytest.raises(ValueError, match="does not suit"):
        AssetConfig(0, "blob", "walk")
    with pytest.raises(ValueError, match="frames"):
        AssetConfig(0, "blob", "wave", frames=0)
