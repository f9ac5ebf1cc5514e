"""Exports: npz sequences, morph-target glTF (round trip, PCA, Khronos validator), atomic writes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from render.errors import MeshError, OutputError
from render.io import export
from render.io.atomic import atomic_dir
from render.io.export import load_npz, morph_targets, save_npz, write_morph_glb
from render.io.gltf import GltfAsset, load_animation
from render.io.mesh import MeshSequence
from render.io.validate import validate_gltf, validator_home


def wave(frames: int, seed: int = 0) -> MeshSequence:
    s = trimesh.creation.icosphere(2, radius=0.4)
    v = np.asarray(s.vertices, np.float32)
    t = np.arange(frames)[:, None, None] / 24
    moved = v[None] + 0.05 * np.sin(2 * np.pi * t + 3 * v[None, :, :1]) * [0, 1, 0]
    colors = np.random.default_rng(seed).random((len(v), 3)).astype(np.float32)
    return MeshSequence(moved.astype(np.float32), np.asarray(s.faces), 24.0, colors, name="wave")


def test_npz_round_trip(tmp_path):
    seq = wave(10)
    save_npz(tmp_path / "s.npz", seq)
    back = load_npz(tmp_path / "s.npz")
    np.testing.assert_array_equal(back.vertices, seq.vertices)
    np.testing.assert_array_equal(back.faces, seq.faces)
    assert back.fps == 24.0 and back.vertices.dtype == np.float32 and back.faces.dtype == np.int32
    with np.load(tmp_path / "s.npz") as data:
        assert {"vertices", "faces", "fps"} <= set(data.files)


@pytest.mark.parametrize("case", ["missing", "corrupt", "no_faces", "nan", "pickled", "bad_fps"])
def test_bad_npz(tmp_path, case):
    path = tmp_path / "s.npz"
    seq = wave(3)
    if case == "corrupt":
        path.write_bytes(b"PK\x03\x04 broken")
    elif case == "no_faces":
        np.savez(path, vertices=seq.vertices)
    elif case == "nan":
        v = seq.vertices.copy()
        v[2, 5, 0] = np.nan
        np.savez(path, vertices=v, faces=seq.faces, fps=24.0)
    elif case == "pickled":
        np.savez(path, vertices=np.array([object()], dtype=object), faces=seq.faces)
    elif case == "bad_fps":
        np.savez(path, vertices=seq.vertices, faces=seq.faces, fps=0.0)
    with pytest.raises(MeshError) as info:
        load_npz(path)
    assert "\n" not in str(info.value)


def test_morph_glb_round_trip_is_exact_at_every_frame(tmp_path):
    seq = wave(30)
    write_morph_glb(tmp_path / "a.glb", seq)
    back = load_animation(tmp_path / "a.glb", fps=seq.fps)
    assert back.num_frames == 30
    np.testing.assert_allclose(back.vertices, seq.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, seq.faces)
    np.testing.assert_allclose(back.colors, seq.colors, atol=1e-5)
    # an independent reader sees the rest pose and the morph targets
    scene = trimesh.load(tmp_path / "a.glb", process=False)
    geom = list(scene.geometry.values())[0]
    np.testing.assert_allclose(geom.vertices, seq.vertices[0], atol=1e-6)
    asset = GltfAsset(tmp_path / "a.glb")
    assert len(asset.gltf.meshes[0].primitives[0].targets) == 29


def test_long_clips_are_compressed_into_pca_targets(tmp_path):
    seq = wave(300)
    morph = morph_targets(seq.vertices, max_targets=16)
    assert morph.targets.shape[0] == 16
    np.testing.assert_allclose(morph.weights[0], 0, atol=1e-9)
    write_morph_glb(tmp_path / "long.glb", seq, max_targets=16)
    back = load_animation(tmp_path / "long.glb", fps=seq.fps)
    assert back.num_frames == 300
    # this motion is low-rank (sin(a + b) = sin a cos b + cos a sin b): 16 components reproduce it
    assert np.abs(back.vertices - seq.vertices).max() < 1e-4
    assert len(GltfAsset(tmp_path / "long.glb").gltf.meshes[0].primitives[0].targets) == 16


def test_single_frame_sequence_exports(tmp_path):
    seq = wave(1)
    write_morph_glb(tmp_path / "one.glb", seq)
    np.testing.assert_allclose(GltfAsset(tmp_path / "one.glb").rest_mesh().vertices, seq.vertices[0], atol=1e-6)


@pytest.mark.skipif(validator_home() is None, reason="node or the gltf-validator npm package is missing")
@pytest.mark.parametrize("frames,max_targets", [(30, 256), (300, 16)])
def test_khronos_validator_accepts_the_export(tmp_path, frames, max_targets):
    write_morph_glb(tmp_path / "v.glb", wave(frames), max_targets=max_targets)
    report = validate_gltf(tmp_path / "v.glb")
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]


def test_validator_reports_errors_on_a_broken_file(tmp_path):
    if validator_home() is None:
        pytest.skip("node or the gltf-validator npm package is missing")
    (tmp_path / "bad.glb").write_bytes(b"glTF\x02\x00\x00\x00" + b"\x00" * 16)
    assert validate_gltf(tmp_path / "bad.glb")["errors"] > 0


def test_exports_are_atomic(tmp_path, monkeypatch):
    seq = wave(5)
    target = tmp_path / "a.glb"
    write_morph_glb(target, seq)
    before = target.read_bytes()
    with pytest.raises(OutputError, match="exists"):
        write_morph_glb(target, seq, overwrite=False)

    def explode(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(export.np, "savez_compressed", explode)
    with pytest.raises(RuntimeError):
        save_npz(tmp_path / "s.npz", seq)
    assert not (tmp_path / "s.npz").exists()
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.glb"]


def test_atomic_dir(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "x").write_text("1")
    assert (out / "x").read_text() == "1"
    with pytest.raises(OutputError, match="exists"):
        with atomic_dir(out):
            pass
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(out, overwrite=True) as tmp:
            (tmp / "x").write_text("2")
            raise KeyboardInterrupt
    assert (out / "x").read_text() == "1"
    with atomic_dir(out, overwrite=True) as tmp:
        (tmp / "y").write_text("3")
    assert sorted(p.name for p in out.iterdir()) == [".mesh4d-output", "y"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
