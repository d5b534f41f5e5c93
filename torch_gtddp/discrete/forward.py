"""Discrete-time forward passes: open-loop rollouts, the policy rollout and Algorithm 1's update."""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from torch_gtddp.core.derivatives import chunk_over_members
from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.discrete.compiled import chunks, compiled_chunk


def rollout_chunk(step: Callable, x: Tensor, u: Tensor, v: Tensor, times: Tensor) -> Tensor:
    """The states after each of a chunk's C knots (B, C, n) from x (B, n) under u (B, C, m_u),
    v (B, C, m_v) at times (C,), in one call (one compiled call a chunk with `rollout`'s
    ``fused``; the whole horizon as one chunk without)."""
    xs = []
    for k in range(u.shape[-2]):  # indexed from the right: `chunk_over_members` runs it per member
        x = step(x, u[..., k, :], v[..., k, :], times[k])
        xs.append(x)
    return torch.stack(xs, dim=-2)


def rollout(step: Callable, x0: Tensor, u: Tensor, v: Tensor, times: Tensor, fused: bool = False,
            chunk: int = 1) -> Tensor:
    """Open-loop states under fixed controls.

    Args:
        step: batched step map (B, n), (B, m_u), (B, m_v), () -> (B, n).
        x0: (B, n); u: (B, N, m_u); v: (B, N, m_v); times: (N+1,).
        fused: through torch.compile, ``chunk`` knots per call (`rollout_chunk`; same values).

    Returns:
        x (B, N+1, n).
    """
    run_chunk = compiled_chunk(rollout_chunk, x0.device, chunk) if fused else chunk_over_members(
        rollout_chunk, step, (0, 0, None))
    xs = [x0.unsqueeze(1)]
    for start, end in chunks(u.shape[1], chunk) if fused else [(0, u.shape[1])]:
        xs.append(run_chunk(step, xs[-1][:, -1], u[:, start:end], v[:, start:end], times[start:end]))
    return torch.cat(xs, dim=1)


def policy_knot(
    step: Callable, x: Tensor, x_bar: Tensor, feedforward: Tensor, K: Tensor, t: Tensor, m_u: int,
    bounds: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """One knot of the policy rollout: c = feedforward + K (x - x_bar), then x' = step(x, c).

    With ``bounds`` (lower, upper), each (B, m), c is clamped to them first: the feedback
    term may push a control out of its box, and a real actuator saturates there.

    Args:
        x, x_bar: (B, n); feedforward: (B, m); K: (B, m, n); t: ().

    Returns:
        x' (B, n) and c (B, m).
    """
    c = feedforward + (K * (x - x_bar).unsqueeze(-2)).sum(-1)
    if bounds is not None:
        c = torch.minimum(torch.maximum(c, bounds[0]), bounds[1])
    return step(x, c[..., :m_u], c[..., m_u:], t), c


def policy_chunk(
    step: Callable, x: Tensor, x_bar: Tensor, feedforward: Tensor, K: Tensor, times: Tensor, m_u: int,
    bounds: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """`policy_knot` over a chunk of C knots in one call (one compiled call a chunk with
    `policy_rollout`'s ``fused``; the whole horizon as one chunk without).

    Args:
        x: (B, n) at the chunk's first knot; x_bar (B, C, n), feedforward (B, C, m),
            K (B, C, m, n), times (C,): the chunk's knots; bounds: see `policy_knot`.

    Returns:
        the states after each knot (B, C, n) and the controls (B, C, m).
    """
    xs, cs = [], []
    for k in range(feedforward.shape[-2]):  # indexed from the right: `chunk_over_members` runs it per member
        x, c = policy_knot(step, x, x_bar[..., k, :], feedforward[..., k, :], K[..., k, :, :], times[k], m_u, bounds)
        xs.append(x)
        cs.append(c)
    return torch.stack(xs, dim=-2), torch.stack(cs, dim=-2)


def policy_rollout(
    step: Callable, nominal: Trajectory, policy: Policy, gamma: float, times: Tensor, fused: bool = False,
    chunk: int = 1,
) -> Trajectory:
    """Nonlinear forward pass: c_k = c_bar_k + gamma*l_k + K_k (x_k - x_bar_k), c = [u, v].

    ``fused`` runs the knots through torch.compile, ``chunk`` knots per call (`policy_chunk`;
    same values). With ``nominal.bounds`` each c_k is clamped to them (not with ``fused``).
    """
    if fused and nominal.bounds is not None:
        raise ValueError("compile: control bounds (u_bounds / v_bounds) are not available with compile=True")
    m_u = nominal.u.shape[-1]
    feedforward = torch.cat([nominal.u, nominal.v], dim=-1) + gamma * policy.l
    N = feedforward.shape[1]
    run_chunk = compiled_chunk(policy_chunk, feedforward.device, chunk) if fused else chunk_over_members(
        policy_chunk, step, (0, 0, 0, None, None, None if nominal.bounds is None else 0))
    xs, cs = [nominal.x[:, :1]], []
    for start, end in chunks(N, chunk) if fused else [(0, N)]:
        x_chunk, c = run_chunk(step, xs[-1][:, -1], nominal.x[:, start:end], feedforward[:, start:end],
                               policy.K[:, start:end], times[start:end], m_u, nominal.bounds)
        xs.append(x_chunk)
        cs.append(c)
    c = torch.cat(cs, dim=1)
    return Trajectory(torch.cat(xs, dim=1), c[..., :m_u], c[..., m_u:], nominal.bounds)


def linear_rollout(
    A: Tensor, B_c: Tensor, l: Tensor, K: Tensor, dx0: Tensor, gamma: float,
    defects: Tensor | None = None, box: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """The linearised dynamics under the affine policy: dx_{k+1} = A_k dx_k + B_k dc_k (+ d_k),
    dc_k = gamma l_k + K_k dx_k, from dx_0 = ``dx0``.

    Args:
        A: (B, N, n, n); B_c: (B, N, n, m); l: (B, N, m); K: (B, N, m, n); dx0: (B, n).
        defects: None, or (B, N, n) the gaps of a multiple-shooting nominal.
        box: None, or (lower, upper), each (B, N, m): each dc is clamped into it.

    Returns:
        dx (B, N+1, n) and dc (B, N, m).
    """
    dx, dxs, dcs = dx0, [dx0], []
    for k in range(A.shape[1]):
        dc = gamma * l[:, k] + (K[:, k] @ dx.unsqueeze(-1)).squeeze(-1)
        if box is not None:
            dc = torch.minimum(torch.maximum(dc, box[0][:, k]), box[1][:, k])
        dx = (A[:, k] @ dx.unsqueeze(-1) + B_c[:, k] @ dc.unsqueeze(-1)).squeeze(-1)
        if defects is not None:
            dx = dx + defects[:, k]
        dxs.append(dx)
        dcs.append(dc)
    return torch.stack(dxs, dim=1), torch.stack(dcs, dim=1)


def linearized_update(nominal: Trajectory, policy: Policy, gamma: float) -> tuple[Tensor, Tensor]:
    """Algorithm 1, lines 8-10: propagate dx_{k+1} = A dx_k + B_c dc_k with dc = l + K dx.

    Returns the updated controls u_bar + gamma*du (B, N, m_u) and v_bar + gamma*dv. With
    ``nominal.bounds`` each dc is clamped to the box less the nominal, so that the update
    stays inside it (the box is convex and gamma <= 1).
    """
    A, B_c = policy.linearization
    m_u = nominal.u.shape[-1]
    box = None
    if nominal.bounds is not None:
        c_bar = torch.cat([nominal.u, nominal.v], dim=-1)
        box = (nominal.bounds[0].unsqueeze(1) - c_bar, nominal.bounds[1].unsqueeze(1) - c_bar)
    _, dc = linear_rollout(A, B_c, policy.l, policy.K, torch.zeros_like(nominal.x[:, 0]), 1.0, box=box)
    return nominal.u + gamma * dc[..., :m_u], nominal.v + gamma * dc[..., m_u:]
