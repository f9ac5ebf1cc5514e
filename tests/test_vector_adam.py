"""VectorAdam against plain Adam: identical on scalars, rotation-equivariant, small steps on weak components."""

import numpy as np
import pytest
import torch

from refine.vector_adam import VectorAdam


def _run(optimizer_cls, x0, loss_fn, steps=25, **kw):
    x = torch.nn.Parameter(x0.clone())
    opt = optimizer_cls([x], **kw)
    path = []
    for _ in range(steps):
        opt.zero_grad()
        loss_fn(x).backward()
        opt.step()
        path.append(x.detach().clone())
    return torch.stack(path)


def test_matches_adam_when_vectors_are_scalars():
    torch.manual_seed(0)
    x0, c = torch.randn(7, 1, dtype=torch.float64), torch.randn(7, 1, dtype=torch.float64)
    loss = lambda x: ((x - c) ** 4).sum() + (x * c).sum()
    ours = _run(VectorAdam, x0, loss, lr=0.05, vector_dim=1)
    ref = _run(torch.optim.Adam, x0, loss, lr=0.05)
    assert torch.allclose(ours, ref, atol=1e-12)


def test_rotation_equivariant_unlike_adam():
    """Optimising a rotated problem gives the rotated path; plain Adam's path depends on the world axes."""
    torch.manual_seed(1)
    d = torch.float64
    x0, c = torch.randn(5, 3, dtype=d), torch.randn(5, 3, dtype=d)
    m = torch.diag(torch.tensor([4.0, 1.0, 0.05], dtype=d))
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=d))
    loss = lambda x, mm, cc: torch.einsum("ni,ij,nj->", x - cc, mm, x - cc)
    rot_m, rot_c, rot_x0 = q @ m @ q.T, c @ q.T, x0 @ q.T
    for cls, equivariant in ((VectorAdam, True), (torch.optim.Adam, False)):
        plain = _run(cls, x0, lambda x: loss(x, m, c), lr=0.05)
        rotated = _run(cls, rot_x0, lambda x: loss(x, rot_m, rot_c), lr=0.05)
        gap = (rotated - plain @ q.T).abs().max().item()
        assert (gap < 1e-10) if equivariant else (gap > 1e-3), (cls.__name__, gap)


def test_weak_component_takes_a_small_step():
    """A constant gradient (1, 0.01, 0): Adam moves both components by the learning rate, VectorAdam moves
    the weak one 100 times less."""
    g = torch.tensor([[1.0, 0.01, 0.0]], dtype=torch.float64)
    loss = lambda x: (x * g).sum()
    x0 = torch.zeros(1, 3, dtype=torch.float64)
    adam = _run(torch.optim.Adam, x0, loss, steps=1, lr=0.1)[-1, 0]
    ours = _run(VectorAdam, x0, loss, steps=1, lr=0.1)[-1, 0]
    assert adam[1].item() == pytest.approx(-0.1, rel=1e-3)
    assert ours[1].item() == pytest.approx(-0.1 * 0.01 / np.sqrt(1 + 1e-4), rel=1e-3)
    assert ours[0].item() == pytest.approx(-0.1 / np.sqrt(1 + 1e-4), rel=1e-3)


def test_other_shapes_fall_back_to_adam():
    """Parameters whose last dimension is not the vector size get per-coordinate Adam."""
    torch.manual_seed(2)
    x0, c = torch.randn(4, 5, dtype=torch.float64), torch.randn(4, 5, dtype=torch.float64)
    loss = lambda x: ((x - c) ** 2 * torch.arange(1, 6)).sum()
    assert torch.allclose(_run(VectorAdam, x0, loss, lr=0.05), _run(torch.optim.Adam, x0, loss, lr=0.05), atol=1e-12)


def test_rejects_bad_settings():
    with pytest.raises(ValueError):
        VectorAdam([torch.nn.Parameter(torch.zeros(3))], lr=-1)
