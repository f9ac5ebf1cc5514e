"""The feed-forward network: shapes, windows, training, checkpoints, DDP, the shipped checkpoint."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from feedforward.checkpoint import load_model, load_optimizer, save_model, save_optimizer
from feedforward.model import MotionNetwork, NetworkConfig
from feedforward.predict import MotionPredictor, window_plan

TINY = NetworkConfig(width=32, heads=2, shape_tokens=8, shape_layers=1, blocks=2, points=64, fourier_freqs=4,
                     image_size=32, patch=8, decode_chunk=256)


def _inputs(b, t, v, config=TINY, seed=0):
    g = torch.Generator().manual_seed(seed)
    video = torch.rand(b, t, 3, 32, 32, generator=g)
    pts = torch.rand(b, config.points, 3, generator=g) - 0.5
    nrm = torch.nn.functional.normalize(torch.randn(b, config.points, 3, generator=g), dim=-1)
    col = torch.rand(b, config.points, 3, generator=g)
    verts = torch.rand(b, v, 3, generator=g) - 0.5
    vn = torch.nn.functional.normalize(torch.randn(b, v, 3, generator=g), dim=-1)
    vc = torch.rand(b, v, 3, generator=g)
    uv = torch.rand(b, v, 2, generator=g) * 2 - 1
    return video, pts, nrm, col, verts, vn, vc, uv


@pytest.mark.parametrize("frames,vertices", [(1, 10), (12, 1000), (12, 10_000), (300, 10)])
def test_output_shapes(frames, vertices):
    model = MotionNetwork(TINY).eval()
    with torch.no_grad():
        out = model(*_inputs(1, frames, vertices))
    assert out.shape == (1, frames, vertices, 3) and torch.isfinite(out).all()


def test_untrained_network_is_the_static_baseline():
    inputs = _inputs(2, 5, 50)
    out = MotionNetwork(TINY)(*inputs)
    torch.testing.assert_close(out, inputs[4][:, None].expand(-1, 5, -1, -1))


def test_rotation_6d_gives_proper_rotations_and_identity_at_zero():
    from feedforward.model import rotation_6d

    torch.testing.assert_close(rotation_6d(torch.zeros(6)), torch.eye(3))
    r = rotation_6d(torch.randn(100, 6, generator=torch.Generator().manual_seed(0)))
    torch.testing.assert_close(r.transpose(-1, -2) @ r, torch.eye(3).expand(100, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(100), atol=1e-5, rtol=0)


GLOBAL = replace(TINY, global_motion=True, silhouette_moments=True)
PLAIN = replace(TINY, global_motion=False, silhouette_moments=False)


def test_configs_saved_before_the_global_motion_switches_load_without_them():
    old = {k: v for k, v in PLAIN.to_dict().items() if k not in ("global_motion", "silhouette_moments")}
    assert NetworkConfig.from_dict(old) == PLAIN
    assert NetworkConfig.from_dict(GLOBAL.to_dict()) == GLOBAL
    with pytest.raises(ValueError):
        MotionNetwork(replace(PLAIN, silhouette_moments=True))


def test_global_motion_head_starts_static_and_moves_rigidly_about_the_centroid():
    inputs = _inputs(2, 4, 30, GLOBAL)
    model = MotionNetwork(GLOBAL)
    torch.testing.assert_close(model(*inputs), inputs[4][:, None].expand(-1, 4, -1, -1))  # untrained: static
    # a pose-head bias of a quarter turn about z and a shift: every vertex moves by that rigid motion
    # about the shape points' centroid, and nothing else (the residual head is still zero)
    with torch.no_grad():
        model.pose_head[-1].bias.copy_(torch.tensor([-1.0, 1.0, 0, -1.0, -1.0, 0, 0.1, -0.2, 0.3]))
    out = model(*inputs)
    centre = inputs[1].mean(1)[:, None]
    rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    expected = (inputs[4] - centre) @ rz.T + centre + torch.tensor([0.1, -0.2, 0.3])
    torch.testing.assert_close(out, expected[:, None].expand(-1, 4, -1, -1), atol=1e-5, rtol=0)
    # the pose reaches the loss: its zero-initialised output layer gets gradients
    out.square().sum().backward()
    assert model.pose_head[-1].weight.grad.abs().sum() > 0
    # pose_depth false: the same head, without the shift along the input camera's axis (z)
    flat = MotionNetwork(replace(GLOBAL, pose_depth=False))
    flat.load_state_dict(model.state_dict())
    expected = (inputs[4] - centre) @ rz.T + centre + torch.tensor([0.1, -0.2, 0.0])
    torch.testing.assert_close(flat(*inputs), expected[:, None].expand(-1, 4, -1, -1), atol=1e-5, rtol=0)


def test_moment_features_locate_the_foreground():
    from feedforward.model import moment_features

    frames = torch.zeros(1, 2, 3, 40, 40)
    frames[0, 0, 1, 10:20, 10:20] = 0.5  # a 10 px square, centre (15, 15) px
    frames[0, 1, 0, 20:40, 0:20] = 0.3   # a 20 px square, centre (10, 30) px
    f = moment_features(frames)[0]
    px = lambda c: c / 20 - 1  # a position in pixels from the left/top edge, in [-1, 1]
    torch.testing.assert_close(f[:, 0], torch.tensor([100 / 1600, 400 / 1600]))
    torch.testing.assert_close(f[0, 1:3], torch.tensor([px(15), px(15)]), atol=1e-5, rtol=0)
    torch.testing.assert_close(f[1, 1:3], torch.tensor([px(10), px(30)]), atol=1e-5, rtol=0)
    torch.testing.assert_close(f[1, 6:9], f[1, :3] - f[0, :3])
    var = lambda n: (n * n - 1) / 12 * (2 / 40) ** 2  # variance of n pixel centres, in [-1, 1] units
    torch.testing.assert_close(f[:, 3:5], torch.tensor([[var(10), var(10)], [var(20), var(20)]]), rtol=1e-4, atol=0)
    torch.testing.assert_close(f[:, 5], torch.zeros(2), atol=1e-6, rtol=0)
    torch.testing.assert_close(f[1, -1], torch.log(torch.tensor((0.25 + 1e-4) / (0.0625 + 1e-4))))
    assert torch.isfinite(moment_features(torch.zeros(1, 3, 3, 8, 8))).all()  # empty frames stay finite


def test_paper_configuration_is_constructible():
    paper = NetworkConfig.paper()
    assert (paper.width, paper.shape_tokens, paper.blocks, paper.points) == (768, 64, 16, 4096)
    model = MotionNetwork(replace(paper, image_encoder="conv"))  # DINOv2 weights are not needed to build it
    assert model.num_parameters() > 100_000_000


@pytest.mark.parametrize("per_frame", [True, False])
def test_the_decoders_inference_path_is_its_training_path(per_frame):
    """Without gradients the decoder rearranges its attention for speed (norm weight and scale on the keys, the
    output projection on the values); with them it is PyTorch's own attention. The two agree."""
    from feedforward.model import CrossDecoder

    torch.manual_seed(0)
    decoder = CrossDecoder(32, 4)
    for p in decoder.parameters():
        p.data.normal_(0, 0.4)  # away from the initial norm weights of 1 and biases of 0
    g = torch.Generator().manual_seed(1)
    for batch in (2, 1):  # (one clip: the shared queries' expansion over the frames is a view there)
        queries = torch.randn(*((batch, 5, 37, 32) if per_frame else (batch, 37, 32)), generator=g)
        motion = torch.randn(batch, 5, 8, 32, generator=g)
        trained = decoder(queries, motion)
        assert trained.requires_grad
        with torch.no_grad():
            inferred = decoder(queries, motion)
        assert inferred.shape == (batch, 5, 37, 32)
        torch.testing.assert_close(inferred, trained.detach(), atol=2e-5, rtol=1e-5)
        assert (inferred - trained.detach()).abs().max() > 0  # it did take the other path


def test_decoding_in_small_chunks_on_the_cpu_gives_the_same_positions(monkeypatch):
    import feedforward.model as M

    model = MotionNetwork(replace(TINY, decode_chunk=4096)).eval()
    for p in model.head.parameters():
        p.data.normal_(0, 0.2)  # the head starts at zero offsets
    inputs = _inputs(1, 6, 700)
    with torch.no_grad():
        whole = model(*inputs)
        monkeypatch.setattr(M, "CPU_DECODE_TOKENS", 6 * 64)  # chunks of 64 vertices
        calls = []
        model.point_embed.register_forward_hook(lambda *a: calls.append(1))
        chunked = model(*inputs)
    assert len(calls) == 1 + 11  # the shape encoder's samples, then 700 vertices in chunks of 64
    torch.testing.assert_close(chunked, whole, atol=0, rtol=0)
    assert not torch.equal(whole, inputs[4][:, None].expand_as(whole))


def test_the_inference_rms_norm_is_torchs_rms_norm():
    """``RMSNorm`` (without gradients on the CPU: x times the reciprocal root mean square, times the weight) gives
    ``nn.RMSNorm``'s numbers, with gradients its own path, and keeps its state-dict keys."""
    from feedforward.model import RMSNorm

    fast = RMSNorm(32)
    fast.weight.data = torch.rand(32, generator=torch.Generator().manual_seed(0)) + 0.5
    plain = torch.nn.RMSNorm(32)
    plain.load_state_dict(fast.state_dict())
    x = torch.randn(3, 7, 4, 32, generator=torch.Generator().manual_seed(1)) * 3
    with torch.no_grad():
        torch.testing.assert_close(fast(x), plain(x), atol=1e-6, rtol=1e-6)
    y = fast(x.requires_grad_())
    assert y.requires_grad
    torch.testing.assert_close(y, plain(x))


def test_decoding_from_frame_1_gives_the_later_frames_of_a_whole_decoding():
    """Inference skips the reference frame 0 (its positions are the rest pose): the later frames are those of a
    decoding of every frame, to the bit; a clip of frame 0 alone decodes to no frames."""
    model = MotionNetwork(TINY).eval()
    for p in model.head.parameters():
        p.data.normal_(0, 0.2)
    inputs = _inputs(2, 5, 300)
    with torch.no_grad():
        whole = model(*inputs)
        later = model(*inputs, first=1)
        assert model(*_inputs(1, 1, 300), first=1).shape == (1, 0, 300, 3)
    torch.testing.assert_close(later, whole[:, 1:], atol=0, rtol=0)
    assert not torch.equal(whole[:, 1:], inputs[4][:, None].expand_as(whole[:, 1:]))


def test_the_inference_linear_is_torchs_linear():
    """The decoder's ``Linear`` (a product, then the bias added in place, without gradients on the CPU) gives
    ``nn.Linear``'s numbers, with gradients its own path, and keeps ``nn.Linear``'s state-dict keys."""
    from feedforward.model import Linear

    torch.manual_seed(0)
    fast = Linear(150, 32)
    plain = torch.nn.Linear(150, 32)
    plain.load_state_dict(fast.state_dict())
    x = torch.randn(2, 7, 41, 150)
    with torch.no_grad():
        torch.testing.assert_close(fast(x), plain(x), atol=1e-6, rtol=1e-6)
        assert fast(x).shape == (2, 7, 41, 32)
        torch.testing.assert_close(fast(x[0, 0, 0]), plain(x[0, 0, 0]), atol=1e-6, rtol=1e-6)  # one row
    y = fast(x)
    assert y.requires_grad
    y.sum().backward()
    torch.testing.assert_close(fast.weight.grad, x.reshape(-1, 150).sum(0).expand(32, 150), rtol=1e-4, atol=1e-4)


def test_the_decoding_split_interpolates_half_the_vertices_each_from_three_decoded_neighbours():
    """On a sphere of 2,562 vertices: decoded and interpolated vertices partition the mesh, about half are
    interpolated, each from at least 3 decoded one-ring neighbours with weights summing to 1 (none below -0.5), whose
    weighted mean lies on the vertex's normal; the split follows the positions, not the vertices' order; None (or a
    mesh without faces) decodes everything."""
    import trimesh

    from feedforward.surface import decoding_split
    from render.io.mesh import vertex_normals

    s = trimesh.creation.icosphere(4, radius=0.4)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    split = decoding_split(f, v)
    assert np.array_equal(np.sort(np.concatenate([split.decoded, split.interpolated])), np.arange(len(v)))
    assert 0.45 < len(split.interpolated) / len(v) < 0.6
    w = split.weights.toarray()
    np.testing.assert_allclose(w.sum(1), 1.0)
    assert ((w != 0).sum(1) >= 3).all()
    ring = s.vertex_neighbors
    assert (w >= -0.5).all() and (np.abs(w).sum(1) <= 2 + 1e-9).all() and (w < 0).any()
    for row, u in zip(w, split.interpolated):  # the weights sit on the decoded one-ring neighbours
        assert set(split.decoded[row != 0]) == set(ring[u]) - set(split.interpolated)
    offset = v[split.interpolated] - w @ v[split.decoded]
    normal = vertex_normals(v, f)[split.interpolated]
    tangential = offset - (offset * normal).sum(1, keepdims=True) * normal
    assert np.abs(tangential).max() < 1e-3 * np.abs(offset).max()
    order = np.random.default_rng(0).permutation(len(v))  # the same mesh, its vertices renumbered
    moved = decoding_split(np.argsort(order)[f], v[order])
    assert np.array_equal(np.sort(order[moved.interpolated]), split.interpolated)
    for none in (decoding_split(f, v, None), decoding_split(f[:0], v)):
        assert np.array_equal(none.decoded, np.arange(len(v))) and len(none.interpolated) == 0
        positions = np.random.default_rng(1).random((3, len(v), 3))
        np.testing.assert_array_equal(none.expand(positions, v), positions.astype(np.float32))


def test_interpolated_vertices_follow_a_rigid_motion_exactly_and_a_bend_closely():
    """``expand``: where the decoded vertices move rigidly, the interpolated ones do too (to rounding); under a
    smooth bend they land near the bend's own positions, far nearer than their own neighbours' spacing."""
    import trimesh
    from scipy.spatial.transform import Rotation

    from feedforward.surface import decoding_split

    s = trimesh.creation.icosphere(4, radius=0.4)
    v = np.asarray(s.vertices)
    split = decoding_split(np.asarray(s.faces), v)
    rot = Rotation.from_rotvec([[0, 0, 0], [0.3, -0.5, 0.9], [2.0, 0.1, -0.4]]).as_matrix()
    moved = np.einsum("tij,vj->tvi", rot, v) + np.array([[0, 0, 0], [0.1, 0.2, -0.3], [-0.5, 0, 0.2]])[:, None]
    got = split.expand(moved[:, split.decoded], v)
    np.testing.assert_allclose(got, moved, atol=1e-6)
    bent = v.copy()
    bent[:, 0] += 0.5 * v[:, 1] ** 2  # a smooth bend
    got = split.expand(bent[None, split.decoded], v)[0]
    edge = np.linalg.norm(v[s.edges_unique[:, 0]] - v[s.edges_unique[:, 1]], axis=1).mean()
    assert np.abs(got - bent).max() < 0.05 * edge
    np.testing.assert_array_equal(got[split.decoded], bent[split.decoded].astype(np.float32))


def test_the_predictor_decodes_only_the_split_and_interpolates_the_rest():
    """With interpolation (the default) a large mesh is decoded at its split's vertices only, and those get exactly
    the network's positions for them; small meshes, and ``interpolate=None``, are decoded whole."""
    import trimesh

    from feedforward.predict import INTERPOLATE_MIN_VERTICES
    from feedforward.surface import decoding_split

    big = trimesh.creation.icosphere(4, radius=0.4)
    v, f = np.asarray(big.vertices, np.float32), np.asarray(big.faces)
    assert len(v) >= INTERPOLATE_MIN_VERTICES
    frames = np.random.default_rng(0).random((4, 32, 32, 3)).astype(np.float32)
    seen = []
    model = _NormalPush(TINY)
    model.register_forward_hook(lambda m, args, out: seen.append(args[4].shape[1]))
    whole = MotionPredictor(model, interpolate=None).predict_normalized(frames, v, f, np.ones_like(v))
    part = MotionPredictor(model).predict_normalized(frames, v, f, np.ones_like(v))
    split = decoding_split(f, v)
    assert seen == [len(v), len(split.decoded)]
    np.testing.assert_allclose(part[:, split.decoded], whole[:, split.decoded], atol=1e-6)
    assert np.abs(part - whole).max() < 0.01 and not np.array_equal(part, whole)
    np.testing.assert_array_equal(part[0], v)
    small = trimesh.creation.icosphere(2, radius=0.4)
    MotionPredictor(model).predict_normalized(frames, np.asarray(small.vertices, np.float32), np.asarray(small.faces),
                                              np.ones((len(small.vertices), 3), np.float32))
    assert seen[-1] == len(small.vertices)


def test_window_plan_covers_every_frame_once_after_frame_0():
    for t in (1, 5, 256, 257, 1000):
        plans = window_plan(t, 256, 255)
        assert all(p[0] == 0 and len(p) <= 256 for p in plans)
        rest = np.concatenate([p[1:] for p in plans])
        np.testing.assert_array_equal(np.sort(rest), np.arange(1, t))


def test_overlapping_windows_share_frames_and_their_weights_cross_fade():
    from feedforward.predict import window_weights

    for t, window, stride in ((10, 4, 3), (10, 4, 2), (23, 6, 3), (40, 8, 2), (9, 9, 1), (30, 5, 1)):
        plans = window_plan(t, window, stride)
        assert all(p[0] == 0 and len(p) <= window and np.all(np.diff(p[1:]) == 1) for p in plans)
        assert set(np.concatenate(plans)) == set(range(t))
        if len(plans) > 1:
            assert [p[1] for p in plans] == list(range(1, 1 + stride * len(plans), stride))
        total = np.zeros(t)
        for ids, w in zip(plans, window_weights(plans)):
            assert (w > 0).all() and (w <= 1).all()
            total[ids[1:]] += w[1:]
        if 2 * stride >= window - 1:  # at most two windows share a frame: the cross-fade sums to 1 exactly
            np.testing.assert_allclose(total[1:], 1.0)
    w = window_weights(window_plan(10, 4, 2))  # windows 1-3, 3-5, 5-7, 7-9 share one frame each
    np.testing.assert_allclose(w[0], [1, 1, 1, 0.5])
    np.testing.assert_allclose(w[1], [1, 0.5, 1, 0.5])
    for window, stride in ((4, 4), (4, 0), (1, 1)):
        with pytest.raises(ValueError, match="stride"):
            window_plan(10, window, stride)


class _FrameLocal(torch.nn.Module):
    """A stand-in network whose answer for a frame depends on that frame alone (brightness -> lift)."""

    def __init__(self, config):
        super().__init__()
        self.config = config

    def forward(self, video, points, pn, pc, vertices, normals, colors, uv, first=0):
        lift = video.mean(dim=(2, 3, 4))[:, first:]  # [B, T - first]
        return vertices[:, None] + lift[:, :, None, None] * torch.tensor([0.0, 1.0, 0.0])


def test_windows_are_stitched_in_order():
    import trimesh

    s = trimesh.creation.icosphere(1, radius=0.4)
    v, f = np.asarray(s.vertices, np.float32), np.asarray(s.faces)
    frames = np.random.default_rng(0).random((10, 32, 32, 3)).astype(np.float32)
    windowed = MotionPredictor(_FrameLocal(replace(TINY, window=4, window_stride=3)))
    whole = MotionPredictor(_FrameLocal(replace(TINY, window=16, window_stride=15)))
    a = windowed.predict_normalized(frames, v, f, np.ones_like(v))
    b = whole.predict_normalized(frames, v, f, np.ones_like(v))
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(a[3, :, 1] - v[:, 1], frames[3].mean(), atol=1e-6)
    np.testing.assert_array_equal(a[0], v)  # frame 0 is the reference mesh
    # overlapping windows (a network that answers each frame alone agrees with itself on shared frames)
    for window, stride in ((4, 2), (5, 1)):
        overlapped = MotionPredictor(_FrameLocal(TINY), window=window, window_stride=stride)
        np.testing.assert_allclose(overlapped.predict_normalized(frames, v, f, np.ones_like(v)), b, atol=1e-6)
    for window, stride in ((4, 4), (4, 0), (0, None)):
        with pytest.raises(ValueError, match="stride"):
            MotionPredictor(_FrameLocal(TINY), window=window, window_stride=stride)


class _WindowBias(_FrameLocal):
    """A stand-in whose answer depends on the window: every frame is lifted by the window's first later frame
    number (so a seam between windows is a jump unless the windows are blended)."""

    def forward(self, video, points, pn, pc, vertices, normals, colors, uv, first=0):
        lift = video[:, 1].mean() if video.shape[1] > 1 else video.new_zeros(())
        return vertices[:, None] + (lift + torch.zeros(video.shape[1] - first))[None, :, None, None] * torch.tensor([0.0, 1.0, 0.0])


def test_overlapping_windows_blend_across_the_seam():
    import trimesh

    s = trimesh.creation.icosphere(1, radius=0.4)
    v, f = np.asarray(s.vertices, np.float32), np.asarray(s.faces)
    frames = np.stack([np.full((16, 16, 3), i / 20, np.float32) for i in range(12)])  # brightness = frame / 20
    lift = lambda window, stride: MotionPredictor(_WindowBias(replace(TINY, window=window, window_stride=stride))
                                                  ).predict_normalized(frames, v, f, np.ones_like(v))[:, 0, 1] - v[0, 1]
    tiled = lift(5, 4)  # windows 1-4, 5-8, 9-11: lifts 0.05, 0.25, 0.45 with jumps of 0.2 at the seams
    np.testing.assert_allclose(tiled[1:], np.repeat([0.05, 0.25, 0.45], [4, 4, 3]), atol=1e-6)
    faded = lift(5, 2)  # windows start at 1, 3, 5, 7, 9, each sharing two frames with the next
    np.testing.assert_allclose(faded[[1, 2]], 0.05, atol=1e-6)
    np.testing.assert_allclose(faded[3], (2 * 0.05 + 1 * 0.15) / 3, atol=1e-6)  # 2/3 of window 1, 1/3 of window 2
    assert np.abs(np.diff(faded[1:])).max() < np.abs(np.diff(tiled[1:])).max() / 2
    # the same through the predictor's own window options, and with four windows sharing a frame (stride 1):
    # frame 4 is in the windows starting at 1, 2, 3, 4 (three frames shared between neighbours), with weights
    # min(fade in, fade out) = 1/4, min(3/4, 2/4), min(2/4, 3/4), 1/4
    model = _WindowBias(TINY)
    via_options = MotionPredictor(model, window=5, window_stride=2).predict_normalized(frames, v, f, np.ones_like(v))
    np.testing.assert_allclose(via_options[:, 0, 1] - v[0, 1], faded, atol=1e-6)
    dense = MotionPredictor(model, window=5, window_stride=1).predict_normalized(frames, v, f, np.ones_like(v))
    w, first = np.array([1, 2, 2, 1]) / 4, np.array([1, 2, 3, 4]) / 20
    np.testing.assert_allclose(dense[4, 0, 1] - v[0, 1], (w * first).sum() / w.sum(), atol=1e-6)


def test_tiled_windows_give_each_windows_output_bit_for_bit():
    """The default (stride = window - 1): each frame is its window's prediction exactly, -0.0 included."""
    import trimesh

    class Signed(_FrameLocal):
        def forward(self, video, *rest, first=0):
            out = super().forward(video, *rest, first=first)
            return torch.where(out > 0, out, torch.full_like(out, -0.0))  # some exact negative zeros

    s = trimesh.creation.icosphere(1, radius=0.4)
    v, f = np.asarray(s.vertices, np.float32), np.asarray(s.faces)
    frames = np.random.default_rng(1).random((9, 16, 16, 3)).astype(np.float32)
    model = Signed(TINY)
    got = MotionPredictor(model, window=4, interpolate=None).predict_normalized(frames, v, f, np.ones_like(v))
    assert (np.signbit(got[1:]) & (got[1:] == 0)).any()
    for ids in window_plan(9, 4, 3):
        with torch.no_grad():
            uv = torch.zeros(1, len(v), 2)
            expected = model(torch.as_tensor(frames[ids]).permute(0, 3, 1, 2)[None], None, None, None,
                             torch.as_tensor(v)[None], None, None, uv)[0].numpy()
        assert got[ids[1:]].tobytes() == expected[1:].tobytes()


class _NormalPush(_FrameLocal):
    """A stand-in network that pushes every vertex along its normal (by the frame's brightness)."""

    def forward(self, video, points, pn, pc, vertices, normals, colors, uv, first=0):
        lift = video.mean(dim=(2, 3, 4))[:, first:]  # [B, T - first]
        return vertices[:, None] + lift[:, :, None, None] * normals[:, None]


def test_a_mesh_split_at_seams_is_predicted_as_one_surface():
    """Every face with its own vertices (flat shading, UV seams): the predictor welds the mesh, so the network
    sees smooth normals and the duplicates of a point get one position (no cracks), exactly the welded
    mesh's prediction."""
    import trimesh

    s = trimesh.creation.icosphere(1, radius=0.4)
    v, f = np.asarray(s.vertices, np.float32), np.asarray(s.faces, np.int32)
    soup_v = v[f].reshape(-1, 3)
    soup_f = np.arange(len(soup_v), dtype=np.int32).reshape(-1, 3)
    frames = np.random.default_rng(0).random((5, 32, 32, 3)).astype(np.float32)
    predictor = MotionPredictor(_NormalPush(TINY))
    soup = predictor.predict_normalized(frames, soup_v, soup_f, np.ones_like(soup_v))
    whole = predictor.predict_normalized(frames, v, f, np.ones_like(v))
    np.testing.assert_allclose(soup, whole[:, f.reshape(-1)], atol=1e-6)
    np.testing.assert_array_equal(soup[0], soup_v)
    assert np.abs(soup[1] - soup_v).max() > 0.1  # the stand-in did move the vertices


@pytest.mark.parametrize("config", [PLAIN, GLOBAL], ids=["offsets", "global-motion"])
def test_checkpoint_round_trip(tmp_path, config):
    model = MotionNetwork(config)
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.1)
    save_model(tmp_path / "m.safetensors", model, {"note": "x"})
    back, extra = load_model(tmp_path / "m.safetensors")
    assert extra == {"note": "x"} and back.config == config
    inputs = _inputs(1, 3, 20)
    torch.testing.assert_close(back(*inputs), model.eval()(*inputs))
    opt = torch.optim.AdamW(model.parameters())
    model(*inputs).sum().backward()
    opt.step()
    save_optimizer(tmp_path / "o.safetensors", opt, {"step": 1})
    opt2 = torch.optim.AdamW(MotionNetwork(config).parameters())
    assert load_optimizer(tmp_path / "o.safetensors", opt2) == {"step": 1}
    torch.testing.assert_close(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    (tmp_path / "bad.safetensors").write_bytes(b"garbage")
    from render.errors import InputError

    with pytest.raises(InputError):
        load_model(tmp_path / "bad.safetensors")


def _tiny_train_args(tmp_path, steps):
    return ["--out", str(tmp_path / "run"), "--cache", str(tmp_path / "cache"), "--steps", str(steps),
            "--clips", "3", "--validation-clips", "1", "--clip-size", "32", "--batch", "2", "--tracked-points", "64",
            "--validate-every", str(steps), "--workers", "0", "--warmup", "2", "--window", "4",
            "--net-width", "32", "--net-heads", "2", "--net-shape-tokens", "8", "--net-shape-layers", "1",
            "--net-blocks", "2", "--net-points", "64", "--net-image-size", "32", "--net-patch", "8"]


def test_short_training_lowers_the_loss(tmp_path):
    import json

    from feedforward import train as T

    config = T.config_from_args(_tiny_train_args(tmp_path, 40) + ["--lr", "2e-3"])
    T.train(config, log=lambda *a: None)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    first, last = np.mean([r["loss"] for r in log[:5]]), np.mean([r["loss"] for r in log[-5:]])
    assert last < 0.8 * first, (first, last)
    assert (tmp_path / "run" / "best.safetensors").is_file() and (tmp_path / "run" / "curve.png").is_file()
    from feedforward.checkpoint import read_metadata

    extra = read_metadata(tmp_path / "run" / "best.safetensors")["extra"]
    assert extra["val_static_rec_mse"] > 0 and np.isfinite(extra["val_rec_mse"])
    # resuming continues from the saved step
    T.train(T.config_from_args(_tiny_train_args(tmp_path, 42)), log=lambda *a: None)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log[-2:]] == [41, 42]
    # resuming with another network is a clear error, not a state-dict traceback
    from render.errors import InputError

    with pytest.raises(InputError, match="global_motion"):
        T.train(T.config_from_args(_tiny_train_args(tmp_path, 44) + ["--net-global-motion", "false",
                                                                      "--net-silhouette-moments", "false"]))


def test_a_resumed_run_ends_where_an_uninterrupted_one_does(tmp_path):
    """Resuming restores the weights, the optimiser and the step, and skips the windows already drawn."""
    from feedforward import train as T

    def run(out, steps):
        args = _tiny_train_args(tmp_path, steps)
        args[1] = str(tmp_path / out)
        T.train(T.config_from_args(args + ["--validate-every", "2", "--lr", "2e-3"]), log=lambda *a: None)
        return load_model(tmp_path / out / "last.safetensors")[0].state_dict()

    whole = run("whole", 4)
    run("parts", 2)
    resumed = run("parts", 4)
    for name, value in whole.items():
        torch.testing.assert_close(resumed[name], value, rtol=0, atol=0, msg=name)


def test_training_with_shading_augmentation_caches_normals_and_records_it(tmp_path):
    """``--shading``: the training clips are cached with their normals (under other names), the validation
    clips without; the probability is in the checkpoint's metadata."""
    from feedforward import train as T

    T.train(T.config_from_args(_tiny_train_args(tmp_path, 2) + ["--shading", "1"]), log=lambda *a: None)
    clips = sorted((tmp_path / "cache").iterdir())
    shaded = [p for p in clips if p.name.endswith("-n")]
    assert len(shaded) == 3 and all((p / "normals.npy").is_file() for p in shaded)
    assert len(clips) == 4 and not ((set(clips) - set(shaded)).pop() / "normals.npy").exists()
    _, extra = load_model(tmp_path / "run" / "last.safetensors")
    assert extra["train"]["shading"] == 1.0 and np.isfinite(extra["val_rec_mse"])


def test_rigid_targets_recover_a_rigid_motion_and_ignore_a_deformation():
    from feedforward.model import rotation_6d
    from feedforward.train import rigid_targets

    g = torch.Generator().manual_seed(3)
    ref = torch.rand(2, 50, 3, generator=g) - 0.5
    rot = rotation_6d(torch.randn(2, 4, 6, generator=g))
    shift = torch.randn(2, 4, 1, 3, generator=g) * 0.1
    moved = ref[:, None] @ rot.transpose(-1, -2) + shift
    moved[:, 0] = ref
    torch.testing.assert_close(rigid_targets(moved), moved, atol=1e-5, rtol=0)
    # a squash along the axes of a box's corners (no net rotation or translation) has the identity as its fit
    corners = torch.cartesian_prod(*[torch.tensor([-s, s]) for s in (0.3, 0.2, 0.1)])[None]
    squash = corners * torch.tensor([1.2, 1 / 1.2, 1.0])
    target = rigid_targets(torch.stack([corners, squash], dim=1))
    torch.testing.assert_close(target[:, 1], corners, atol=1e-6, rtol=0)


def test_pose_loss_is_zero_at_the_true_pose_and_its_gradient_matches_finite_differences():
    from feedforward.model import rotation_6d
    from feedforward.train import pose_mse

    g = torch.Generator().manual_seed(4)
    ref = torch.rand(1, 20, 3, generator=g, dtype=torch.float64) - 0.5
    centre = ref.mean(1)
    raw = torch.randn(1, 3, 6, generator=g, dtype=torch.float64)
    trans = torch.randn(1, 3, 3, generator=g, dtype=torch.float64) * 0.1
    rot = rotation_6d(raw)
    target = (ref[:, None] - centre[:, None, None]) @ rot.transpose(-1, -2) + (centre[:, None] + trans)[:, :, None]
    assert float(pose_mse((rot, trans, centre), ref, target)) < 1e-20
    # away from it, against finite differences in the 6D rotation and the translation
    raw0 = (raw + 0.3 * torch.randn(1, 3, 6, generator=g, dtype=torch.float64)).requires_grad_()
    trans0 = torch.zeros(1, 3, 3, dtype=torch.float64, requires_grad=True)
    assert float(pose_mse((rotation_6d(raw0.detach()), trans0.detach(), centre), ref, target)) > 1e-3
    assert torch.autograd.gradcheck(lambda r, t: pose_mse((rotation_6d(r), t, centre), ref, target), (raw0, trans0))


def test_training_with_the_pose_loss_records_it_and_teaches_the_pose_head(tmp_path):
    """``--pose-loss``: logged per step, in the checkpoint's metadata; over a short run it falls."""
    import json

    from feedforward import train as T

    T.train(T.config_from_args(_tiny_train_args(tmp_path, 40) + ["--lr", "2e-3", "--pose-loss", "1"]),
            log=lambda *a: None)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    first, last = np.mean([r["pose_loss"] for r in log[:5]]), np.mean([r["pose_loss"] for r in log[-5:]])
    assert last < 0.8 * first, (first, last)
    for r in log:
        assert abs(r["loss"] - (r["rec_mse"] + r["pose_loss"])) < 1e-6 * max(1.0, r["loss"])
    _, extra = load_model(tmp_path / "run" / "last.safetensors")
    assert extra["train"]["pose_loss"] == 1.0


def test_training_can_start_from_a_checkpoint(tmp_path):
    from feedforward import train as T
    from feedforward.checkpoint import load_model, read_metadata
    from render.errors import InputError

    args = _tiny_train_args(tmp_path, 2)
    T.train(T.config_from_args(args), log=lambda *a: None)
    start, _ = load_model(tmp_path / "run" / "last.safetensors")
    # a fine-tuning run with a zero learning rate keeps the weights it started from, and records where from
    logs = []
    tuned = args[:1] + [str(tmp_path / "tuned")] + args[2:] + ["--init", str(tmp_path / "run" / "last.safetensors"),
                                                               "--lr", "0"]
    T.train(T.config_from_args(tuned), log=logs.append)
    assert any("initialised from" in line for line in logs)
    end, extra = load_model(tmp_path / "tuned" / "last.safetensors")
    for (name, a), b in zip(start.state_dict().items(), end.state_dict().values()):
        assert torch.equal(a, b), name
    assert extra["train"]["init"].endswith("last.safetensors")
    # without --init the same run (same seed) starts from its own initialisation, not the checkpoint
    T.train(T.config_from_args(args[:1] + [str(tmp_path / "fresh")] + args[2:] + ["--lr", "0"]), log=lambda *a: None)
    fresh, _ = load_model(tmp_path / "fresh" / "last.safetensors")
    assert not all(torch.equal(a, b) for a, b in zip(start.state_dict().values(), fresh.state_dict().values()))
    # a resumed run ignores --init (here a file that no longer exists)
    T.train(T.config_from_args(tuned[:-4] + ["--init", str(tmp_path / "gone.safetensors"), "--lr", "0"]
                               + ["--steps", "3"]), log=lambda *a: None)
    assert read_metadata(tmp_path / "tuned" / "last.safetensors")["extra"]["step"] == 3
    # another network is a clear error before any clip is rendered
    with pytest.raises(InputError, match="width"):
        T.train(T.config_from_args(args[:1] + [str(tmp_path / "other")] + args[2:] +
                                   ["--init", str(tmp_path / "run" / "last.safetensors"), "--net-width", "16",
                                    "--cache", str(tmp_path / "unused")]))
    assert not (tmp_path / "unused").exists()


@pytest.mark.timeout(420)
def test_distributed_data_parallel_on_cpu_with_gloo(tmp_path):
    """Two processes (torchrun, gloo) train; a run stopped and resumed ends bitwise where an uninterrupted one
    does (each rank restores the weights, the optimiser and the step, and skips the windows it drew)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")

    def run(out, steps, port):
        args = _tiny_train_args(tmp_path, steps) + ["--validate-every", "2", "--lr", "2e-3"]
        args[1] = str(tmp_path / out)
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(port),
               "-m", "feedforward.train"] + args
        result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parents[1],
                                timeout=90)
        assert result.returncode == 0, result.stderr[-2000:]
        return result

    run("whole", 4, 29517)
    run("parts", 2, 29518)
    assert "resumed at step 2" in run("parts", 4, 29519).stdout
    whole = load_model(tmp_path / "whole" / "last.safetensors")[0].state_dict()
    resumed = load_model(tmp_path / "parts" / "last.safetensors")[0].state_dict()
    for name, value in whole.items():
        torch.testing.assert_close(resumed[name], value, rtol=0, atol=0, msg=name)
    # the two ranks drew different windows: a single process's run of the same steps ends elsewhere
    args = _tiny_train_args(tmp_path, 4) + ["--validate-every", "2", "--lr", "2e-3"]
    args[1] = str(tmp_path / "single")
    from feedforward import train as T

    T.train(T.config_from_args(args), log=lambda *a: None)
    single = load_model(tmp_path / "single" / "last.safetensors")[0].state_dict()
    assert not all(torch.equal(single[name], value) for name, value in whole.items())


@pytest.mark.parametrize("extra,message", [
    (["--steps", "-1"], "--steps"), (["--batch", "0"], "--batch"), (["--window", "0"], "--window"),
    (["--lr", "nan"], "--lr"), (["--clips", "0"], "--clips"), (["--workers", "-1"], "--workers"),
    (["--bf16", "maybe"], "--bf16"), (["--resume", "maybe"], "expected true or false"),
    (["--net-heads", "3"], "not divisible by heads"), (["--net-image-encoder", "foo"], "image_encoder"),
    (["--net-window-stride", "300"], "windows start with frame 0"), (["--clip-size", "4"], "--clip-size"),
    (["--shading", "1.5"], "--shading"), (["--shading", "nan"], "--shading"),
    (["--pose-loss", "-1"], "--pose-loss"),
    (["--pose-loss", "1", "--net-global-motion", "false", "--net-silhouette-moments", "false"], "needs --net-global-motion"),
])
def test_bad_training_options_are_one_line_errors(tmp_path, capsys, extra, message):
    """Refused while the options are read: nothing is created or rendered."""
    from feedforward import ablate
    from feedforward import train as T
    from render.console import run_cli

    for main in (T.main, ablate.main):
        assert run_cli(main, _tiny_train_args(tmp_path, 2) + extra) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and message in err and "\n" not in err, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()


def test_unwritable_training_folders_are_one_line_errors_and_create_nothing(tmp_path, capsys):
    from feedforward import train as T
    from render.console import run_cli

    blocker = tmp_path / "file"
    blocker.write_text("x")
    for option in ("--out", "--cache"):
        args = _tiny_train_args(tmp_path, 2)
        args[args.index(option) + 1] = str(blocker / "sub")  # under a file: cannot be created
        assert run_cli(T.main, args) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and option in err and "\n" not in err, err
        # the other folder was not created either
        assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()
    assert blocker.read_text() == "x"


def test_ablate_help_names_the_ablation_command(capsys):
    from feedforward import ablate
    from render.console import run_cli

    with pytest.raises(SystemExit):
        run_cli(ablate.main, ["--help"])
    text = capsys.readouterr().out
    assert text.startswith("usage: mesh4d-ablate") and "Ablations" in text


def test_ablation_switches_change_what_the_network_attends_to():
    """With the same (random, non-zero) weights: without global attention a frame's output depends on no
    other frame's image; with it, it does. Switching off frame attention or the reference token changes the
    output (a weaker check: only that the switch is honoured)."""
    torch.manual_seed(0)
    weights = MotionNetwork(TINY).state_dict()
    weights = {k: torch.randn_like(v) * 0.2 if v.is_floating_point() else v for k, v in weights.items()}

    def net(**switches):
        model = MotionNetwork(replace(TINY, **switches)).eval()
        missing, _ = model.load_state_dict(weights, strict=False)  # the same weights, less any switched off
        assert not missing
        return model

    inputs = list(_inputs(1, 5, 40))
    changed = [x.clone() for x in inputs]
    changed[0][:, 2] = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(9))
    others = [0, 1, 3, 4]
    with torch.no_grad():
        full, full_changed = net()(*inputs), net()(*changed)
        local, local_changed = net(global_attention=False)(*inputs), net(global_attention=False)(*changed)
        assert (full[:, others] - full_changed[:, others]).abs().max() > 1e-4
        torch.testing.assert_close(local[:, others], local_changed[:, others])
        assert (local[:, 2] - local_changed[:, 2]).abs().max() > 1e-4
        assert (net(frame_attention=False)(*inputs) - full).abs().max() > 1e-4
        assert (net(reference_token=False)(*inputs) - full).abs().max() > 1e-4


def test_ablation_command_prints_the_table(tmp_path, capsys):
    from feedforward import ablate

    args = _tiny_train_args(tmp_path, 2)
    assert ablate.main(args) == 0
    out = capsys.readouterr().out
    assert out.count("\n| ") >= 4 and "no reference token" in out and "val Rec MSE" in out
