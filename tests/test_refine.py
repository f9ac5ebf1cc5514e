"""refine/: the deformation graph, the optimiser (recovery, guard, retargeting) and the alignment step."""

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from refine.align import Similarity, align_to_frame0, frame0_iou
from refine.graph import (DeformationGraph, farthest_points, fit_node_transforms, graph_weights, keyframe_basis,
                          vertex_concavity)
from refine.optimize import RefineConfig, Refiner, View
from feedforward.metrics import edge_length_distortion
from render.camera import default_camera
from render.errors import InputError


def _sphere(subdivisions=2, radius=0.3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = np.asarray(m.vertices, np.float32)
    colors = np.clip(0.5 + v / (2 * radius), 0, 1).astype(np.float32)
    return v, np.asarray(m.faces, np.int32), colors


def _two_prongs():
    """Two separate boxes 0.02 apart (touching parts that are not connected)."""
    a = trimesh.creation.box([0.1, 0.6, 0.1])
    a.apply_translation([-0.06, 0, 0])
    b = trimesh.creation.box([0.1, 0.6, 0.1])
    b.apply_translation([0.06, 0, 0])
    a = a.subdivide().subdivide()
    b = b.subdivide().subdivide()
    m = trimesh.util.concatenate([a, b])
    return np.asarray(m.vertices), np.asarray(m.faces), len(a.vertices)


def test_farthest_points_are_spread():
    pts = np.random.default_rng(0).uniform(size=(500, 3))
    idx = farthest_points(pts, 20)
    assert len(set(idx.tolist())) == 20
    d = np.linalg.norm(pts[idx][:, None] - pts[idx][None], axis=-1) + np.eye(20)
    assert d.min() > 0.15


def test_geodesic_weights_keep_touching_parts_apart():
    v, f, split = _two_prongs()
    geo = graph_weights(v, f, num_nodes=12, k=4, geodesic=True)
    euc = graph_weights(v, f, num_nodes=12, k=4, geodesic=False)
    for w in (geo, euc):
        assert np.allclose(w.weights.sum(1), 1, atol=1e-5)
    side = lambda w: (w.nodes[w.neighbors] >= split)  # node lies on the second box
    vertex_side = (np.arange(len(v)) >= split)[:, None]
    cross_geo = ((side(geo) != vertex_side) * geo.weights).sum()
    cross_euc = ((side(euc) != vertex_side) * euc.weights).sum()
    assert cross_geo == 0  # no node drives vertices on the other part
    assert cross_euc > 1.0  # Euclidean weights tie the parts together


def _valley(n=9):
    """An open grid z = |x| over [-0.5, 0.5]^2 with normals up: a valley (concave crease) along x = 0."""
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n))
    v = np.stack([x.ravel(), y.ravel(), np.abs(x).ravel()], 1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return v, f


def test_vertex_concavity_marks_valleys_and_not_convex_surfaces():
    v, f, _ = _sphere(2)
    assert np.abs(vertex_concavity(v, f)).max() < 1e-6  # convex everywhere
    v, f = _valley()
    assert trimesh.Trimesh(v, f, process=False).face_normals[:, 2].min() > 0  # normals up: a valley
    c = vertex_concavity(v, f)
    on_crease = np.isclose(v[:, 0], 0)
    assert np.allclose(c[on_crease], np.pi / 2, atol=1e-6)  # the normals of the two slopes are 90 degrees apart
    assert np.abs(c[~on_crease & (np.abs(v[:, 0]) > 0.2)]).max() < 1e-6  # flat slopes
    flipped = vertex_concavity(v, f[:, ::-1])  # the same surface seen from below is a ridge: convex
    assert np.abs(flipped).max() < 1e-6
    # against a naive loop over face pairs on a bumpy sphere (valleys between the bumps)
    m = trimesh.creation.icosphere(subdivisions=2)
    bumpy = m.vertices * (1 + 0.15 * np.random.default_rng(4).uniform(-1, 1, (len(m.vertices), 1)))
    expected = np.zeros(len(bumpy))
    faces = np.asarray(m.faces)
    for a in range(len(faces)):
        for b in range(a + 1, len(faces)):
            shared = np.intersect1d(faces[a], faces[b])
            if len(shared) != 2:
                continue
            n1, n2 = (np.cross(*(bumpy[f[1:]] - bumpy[f[0]])) for f in (faces[a], faces[b]))
            n1, n2 = n1 / np.linalg.norm(n1), n2 / np.linalg.norm(n2)
            opposite = np.setdiff1d(faces[b], shared)[0]
            if (bumpy[opposite] - bumpy[shared[0]]) @ n1 > 1e-12:  # face b rises above face a's plane: a valley
                expected[shared] = np.maximum(expected[shared], np.arccos(np.clip(n1 @ n2, -1, 1)))
    assert (expected > 0.1).sum() > 20
    assert np.allclose(vertex_concavity(bumpy, faces), expected, atol=1e-6)
    box = trimesh.creation.box().subdivide()
    faces = np.array(box.faces)
    faces[3] = faces[3][::-1]  # one face wound the other way is no crease
    assert np.abs(vertex_concavity(box.vertices, faces)).max() < 1e-6


def test_crease_weights_separate_parts_fused_where_they_touch():
    """The benchmark's arms-against-torso family is meshed as one surface, arms fused to the torso along
    their length; geodesic weights alone then tie them (half the weight of an arm vertex comes from torso
    nodes), crease-lengthened distances do not."""
    from feedforward.data.procedural import AssetConfig, generate

    asset = generate(AssetConfig(32, "arms_against_torso", "swing", 2))
    v, f, stuck = asset.sequence.vertices[0], asset.sequence.faces, asset.stuck

    def cross(w):  # mean weight an arm vertex gets from nodes off the arms
        return float((w.weights * (stuck[w.nodes][w.neighbors] != stuck[:, None])).sum(1)[stuck].mean())

    plain, creased = graph_weights(v, f, 32, 4), graph_weights(v, f, 32, 4, crease=10.0)
    assert np.allclose(creased.weights.sum(1), 1, atol=1e-5)
    assert cross(plain) > 0.4
    assert cross(creased) < 0.5 * cross(plain)
    # a convex surface has no crease: the same graph
    s, sf, _ = _sphere(2)
    a, b = graph_weights(s, sf, 12, 4), graph_weights(s, sf, 12, 4, crease=10.0)
    assert np.array_equal(a.nodes, b.nodes) and np.allclose(a.weights, b.weights)


def test_graph_identity_and_rigid_fit():
    v, f, _ = _sphere(2)
    w = graph_weights(v, f, num_nodes=24)
    raw = np.stack([v, v + 0.1, v @ trimesh.transformations.rotation_matrix(0.6, [0, 1, 0])[:3, :3].T.astype(np.float32)])
    frames = torch.arange(3)
    g = DeformationGraph(w, 3, len(v), anchor="raw")
    assert torch.allclose(g(torch.as_tensor(raw), frames), torch.as_tensor(raw))
    # anchored at rest, every node starts from its best rigid fit: a rigid motion is reproduced exactly
    g = DeformationGraph(w, 3, len(v), anchor="rest", rest=v, raw=raw)
    assert torch.allclose(g(torch.as_tensor(raw), frames), torch.as_tensor(raw), atol=1e-5)
    rot, trans = fit_node_transforms(torch.as_tensor(v, dtype=torch.float64), torch.as_tensor(raw, dtype=torch.float64), w)
    assert torch.allclose(torch.det(rot), torch.ones(rot.shape[:2], dtype=rot.dtype))


def test_graph_gradcheck():
    v, f, _ = _sphere(1)
    w = graph_weights(v, f, num_nodes=8)
    g = DeformationGraph(w, 2, len(v), anchor="raw").double()
    raw = torch.as_tensor(v, dtype=torch.float64)[None].repeat(2, 1, 1)
    frames = torch.arange(2)
    rot = (torch.randn(2, g.num_nodes, 3, dtype=torch.float64) * 0.1).requires_grad_(True)
    trans = (torch.randn(2, g.num_nodes, 3, dtype=torch.float64) * 0.1).requires_grad_(True)

    def fn(r, t):
        return torch.func.functional_call(g, {"rotation": r, "translation": t}, (raw, frames))

    assert torch.autograd.gradcheck(fn, (rot, trans))


def test_keyframe_basis_interpolates_linearly():
    b = keyframe_basis(10, 4)  # keys 0, 4, 8, 9
    assert b.shape == (10, 4) and np.allclose(b.sum(1), 1)
    keys = np.array([0, 4, 8, 9])
    assert np.allclose(b[keys], np.eye(4))
    assert np.allclose(b @ keys, np.arange(10))  # a linear function of time is reproduced exactly
    assert np.allclose(keyframe_basis(5, 1), np.eye(5)) and np.allclose(keyframe_basis(1, 4), 1)
    with pytest.raises(ValueError):
        keyframe_basis(5, 0)


def test_keyframed_graph_interpolates_and_gradchecks():
    v, f, _ = _sphere(1)
    w = graph_weights(v, f, num_nodes=8)
    raw = torch.as_tensor(v, dtype=torch.float64)[None].repeat(5, 1, 1)
    g = DeformationGraph(w, 5, len(v), residuals=False, anchor="raw", keyframe_every=4).double()
    assert g.translation.shape == (2, g.num_nodes, 3)  # keyframes 0 and 4
    frames = torch.arange(5)
    assert torch.allclose(g(raw, frames), raw)  # zero corrections: the raw frames
    with torch.no_grad():
        g.translation[1] = torch.tensor([0.08, 0.0, 0.0])
    moved = g(raw, frames) - raw
    assert torch.allclose(moved[..., 0], (0.02 * frames.double())[:, None].expand(5, len(v)))
    rot = (torch.randn(2, g.num_nodes, 3, dtype=torch.float64) * 0.1).requires_grad_(True)
    trans = (torch.randn(2, g.num_nodes, 3, dtype=torch.float64) * 0.1).requires_grad_(True)
    fn = lambda r, t: torch.func.functional_call(g, {"rotation": r, "translation": t}, (raw[:3], frames[[1, 2, 4]]))
    assert torch.autograd.gradcheck(fn, (rot, trans))


@pytest.mark.parametrize("options", [{}, {"keyframe_every": 2}, {"optimizer": "vector_adam"}, {"w_chamfer": 1.0, "w_depth": 1.0},
                                     {"w_centroid_depth": 10.0}, {"w_pixel": 1.0, "pixel_kind": "chroma"},
                                     {"w_pixel": 1.0, "color_boundary": True}, {"w_flow": 0.1}])
def test_refine_recovers_translated_frames(options, monkeypatch):
    """Ground truth moves the sphere; raw is static; refinement against the silhouette recovers the motion
    (per-frame or keyframed corrections, Adam or VectorAdam, with the chamfer and depth terms, the pixel term, the
    flow term)."""
    v, f, c = _sphere(2)
    gt = np.stack([v, v + [0.06, 0.0, 0.0], v + [0.0, -0.06, 0.0]]).astype(np.float32)
    cam = default_camera(48, 48)
    from render.renderer import RenderConfig, Renderer

    rgb, alpha = Renderer(f, c, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    raw = np.repeat(v[None], 3, axis=0)
    cfg = RefineConfig(iters=40, size=48, frames_per_iter=2, nodes=16, curriculum=0, lr=0.01, w_perceptual=0.0,
                       w_acceleration=0.0, **options)
    import refine.optimize as optimize

    calls = []  # the chromaticity term is the one evaluated when pixel_kind says so
    chroma = optimize.chromaticity_loss
    monkeypatch.setattr(optimize, "chromaticity_loss", lambda *a: (calls.append(1), chroma(*a))[1])
    result = Refiner(v, f, c, cfg).refine(raw, [View(cam, rgb[:, 0], alpha[:, 0])])
    assert bool(calls) == (options.get("pixel_kind") == "chroma")
    before = np.linalg.norm(raw - gt, axis=-1)[1:].mean()
    after = np.linalg.norm(result.vertices - gt, axis=-1)[1:].mean()
    assert after < 0.4 * before, (before, after)
    assert np.array_equal(result.vertices[0], v)  # frame 0 stays the reference
    assert len(result.history) == 40 and all(np.isfinite(h["total"]) for h in result.history)
    terms = ({"chamfer", "depth"} if "w_chamfer" in options else {"pixel"} if "w_pixel" in options
             else {"flow"} if "w_flow" in options else set())
    assert terms <= result.history[0].keys()  # the optional terms are really evaluated


def test_the_refiners_renderer_takes_the_colour_edge_setting_and_one_thread_only_for_gradients():
    """RefineConfig.color_boundary reaches the renderer (off by default); deterministic runs put only the
    gradient replays on one thread, the forward renders on every core."""
    v, f, c = _sphere(1)
    assert RefineConfig().color_boundary is False
    for flag, deterministic in ((False, True), (True, False)):
        config = Refiner(v, f, c, RefineConfig(color_boundary=flag, deterministic=deterministic)).renderer.config
        assert config.color_boundary is flag and config.forward_threads is None
        assert config.threads == (1 if deterministic else None)


def test_a_second_view_with_its_own_camera_recovers_motion_along_the_first_views_rays():
    """The sphere moves along the input camera's axis (depth, which its silhouette barely shows); a second
    video from the camera 90 degrees round sees that motion across its image, and the two-view refinement
    recovers it where the one-view refinement cannot."""
    from render.camera import orthogonal_views
    from render.renderer import RenderConfig, Renderer

    v, f, c = _sphere(2)
    front, side = orthogonal_views(default_camera(48, 48))[:2]
    axis = np.asarray(front.position, np.float64) - np.asarray(front.target, np.float64)
    axis = (axis / np.linalg.norm(axis)).astype(np.float32)
    gt = np.stack([v, v + 0.08 * axis, v - 0.08 * axis]).astype(np.float32)
    renderer = Renderer(f, c, RenderConfig(spp=8))
    views = []
    for cam in (front, side):
        rgb, alpha = renderer.render_numpy(gt, cam, seed=1)
        views.append(View(cam, rgb[:, 0], alpha[:, 0]))
    raw = np.repeat(v[None], 3, axis=0)
    cfg = RefineConfig(iters=40, size=48, frames_per_iter=2, nodes=16, curriculum=0, lr=0.01, w_perceptual=0.0,
                       w_acceleration=0.0)
    depth_error = lambda x: np.abs(((x - gt) @ axis)[1:]).mean()
    one = Refiner(v, f, c, cfg).refine(raw, views[:1]).vertices
    two = Refiner(v, f, c, cfg).refine(raw, views).vertices
    before = depth_error(raw)
    assert depth_error(two) < 0.3 * before and depth_error(two) < 0.5 * depth_error(one), (
        before, depth_error(one), depth_error(two))


def test_deterministic_refinement_is_bitwise_reproducible():
    """RefineConfig.deterministic: one render thread and torch's deterministic algorithms while refining
    give the same vertices, bit for bit, on every run; torch's setting is restored afterwards."""
    v, f, c = _sphere(2)
    gt = np.stack([v, v + [0.06, 0.0, 0.0], v + [0.0, -0.06, 0.0]]).astype(np.float32)
    cam = default_camera(48, 48)
    from render.renderer import RenderConfig, Renderer

    rgb, alpha = Renderer(f, c, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    raw = np.repeat(v[None], 3, axis=0)
    cfg = RefineConfig(iters=12, size=48, frames_per_iter=2, nodes=16, curriculum=0, lr=0.01, deterministic=True)
    from render import backend

    seen = []  # while refining: torch's deterministic algorithms on, one render thread
    watch = lambda it, rec: seen.append((torch.are_deterministic_algorithms_enabled(), backend.drjit().thread_count()))
    runs = [Refiner(v, f, c, cfg).refine(raw, [View(cam, rgb[:, 0], alpha[:, 0])], callback=watch).vertices
            for _ in range(2)]
    assert np.array_equal(runs[0], runs[1])
    assert seen and set(seen) == {(True, 1)}
    assert not np.array_equal(runs[0], raw)  # it did refine
    assert not torch.are_deterministic_algorithms_enabled()


def test_deterministic_mode_does_not_load_the_compiler():
    """Switching torch's deterministic algorithms on and off for a refinement does not import torch._inductor
    (1.9-2.8 s here; torch.use_deterministic_algorithms imports it to set the compiler's flag), in a fresh process."""
    import subprocess
    import sys

    code = ("import sys, torch\n"
            "from refine.optimize import deterministic_torch\n"
            "with deterministic_torch(True):\n"
            "    assert torch.are_deterministic_algorithms_enabled()\n"
            "    assert torch.is_deterministic_algorithms_warn_only_enabled()\n"
            "assert not torch.are_deterministic_algorithms_enabled()\n"
            "print('torch._inductor' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_mesh_split_at_seams_is_refined_as_one_surface():
    """A file that stores every face with its own vertices (flat shading, UV seams: Fox.glb is 576 separate
    triangles) is welded for the graph, ARAP and the Laplacian: the graph gets the connected surface's
    nodes, not one per triangle, the motion is recovered as on the welded sphere, and the duplicates of a
    point move together in every frame (no cracks). Raw frames whose duplicates disagree are averaged."""
    v, f, c = _sphere(2)
    soup_v, soup_c = v[f].reshape(-1, 3), c[f].reshape(-1, 3)
    soup_f = np.arange(len(soup_v), dtype=np.int32).reshape(-1, 3)
    gt = np.stack([v, v + [0.06, 0.0, 0.0], v + [0.0, -0.06, 0.0]]).astype(np.float32)
    cam = default_camera(48, 48)
    from render.renderer import RenderConfig, Renderer

    rgb, alpha = Renderer(f, c, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    cfg = RefineConfig(iters=40, size=48, frames_per_iter=2, nodes=16, curriculum=0, lr=0.01, w_perceptual=0.0,
                       w_acceleration=0.0)
    refiner = Refiner(soup_v, soup_f, soup_c, cfg)
    assert len(refiner.weights.nodes) == len(Refiner(v, f, c, cfg).weights.nodes) <= 16  # not one per triangle
    raw = np.repeat(soup_v[None], 3, axis=0)
    raw[1:, ::3] += 0.003  # one duplicate of each point disagrees a little: averaged away
    result = refiner.refine(raw, [View(cam, rgb[:, 0], alpha[:, 0])])
    welded = result.vertices[:, refiner.weld.first][:, refiner.weld.index]
    np.testing.assert_array_equal(result.vertices, welded)  # every duplicate sits on its point
    np.testing.assert_array_equal(result.vertices[0], soup_v)  # frame 0 stays the reference
    gt_soup = gt[:, f.reshape(-1)]
    before = np.linalg.norm(soup_v - gt_soup, axis=-1)[1:].mean()
    after = np.linalg.norm(result.vertices - gt_soup, axis=-1)[1:].mean()
    assert after < 0.4 * before, (before, after)
    # without iterations the result is the raw frames with each point's duplicates averaged
    index = refiner.weld.index
    mean = np.stack([raw[:, index == j].mean(1) for j in range(index.max() + 1)], 1)[:, index]
    zero = Refiner(soup_v, soup_f, soup_c, replace(cfg, iters=0)).refine(raw, [])
    np.testing.assert_allclose(zero.vertices, mean, atol=1e-7)
    # the static start, in the file's layout: every frame is frame 0
    start, info = Refiner(soup_v, soup_f, soup_c, replace(cfg, start="static")).choose_start(raw, [], np.arange(1, 3))
    assert info == {"start": "static"} and start.shape == raw.shape and (start == soup_v).all()


def test_escalation_refines_again_with_more_reach_when_the_input_fit_stays_poor():
    """A far move that the small default rates cannot reach in a few steps: the input-view IoU stays below
    the threshold, the escalated run (keyframes, rates x 8) fits better and is kept; above the threshold,
    or with escalation off, one run."""
    v, f, c = _sphere(2)
    gt = np.stack([v, v + [0.12, 0.0, 0.0], v + [0.12, 0.0, 0.0], v + [0.12, 0.0, 0.0]]).astype(np.float32)
    cam = default_camera(48, 48)
    from render.renderer import RenderConfig, Renderer

    rgb, alpha = Renderer(f, c, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    view = View(cam, rgb[:, 0], alpha[:, 0])
    raw = np.repeat(v[None], 4, axis=0)
    base = dict(iters=30, size=48, frames_per_iter=1, nodes=16, curriculum=0, lr=0.001, lr_rotation=0.001,
                w_perceptual=0.0, w_acceleration=0.0, escalate_keyframe_every=2, escalate_lr_scale=8.0)
    calls = []
    # a depth term and crease-lengthened distances in the first run only (escalate_w_depth and escalate_crease
    # 0, the defaults): the wider run is free to move in depth and has the plain graph
    refiner = Refiner(v, f, c, RefineConfig(**base, escalate_iou=0.97, w_depth=0.01, escalate_w_depth=0.0, crease=5.0))
    asked = []  # the crease each run's graph is built for
    build = refiner.graph_weights
    refiner.graph_weights = lambda crease: (asked.append(crease), build(crease))[1]
    result = refiner.refine(raw, [view], callback=lambda it, rec: calls.append(it))
    assert asked == [5.0, 0.0]
    assert [s["kept"] for s in result.stages] == [False, True], result.stages
    assert [s["w_depth"] for s in result.stages] == [0.01, 0.0]
    assert [s["crease"] for s in result.stages] == [5.0, 0.0] and sorted(refiner._graphs) == [0.0, 5.0]
    assert RefineConfig(crease=5.0, escalate_crease=-1).escalated().crease == 5.0
    # the pixel term: the same in the wider run unless escalate_w_pixel says otherwise
    assert RefineConfig(w_pixel=1.0).escalated().w_pixel == 1.0
    assert RefineConfig(w_pixel=1.0, escalate_w_pixel=0.0).escalated().w_pixel == 0.0
    assert [s["w_pixel"] for s in result.stages] == [0.0, 0.0]
    assert ["depth" in r for r in result.history] == [True] * 30 + [False] * 30
    assert result.stages[1]["input_iou"] > result.stages[0]["input_iou"]
    assert result.stages[1]["keyframe_every"] == 2 and len(result.history) == len(calls) == 60
    assert refiner.config.escalate_iou == 0.97 and refiner.config.keyframe_every == 0  # config restored
    assert refiner.input_iou(result.vertices, [view], np.arange(1, 4)) == pytest.approx(result.stages[1]["input_iou"])
    assert refiner.input_iou(gt, [view], np.arange(1, 4)) > 0.9  # 48 px masks judged at 256 px
    once = Refiner(v, f, c, RefineConfig(**base, escalate_iou=0.01)).refine(raw, [view])
    assert len(once.stages) == 1 and once.stages[0]["kept"] and len(once.history) == 30
    assert Refiner(v, f, c, RefineConfig(**base, escalate_iou=0.0)).refine(raw, [view]).stages == []
    with pytest.raises(InputError, match="escalate_iou"):
        RefineConfig(escalate_iou=1.5)
    with pytest.raises(InputError, match="escalate_w_depth"):
        RefineConfig(escalate_w_depth=-0.5)
    with pytest.raises(InputError, match="escalate_w_pixel"):
        RefineConfig(escalate_w_pixel=-0.5)
    with pytest.raises(InputError, match="escalate_crease"):
        RefineConfig(escalate_crease=-0.5)
    # a wider run that moves less than the first (rates x 0.01) is stopped at its trial check, not kept;
    # a second attempt with the next seed follows (escalate_attempts 2, the default), stopped there too
    calls.clear()
    records = []
    slow_cfg = dict(**{**base, "escalate_lr_scale": 0.01, "lr": 0.003, "lr_rotation": 0.003}, escalate_iou=0.99,
                    escalate_trial=0.4, escalate_trial_slack=0.0, seed=3)
    slow = Refiner(v, f, c, RefineConfig(**slow_cfg))
    result = slow.refine(raw, [view], callback=lambda it, rec: (calls.append(it), records.append(rec.get("stage", 0))))
    first, *wider = result.stages
    assert first["kept"] and len(wider) == 2 and [w["seed"] for w in wider] == [3, 4], result.stages
    for second in wider:
        assert not second["kept"] and second["stopped_at_trial"], result.stages
        assert second["trial"]["steps"] == 12 and second["input_iou"] < first["input_iou"]
    assert wider[0]["input_iou"] != wider[1]["input_iou"]  # another seed, another run
    assert len(calls) == 30 + 12 + 12 and records == [0] * 30 + [1] * 12 + [2] * 12
    assert len(result.history) == 30 and result.stopped == "iterations"
    once = Refiner(v, f, c, RefineConfig(**slow_cfg, escalate_attempts=1)).refine(raw, [view])
    assert len(once.stages) == 2 and once.stages[1]["stopped_at_trial"]
    with pytest.raises(InputError, match="escalate_attempts"):
        RefineConfig(escalate_attempts=0)
    # within the slack (here 1: any IoU) of the first run: it runs to the end (and is judged there)
    lenient = Refiner(v, f, c, RefineConfig(**{**base, "escalate_lr_scale": 0.01, "lr": 0.003, "lr_rotation": 0.003},
                                            escalate_iou=0.99, escalate_trial=0.4, escalate_trial_slack=1.0))
    stages = lenient.refine(raw, [view]).stages
    second = stages[1]
    assert second["trial"]["steps"] == 12 and not second["stopped_at_trial"] and not second["kept"]
    assert len(stages) == 2  # judged at its end: no further attempt
    with pytest.raises(InputError, match="escalate_trial"):
        RefineConfig(escalate_trial=1.5)


def test_auto_start_is_the_static_mesh_where_it_fits_the_input_view_better_than_the_raw_frames():
    """Raw frames far off the silhouettes (a domain gap) and an object that hardly moves: ``auto`` starts
    from the reference mesh, records both IoUs, and keeps frame 0; raw frames on the silhouettes are kept;
    without views ``auto`` cannot judge and keeps them; ``static`` always starts from the reference."""
    v, f, c = _sphere(2)
    gt = np.stack([v, v + [0.02, 0.0, 0.0], v + [0.03, 0.0, 0.0]]).astype(np.float32)
    cam = default_camera(48, 48)
    from render.renderer import RenderConfig, Renderer

    rgb, alpha = Renderer(f, c, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    view = View(cam, rgb[:, 0], alpha[:, 0])
    bad = gt + np.array([0.0, 0.6, 0.0], np.float32) * (np.arange(3) > 0)[:, None, None]
    refiner = Refiner(v, f, c, RefineConfig(iters=6, size=48, frames_per_iter=1, nodes=8, w_perceptual=0.0,
                                            escalate_iou=0.0, start="auto"))
    frames = np.arange(1, 3)
    start, judged = refiner.choose_start(bad, [view], frames)
    assert judged["start"] == "static" and judged["static_iou"] > 0.7 > 0.3 > judged["raw_iou"], judged
    assert np.array_equal(start[0], bad[0]) and np.array_equal(start[1:], np.stack([v, v]))
    kept, info = refiner.choose_start(gt, [view], frames)
    assert info["start"] == "raw" and kept is gt and info["raw_iou"] > info["static_iou"]
    assert refiner.choose_start(bad, [], frames)[1] == {"start": "raw"}
    refiner.config.start = "static"
    assert refiner.choose_start(gt, [], frames)[1] == {"start": "static"}
    # the static pose is the given frame 0 (the pipeline's raw frames start from the aligned mesh)
    moved = gt + np.float32(0.1)
    assert np.array_equal(refiner.choose_start(moved, [], frames)[0], np.stack([moved[0]] * 3))
    refiner.config.start = "auto"
    # the refinement itself: from the static start, its result fits the view better than the raw frames
    result = refiner.refine(bad, [view])
    assert np.array_equal(result.vertices[0], bad[0])
    assert result.start == judged and refiner.input_iou(result.vertices, [view], frames) > judged["raw_iou"] + 0.4
    assert RefineConfig().start == "raw"  # the default
    with pytest.raises(InputError, match="start must be"):
        RefineConfig(start="rest")
    with pytest.raises(InputError, match="start_margin"):
        RefineConfig(start_margin=2.0)


def test_refine_retarget_mode_makes_raw_rigid_without_rendering():
    v, f, c = _sphere(2)
    rng = np.random.default_rng(0)
    raw = np.stack([v, v + rng.normal(0, 0.01, v.shape), v + 0.05 + rng.normal(0, 0.01, v.shape)]).astype(np.float32)
    refiner = Refiner(v, f, c, RefineConfig(iters=30, mode="retarget", nodes=16, w_arap=1.0))
    result = refiner.refine(raw, [])
    assert refiner._renderer is None  # no image term, no renderer
    assert edge_length_distortion(v, result.vertices, f) < 0.5 * edge_length_distortion(v, raw, f)


def test_regularized_frames_reach_frames_outside_the_batch():
    """With one frame per step, few steps leave most frames untouched; extra regularised frames (no
    rendering) reach them all, so the whole sequence gets more rigid."""
    v, f, c = _sphere(2)
    rng = np.random.default_rng(1)
    raw = (v[None] * (1 + rng.normal(0, 0.08, (10, len(v), 1)))).astype(np.float32)
    raw[0] = v
    common = dict(iters=6, mode="retarget", nodes=16, w_arap=1.0, frames_per_iter=1, curriculum=0, lr=0.01)
    plain = Refiner(v, f, c, RefineConfig(regularized_frames=0, **common)).refine(raw, []).vertices
    wide = Refiner(v, f, c, RefineConfig(regularized_frames=9, **common)).refine(raw, []).vertices
    per_frame = lambda x: np.array([edge_length_distortion(v, x[t:t + 1], f) for t in range(1, 10)])
    assert per_frame(wide).max() < per_frame(plain).max()
    assert edge_length_distortion(v, wide, f) < edge_length_distortion(v, plain, f)
    with pytest.raises(InputError):
        RefineConfig(regularized_frames=-2)
    auto = RefineConfig()  # -1: 16 extra frames on long clips only
    assert auto.extra_frames(32) == 0 and auto.extra_frames(160) == 16 and RefineConfig(regularized_frames=3).extra_frames(160) == 3
    assert RefineConfig(regularized_frames=1000).extra_frames(10) == 6  # at most the frames outside a batch of 4
    for bad in ({"keyframe_every": 2.5}, {"regularized_frames": 1.5}, {"iters": True}, {"flow_scale_px": 0.0},
                {"flow_scale_px": float("nan")}, {"w_flow": -1.0}):
        with pytest.raises(InputError):
            RefineConfig(**bad)
    for bad in (2.0, -0.1, float("nan")):  # once accepted (NaN acted as 0)
        with pytest.raises(InputError, match="curriculum"):
            RefineConfig(curriculum=bad)


def test_divergence_guard_restores_best(monkeypatch):
    v, f, c = _sphere(1)
    raw = np.repeat(v[None], 3, axis=0) + 0.01
    raw[0] = v
    refiner = Refiner(v, f, c, RefineConfig(iters=12, mode="retarget", nodes=8))
    real = refiner._loss_terms
    calls = {"n": 0}

    def flaky(*args):
        calls["n"] += 1
        terms = real(*args)
        if calls["n"] % 3 == 0:
            terms["arap"] = terms["arap"] * float("nan")
        return terms

    monkeypatch.setattr(refiner, "_loss_terms", flaky)
    result = refiner.refine(raw, [])
    assert result.restores >= 3 and np.isfinite(result.vertices).all()
    assert any("restored" in h.get("event", "") for h in result.history)

    monkeypatch.setattr(refiner, "_loss_terms", lambda *a: {"arap": real(*a)["arap"] * float("nan")})
    result = refiner.refine(raw, [])
    assert result.stopped == "diverged" and np.array_equal(result.vertices, raw)


def test_divergence_guard_restores_the_best_iterate_when_the_loss_keeps_rising(monkeypatch):
    """A loss that keeps rising (here a term that grows with every call, whatever the parameters) makes the
    guard restore the best checked iterate and halve the learning rate."""
    v, f, c = _sphere(1)
    raw = np.repeat(v[None], 4, axis=0) + np.array([0.03, 0.0, 0.0])
    raw[0] = v
    config = RefineConfig(iters=80, mode="retarget", nodes=8, check_every=5, divergence_patience=2, curriculum=0)
    refiner = Refiner(v, f, c, config)
    real = refiner._loss_terms
    calls = {"n": 0}

    def rising(*args):
        calls["n"] += 1
        terms = real(*args)
        terms["arap"] = terms["arap"] + 0.01 * max(0, calls["n"] - 20)  # rises after iteration 20
        return terms

    monkeypatch.setattr(refiner, "_loss_terms", rising)
    result = refiner.refine(raw, [])
    events = [h.get("event", "") for h in result.history]
    assert result.restores >= 1 and any("kept rising" in e for e in events)
    assert result.best_iter < 25 and result.stopped == "iterations" and np.isfinite(result.vertices).all()
    # without the rising term the same run neither restores nor keeps an early iterate
    monkeypatch.setattr(refiner, "_loss_terms", real)
    plain = refiner.refine(raw, [])
    assert plain.restores == 0 and plain.best_iter > 25


def test_curriculum_unlocks_frames_in_order_and_batches_are_mini_batches(monkeypatch):
    v, f, c = _sphere(0)
    raw = np.repeat(v[None], 21, axis=0)
    refiner = Refiner(v, f, c, RefineConfig(iters=40, mode="retarget", nodes=4, curriculum=0.5, frames_per_iter=3))
    real = refiner._loss_terms
    batches = []

    def record(model, raw_t, batch, *rest):
        batches.append(np.asarray(batch).copy())
        return real(model, raw_t, batch, *rest)

    monkeypatch.setattr(refiner, "_loss_terms", record)
    refiner.refine(raw, [])
    assert len(batches) == 40 and all(len(b) == 3 and len(set(b)) == 3 and 0 not in b for b in batches)
    # unlocked in order over the first half of the run (frames 1..20): iteration i sees frames up to
    # ceil((i + 1) / 20 * 20), then all of them
    for i, b in enumerate(batches):
        assert b.max() <= max(3, min(20, i + 1)), (i, b)
    assert set(np.concatenate(batches[20:])) - set(range(1, 11))  # late batches reach the last frames


def test_refine_config_and_input_errors():
    v, f, c = _sphere(1)
    with pytest.raises(InputError):
        RefineConfig(iters=-1)
    with pytest.raises(InputError):
        RefineConfig(w_arap=float("nan"))
    with pytest.raises(InputError):
        RefineConfig(mode="other")
    with pytest.raises(InputError):
        RefineConfig(optimizer="sgd")
    with pytest.raises(InputError):
        RefineConfig(keyframe_every=-1)
    with pytest.raises(InputError, match="pixel_kind"):
        RefineConfig(pixel_kind="hsv")
    for crease in (-1.0, float("nan"), 1e4):
        with pytest.raises(InputError):
            RefineConfig(crease=crease)
    refiner = Refiner(v, f, c, RefineConfig(iters=2))
    with pytest.raises(InputError):
        refiner.refine(np.zeros((2, 5, 3)), [])
    bad = np.repeat(v[None], 2, axis=0)
    bad[1, 0, 0] = np.nan
    with pytest.raises(InputError):
        refiner.refine(bad, [])
    # nothing to refine: one frame, or zero iterations
    assert np.array_equal(refiner.refine(v[None], []).vertices, v[None])
    assert Refiner(v, f, c, RefineConfig(iters=0)).refine(np.repeat(v[None], 2, 0), []).history == []


def test_alignment_recovers_a_shifted_scaled_mesh():
    v, f, c = _sphere(2)
    box = trimesh.creation.box([0.5, 0.3, 0.2])
    v = np.asarray(box.subdivide().subdivide().vertices, np.float32)
    f = np.asarray(box.subdivide().subdivide().faces, np.int32)
    c = np.full_like(v, 0.8)
    cam = default_camera(64, 64)
    from render.renderer import RenderConfig, Renderer

    renderer = Renderer(f, c, RenderConfig(spp=4))
    truth = Similarity(1.25, None, np.array([0.12, -0.08, 0.0]))
    _, alpha = renderer.render_numpy(truth.apply(v), cam, seed=0)
    before = frame0_iou(renderer, v, cam, alpha[0, 0])
    sim, after = align_to_frame0(renderer, v, cam, alpha[0, 0], iters=30, yaws=(0.0,))
    assert before < 0.6 and after > 0.9, (before, after)
    assert sim.scale == pytest.approx(1.25, rel=0.1)
    assert np.allclose(sim.invert(sim.apply(v)), v, atol=1e-5)


def test_a_large_mesh_is_aligned_on_a_simplified_copy(monkeypatch):
    """The fit's 240 renders cost time in proportion to the faces (128 s for a 164k-vertex sphere): a mesh of more
    than 2 x ALIGN_FACES faces is fitted on a simplified copy, and the IoU returned is its own."""
    from refine import align
    from render.renderer import RenderConfig, Renderer

    sphere = trimesh.creation.icosphere(4, radius=0.3)  # 5,120 faces
    v, f = np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces, np.int32)
    renderer = Renderer(f, np.full_like(v, 0.8), RenderConfig(spp=4))
    cam = default_camera(64, 64)
    truth = Similarity(1.3, None, np.array([0.1, 0.05, 0.0]))
    _, alpha = renderer.render_numpy(truth.apply(v), cam, seed=0)
    monkeypatch.setattr(align, "ALIGN_FACES", 500)
    proxy, points = align._proxy(renderer, v)
    assert proxy is not renderer and len(proxy.faces) <= 520 and len(points) < len(v) / 5
    full_alpha = renderer.render_numpy(v, cam, seed=0)[1][0, 0]
    assert frame0_iou(proxy, points, cam, full_alpha) > 0.95  # the same silhouette
    fitted = []
    real = align.frame0_iou
    monkeypatch.setattr(align, "frame0_iou", lambda r, *a, **k: fitted.append(len(r.faces)) or real(r, *a, **k))
    sim, after = align.align_to_frame0(renderer, v, cam, alpha[0, 0], iters=30, yaws=(0.0,))
    assert fitted == [len(proxy.faces), len(f)]  # fitted on the copy, judged on the mesh
    assert after > 0.9 and sim.scale == pytest.approx(1.3, rel=0.1)
    assert after == pytest.approx(real(renderer, sim.apply(v), cam, alpha[0, 0]))


def test_early_stopping_ends_a_stalled_run():
    v, f, c = _sphere(1)
    raw = np.repeat(v[None], 4, axis=0)  # already rigid: nothing left to improve
    cfg = RefineConfig(iters=200, mode="retarget", nodes=8, curriculum=0, check_every=5, early_stop_patience=2)
    result = Refiner(v, f, c, cfg).refine(raw, [])
    assert result.stopped == "early stop" and len(result.history) < 200


def test_depth_term_penalises_only_what_no_view_sees():
    from refine.optimize import _along_rays

    front = default_camera(32, 32)  # at +Z looking at the origin
    side = front.orbit(90.0)
    points = torch.zeros(1, 2, 3)
    along_z = torch.tensor([[[0.0, 0.0, 0.1], [0.0, 0.0, 0.1]]])
    along_x = torch.tensor([[[0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]])
    assert _along_rays(along_z, points, [front]).item() == pytest.approx(0.01, rel=1e-5)
    assert _along_rays(along_x, points, [front]).item() == pytest.approx(0.0, abs=1e-12)
    assert _along_rays(along_z, points, [front, side]).item() == pytest.approx(0.0, abs=1e-10)  # the side view sees z
    corr = (torch.randn(1, 2, 3, dtype=torch.float64) * 0.1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda c: _along_rays(c, points.double(), [front]), (corr,))


def test_centroid_depth_term_keeps_a_growing_object_from_coming_nearer():
    """One view cannot tell 'nearer' from 'bigger': a sphere that grows in place is matched by moving it
    towards the camera, unless the centroid-depth term holds the whole object's depth at the raw frames'."""
    from render.renderer import RenderConfig, Renderer

    v, f, c = _sphere(2)
    gt = np.stack([v, v * 1.15, v * 1.25]).astype(np.float32)
    cam = default_camera(48, 48)  # at +Z: nearer is +z
    rgb, alpha = Renderer(f, c, RenderConfig(spp=8)).render_numpy(gt, cam, seed=1)
    raw = np.repeat(v[None], 3, axis=0)
    out = {}
    for w in (0.0, 10.0):
        cfg = RefineConfig(iters=40, size=48, frames_per_iter=2, nodes=16, curriculum=0, lr=0.01, w_perceptual=0.0,
                           w_acceleration=0.0, w_centroid_depth=w)
        result = Refiner(v, f, c, cfg).refine(raw, [View(cam, rgb[:, 0], alpha[:, 0])])
        out[w] = (result.vertices[1:].mean(1)[:, 2], np.linalg.norm(result.vertices - gt, axis=-1)[1:].mean())
    assert (out[0.0][0] > 0.03).all(), out  # without the term it comes nearer
    assert (np.abs(out[10.0][0]) < 0.005).all(), out
    assert out[10.0][1] < 0.7 * out[0.0][1], out


def test_centroid_depth_term_penalises_only_the_whole_object_moving_in_depth():
    from refine.optimize import _centroid_along_rays

    front = default_camera(32, 32)
    side = front.orbit(90.0)
    points = torch.tensor([[[-0.1, 0.0, 0.0], [0.1, 0.0, 0.0]], [[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]]])
    shift = torch.tensor([0.0, 0.0, 0.1]).expand(2, 2, 3)  # both frames: the whole object 0.1 nearer
    opposite = torch.tensor([[[0.0, 0.0, 0.1], [0.0, 0.0, -0.1]]]).expand(2, 2, 3)  # parts against each other
    assert _centroid_along_rays(shift, points, [front]).item() == pytest.approx(0.01, rel=1e-5)
    assert _centroid_along_rays(opposite, points, [front]).item() == pytest.approx(0.0, abs=1e-12)
    assert _centroid_along_rays(shift, points, [front, side]).item() == pytest.approx(0.0, abs=1e-10)
    # per frame, then averaged: one frame shifted, one not
    half = torch.stack([shift[0], torch.zeros(2, 3)])
    assert _centroid_along_rays(half, points, [front]).item() == pytest.approx(0.005, rel=1e-5)
    corr = (torch.randn(2, 2, 3, dtype=torch.float64) * 0.1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda c: _centroid_along_rays(c, points.double(), [front]), (corr,))


def test_depth_reference_start_measures_from_the_rigid_fit_not_the_raw_frames():
    """With ``anchor=rest`` the start is the node-wise rigid fit of the raw frames: a raw frame stretched
    along the view ray differs from its fit in depth, so the depth term from ``raw`` is non-zero at the first
    step, while from ``start`` it is zero there (only the optimiser's own movement counts)."""
    v, f, c = _sphere(2)
    cam = default_camera(32, 32)  # at +Z: depth is z
    from render.renderer import RenderConfig, Renderer

    raw = np.stack([v, v * [1.0, 1.0, 1.6]]).astype(np.float32)
    rgb, alpha = Renderer(f, c, RenderConfig(spp=2)).render_numpy(raw, cam, seed=1)
    view = View(cam, rgb[:, 0], alpha[:, 0])
    base = dict(iters=1, size=32, frames_per_iter=1, nodes=4, curriculum=0, w_perceptual=0.0, w_depth=1.0,
                escalate_iou=0.0)
    first = {ref: Refiner(v, f, c, RefineConfig(**base, depth_reference=ref)).refine(raw, [view]).history[0]["depth"]
             for ref in ("raw", "start")}
    assert first["raw"] > 1e-4 and first["start"] == pytest.approx(0.0, abs=1e-10), first
    with pytest.raises(InputError, match="depth_reference"):
        RefineConfig(depth_reference="rest")


def test_the_flow_term_reads_each_pairs_own_flow_and_pulls_along_it():
    """Refiner._flow_term on a static sphere given as frames 3, 4, 5: a flow of +2 pixels (u, to the right) for the
    pair of frames 4 -> 5 only pulls frame 5 to the right and frame 4 to the left, leaves the pair 3 -> 4 (zero flow)
    without a pull, and a frame 5 moved by those 2 pixels costs less."""
    v, f, c = _sphere(2)
    refiner = Refiner(v, f, c, RefineConfig(w_flow=1.0, size=48))
    cam = default_camera(48, 48)
    flow = torch.zeros(6, 48, 48, 2)  # pairs 0 -> 1, ..., 5 -> 6; the frames given are 3, 4, 5
    flow[4, ..., 0] = 2.0
    targets = [(cam, None, None, None, (flow, torch.ones(6, 48, 48)))]
    ids, pairs = np.array([3, 4, 5]), torch.tensor([0, 1])
    frames = torch.as_tensor(np.stack([v, v, v])).requires_grad_(True)
    loss = refiner._flow_term(frames, ids, pairs, targets)
    loss.backward()
    gx = frames.grad[..., 0].sum(1)  # the camera looks along -Z from +Z: u grows with x
    assert gx[2] < 0 < gx[1] and abs(gx[0]) < 1e-6 * abs(gx[2])
    # 2 pixels at the sphere's depth, in world units along x
    depth = float(cam.position[2]) - v[:, 2].mean()
    shift = 2.0 * depth / cam.focal_px
    moved = torch.as_tensor(np.stack([v, v, v + [shift, 0.0, 0.0]]))
    assert refiner._flow_term(moved, ids, pairs, targets) < 0.2 * loss.detach()
