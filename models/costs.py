"""Quadratic game costs: the running and terminal costs of the paper's examples (eqs. 43, 45)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


def _quadratic(e: Tensor, W: Tensor) -> Tensor:
    # e'We as (eW)e: with W itself, not a transposed view, whose one-row product takes another
    # BLAS path than a batch's (a member would round differently alone than in a batch).
    terms = e * (e @ W)
    if terms.shape[-1] == 2 and terms.numel() > 4096:
        # torch's sum over a last axis of 2 took 2.7 ms on 10^5 knots, one addition 0.06 ms; a
        # sum of two numbers is one rounding either way, so a member rounds alike alone.
        return terms[..., 0] + terms[..., 1]
    return terms.sum(-1)


def _symmetric(W: Tensor) -> Tensor:
    # d(e'We)/de = (W + W')e: the weights need not be given symmetric.
    return W + W.mT


def _kept(module: nn.Module, weights: tuple[Tensor, ...], dtype: torch.dtype, build):
    """``build()``, the closed-form curvature of ``module``'s ``weights``, kept on the module until
    a weight's storage or in-place version, the scale or ``dtype`` changes (the solver asks for it
    at every iteration of a B = 1 solve, where each small operation counts); built afresh where a
    weight carries a graph, under a torch.func transform or while torch.compile traces."""
    if torch.compiler.is_compiling() or any(
            w.requires_grad or torch._C._functorch.is_functorch_wrapped_tensor(w) for w in weights):
        return build()
    key = (tuple((w.data_ptr(), w._version) for w in weights), module.scale, dtype)
    kept = module.__dict__.get("_kept_curvature")
    if kept is None or kept[0] != key:
        kept = (key, build())
        module.__dict__["_kept_curvature"] = kept
    return kept[1]


class QuadraticRunningCost(nn.Module):
    """L = scale * ((x - x_goal)' Q (x - x_goal) + u' R_u u - v' R_v v).

    Args:
        Q: (n, n) state weight; R_u: (m_u, m_u) > 0; R_v: (m_v, m_v) > 0, or (0, 0) for DDP.
        x_goal: (n,) target state.
        scale: 1 for eq. (43), 1/2 for eq. (45).
    """

    time_invariant = True  # t is ignored

    def __init__(self, Q: Tensor, R_u: Tensor, R_v: Tensor, x_goal: Tensor, scale: float = 1.0):
        super().__init__()
        self.register_buffer("Q", Q)
        self.register_buffer("R_u", R_u)
        self.register_buffer("R_v", R_v)
        self.register_buffer("x_goal", x_goal)
        self.scale = scale

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> Tensor:
        e = x - self.x_goal
        return self.scale * (_quadratic(e, self.Q) + _quadratic(u, self.R_u) - _quadratic(v, self.R_v))

    def expansion(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """L (...,), its gradient (..., nz) and its constant Hessian (nz, nz) in z = [x, u, v],
        nz = n + m_u + m_v, in closed form; the solver broadcasts the Hessian to every knot
        instead of differentiating L there (`torch_gtddp.core.derivatives.cost_expansion`)."""
        def build() -> tuple[Tensor, ...]:
            Q, R_u, R_v = _symmetric(self.Q), _symmetric(self.R_u), _symmetric(self.R_v)
            return Q, R_u, R_v, (self.scale * torch.block_diag(Q, R_u, -R_v)).to(x.dtype)

        Q, R_u, R_v, hessian = _kept(self, (self.Q, self.R_u, self.R_v), x.dtype, build)
        e = x - self.x_goal
        gradient = self.scale * torch.cat([e @ Q, u @ R_u, -(v @ R_v)], dim=-1)  # Q, R symmetric
        return self.forward(x, u, v, t), gradient, hessian


class QuadraticTerminalCost(nn.Module):
    """phi = scale * (x - x_goal)' Q_f (x - x_goal); Q_f = 0 gives no terminal cost."""

    def __init__(self, Q_f: Tensor, x_goal: Tensor, scale: float = 1.0):
        super().__init__()
        self.register_buffer("Q_f", Q_f)
        self.register_buffer("x_goal", x_goal)
        self.scale = scale

    def forward(self, x: Tensor) -> Tensor:
        return self.scale * _quadratic(x - self.x_goal, self.Q_f)

    def expansion(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """phi (...,), its gradient (..., n) and its constant Hessian (n, n) in closed form."""
        def build() -> tuple[Tensor, Tensor]:
            Q_f = _symmetric(self.Q_f)
            return Q_f, (self.scale * Q_f).to(x.dtype)

        Q_f, hessian = _kept(self, (self.Q_f,), x.dtype, build)
        return self.forward(x), self.scale * ((x - self.x_goal) @ Q_f), hessian
