"""Discrete-time forward passes: open-loop rollouts, the policy rollout and Algorithm 1's update."""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.discrete.compiled import compiled


def rollout(step: Callable, x0: Tensor, u: Tensor, v: Tensor, times: Tensor) -> Tensor:
    """Open-loop states under fixed controls.

    Args:
        step: batched step map (B, n), (B, m_u), (B, m_v), () -> (B, n).
        x0: (B, n); u: (B, N, m_u); v: (B, N, m_v); times: (N+1,).

    Returns:
        x (B, N+1, n).
    """
    xs = [x0]
    for k in range(u.shape[1]):
        xs.append(step(xs[-1], u[:, k], v[:, k], times[k]))
    return torch.stack(xs, dim=1)


def policy_knot(
    step: Callable, x: Tensor, x_bar: Tensor, feedforward: Tensor, K: Tensor, t: Tensor, m_u: int
) -> tuple[Tensor, Tensor]:
    """One knot of the policy rollout: c = feedforward + K (x - x_bar), then x' = step(x, c).

    Args:
        x, x_bar: (B, n); feedforward: (B, m); K: (B, m, n); t: ().

    Returns:
        x' (B, n) and c (B, m).
    """
    c = feedforward + (K * (x - x_bar).unsqueeze(-2)).sum(-1)
    return step(x, c[:, :m_u], c[:, m_u:], t), c


def policy_rollout(
    step: Callable, nominal: Trajectory, policy: Policy, gamma: float, times: Tensor, fused: bool = False
) -> Trajectory:
    """Nonlinear forward pass: c_k = c_bar_k + gamma*l_k + K_k (x_k - x_bar_k), c = [u, v].

    ``fused`` runs each knot as one torch.compile'd `policy_knot` (same values).
    """
    m_u = nominal.u.shape[-1]
    knot = compiled(policy_knot) if fused else policy_knot
    feedforward = torch.cat([nominal.u, nominal.v], dim=-1) + gamma * policy.l
    x = nominal.x[:, 0]
    xs, cs = [x], []
    for k in range(feedforward.shape[1]):
        x, c = knot(step, x, nominal.x[:, k], feedforward[:, k], policy.K[:, k], times[k], m_u)
        xs.append(x)
        cs.append(c)
    c = torch.stack(cs, dim=1)
    return Trajectory(torch.stack(xs, dim=1), c[..., :m_u], c[..., m_u:])


def linearized_update(nominal: Trajectory, policy: Policy, gamma: float) -> tuple[Tensor, Tensor]:
    """Algorithm 1, lines 8-10: propagate dx_{k+1} = A dx_k + B_c dc_k with dc = l + K dx.

    Returns the updated controls u_bar + gamma*du (B, N, m_u) and v_bar + gamma*dv.
    """
    A, B_c = policy.linearization
    m_u = nominal.u.shape[-1]
    dx = torch.zeros_like(nominal.x[:, 0])
    dcs = []
    for k in range(A.shape[1]):
        dc = policy.l[:, k] + (policy.K[:, k] @ dx.unsqueeze(-1)).squeeze(-1)
        dx = (A[:, k] @ dx.unsqueeze(-1) + B_c[:, k] @ dc.unsqueeze(-1)).squeeze(-1)
        dcs.append(dc)
    dc = torch.stack(dcs, dim=1)
    return nominal.u + gamma * dc[..., :m_u], nominal.v + gamma * dc[..., m_u:]
