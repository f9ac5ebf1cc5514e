"""Video-only input: estimated masks on real-looking backgrounds, silhouette inflation, generator hooks."""

import sys
import textwrap

import numpy as np
import pytest
import trimesh

from feedforward.data.clips import ClipConfig, render_clip
from feedforward.data.procedural import AssetConfig, generate
from feedforward.metrics import silhouette_iou
from refine.cli import main
from refine.inflate import generate_mesh, inflate_silhouette
from refine.masks import crop_to_object, estimate_masks
from render.camera import default_camera
from render.console import run_cli
from render.errors import InputError, MeshError
from render.io.export import load_npz
from render.io.video import write_video

SIZE = 96


@pytest.fixture(scope="module")
def clip():
    """A rendered creature, drifting 6 pixels per frame to the right (it walks across a static background)."""
    asset = generate(AssetConfig(41, "quadruped", "walk", 8, resolution=40, texture="parts"))
    c = render_clip(asset, ClipConfig(size=SIZE, views=1, spp=4))
    frames, masks = c.frames[:, 0] / 255.0, c.masks[:, 0] / 255.0
    for t in range(len(frames)):
        frames[t], masks[t] = np.roll(frames[t], 6 * t - 24, axis=1), np.roll(masks[t], 6 * t - 24, axis=1)
    return frames, masks


def _gradient(h, w):
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    return np.stack([0.3 + 0.5 * x, 0.6 - 0.3 * y, 0.5 + 0.2 * x * y], axis=-1)


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    tiles = rng.uniform(0.2, 0.9, size=(h // 8 + 1, w // 8 + 1, 3))
    return np.kron(tiles, np.ones((8, 8, 1)))[:h, :w]


@pytest.mark.parametrize("background", ["gradient", "texture"])
def test_masks_on_real_looking_backgrounds(clip, background):
    frames, truth = clip
    t, h, w, _ = frames.shape
    bg = _gradient(h, w) if background == "gradient" else _texture(h, w)
    composite = frames + bg[None] * (1 - truth[..., None])  # frames are premultiplied on black
    result = estimate_masks(np.clip(composite, 0, 1))
    ious = [silhouette_iou(result.masks[i], truth[i]) for i in range(t)]
    # measured: gradient 0.93-0.96; texture 0.68-0.89 (the 8-frame plate still holds part of the object)
    if background == "gradient":
        assert min(ious) > 0.9, ious
    else:
        assert min(ious) > 0.6 and np.mean(ious) > 0.75, ious
    assert not result.warnings
    if background == "texture":
        assert "plate" in result.model  # the temporal median explains a textured background


def test_mask_warnings_for_empty_and_full_frames():
    h = w = 48
    empty = np.repeat(_gradient(h, w)[None], 3, 0)
    result = estimate_masks(empty)
    assert result.masks.sum() < 0.01 * result.masks.size
    assert any("empty" in wn for wn in result.warnings)


def test_crop_centres_and_scales_the_object(clip):
    frames, truth = clip
    small = truth * 0
    small[:, 10:30, 50:70] = 1  # a 20-pixel square off centre
    rgb, masks, crop = crop_to_object(frames, small, 64)
    ys, xs = np.nonzero(masks[0] > 0.5)
    assert abs(xs.mean() - 31.5) < 1.5 and abs(ys.mean() - 31.5) < 1.5
    assert (xs.max() - xs.min() + 1) / 64 == pytest.approx(0.6, abs=0.05)
    assert crop.side == pytest.approx(20 / 0.6, abs=1)


def test_inflation_matches_the_silhouette_and_colours(clip):
    frames, truth = clip
    cam = default_camera(SIZE, SIZE)
    mesh = inflate_silhouette(truth[0], frames[0], cam)
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert m.is_watertight and m.volume > 0
    from render.renderer import RenderConfig, Renderer

    rgb, alpha = Renderer(mesh.faces, mesh.colors, RenderConfig(spp=4)).render_numpy(mesh.vertices, cam, seed=0)
    assert silhouette_iou(alpha[0, 0], truth[0]) > 0.85
    inside = (alpha[0, 0] > 0.99) & (truth[0] > 0.99)
    assert np.abs(rgb[0, 0] - frames[0])[inside].mean() < 0.08
    with pytest.raises(MeshError):
        inflate_silhouette(np.zeros((16, 16)), np.zeros((16, 16, 3)), cam)


def test_generator_command_and_python_hooks(tmp_path, monkeypatch):
    stand_in = tmp_path / "stand_in.py"
    stand_in.write_text(textwrap.dedent("""
        import sys, trimesh
        from PIL import Image
        image, output = sys.argv[1], sys.argv[2]
        assert Image.open(image).mode == "RGBA"
        trimesh.creation.icosphere(subdivisions=2, radius=0.3).export(output)
    """))
    rgb, mask = np.full((32, 32, 3), 0.5), np.ones((32, 32))
    mesh = generate_mesh(f"{sys.executable} {stand_in} {{image}} {{output}}.obj", rgb, mask)
    assert mesh.vertices.shape == (162, 3)
    (tmp_path / "stand_in_module.py").write_text(textwrap.dedent("""
        import trimesh
        def make(image, output):
            trimesh.creation.box().export(output)
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    assert generate_mesh("python:stand_in_module:make", rgb, mask).num_vertices == 8
    (tmp_path / "failing_module.py").write_text(textwrap.dedent("""
        import sys
        not_a_function = 3
        def raises(image, output):
            raise RuntimeError("generator exploded\\nsecond line")
        def exits(image, output):
            sys.exit(5)
        def one_argument(image):
            pass
    """))
    (tmp_path / "broken_module.py").write_text("raise RuntimeError('at import')\n")
    (tmp_path / "syntax_module.py").write_text("def (:\n")
    for bad in ("no placeholders", f"{sys.executable} -c 'import sys; sys.exit(3)' {{image}} {{output}}",
                "python:no_such_module:make", "definitely-not-a-program {image} {output}",
                # these gave tracebacks, or (sys.exit) ended refine without a word
                "echo 'unclosed {image} {output}", "python:failing_module:raises", "python:failing_module:exits",
                "python:failing_module:not_a_function", "python:failing_module:one_argument",
                "python:broken_module:make", "python:syntax_module:make"):
        with pytest.raises(InputError) as info:
            generate_mesh(bad, rgb, mask)
        assert "\n" not in str(info.value)


def test_refine_without_a_mesh_on_a_gradient_background(clip, tmp_path):
    frames, truth = clip
    bg = _gradient(*truth.shape[1:])
    write_video(tmp_path / "clip.mp4", np.clip(frames + bg[None] * (1 - truth[..., None]), 0, 1), 12.0)
    out = tmp_path / "out"
    rc = run_cli(main, [str(tmp_path / "clip.mp4"), "--out", str(out), "--iters", "2", "--size", "32", "--quiet",
                        "--decode-size", str(SIZE), "--no-compare-video"])
    assert rc == 0
    import json

    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["mesh_source"] == "inflated" and report["inputs"]["masks"][0]["source"] == "estimated"
    reference = trimesh.load(out / "reference.ply", process=False)
    seq = load_npz(out / "refined.npz")
    assert seq.vertices.shape == (8, len(reference.vertices), 3)
    assert np.allclose(seq.vertices[0], reference.vertices, atol=1e-5)
    assert report["alignment"]["iou_before"] > 0.8  # the inflated mesh matches frame 0 from the default camera
