"""The differentiable renderer: gradients against finite differences, analytic areas, recovery, colours."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from render.camera import Camera, default_camera
from render.errors import CameraError, InputError, MeshError
from render.renderer import RenderConfig, Renderer, render_wrapped


def sphere(subdivisions: int, radius: float, center=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions, radius=radius)
    v = np.asarray(s.vertices, np.float32) + np.asarray(center, np.float32)
    colors = (0.5 + 0.5 * np.asarray(s.vertices) / radius).astype(np.float32)
    return v, np.asarray(s.faces), colors


def smooth_weights(h: int, w: int, channels: int | None = None, seed: int = 0) -> torch.Tensor:
    """A low-frequency weight image: pixel-scale noise in the weights would swamp finite differences."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    shape = (h, w) if channels is None else (h, w, channels)
    out = np.zeros(shape)
    for c in range(1 if channels is None else channels):
        a, b, p, q = rng.uniform(1, 3, 4)
        field = np.sin(a * 2 * x + p) * np.cos(b * 2 * y + q) + 0.5 * x
        if channels is None:
            out = field
        else:
            out[..., c] = field
    return torch.tensor(out, dtype=torch.float32)


def sphere_silhouette_area(radius: float, camera: Camera, center) -> float:
    """Area in pixels of a sphere's perspective image: an ellipse, the cut of its tangent cone.

    Cone half-angle a = asin(r / d), axis at angle theta to the optical axis; on the image plane at focal
    length f the semi-axes are f sin(a) cos(a) / (cos^2 theta - sin^2 a) and f sin(a) / sqrt(cos^2 theta - sin^2 a).
    """
    rel = np.asarray(center, np.float64) - np.asarray(camera.position)
    d = np.linalg.norm(rel)
    a = math.asin(radius / d)
    cos_t = float(np.dot(rel / d, camera.basis()[2]))
    f = camera.focal_px
    denom = cos_t ** 2 - math.sin(a) ** 2
    return math.pi * (f * math.sin(a) * math.cos(a) / denom) * (f * math.sin(a) / math.sqrt(denom))


# --- gradients -----------------------------------------------------------------------------------

def _loss(rgb, alpha, w_rgb, w_alpha, which):
    if which == "rgb":
        return (rgb[0, 0] * w_rgb).sum()
    return (alpha[0, 0] * w_alpha).sum()


@pytest.mark.parametrize("which", ["rgb", "silhouette"])
def test_vertex_gradients_match_central_finite_differences(which):
    v, f, c = sphere(1, 0.35)  # 42 vertices
    cam = default_camera(64, 64)
    renderer = Renderer(f, c, RenderConfig(spp=4, sppc=16, sppp=16, seed=1))
    w_rgb, w_alpha = smooth_weights(64, 64, 3), smooth_weights(64, 64)

    x = torch.tensor(v, requires_grad=True)
    grads = []
    for _ in range(6):
        out = renderer.render(x, cam)
        x.grad = None
        _loss(out.rgb, out.alpha, w_rgb, w_alpha, which).backward()
        grads.append(x.grad.numpy().copy())
    ad = np.mean(grads, axis=0)

    def loss_at(vertices):
        rgb, alpha = renderer.render_numpy(vertices, cam, spp=1024, seed=7)
        return float(_loss(torch.from_numpy(rgb), torch.from_numpy(alpha), w_rgb, w_alpha, which))

    eps = 4e-3
    # The rigid translation (sum of vertex gradients) plus single vertices on and inside the silhouette.
    uv, _ = cam.project(torch.tensor(v))
    radial = np.linalg.norm(v[:, :2], axis=1)
    rim = int(np.argmax(radial * (v[:, 2] > -0.05)))
    front = int(np.argmax(v[:, 2]))
    checks = []
    for axis in range(3):
        d = np.zeros(3, np.float32)
        d[axis] = eps
        fd = (loss_at(v + d) - loss_at(v - d)) / (2 * eps)
        checks.append(("translation", axis, ad[:, axis].sum(), fd))
    for vertex in (rim, front):
        for axis in range(3):
            d = np.zeros_like(v)
            d[vertex, axis] = eps
            fd = (loss_at(v + d) - loss_at(v - d)) / (2 * eps)
            checks.append((f"vertex {vertex}", axis, ad[vertex, axis], fd))
    # Relative to the largest component of each group: the silhouette has no interior term, so the
    # front vertex's gradients there are exactly zero in both estimates.
    scales = {name: max(abs(fd) for n, _, _, fd in checks if n == name) for name, _, _, _ in checks}
    assert scales["translation"] > 0 and scales[f"vertex {rim}"] > 0
    for name, axis, a, fd in checks:
        scale = max(scales[name], 1e-3 * scales["translation"])
        assert abs(a - fd) <= 0.08 * scale, f"{which} {name} axis {axis}: AD {a:.4f} vs FD {fd:.4f}"


def test_wrapped_bridge_agrees_with_renderer():
    v, f, c = sphere(1, 0.35)
    cam = default_camera(48, 48)
    renderer = Renderer(f, c, RenderConfig(spp=8, sppc=8, sppp=8))
    w = smooth_weights(48, 48)
    x = torch.tensor(v, requires_grad=True)
    ours, wrapped = [], []
    for _ in range(6):
        x.grad = None
        (renderer.render(x, cam).alpha[0, 0] * w).sum().backward()
        ours.append(x.grad.sum(0).numpy())
        x.grad = None
        (render_wrapped(renderer, x, cam, silhouette=True, spp=8)[..., 0] * w).sum().backward()
        wrapped.append(x.grad.sum(0).numpy())
    a, b = np.mean(ours, 0), np.mean(wrapped, 0)
    assert np.abs(a - b).max() <= 0.08 * np.abs(b).max(), (a, b)


def test_several_frames_and_cameras_keep_their_own_gradients():
    """The dr.wrap pitfalls (zeroed or crossed gradients across frames) must not occur."""
    v, f, c = sphere(1, 0.3)
    cams = [default_camera(48, 48), default_camera(48, 48).orbit(90)]
    renderer = Renderer(f, c, RenderConfig(spp=4, sppc=8, sppp=8))
    w = smooth_weights(48, 48)
    w = torch.stack([w, -w.flip(1)])[:, None]  # per-frame weights [T, 1, H, W]: gradients differ by frame
    shifted = v + np.array([0.15, 0.05, 0.0], np.float32)
    frames = torch.tensor(np.stack([v, shifted]), requires_grad=True)
    batch, single = [], []
    for _ in range(6):
        frames.grad = None
        out = renderer.render(frames, cams)
        (out.alpha * w).sum().backward()
        batch.append(frames.grad.sum(1).numpy())  # [T, 3]
        per = []
        for t, frame in enumerate((v, shifted)):
            x = torch.tensor(frame, requires_grad=True)
            (renderer.render(x, cams).alpha[0] * w[t]).sum().backward()
            per.append(x.grad.sum(0).numpy())
        single.append(np.stack(per))
    a, b = np.mean(batch, 0), np.mean(single, 0)
    assert np.abs(b[0] - b[1]).max() > 0.2 * np.abs(b).max(), "test needs frames with different gradients"
    assert np.abs(a - b).max() <= 0.08 * np.abs(b).max(), (a, b)
    # A loss on frame 1 only gives frame 0 no gradient at all.
    frames.grad = None
    (renderer.render(frames, cams).alpha[1] * w[1]).sum().backward()
    assert torch.all(frames.grad[0] == 0) and torch.any(frames.grad[1] != 0)


# --- forward values ------------------------------------------------------------------------------

@pytest.mark.parametrize("center", [(0.0, 0.0, 0.0), (0.35, -0.2, 0.1)])
def test_sphere_silhouette_area_matches_analytic_projection(center):
    radius = 0.3
    v, f, c = sphere(5, radius, center)  # 10k vertices: the inscribed polygon loses < 0.1% of the area
    cam = default_camera(256, 256)
    renderer = Renderer(f, c, RenderConfig(spp=16))
    _, alpha = renderer.render_numpy(v, cam)
    measured = float(alpha.sum())
    expected = sphere_silhouette_area(radius, cam, center)
    assert abs(measured - expected) / expected < 0.02, (measured, expected)


def test_vertex_colours_land_where_expected():
    """Red quad at +X appears right, green at +Y at the top, blue at -X left; camera.project agrees."""
    quads, colors, faces = [], [], []
    for k, (cx, cy, color) in enumerate([(0.3, 0.0, (1, 0, 0)), (0.0, 0.3, (0, 1, 0)), (-0.3, 0.0, (0, 0, 1))]):
        s = 0.08
        quads += [[cx - s, cy - s, 0], [cx + s, cy - s, 0], [cx + s, cy + s, 0], [cx - s, cy + s, 0]]
        colors += [color] * 4
        faces += [[4 * k, 4 * k + 1, 4 * k + 2], [4 * k, 4 * k + 2, 4 * k + 3]]
    v = np.asarray(quads, np.float32)
    cam = default_camera(96, 96)
    renderer = Renderer(np.asarray(faces), np.asarray(colors, np.float32), RenderConfig(spp=4))
    rgb, alpha = renderer.render_numpy(v, cam)
    image = rgb[0, 0]
    for k, channel in enumerate((0, 1, 2)):
        centre = torch.tensor(v[4 * k:4 * k + 4].mean(0))
        (u, row), _ = cam.project(centre)
        px = image[int(row), int(u)]
        expected = np.zeros(3)
        expected[channel] = 1
        np.testing.assert_allclose(px, expected, atol=1e-3)
    assert image[:, :40, 0].sum() == 0 and image[:, 56:, 2].sum() == 0  # red never left, blue never right
    assert image[:40, :, 1].sum() > 0 and image[56:, :, 1].sum() == 0    # green at the top only
    assert alpha[0, 0].max() == pytest.approx(1.0) and alpha[0, 0, 0, 0] == 0


def test_colours_given_per_call_replace_the_renderers_for_that_call_only():
    """``render_numpy(colors=...)``: per-frame vertex colours give what a renderer built with them gives, the
    renderer's own colours come back for the next call, and bad colours are refused."""
    v, f, colors = sphere(2, 0.3)
    other = np.ascontiguousarray(colors[:, ::-1])
    cam = default_camera(32, 32)
    frames = np.stack([v, v + np.array([0.05, 0, 0], np.float32)])
    renderer = Renderer(f, colors, RenderConfig(spp=2))
    own, _ = renderer.render_numpy(frames, cam, seed=3)
    mixed, _ = renderer.render_numpy(frames, cam, seed=3, colors=np.stack([other, colors]))
    reference, _ = Renderer(f, other, RenderConfig(spp=2)).render_numpy(frames, cam, seed=3)
    np.testing.assert_allclose(mixed[0], reference[0], atol=1e-6)
    np.testing.assert_allclose(mixed[1], own[1], atol=1e-6)
    assert np.abs(mixed[0] - own[0]).max() > 0.1
    np.testing.assert_array_equal(renderer.render_numpy(frames, cam, seed=3)[0], own)
    for bad in (other[:-1], -other, np.full_like(other, np.nan)):
        with pytest.raises(InputError, match="colors"):
            renderer.render_numpy(v, cam, colors=bad)


def test_gradient_descent_recovers_a_small_translation():
    v, f, c = sphere(2, 0.3)
    cam = default_camera(64, 64)
    renderer = Renderer(f, c, RenderConfig(spp=4, sppc=2, sppp=2, seed=3))
    true = torch.tensor([0.04, -0.03, 0.0])
    _, target = renderer.render_numpy(v + true.numpy(), cam, spp=64)
    target = torch.from_numpy(target)
    base = torch.tensor(v)
    offset = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([offset], lr=0.004)
    for _ in range(60):
        opt.zero_grad()
        out = renderer.render(base + offset, cam)
        ((out.alpha - target) ** 2).mean().backward()
        opt.step()
    error = (offset.detach() - true)[:2].abs().max().item()
    assert error < 0.008, (offset, true)


# --- bad input -----------------------------------------------------------------------------------

def test_bad_inputs_raise_typed_errors():
    v, f, c = sphere(1, 0.3)
    renderer = Renderer(f, c, RenderConfig(spp=1))
    cam = default_camera(32, 32)
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        renderer.render_numpy(bad, cam)
    with pytest.raises(InputError, match="shape"):
        renderer.render_numpy(v[:-1], cam)
    with pytest.raises(CameraError, match="resolution"):
        renderer.render_numpy(v, [cam, default_camera(64, 64)])
    with pytest.raises(MeshError, match="out of range"):
        Renderer(np.array([[0, 1, 99]]), c[:3])
    with pytest.raises(MeshError, match="no faces"):
        Renderer(np.zeros((0, 3), int), c)
    with pytest.raises(InputError, match="spp"):
        RenderConfig(spp=0)


@pytest.mark.slow
def test_every_vertex_gradient_of_a_tiny_mesh_matches_finite_differences_at_128px():
    """All 6 x 3 vertex gradients of an octahedron, RGB and silhouette together (make test-all)."""
    v = np.array([[0.3, 0, 0], [-0.3, 0, 0], [0, 0.3, 0], [0, -0.3, 0], [0, 0, 0.3], [0, 0, -0.3]], np.float32)
    v = v @ np.array([[0.9, 0.3, 0.3], [-0.3, 0.95, 0.0], [-0.3, -0.1, 0.95]], np.float32)  # no symmetry
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    c = np.random.default_rng(0).random((6, 3)).astype(np.float32)
    cam = default_camera(128, 128)
    renderer = Renderer(f, c, RenderConfig(spp=4, sppc=32, sppp=32, seed=2))
    w_rgb, w_alpha = smooth_weights(128, 128, 3, seed=4), smooth_weights(128, 128, seed=5)
    x = torch.tensor(v, requires_grad=True)
    grads = []
    for _ in range(8):
        out = renderer.render(x, cam)
        x.grad = None
        ((out.rgb[0, 0] * w_rgb).sum() + (out.alpha[0, 0] * w_alpha).sum()).backward()
        grads.append(x.grad.numpy().copy())
    ad = np.mean(grads, axis=0)

    def loss_at(vertices):
        rgb, alpha = renderer.render_numpy(vertices, cam, spp=4096, seed=11)
        return float((torch.from_numpy(rgb[0, 0]) * w_rgb).sum() + (torch.from_numpy(alpha[0, 0]) * w_alpha).sum())

    eps = 2e-3
    fd = np.zeros_like(v)
    for i in range(len(v)):
        for axis in range(3):
            d = np.zeros_like(v)
            d[i, axis] = eps
            fd[i, axis] = (loss_at(v + d) - loss_at(v - d)) / (2 * eps)
    scale = np.abs(fd).max()
    assert np.abs(ad - fd).max() <= 0.05 * scale, (ad, fd)
    assert np.abs(ad - fd).mean() <= 0.015 * scale, (ad, fd)


def test_forward_renders_and_geometry_updates_give_the_same_bits_on_one_thread_and_on_every_core():
    """forward_threads changes nothing but the speed: images (spp 2 and 4) and the one-thread gradients that
    follow geometry updates (a BVH rebuild per frame) are bitwise the same with forward_threads 1 and None."""
    v, f, c = sphere(3, 0.3)
    rng = np.random.default_rng(3)
    frames = (v[None] + rng.normal(0, 0.02, (3, 1, 3)) + rng.normal(0, 0.003, (3,) + v.shape)).astype(np.float32)
    camera = default_camera(64, 64)

    def run(forward_threads):
        renderer = Renderer(f, c, RenderConfig(threads=1, forward_threads=forward_threads))
        images = [renderer.render_numpy(frames, camera, spp=spp, seed=5) for spp in (2, 4)]
        x = torch.as_tensor(frames).requires_grad_(True)
        out = renderer.render(x, [camera])
        ((out.alpha ** 2).mean() + (out.rgb * torch.linspace(0, 1, 64)[:, None]).mean()).backward()
        return [a for pair in images for a in pair] + [out.rgb.detach().numpy(), x.grad.numpy()]

    one, every = run(1), run(None)
    assert np.abs(one[-1]).max() > 0
    for a, b in zip(one, every):
        assert np.array_equal(a, b)
    with pytest.raises(InputError, match="forward_threads"):
        RenderConfig(forward_threads=0)


def test_without_the_colour_boundary_term_a_flat_colour_gives_no_gradient_and_the_silhouette_is_unchanged():
    """color_boundary=False: the colour backward keeps only the interior derivative. A uniformly coloured
    sphere's colour image changes only at its outline, so its colour gradient vanishes (it is clearly
    nonzero with the boundary term); the silhouette gradient is bitwise the one with the term."""
    v, f, _ = sphere(3, 0.3)
    flat = np.full((len(v), 3), 0.6, np.float32)
    camera = default_camera(64, 64)
    weights = smooth_weights(64, 64, 3)

    def gradient(color_boundary, term):
        x = torch.as_tensor(v[None] + 0.01).requires_grad_(True)
        out = Renderer(f, flat, RenderConfig(threads=1, color_boundary=color_boundary)).render(x, [camera])
        loss = (out.rgb[0, 0] * weights).mean() if term == "rgb" else (out.alpha[0, 0] * weights[..., 0]).mean()
        loss.backward()
        return x.grad.numpy().copy()

    with_edges, interior = gradient(True, "rgb"), gradient(False, "rgb")
    assert np.abs(with_edges).max() > 1e-4
    assert np.abs(interior).max() <= 1e-3 * np.abs(with_edges).max()
    assert np.array_equal(gradient(True, "alpha"), gradient(False, "alpha"))


def test_one_render_thread_gives_bitwise_reproducible_gradients_and_the_count_is_restored_after():
    """threads=1 makes the backward's scatter-adds run in one order: the same seeds give the same gradient
    on every call, even after a render on all threads in between; a threads=None render restores the
    count Dr.Jit started with."""
    from render import backend

    v, f, c = sphere(3, 0.3)
    camera = default_camera(64, 64)

    def gradient(threads):
        x = torch.as_tensor(v[None] + 0.01).requires_grad_(True)
        out = Renderer(f, c, RenderConfig(threads=threads)).render(x, [camera])
        ((out.alpha ** 2).mean() + out.rgb.mean()).backward()
        return x.grad.numpy().copy()

    dr = backend.drjit()
    default = backend._STATE["default_threads"]
    one = Renderer(f, c, RenderConfig(threads=1))  # built first: its renders must set the count themselves
    first = gradient(1)
    assert dr.thread_count() == 1
    everywhere = gradient(None)
    assert dr.thread_count() == default
    one.render_numpy(v, camera)
    assert dr.thread_count() == default  # forward renders run on every core (forward_threads=None)
    x = torch.as_tensor(v[None]).requires_grad_(True)
    one.render(x, [camera]).alpha.mean().backward()
    assert dr.thread_count() == 1  # set again by the gradient replay, after another renderer restored the default
    backend.set_threads(None)
    assert np.allclose(everywhere, first, rtol=1e-4, atol=1e-6 * np.abs(first).max())  # the same gradient
    for _ in range(3):
        assert np.array_equal(gradient(1), first)
    with pytest.raises(InputError, match="threads"):
        RenderConfig(threads=0)
    with pytest.raises(backend.BackendError, match="thread count"):
        backend.set_threads(0)
