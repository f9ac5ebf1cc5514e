"""Rendered clips, surface samples, windows and the loaders."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from feedforward.data import clips as C
from feedforward.data.procedural import HELD_OUT_MOTIONS, HELD_OUT_SHAPES, AssetConfig, generate
from render.camera import default_camera


@pytest.fixture(scope="module")
def asset():
    return generate(AssetConfig(9, "biped", "walk", 10, resolution=36))


def test_render_clip_views_and_masks(asset):
    clip = C.render_clip(asset, C.ClipConfig(size=48, views=4))
    assert clip.frames.shape == (10, 4, 48, 48, 3) and clip.frames.dtype == np.uint8
    assert clip.masks.shape == (10, 4, 48, 48)
    assert (clip.frames[clip.masks == 0] == 0).all()  # black background
    for view in range(4):
        assert clip.masks[0, view].max() == 255
    # the input view sees the mesh where the camera projects it
    uv, _ = default_camera(48, 48).project(torch.tensor(asset.sequence.vertices[0]))
    centre = uv.mean(0).round().int()
    assert clip.masks[0, 0, centre[1], centre[0]] > 0


def test_surface_samples_track_the_surface(asset):
    seq = asset.sequence
    rng = np.random.default_rng(0)
    face_ids, bary = C.sample_surface(seq.vertices[0], seq.faces, 500, rng)
    np.testing.assert_allclose(bary.sum(1), 1)
    assert (bary >= 0).all()
    tracked = C.interpolate(seq.vertices, seq.faces, face_ids, bary)
    assert tracked.shape == (10, 500, 3)
    naive = np.array([[sum(bary[n, k] * seq.vertices[t, seq.faces[face_ids[n], k]] for k in range(3))
                       for n in range(0, 500, 50)] for t in range(10)])
    np.testing.assert_allclose(tracked[:, ::50], naive, atol=1e-6)


def test_window_indices():
    rng = np.random.default_rng(0)
    for _ in range(50):
        ids = C.window_indices(100, 12, (1, 2, 4), rng)
        stride = ids[1] - ids[0]
        assert len(ids) == 12 and stride in (1, 2, 4) and (np.diff(ids) == stride).all() and ids[-1] < 100
    assert set(np.diff(C.window_indices(20, 12, (1, 2, 4), rng))) == {1}  # only stride 1 fits
    short = C.window_indices(5, 12, (1, 2, 4), rng)
    assert len(short) == 12 and short.max() == 4


def test_cache_and_window_dataset(tmp_path, asset):
    cache = C.ClipCache(tmp_path, C.ClipConfig(size=32, views=4))
    config = AssetConfig(9, "biped", "walk", 10, resolution=36)
    path = cache.get(config)
    mtime = (path / "frames.npy").stat().st_mtime
    assert cache.get(config) == path and (path / "frames.npy").stat().st_mtime == mtime  # cached
    data = C.ClipCache.load(path)
    assert isinstance(data["frames"], np.memmap) and data["frames"].shape == (10, 4, 32, 32, 3)
    np.testing.assert_array_equal(data["vertices"], asset.sequence.vertices)
    ds = C.WindowDataset([path], points=256, length=4, samples_per_clip=3)
    assert len(ds) == 3
    a, b = ds[1], ds[1]
    torch.testing.assert_close(a.points, b.points)  # reproducible per (epoch, index)
    ds.set_epoch(1)
    assert not torch.equal(ds[1].points, a.points)
    assert a.video.shape == (4, 3, 32, 32) and a.masks.shape == (4, 32, 32) and a.points.shape == (4, 256, 3)
    assert a.normals.shape == (256, 3) and torch.allclose(a.normals.norm(dim=1), torch.ones(256), atol=1e-4)
    batch = C.collate([ds[0], ds[2]])
    assert batch.points.shape == (2, 4, 256, 3)
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=C.collate)
    assert next(iter(loader)).video.shape == (3, 4, 3, 32, 32)


def test_streaming_clips_yield_training_windows():
    stream = C.StreamingClips(points=64, length=3, clip_config=C.ClipConfig(size=24, views=1), frames=(4, 6))
    sample = next(iter(stream))
    assert sample.video.shape == (3, 3, 24, 24) and sample.points.shape == (3, 64, 3)


def test_training_split_excludes_held_out_families():
    for i in range(200):
        config = C.training_config(i)
        assert config.family not in HELD_OUT_SHAPES and config.motion not in HELD_OUT_MOTIONS
        assert config.seed >= C.TRAIN_SEED_OFFSET


def test_normals_are_rendered_and_decoded_for_shading():
    """A sphere in front of the camera: its decoded normal points at the camera in the middle and to the
    side at the side; a light along the normal leaves a pixel's colour times the gain, one behind it leaves
    the ambient part, and the background stays black."""
    import trimesh

    sphere = trimesh.creation.icosphere(3, radius=0.4)
    from feedforward.data.procedural import ProceduralAsset
    from render.io.mesh import MeshSequence

    v = len(sphere.vertices)
    seq = MeshSequence(np.repeat(np.asarray(sphere.vertices, np.float32)[None], 3, axis=0),
                       np.asarray(sphere.faces, np.int32), 24.0, np.full((v, 3), 0.8, np.float32))
    asset = ProceduralAsset(AssetConfig(9, "blob", "wave", 3), seq, np.zeros(v, np.int64), np.zeros(v, bool), ["body"])
    plain = C.render_clip(asset, C.ClipConfig(size=48, views=1))
    clip = C.render_clip(asset, C.ClipConfig(size=48, views=1, normals=True))
    assert plain.normals is None and clip.normals.shape == (3, 48, 48, 3) and clip.normals.dtype == np.uint8
    np.testing.assert_array_equal(plain.frames, clip.frames)  # the frames do not depend on the normals pass
    mask, frame = clip.masks[0, 0], clip.frames[0, 0]
    ys, xs = np.nonzero(mask == 255)
    cy, cx = int(np.round(ys.mean())), int(np.round(xs.mean()))
    decode = lambda y, x: clip.normals[0, y, x] / 255.0 * 2 - 1
    assert decode(cy, cx)[2] > 0.95  # facing the camera (+Z)
    # the normals pass samples the pixels as the frame did: at a partly covered pixel, un-premultiplied by the
    # frame's coverage, the normal keeps unit length
    edge = (mask >= 96) & (mask < 255)
    raw = clip.normals[0][edge] / 255.0 / (mask[edge, None] / 255.0) * 2 - 1
    assert edge.sum() > 20 and np.abs(np.linalg.norm(raw, axis=1) - 1).max() < 0.1
    right = xs.max() - 2  # near the silhouette's right edge, still fully covered
    assert decode(cy, right)[0] > 0.6 and abs(decode(cy, right)[1]) < 0.2
    gain = np.array([1.0, 0.8, 0.6])
    facing = C.shade_frames(frame, clip.normals[0], mask, light=np.array([0, 0, 1.0]), ambient=0.2, gain=gain)
    np.testing.assert_allclose(facing[cy, cx], frame[cy, cx] * gain, atol=0.02 * 255)
    behind = C.shade_frames(frame, clip.normals[0], mask, light=np.array([0, 0, -1.0]), ambient=0.2, gain=gain)
    np.testing.assert_allclose(behind[cy, cx], frame[cy, cx] * 0.2 * gain, atol=2)
    assert (facing[mask == 0] == 0).all() and facing[cy, right, 0] < facing[cy, cx, 0]  # the side is darker


def test_shading_augmentation_changes_only_the_frames(tmp_path):
    cache = C.ClipCache(tmp_path, C.ClipConfig(size=32, views=1, normals=True))
    config = AssetConfig(9, "biped", "walk", 10, resolution=36)
    path = cache.get(config)
    assert path.name.endswith("-n") and path != C.ClipCache(tmp_path, C.ClipConfig(size=32, views=1)).path(config)
    assert C.ClipCache.load(path)["normals"].shape == (10, 32, 32, 3)
    unlit, lit = (C.WindowDataset([path], points=64, length=4, shading=p)[0] for p in (0.0, 1.0))
    torch.testing.assert_close(unlit.points, lit.points)
    torch.testing.assert_close(unlit.masks, lit.masks)
    assert not torch.equal(unlit.video, lit.video)
    assert (lit.video.sum(1)[unlit.masks == 0] == 0).all()  # black stays black
    lights = [C.random_shading(np.random.default_rng(i)) for i in range(50)]
    assert all(s["light"][2] > 0.25 and 0.15 <= s["ambient"] <= 0.5 and s["gain"].max() == 1 for s in lights)
    plain = C.ClipCache(tmp_path / "plain", C.ClipConfig(size=32, views=1)).get(config)
    assert C.ClipCache.load(plain)["normals"] is None
    with pytest.raises(C.InputError, match="normals"):
        C.WindowDataset([plain], points=64, length=4, shading=0.5)[0]
    stream = C.StreamingClips(points=16, length=3, clip_config=C.ClipConfig(size=24, views=1), frames=(4, 6),
                              shading=1.0)
    assert next(iter(stream)).video.shape == (3, 3, 24, 24)


def test_cache_name_tells_apart_every_setting(tmp_path):
    from dataclasses import replace
    cache = C.ClipCache(tmp_path, C.ClipConfig(size=32, views=1))
    config = AssetConfig(9, "biped", "walk", 10, resolution=36)
    assert cache.path(config) == C.ClipCache(tmp_path, C.ClipConfig(size=32, views=1)).path(AssetConfig(
        9, "biped", "walk", 10, resolution=36))
    others = [replace(config, amplitude=0.5), replace(config, yaw_deg=30.0), replace(config, texture="checker"),
              replace(config, resolution=40), replace(config, fps=12.0)]
    names = {cache.path(c) for c in others} | {C.ClipCache(tmp_path, C.ClipConfig(size=32, views=1, spp=2)).path(config),
                                               cache.path(config)}
    assert len(names) == len(others) + 2
    small = cache.get(config)
    large = cache.get(replace(config, amplitude=0.3))  # not served the clip made with amplitude 1
    assert small != large
    vertices = [np.asarray(C.ClipCache.load(p)["vertices"]) for p in (small, large)]
    moved = [np.abs(v[-1] - v[0]).max() for v in vertices]
    assert moved[1] < moved[0]
