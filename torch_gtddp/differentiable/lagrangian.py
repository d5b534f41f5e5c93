"""The Lagrangian of a discrete problem along its solution: costates, KKT residual, curvature.

For one member, with the step map f and x_0 = x0,
``L = sum_k l(x_k, u_k, v_k, t_k) dt + phi(x_N) + sum_k lam_{k+1}' (f(x_k, u_k, v_k, t_k) - x_{k+1})``.
A converged saddle point of either player's DDP is a stationary point of L in the states, both
players' controls and the costates at once (the backward pass's Q_u = Q_v = 0 with lam = V_x),
so its sensitivities are those of the stationarity conditions (the implicit function theorem).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.func import hessian, vmap

from torch_gtddp.core.derivatives import (
    cost_expansion,
    dynamics_jacobians,
    evaluate_at_knots,
    evaluate_over_members,
    flatten_knots,
    terminal_expansion,
)
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.discrete.method import step_map


def costates(A: Tensor, cost_grad_x: Tensor, terminal_grad: Tensor) -> Tensor:
    """lam_1..lam_N (B, N, n) that make L stationary in x_1..x_N.

    lam_N = phi_x(x_N) and lam_k = l_x(k) dt + A_k' lam_{k+1}: the adjoint recursion.

    Args:
        A: (B, N, n, n) step Jacobians d x_{k+1} / d x_k.
        cost_grad_x: (B, N, n) gradient of the stage cost l dt in x_k.
        terminal_grad: (B, n).
    """
    N = A.shape[1]
    lam = [terminal_grad]
    for k in range(N - 1, 0, -1):
        lam.append(cost_grad_x[:, k] + (A[:, k].mT @ lam[-1].unsqueeze(-1)).squeeze(-1))
    return torch.stack(lam[::-1], dim=1)


def kkt_residual(
    problem: Problem, options: SolverOptions, x0: Tensor, x: Tensor, u: Tensor, v: Tensor, lam: Tensor,
    params: Tensor | None, graph: bool = True,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The gradient of L in (x_1..x_N, u, v, lam) at the given point, with autograd's graph
    to whatever the problem's functions, ``x0`` and ``params`` depend on (``graph=False``:
    the values only).

    Args:
        x0: (B, n); x: (B, N, n) the states x_1..x_N; u (B, N, m_u); v (B, N, m_v);
        lam: (B, N, n) lam_1..lam_N, held fixed (L is linear in them).

    Returns:
        dL/dx (B, N, n), dL/du (B, N, m_u), dL/dv (B, N, m_v) and dL/dlam = f - x_next (B, N, n).
    """
    z = [t.detach().requires_grad_(True) for t in (x, u, v)]
    with torch.enable_grad():
        states = torch.cat([x0.unsqueeze(1), z[0]], dim=1)
        times = problem.times[:-1]
        running = evaluate_at_knots(problem.running_cost, states[:, :-1], z[1], z[2], times, params)
        terminal = evaluate_over_members(problem.terminal_cost, states[:, -1], params=params)
        following = evaluate_at_knots(step_map(problem, options), states[:, :-1], z[1], z[2], times, params)
        gap = following - z[0]
        total = running.sum() * problem.dt + terminal.sum() + (lam * gap).sum()
        grads = torch.autograd.grad(total, z, create_graph=graph, allow_unused=True)
    grads = [torch.zeros_like(t) if g is None else g for g, t in zip(grads, z)]
    return grads[0], grads[1], grads[2], gap if graph else gap.detach()


def lagrangian(
    problem: Problem, options: SolverOptions, x0: Tensor, x: Tensor, u: Tensor, v: Tensor, lam: Tensor,
    params: Tensor | None,
) -> Tensor:
    """L (B,) at the given point (shapes as in `kkt_residual`); equal to J where x follows the
    dynamics from x0, and its gradient in the problem's parameters at fixed (x, u, v, lam) is
    the value's (the envelope theorem) at a stationary point."""
    states = torch.cat([x0.unsqueeze(1), x], dim=1)
    times = problem.times[:-1]
    running = evaluate_at_knots(problem.running_cost, states[:, :-1], u, v, times, params)
    terminal = evaluate_over_members(problem.terminal_cost, states[:, -1], params=params)
    following = evaluate_at_knots(step_map(problem, options), states[:, :-1], u, v, times, params)
    return running.sum(1) * problem.dt + terminal + (lam * (following - x)).sum((1, 2))


def expansion_along(
    problem: Problem, options: SolverOptions, x: Tensor, u: Tensor, v: Tensor, params: Tensor | None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """What the sensitivities need along a solution x (B, N+1, n), u, v, without a graph.

    Returns:
        lam (B, N, n), the step Jacobian [A, B_u, B_v] (B, N, n, nz), the curvature of each
        stage's Lagrangian l dt + lam_{k+1}' f in z = [x, u, v] (B, N, nz, nz) (the dynamics'
        second derivatives included: exact, not Gauss-Newton), and phi's gradient (B, n) and
        Hessian (B, n, n) at x_N.
    """
    with torch.no_grad():
        times = problem.times[:-1]
        step = step_map(problem, options)
        A, B_u, B_v = dynamics_jacobians(step, x[:, :-1], u, v, times, params)
        _, cost_grad, _ = cost_expansion(problem.running_cost, x[:, :-1], u, v, times, params)
        _, terminal_grad, terminal_hess = terminal_expansion(problem.terminal_cost, x[:, -1], params)
        lam = costates(A, cost_grad[..., : problem.n] * problem.dt, terminal_grad)
        curvature = stage_curvature(problem, step, x[:, :-1], u, v, lam, params)
    return lam, torch.cat([A, B_u, B_v], dim=-1), curvature, terminal_grad, terminal_hess


def stage_curvature(
    problem: Problem, step, x: Tensor, u: Tensor, v: Tensor, lam: Tensor, params: Tensor | None,
) -> Tensor:
    """The Hessian of l(x_k, u_k, v_k, t_k) dt + lam_{k+1}' f(x_k, u_k, v_k, t_k) in [x, u, v]
    at every knot: x (B, N, n), u, v, lam (B, N, n) -> (B, N, nz, nz)."""
    n, m_u, dt = problem.n, problem.m_u, problem.dt
    cost, dynamics = problem.running_cost, step

    def stage(z: Tensor, multiplier: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        x_, u_, v_ = z[:n], z[n : n + m_u], z[n + m_u :]
        return cost(x_, u_, v_, t, *p) * dt + (multiplier * dynamics(x_, u_, v_, t, *p)).sum()

    B, N = x.shape[:2]
    flat = flatten_knots(x, u, v, problem.times[:-1], params)
    z = torch.cat(flat[:3], dim=-1)
    curvature = vmap(hessian(stage))(z, lam.reshape(B * N, -1), *flat[3:])
    return curvature.reshape(B, N, z.shape[-1], z.shape[-1]).to(x.dtype)
