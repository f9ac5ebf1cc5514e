"""The renderer as a torch operation (:class:`MeshRenderFunction`), apart from :mod:`render.renderer` so that a
process that only replays gradients (:mod:`render.replay`) does not load torch (0.19 GB)."""

from __future__ import annotations

import numpy as np
import torch

from .renderer import Renderer


class MeshRenderFunction(torch.autograd.Function):
    """torch op: vertices [T, V, 3] -> (rgb [T, C, H, W, 3], alpha [T, C, H, W]); see the module docstring."""

    @staticmethod
    def forward(ctx, vertices: torch.Tensor, renderer: Renderer, cameras: tuple):
        ctx.set_materialize_grads(False)
        v = vertices.detach().cpu().numpy().astype(np.float32)
        rgb, alpha = renderer.render_numpy(v, cameras, _keep_last_for_backward=ctx.needs_input_grad[0])
        ctx.renderer, ctx.cameras = renderer, cameras
        ctx.save_for_backward(vertices)
        return (torch.from_numpy(rgb).to(vertices.device, vertices.dtype),
                torch.from_numpy(alpha).to(vertices.device, vertices.dtype))

    @staticmethod
    def backward(ctx, grad_rgb, grad_alpha):
        (vertices,) = ctx.saved_tensors
        if grad_rgb is None and grad_alpha is None:
            return None, None, None
        v = vertices.detach().cpu().numpy().astype(np.float32)
        as_np = (lambda g: None if g is None else g.detach().cpu().numpy().astype(np.float32))
        grad = ctx.renderer._backward(v, ctx.cameras, as_np(grad_rgb), as_np(grad_alpha))
        return torch.from_numpy(grad).to(vertices.device, vertices.dtype), None, None
