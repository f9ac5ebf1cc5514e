"""VectorAdam: Adam whose second moment is shared by the components of each 3-vector.

Plain Adam normalises every coordinate by its own gradient history, so a coordinate with a weak, noisy
gradient (a node's depth seen from one camera) takes steps of about the learning rate, as large as the
well-observed ones: the optimiser random-walks along the view ray. VectorAdam (Ling, Sharp and Jacobson,
*VectorAdam for Rotation Equivariant Geometry Optimization*, NeurIPS 2022) keeps the first moment per
coordinate but divides by the running mean of the squared *norm* of the vector gradient, so the step of
each vector points along its averaged gradient and a weak component stays weak. The update is also
equivariant to rotations of the world frame (plain Adam's is not: it depends on the world axes).

Parameters whose last dimension is not the vector dimension fall back to per-coordinate Adam.
"""

from __future__ import annotations

import torch


class VectorAdam(torch.optim.Optimizer):
    """Adam with one second moment per vector along the last dimension (size ``vector_dim``).

    Update per vector g (shape [..., vector_dim]):
        m <- b1 m + (1 - b1) g,  v <- b2 v + (1 - b2) |g|^2,  x <- x - lr * m_hat / (sqrt(v_hat) + eps).
    """

    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 vector_dim: int = 3):
        if not lr >= 0 or not eps >= 0 or not all(0 <= b < 1 for b in betas) or vector_dim < 1:
            raise ValueError(f"invalid VectorAdam settings lr={lr}, betas={betas}, eps={eps}, vector_dim={vector_dim}")
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps, vector_dim=vector_dim))

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                g = p.grad
                state = self.state[p]
                vector = p.ndim >= 1 and p.shape[-1] == group["vector_dim"]
                if not state:
                    state["step"] = 0
                    state["m"] = torch.zeros_like(p)
                    state["v"] = torch.zeros_like(p[..., :1]) if vector else torch.zeros_like(p)
                state["step"] += 1
                t = state["step"]
                state["m"].mul_(b1).add_(g, alpha=1 - b1)
                sq = (g * g).sum(-1, keepdim=True) if vector else g * g
                state["v"].mul_(b2).add_(sq, alpha=1 - b2)
                m_hat = state["m"] / (1 - b1 ** t)
                v_hat = state["v"] / (1 - b2 ** t)
                p.sub_(group["lr"] * m_hat / (v_hat.sqrt() + group["eps"]))
        return loss
