"""regularizers/: ARAP with cotangent weights and Procrustes rotations, image and smoothness losses, LPIPS loading."""

import math

import numpy as np
import pytest
import torch
import trimesh

from feedforward.metrics import edge_length_distortion
from regularizers.arap import ARAPLoss, arap_energy, cotangent_weights, procrustes_rotations, uniform_weights
from regularizers.losses import (acceleration, chromaticity_loss, laplacian_smoothness, pixel_loss, prior_deviation,
                                 silhouette_loss, ssim_loss, uniform_laplacian, velocity)
from regularizers.perceptual import (LPIPS, VGGBackbone, load_lpips_weights, load_vgg16, perceptual_distance,
                                     perceptual_from_spec)


def _sphere(subdivisions=1):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.4)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _rotation(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def _naive_cot_weight(v, f, i, j):
    """(cot a + cot b) / 2 over the triangles sharing edge ij, by hand."""
    total = 0.0
    for tri in f:
        if i in tri and j in tri:
            k = [x for x in tri if x not in (i, j)][0]
            a, b = v[i] - v[k], v[j] - v[k]
            total += 0.5 * np.dot(a, b) / np.linalg.norm(np.cross(a, b))
    return total


def _naive_arap(p, q, v_edges, rotations):
    e = 0.0
    for (i, j), w in v_edges:
        r = (q[i] - q[j]) - rotations[i] @ (p[i] - p[j])
        e += w * r @ r
    return e


def test_cotangent_weights_match_hand_computed():
    v, f = _sphere(0)
    rng = np.random.default_rng(0)
    v = v + rng.normal(0, 0.02, v.shape)
    g = cotangent_weights(v, f, clamp=None)
    for (i, j), w in zip(g.edges.numpy()[:30], g.weights.numpy()[:30]):
        assert w == pytest.approx(_naive_cot_weight(v, f, i, j), rel=1e-5, abs=1e-7)


def test_procrustes_recovers_rotation_and_never_reflects():
    v, f = _sphere(1)
    g = cotangent_weights(v, f)
    r = _rotation([0.3, 1.0, -0.2], 1.1)
    rest = torch.as_tensor(v)
    rot = procrustes_rotations(rest, rest @ torch.as_tensor(r).T + 0.3, g)
    assert torch.allclose(rot, torch.as_tensor(r).expand_as(rot), atol=1e-6)
    # a mirrored shape: the best proper rotation, det +1, not the reflection
    mirrored = rest * torch.tensor([-1.0, 1.0, 1.0], dtype=rest.dtype)
    rot = procrustes_rotations(rest, mirrored, g)
    assert torch.allclose(torch.det(rot), torch.ones(len(v), dtype=rot.dtype), atol=1e-6)


def test_arap_zero_for_rigid_motion_and_matches_naive_sum():
    v, f = _sphere(1)
    g = cotangent_weights(v, f)
    rest = torch.as_tensor(v)
    rigid = rest @ torch.as_tensor(_rotation([1, 0.5, 0], 0.7)).T + torch.tensor([0.1, -0.2, 0.3], dtype=rest.dtype)
    assert float(arap_energy(rest, rigid, g)) < 1e-12
    rng = np.random.default_rng(1)
    q = v + rng.normal(0, 0.03, v.shape)
    rot = procrustes_rotations(rest, torch.as_tensor(q), g)
    naive = _naive_arap(v, q, zip(g.edges.numpy(), g.weights.numpy()), rot.numpy())
    scale = sum(w * np.sum((v[i] - v[j]) ** 2) for (i, j), w in zip(g.edges.numpy(), g.weights.numpy()))
    assert float(arap_energy(rest, torch.as_tensor(q), g)) == pytest.approx(naive / scale, rel=1e-5)


def test_procrustes_rotations_minimise_the_energy():
    """The fitted rotation is the best per vertex: perturbing any rotation raises the energy."""
    v, f = _sphere(1)
    g = cotangent_weights(v, f)
    rng = np.random.default_rng(2)
    q = torch.as_tensor(v + rng.normal(0, 0.05, v.shape))
    rest = torch.as_tensor(v)
    rot = procrustes_rotations(rest, q, g)
    base = float(arap_energy(rest, q, g, rot))
    for _ in range(5):
        axis = rng.normal(size=3)
        bumped = rot @ torch.as_tensor(_rotation(axis, 0.05))
        assert float(arap_energy(rest, q, g, bumped)) > base


def test_arap_rotation_mode_gradient_matches_finite_differences():
    """With Procrustes rotations held fixed, the gradient is that of min_R E (envelope theorem): compare it
    with central differences of the energy whose rotations are re-fitted at every evaluation."""
    v, f = _sphere(1)
    g = cotangent_weights(v, f)
    g.weights = g.weights.double()
    rest = torch.as_tensor(v)
    rng = np.random.default_rng(3)
    q = torch.as_tensor(v + rng.normal(0, 0.04, v.shape), dtype=torch.float64).requires_grad_(True)
    arap_energy(rest, q, g).backward()
    eps = 1e-6
    for idx in [(0, 0), (5, 1), (17, 2), (33, 0)]:
        plus, minus = q.detach().clone(), q.detach().clone()
        plus[idx] += eps
        minus[idx] -= eps
        fd = (float(arap_energy(rest, plus, g)) - float(arap_energy(rest, minus, g))) / (2 * eps)
        assert float(q.grad[idx]) == pytest.approx(fd, rel=1e-4, abs=1e-9)


def _naive_robust_arap(rest, q, g, c):
    """Per vertex, loops: the cell's Procrustes rotation, its energy and reference scale, c log(1 + x / c)."""
    from regularizers.arap import rotation_from_covariance

    edges, w = g.edges.numpy(), g.weights.numpy()
    total = norm = 0.0
    for i in range(g.num_vertices):
        ring = np.flatnonzero(edges[:, 0] == i)
        a = rest[i] - rest[edges[ring, 1]]
        b = q[i] - q[edges[ring, 1]]
        cov = (w[ring, None, None] * a[:, :, None] * b[:, None, :]).sum(0)
        r = rotation_from_covariance(torch.as_tensor(cov), 1e-12).numpy()
        energy = (w[ring] * ((b - a @ r.T) ** 2).sum(1)).sum()
        scale = (w[ring] * (a ** 2).sum(1)).sum()
        total += scale * c * np.log1p(energy / scale / c)
        norm += scale
    return total / norm


def test_robust_arap_matches_naive_cells_tends_to_plain_and_caps_a_torn_cell():
    """The robust energy against a per-vertex loop; for a large scale it is the plain energy; a single cell
    stretched far costs the robust energy little, the plain one a lot; its ARAP-rotation gradient matches
    central differences (the cell rotation minimises any increasing function of the cell's energy)."""
    v, f = _sphere(1)
    g = cotangent_weights(v, f)
    g.weights = g.weights.double()
    rest = torch.as_tensor(v)
    rng = np.random.default_rng(5)
    q = v + rng.normal(0, 0.04, v.shape)
    robust = float(arap_energy(rest, torch.as_tensor(q), g, robust=0.05))
    assert robust == pytest.approx(_naive_robust_arap(v, q, g, 0.05), rel=1e-6)
    assert float(arap_energy(rest, torch.as_tensor(q), g, robust=1e6)) == pytest.approx(
        float(arap_energy(rest, torch.as_tensor(q), g)), rel=1e-4)
    torn = v.copy()
    torn[3] += 2.0 * (v[3] - v.mean(0))  # one vertex pulled far out: its cell and its neighbours' tear
    plain_torn = float(arap_energy(rest, torch.as_tensor(torn), g))
    robust_torn = float(arap_energy(rest, torch.as_tensor(torn), g, robust=0.05))
    assert plain_torn > 0.1 and robust_torn < 0.2 * plain_torn
    batch = torch.as_tensor(np.stack([q, torn]))
    assert torch.allclose(arap_energy(rest, batch, g, robust=0.05),
                          torch.stack([arap_energy(rest, b, g, robust=0.05) for b in batch]))
    x = torch.as_tensor(q).requires_grad_(True)
    arap_energy(rest, x, g, robust=0.05).backward()
    eps = 1e-6
    for idx in [(0, 0), (5, 1), (17, 2)]:
        plus, minus = torch.as_tensor(q).clone(), torch.as_tensor(q).clone()
        plus[idx] += eps
        minus[idx] -= eps
        fd = (float(arap_energy(rest, plus, g, robust=0.05)) - float(arap_energy(rest, minus, g, robust=0.05))) / (2 * eps)
        assert float(x.grad[idx]) == pytest.approx(fd, rel=1e-4, abs=1e-9)
    loss = ARAPLoss(v.astype(np.float32), f, robust=0.05)
    assert float(loss(torch.as_tensor(torn, dtype=torch.float32)[None])) == pytest.approx(robust_torn, rel=1e-4)


def test_arap_free_rotations_gradcheck():
    v, f = _sphere(0)
    g = uniform_weights(f, len(v))
    g.weights = g.weights.double()
    rest = torch.as_tensor(v)
    rng = np.random.default_rng(4)
    q = torch.as_tensor(v + rng.normal(0, 0.05, v.shape)).requires_grad_(True)
    rot = torch.as_tensor(np.stack([_rotation(rng.normal(size=3), 0.2) for _ in v])).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: arap_energy(rest, a, g, b), (q, rot))


def test_arap_loss_against_rest_and_previous_frame():
    v, f = _sphere(1)
    loss = ARAPLoss(v.astype(np.float32), f)
    rest = torch.as_tensor(v, dtype=torch.float32)
    frames = torch.stack([rest, rest * 1.0, rest @ torch.as_tensor(_rotation([0, 1, 0], 0.5), dtype=torch.float32).T])
    assert float(loss(frames)) < 1e-10
    stretched = frames * torch.tensor([1.3, 1.0, 1.0])
    assert float(loss(stretched)) > 1e-3
    # between frames: a stretched shape that only translates over time is rigid in time
    moving = stretched[:1] + torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.1, 0.0]])[:, None]
    assert float(loss(moving, against="previous")) < 1e-10
    assert float(loss(moving)) > 1e-3
    # only the given pairs (t, t + 1): frames 0 -> 1 are rigid, 1 -> 2 stretch
    gapped = torch.stack([rest, rest + 0.1, rest * torch.tensor([1.3, 1.0, 1.0])])
    assert float(loss(gapped, against="previous", pairs=torch.tensor([0]))) < 1e-10
    assert float(loss(gapped, against="previous", pairs=torch.tensor([1]))) > 1e-3
    expected = arap_energy(gapped[:2].detach(), gapped[1:], loss.graph).mean()
    assert torch.allclose(loss(gapped, against="previous"), expected)
    assert float(loss(gapped, against="previous", pairs=torch.tensor([], dtype=torch.long))) == 0.0
    with pytest.raises(ValueError):
        loss(frames, against="nothing")


def test_edge_length_distortion():
    v, f = _sphere(1)
    assert edge_length_distortion(v, v[None] * 1.0, f) == pytest.approx(0.0)
    assert edge_length_distortion(v, v[None] * 1.1, f) == pytest.approx(0.1, rel=1e-6)


def test_image_losses():
    a = torch.zeros(2, 8, 8)
    a[:, 2:6, 2:6] = 1
    assert float(silhouette_loss(a, a)) == 0 and float(silhouette_loss(a, a, "iou")) == pytest.approx(0, abs=1e-6)
    b = torch.zeros(2, 8, 8)
    b[:, 2:6, 4:8] = 1  # overlaps a in 8 of 24 pixels
    assert float(silhouette_loss(a, b, "iou")) == pytest.approx(1 - 8 / 24)
    assert float(silhouette_loss(a, b)) == pytest.approx(16 / 64)
    x = torch.rand(2, 16, 16, 3)
    assert float(pixel_loss(x, x)) == 0 and float(ssim_loss(x, x)) == pytest.approx(0, abs=1e-5)
    assert float(ssim_loss(x, torch.rand(2, 16, 16, 3))) > 0.1
    with pytest.raises(ValueError):
        silhouette_loss(a, b, "nope")


def test_chromaticity_loss_ignores_shading_and_a_tinted_light_but_not_colour():
    """A textured square against itself shaded per pixel and lit by a tinted light: the plain pixel loss
    sees a large difference, the chromaticity loss almost none (eps damps only the darkest pixels); another
    texture, or the square moved, it does see."""
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(1, 16, 16)
    mask[:, 4:12, 4:12] = 1
    albedo = (0.2 + 0.8 * torch.rand(1, 16, 16, 3, generator=g)) * mask[..., None]
    shade = 0.5 + 0.5 * torch.rand(1, 16, 16, 1, generator=g)
    lit = albedo * shade * torch.tensor([1.0, 0.85, 0.7])
    assert float(chromaticity_loss(albedo, mask, albedo, mask)) == 0
    tinted = albedo * torch.tensor([1.0, 0.85, 0.7])
    assert float(chromaticity_loss(albedo, mask, tinted, mask)) < 1e-5  # a gain per channel: none
    assert float(pixel_loss(albedo, lit)) > 0.05
    assert float(chromaticity_loss(albedo, mask, lit, mask)) < 2e-3
    other = (0.2 + 0.8 * torch.rand(1, 16, 16, 3, generator=g)) * mask[..., None]
    assert float(chromaticity_loss(other, mask, lit, mask)) > 5 * float(chromaticity_loss(albedo, mask, lit, mask))
    moved, moved_mask = torch.roll(albedo, 3, dims=2), torch.roll(mask, 3, dims=2)
    assert float(chromaticity_loss(moved, moved_mask, lit, mask)) > 0.05


def test_chromaticity_counts_an_edge_pixel_in_proportion_to_its_coverage():
    """A pixel of colour c at coverage a (premultiplied: a c) gives a times the chromaticity of c, and the
    gradient along the coverage stays bounded as a goes to 0: a ramp, not a step at the first sample."""
    from regularizers.losses import balanced_chromaticity

    colour = torch.tensor([0.6, 0.3, 0.1])
    mask = torch.ones(1, 4, 4)
    full = balanced_chromaticity(colour.expand(1, 4, 4, 3), mask)[0, 0, 0]
    for a in (0.5, 0.1, 0.02):
        coverage = mask.clone()
        coverage[0, 0, 0] = a
        out = balanced_chromaticity(colour * coverage[..., None], coverage)
        assert torch.allclose(out[0, 0, 0], a * full, rtol=0.05), (a, out[0, 0, 0], full)
    edge = torch.tensor(0.02, requires_grad=True)
    coverage = torch.cat([edge.reshape(1), torch.ones(15)]).reshape(1, 4, 4)
    balanced_chromaticity(colour * coverage[..., None], coverage)[0, 0, 0].sum().backward()
    assert abs(float(edge.grad)) < 2.0  # about the chromaticity's sum (< 1); the step gave about 1 / eps


def test_temporal_terms():
    t = torch.arange(5, dtype=torch.float64)[:, None, None] * torch.tensor([1.0, 0, 0], dtype=torch.float64)
    line = t.expand(5, 3, 3)
    assert float(velocity(line)) == pytest.approx(1.0)
    assert float(acceleration(line)) == pytest.approx(0.0)
    assert float(acceleration(line ** 2)) == pytest.approx(4.0)
    assert float(velocity(line[:1])) == 0 and float(acceleration(line[:2])) == 0
    assert float(prior_deviation(line, line + 0.5)) == pytest.approx(0.75)  # 3 x 0.5^2


def test_laplacian_smoothness_zero_on_constant_field_and_matches_dense():
    v, f = _sphere(1)
    lap = uniform_laplacian(f, len(v))
    const = torch.ones(2, len(v), 3)
    assert float(laplacian_smoothness(const, lap)) == pytest.approx(0.0, abs=1e-10)
    field = torch.as_tensor(np.random.default_rng(5).normal(size=(2, len(v), 3)), dtype=torch.float32)
    dense = lap.to_dense()
    expected = sum(float(((dense @ field[t]) ** 2).sum()) for t in range(2)) / (2 * len(v))
    assert float(laplacian_smoothness(field, lap)) == pytest.approx(expected, rel=1e-5)
    field.requires_grad_(True)
    laplacian_smoothness(field, lap).backward()
    assert torch.isfinite(field.grad).all()


TINY = ((4, 1), (6, 1), (8, 2))


def test_vgg_and_lpips_weights_load_from_local_files(tmp_path):
    """Real LPIPS loading code, on a tiny random VGG in torchvision's state-dict layout and random LPIPS
    weights in the LPIPS package's layout (lin{l}.model.1.weight)."""
    torch.manual_seed(0)
    source = VGGBackbone(TINY)
    state = {k: v for k, v in source.state_dict().items() if k.startswith("features.")}
    state["classifier.0.weight"] = torch.zeros(2, 2)  # a full vgg16 checkpoint also has a classifier
    torch.save(state, tmp_path / "vgg.pth")
    lin = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1) for i, (c, _) in enumerate(TINY)}
    torch.save(lin, tmp_path / "lin.pth")
    loaded = load_vgg16(tmp_path / "vgg.pth", TINY)
    x, y = torch.rand(2, 3, 16, 16), torch.rand(2, 3, 16, 16)
    for a, b in zip(loaded(x), source(x)):
        assert torch.allclose(a, b)
    weights = load_lpips_weights(tmp_path / "lin.pth", loaded.channels)
    metric = LPIPS.from_files(tmp_path / "vgg.pth", tmp_path / "lin.pth", TINY)
    expected = perceptual_distance(x, y, source, weights)
    assert torch.allclose(metric(x, y), expected)
    assert float(metric(x, x).abs().max()) < 1e-6
    # the by-hand LPIPS formula on the first layer alone
    fx, fy = source(x)[0], source(y)[0]
    nx = fx / fx.norm(dim=1, keepdim=True).clamp_min(1e-10)
    ny = fy / fy.norm(dim=1, keepdim=True).clamp_min(1e-10)
    layer0 = ((nx - ny) ** 2 * weights[0][None, :, None, None]).sum(1).mean((1, 2))
    one_layer = perceptual_distance(x, y, _FirstLayer(source), weights[:1])
    assert torch.allclose(one_layer, layer0, atol=1e-6)
    with pytest.raises(ValueError):
        load_lpips_weights(tmp_path / "lin.pth", [5, 6, 8])
    with pytest.raises(FileNotFoundError):
        load_vgg16(tmp_path / "missing.pth")


class _FirstLayer(torch.nn.Module):
    def __init__(self, backbone):
        super().__init__()
        self.backbone = backbone

    def forward(self, x):
        return self.backbone(x)[:1]


def test_perceptual_spec():
    x = torch.rand(1, 3, 32, 32)
    assert float(perceptual_from_spec("filterbank")(x, x)) < 1e-6
    with pytest.raises(ValueError):
        perceptual_from_spec("alexnet")


def test_network_encoder_backbone_is_the_shaded_checkpoints_image_encoder_frozen(tmp_path):
    from torch.autograd import gradcheck

    from feedforward.checkpoint import load_model
    from feedforward.predict import SHADED_CHECKPOINT
    from refine.optimize import RefineConfig
    from regularizers.perceptual import ConvStackBackbone
    from render.errors import InputError

    lpips = perceptual_from_spec("network")
    model, _ = load_model(SHADED_CHECKPOINT)
    x, y = torch.rand(2, 3, 48, 48), torch.rand(2, 3, 48, 48)
    features = lpips.backbone(x)
    assert len(features) == 4 and [f.shape[-1] for f in features] == [24, 12, 6, 3]
    torch.testing.assert_close(features[-1], model.image_encoder.net[:-1](x))  # the encoder's last activation
    assert not any(p.requires_grad for p in lpips.parameters())
    assert float(lpips(x, x).abs().max()) == 0 and (lpips(x, y) > 0).all()
    # differentiable in the images (float64 copy, finite differences)
    backbone = ConvStackBackbone(model.image_encoder.net.double())
    a, b = torch.rand(1, 3, 8, 8, dtype=torch.float64), torch.rand(1, 3, 8, 8, dtype=torch.float64)
    assert gradcheck(lambda p: perceptual_distance(p, b, backbone).sum(), (a.requires_grad_(True),), eps=1e-6, atol=1e-5)
    assert RefineConfig(perceptual="network").perceptual == "network"
    # network:PATH loads that checkpoint's encoder, not the shipped one
    from feedforward.checkpoint import save_model
    from feedforward.model import MotionNetwork

    other = MotionNetwork(model.config)
    save_model(tmp_path / "other.safetensors", other)
    mine = perceptual_from_spec(f"network:{tmp_path / 'other.safetensors'}")
    torch.testing.assert_close(mine.backbone(x)[-1], other.image_encoder.net[:-1](x))
    assert (mine.backbone(x)[-1] - features[-1]).abs().max() > 1e-3
    with pytest.raises(InputError, match="not found"):
        RefineConfig(perceptual="network:/no/such.safetensors")
    with pytest.raises(ValueError, match="nonlinearity"):
        ConvStackBackbone(torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3)))


def test_thin_modules_match_functions():
    from regularizers.losses import LaplacianSmoothness, SilhouetteLoss, TemporalSmoothness, multiscale_silhouette_loss

    a, b = torch.rand(2, 16, 16), torch.rand(2, 16, 16)
    assert torch.allclose(SilhouetteLoss()(a, b), multiscale_silhouette_loss(a, b))
    assert float(SilhouetteLoss()(a, a)) == 0
    seq = torch.rand(4, 5, 3)
    assert torch.allclose(TemporalSmoothness(0.5, 2.0)(seq), 0.5 * velocity(seq) + 2.0 * acceleration(seq))
    v, f = _sphere(0)
    field = torch.rand(2, len(v), 3)
    assert torch.allclose(LaplacianSmoothness(f, len(v))(field), laplacian_smoothness(field, uniform_laplacian(f, len(v))))


def test_remaining_thin_modules_match_functions():
    from regularizers.losses import PixelLoss, PriorDeviation, SSIMLoss

    x, y = torch.rand(2, 16, 16, 3), torch.rand(2, 16, 16, 3)
    assert torch.allclose(PixelLoss("l2")(x, y), pixel_loss(x, y, "l2")) and float(PixelLoss()(x, x)) == 0
    assert torch.allclose(SSIMLoss(5)(x, y), ssim_loss(x, y, 5))
    seq, prior = torch.rand(3, 4, 3, dtype=torch.float64), torch.rand(3, 4, 3)
    assert torch.allclose(PriorDeviation(prior)(seq), prior_deviation(seq, prior.double()))


def test_image_and_smoothness_losses_match_finite_differences():
    """The image and smoothness losses of losses.py (the 2D chamfer has its own gradcheck below) and the
    perceptual distance, by torch's finite-difference gradcheck in float64 (random inputs, away from the
    kinks of L1)."""
    from torch.autograd import gradcheck

    from regularizers.losses import multiscale_silhouette_loss
    from regularizers.perceptual import FilterBankBackbone

    g = torch.Generator().manual_seed(3)
    d = dict(dtype=torch.float64)
    a, b = torch.rand(2, 12, 12, generator=g, **d), torch.rand(2, 12, 12, generator=g, **d)
    x, y = torch.rand(1, 12, 12, 3, generator=g, **d), torch.rand(1, 12, 12, 3, generator=g, **d)
    seq, prior = torch.rand(4, 5, 3, generator=g, **d), torch.rand(4, 5, 3, generator=g, **d)
    v, f = _sphere(0)
    lap = uniform_laplacian(f, len(v))
    field = torch.rand(2, len(v), 3, generator=g, **d)
    bank = FilterBankBackbone().double()
    checks = {
        "silhouette mse": (lambda p: silhouette_loss(p, b), a),
        "silhouette iou": (lambda p: silhouette_loss(p, b, "iou"), a),
        "multi-scale silhouette": (lambda p: multiscale_silhouette_loss(p, b, (0.0, 1.0)), a),
        "pixel l1": (lambda p: pixel_loss(p, y), x),
        "pixel l2": (lambda p: pixel_loss(p, y, "l2"), x),
        "chromaticity, render": (lambda p: chromaticity_loss(p * a[:1, ..., None], a[:1], y, b[:1]), x),
        "chromaticity, coverage": (lambda p: chromaticity_loss(x * p[..., None], p, y, b[:1]), a[:1]),
        "ssim": (lambda p: ssim_loss(p, y, 5), x),
        "velocity": (velocity, seq),
        "acceleration": (acceleration, seq),
        "prior": (lambda p: prior_deviation(p, prior), seq),
        "laplacian": (lambda p: laplacian_smoothness(p, lap), field),
        "perceptual": (lambda p: perceptual_distance(p.permute(0, 3, 1, 2), y.permute(0, 3, 1, 2), bank).sum(), x),
    }
    for name, (fn, value) in checks.items():
        assert gradcheck(fn, (value.clone().requires_grad_(True),), eps=1e-6, atol=1e-5, rtol=1e-3), name


def test_multiscale_silhouette_widens_the_basin():
    """A soft box 8 pixels left of its target: the sharp loss gives (almost) no gradient on its offset, the
    blurred terms pull it towards the target."""
    from regularizers.losses import multiscale_silhouette_loss

    target = torch.zeros(1, 32, 32)
    target[:, 10:20, 20:28] = 1
    cols = torch.arange(32, dtype=torch.float32)
    rows = ((torch.arange(32) >= 10) & (torch.arange(32) < 20)).float()[:, None]

    def grad(sigmas):
        shift = torch.zeros((), requires_grad=True)
        box = torch.sigmoid((cols - 4 - shift) / 0.3) - torch.sigmoid((cols - 12 - shift) / 0.3)
        multiscale_silhouette_loss((rows * box)[None], target, sigmas=sigmas).backward()
        return float(shift.grad)

    assert abs(grad((0.0,))) < 1e-6
    assert grad((0.0, 6.0)) < -1e-4


def test_mask_distance_matches_brute_force():
    from regularizers.losses import mask_distance

    rng = np.random.default_rng(3)
    mask = (rng.uniform(size=(2, 9, 11)) > 0.85).astype(np.float32)
    mask[1] = 0
    dist = mask_distance(mask)
    ys, xs = np.nonzero(mask[0] > 0.5)
    yy, xx = np.mgrid[:9, :11]
    naive = np.sqrt((yy[..., None] - ys) ** 2 + (xx[..., None] - xs) ** 2).min(-1)
    assert np.allclose(dist[0], naive)
    assert np.allclose(dist[1], np.hypot(9, 11))  # empty mask: the diagonal, no crash


def test_projected_silhouette_chamfer_pulls_both_ways_and_gradchecks():
    from regularizers.losses import mask_distance, projected_silhouette_chamfer

    mask = np.zeros((1, 20, 20), np.float32)
    mask[0, 5:15, 5:8] = 1  # a bar on the left
    mask[0, 5:8, 12:18] = 1  # and an arm off to the right that no vertex covers
    m, d = torch.as_tensor(mask), torch.as_tensor(mask_distance(mask))
    uv = torch.tensor([[[6.5, 6.5], [6.5, 13.5], [9.5, 10.0]]], dtype=torch.float64, requires_grad=True)
    loss = projected_silhouette_chamfer(uv, m, d, samples=10_000)
    loss.backward()
    # the vertex outside the mask (u = 9.5) is pulled left towards the bar or right towards the arm;
    # the arm's pixels pull their nearest vertex (the third) to the right
    assert uv.grad[0, 2, 0] < 0  # descent moves u up: towards the uncovered arm
    inside = torch.tensor([[[6.5, 6.5], [6.5, 13.5], [15.0, 6.5]]], dtype=torch.float64)
    assert projected_silhouette_chamfer(inside, m, d, 10_000) < loss.detach()
    g = torch.Generator().manual_seed(0)
    uv0 = (torch.rand(1, 6, 2, dtype=torch.float64, generator=g) * 16 + 2).requires_grad_(True)
    fn = lambda x: projected_silhouette_chamfer(x, m, d.double(), samples=10_000)
    assert torch.autograd.gradcheck(fn, (uv0,), atol=1e-5)
    # an empty-mask frame adds nothing (no constant, no gradient)
    empty = np.concatenate([mask, np.zeros_like(mask)])
    both = projected_silhouette_chamfer(torch.cat([inside, inside]), torch.as_tensor(empty),
                                        torch.as_tensor(mask_distance(empty)), 10_000)
    assert both.item() == pytest.approx(projected_silhouette_chamfer(inside, m, d, 10_000).item())
    assert projected_silhouette_chamfer(inside, torch.zeros(1, 20, 20), d, 10_000).item() == 0


def test_large_batches_of_rotations_are_split_over_threads_bitwise(monkeypatch):
    """A batch of at least PARALLEL_SVD_MIN covariances is decomposed in parts on torch's threads: the
    rotations are bitwise those of one torch.linalg.svd call; with a gradient wanted, the plain call runs
    and the gradient flows."""
    from regularizers import arap
    from regularizers.arap import rotation_from_covariance

    cov = torch.randn(2, arap.PARALLEL_SVD_MIN + 7, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        u, vh = arap._svd_uv(cov)
        ref_u, _, ref_vh = torch.linalg.svd(cov)
        assert u.shape == cov.shape and torch.equal(u, ref_u) and torch.equal(vh, ref_vh)
        fast = rotation_from_covariance(cov, 1e-12)
        torch.set_num_threads(1)
        assert torch.equal(fast, rotation_from_covariance(cov, 1e-12))
        torch.set_num_threads(2)
        wanted = cov[0].clone().requires_grad_(True)  # a large batch: the guard, not its size, picks the plain call
        rotation_from_covariance(wanted, 1e-12).sum().backward()
        assert wanted.grad is not None and torch.isfinite(wanted.grad).all()
        # a process forked after the pool was made (another process id) makes a pool of its own: the parent's
        # threads are not in the child
        first = arap._svd_pool
        monkeypatch.setattr(arap.os, "getpid", lambda: first[0] + 1)
        assert torch.equal(rotation_from_covariance(cov, 1e-12), fast)
        assert arap._svd_pool[0] == first[0] + 1 and arap._svd_pool[2] is not first[2]
    finally:
        torch.set_num_threads(threads)


def test_flow_loss_matches_a_naive_version_and_gradchecks():
    """The flow term against a per-vertex loop (the bilinear mean of the trusted pixels' flow at the frame-a
    projection, zero outside the image; Cauchy cost; weighted mean), zero where the motion is the flow, and
    gradchecked in both frames' positions."""
    from regularizers.losses import flow_loss

    g = torch.Generator().manual_seed(3)
    p, h, w, v = 2, 12, 16, 9
    flow = torch.randn(p, h, w, 2, dtype=torch.float64, generator=g)
    valid = (torch.rand(p, h, w, generator=g) > 0.2).double()
    visible = torch.rand(p, v, generator=g) > 0.2
    uv_a = torch.rand(p, v, 2, dtype=torch.float64, generator=g) * torch.tensor([w + 1.0, h + 1.0]) - 0.5  # some at the border
    uv_b = uv_a + torch.randn(p, v, 2, dtype=torch.float64, generator=g)

    def read(i, u, vv):  # (flow, share): bilinear over the trusted pixels, pixel centres at +0.5, zero outside
        x, y = u - 0.5, vv - 0.5
        x0, y0 = math.floor(x), math.floor(y)
        num, share = torch.zeros(2, dtype=torch.float64), 0.0
        for dx in (0, 1):
            for dy in (0, 1):
                xi, yi = x0 + dx, y0 + dy
                if 0 <= xi < w and 0 <= yi < h:
                    b = (1 - abs(x - xi)) * (1 - abs(y - yi)) * float(valid[i, yi, xi])
                    num, share = num + b * flow[i, yi, xi], share + b
        return (num / share if share > 0 else num), share

    num = den = 0.0
    for i in range(p):
        for j in range(v):
            f, share = read(i, float(uv_a[i, j, 0]), float(uv_a[i, j, 1]))
            weight = share * float(visible[i, j])
            r = uv_b[i, j] - uv_a[i, j] - f
            num += weight * math.log1p(float((r ** 2).sum()) / 0.5 ** 2)
            den += weight
    loss = flow_loss(uv_a, uv_b, flow, valid, visible, scale=0.5)
    assert loss.item() == pytest.approx(num / den, rel=1e-10)

    # the read is a mean of trusted pixels only: a uniform flow is read as itself beside untrusted ones
    half = valid.clone()
    half[:, :, : w // 2] = 0
    uniform = torch.full_like(flow, 1.5)
    inner = uv_a.clone()
    inner[..., 0] = w / 2 + 0.2  # within a pixel of the untrusted half
    inner[..., 1] = h / 2
    assert flow_loss(inner, inner + 1.5, uniform * half[..., None] - 7 * (1 - half[..., None]), half,
                     visible).item() == pytest.approx(0.0, abs=1e-12)
    # motion equal to the flow read at each vertex: zero
    exact_b = uv_a + torch.stack([torch.stack([read(i, float(uv_a[i, j, 0]), float(uv_a[i, j, 1]))[0]
                                               for j in range(v)]) for i in range(p)])
    assert flow_loss(uv_a, exact_b, flow, valid, visible).item() == pytest.approx(0.0, abs=1e-12)
    # nothing visible: zero, and no error
    assert flow_loss(uv_a, uv_b, flow, valid, torch.zeros(p, v, dtype=torch.bool)).item() == 0.0

    # the read position carries no gradient by design, so frame a's positions are checked on a uniform flow and
    # validity (where moving the read position changes nothing) and frame b's on the random ones
    inside = uv_a.clamp(1, min(w, h) - 1)
    fn = lambda b: flow_loss(inside, b, flow, valid, visible, scale=0.5)
    assert torch.autograd.gradcheck(fn, (uv_b.clone().requires_grad_(True),))
    uniform, ones = torch.full_like(flow, 0.7), torch.full_like(valid, 0.8)
    fn = lambda a, b: flow_loss(a, b, uniform, ones, visible, scale=0.5)
    assert torch.autograd.gradcheck(fn, (inside.clone().requires_grad_(True), uv_b.clone().requires_grad_(True)))


def test_video_flow_follows_a_shifted_texture_and_trusts_only_the_object():
    """DIS flow of a texture moved by (+2, +1) pixels: read back inside the object; untrusted on the background, in
    the border band of the shrunk mask, and where forward and backward flow disagree; brought to a smaller,
    non-square size with each axis scaled."""
    from refine.flow import resized_flow, video_flow
    from render.errors import InputError

    rng = np.random.default_rng(0)
    texture = np.kron(rng.random((28, 28, 3)), np.ones((3, 3, 1))).astype(np.float32)  # 84 x 84, 3-pixel blocks
    frames = np.stack([texture[4:52, 4:68], texture[3:51, 2:66]])  # 48 x 64; the second moved by (+2, +1) pixels
    masks = np.zeros((2, 48, 64), np.float32)
    masks[:, 6:42, 8:58] = 1
    found = video_flow(frames, masks)
    assert found.flow.shape == (1, 48, 64, 2) and found.valid.shape == (1, 48, 64)
    trusted = found.valid[0] > 0.5
    assert not trusted[:6].any() and not trusted[:, 58:].any()  # background
    assert not trusted[6:9].any() and not trusted[:, 8:11].any()  # the 3-pixel border band of the mask
    assert trusted[10:20, 12:30].mean() > 0.9
    # a hole in the second frame's mask: the pixels that move into it are not trusted
    holed = masks.copy()
    holed[1, 20:30, 20:40] = 0
    assert not (video_flow(frames, holed).valid[0, 20:28, 19:37] > 0.5).any() and trusted[20:28, 19:37].all()
    # forward and backward flow never agree to a millionth of a pixel: nothing is trusted
    assert not video_flow(frames, masks, consistency_px=1e-6).valid.any()
    assert np.allclose(np.median(found.flow[0][trusted], axis=0), [2.0, 1.0], atol=0.1)
    for bad in (frames[..., :2], frames[:, :12, :12]):
        with pytest.raises(InputError):
            video_flow(bad, masks[:, : bad.shape[1], : bad.shape[2]])

    # brought to 32 x 12 (u halved, v quartered): the mean over the trusted pixels, and their share
    small = resized_flow(found, 32, 12)
    assert small.flow.shape == (1, 12, 32, 2)
    assert np.allclose(np.median(small.flow[0][small.valid[0] > 0.99], axis=0), [1.0, 0.25], atol=0.05)
    block = found.valid[0, 8:12, 10:12]  # the pixels of the small pixel (5, 2): the border band's edge
    assert 0 < block.mean() < 1 and small.valid[0, 2, 5] == pytest.approx(block.mean())
    assert not small.valid[0, :1].any()
