"""The forward passes: (1) under the policy or Algorithm 1's update, and open-loop rollouts with their cost.

- "nonlinear": (1) under u = u_bar + gamma*l_u + K_u (x - x_bar), v likewise, as
  c = offset(t) + K(t) x with the offset folded once per stage time (a `StageCache`);
  the new controls are the policy's values at the grid times, and the new nominal is what
  they fly: (1) integrated again under them, open loop, with the running cost alongside
  (state [x, int L dt]). Between grid times the law that flew and the linear interpolant of
  its samples differ by O(dt^2): the flown states are not what the nominal's controls fly,
  and the value ODEs (which linearise about those controls) and the step rule's reference
  cost would describe two trajectories (`flown_nominal`).
- "linearized": Algorithm 1, lines 8-10: (8) for dx under dc = l + K dx, then
  c_bar += gamma*dc at the grid times, then an open-loop rollout of (1) with its cost.

Each integrates through `integration._integrate`, except that under ``ode_solver="exponential"``
the nonlinear pass's two flights are shot, every grid interval at once (`shooting`,
`_shot_flown_nominal`), and only the members that shooting leaves go through it. The forward
passes of an iteration add their function evaluations to ``policy.stats["nfe_forward"]`` of
the policy they are given.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import torch
from torch import Tensor

from torch_gtddp.continuous import rosenbrock, shooting
from torch_gtddp.continuous.integration import _Field, _integrate
from torch_gtddp.continuous.interpolation import linear, locate, nominal_path, time_major
from torch_gtddp.continuous.stages import StageCache
from torch_gtddp.core.derivatives import (
    cost_expansion,
    dynamics_jacobians,
    evaluate_at_knots,
    evaluate_over_members,
    over_members,
)
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.trajectory import Policy, Trajectory


def forward(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Trajectory, Tensor]:
    """The next nominal and its cost J = phi(x(t_f)) + int L dt, (B,).

    Adds its function evaluations to ``policy.stats["nfe_forward"]``.
    """
    if options.forward_pass == "nonlinear":
        traj, cost, nfe = flown_nominal(problem, nominal, policy, params, options)
    else:
        u, v, nfe_update = linearized_update(problem, nominal, policy, params, options)
        traj, cost, nfe = rollout(problem, nominal.x[:, 0], u, v, params, options)
        nfe += nfe_update
    # Summed: a step rule may run several forward passes on one policy in an iteration.
    policy.stats["nfe_forward"] = policy.stats.get("nfe_forward", 0) + nfe
    return traj, cost


def flown_nominal(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Trajectory, Tensor, int]:
    """The nominal the nonlinear forward pass leaves: `policy_rollout`'s controls, and the
    states and cost (B,) they give under `rollout`, so that the value ODEs (which linearise
    about piecewise-linear controls) and the cost describe one trajectory. A member whose
    closed-loop pass failed is not integrated again (cost NaN).

    Returns:
        the trajectory, its cost (B,) and the function evaluations of both integrations.
    """
    if options.ode_solver == "exponential":
        return _shot_flown_nominal(problem, nominal, policy, params, options)
    flown, closed_loop_cost, nfe = policy_rollout(problem, nominal, policy, params, options)
    traj, cost, nfe_open = rollout(problem, nominal.x[:, 0], flown.u, flown.v, params, options,
                                   skip=~torch.isfinite(closed_loop_cost))
    return traj, cost, nfe + nfe_open


def _shot_flown_nominal(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Trajectory, Tensor, int]:
    """`flown_nominal` by interval-parallel shooting (`shooting`): the closed loop from the
    linearised closed loop's flight, then the open loop under its controls from its states.
    Members that either shooting leaves unconverged fly the sequential passes."""
    m_u, gamma, dt = problem.m_u, options.gamma, problem.dt
    path = nominal_path(problem, nominal, params)
    l_samples, K_samples = time_major(policy.l), time_major(policy.K)
    F_x, F_c = _jacobians(problem, nominal.x, path.c, problem.times, params)
    closed_b = gamma * (F_c @ policy.l.unsqueeze(-1)).squeeze(-1)
    Phi, psi = shooting.interval_propagators(F_x + F_c @ policy.K, closed_b, dt)
    finite = policy.finite & torch.isfinite(Phi).flatten(1).all(dim=1) & torch.isfinite(psi).flatten(1).all(dim=1)
    guess = nominal.x + shooting.linear_flight(torch.zeros_like(nominal.x[:, 0]), Phi, psi)
    guess = torch.where(finite[:, None, None], guess, nominal.x)
    flow = _flow_and_cost(problem)

    @_once_per_position
    def closed_law(s: Tensor) -> tuple[Tensor, ...]:  # x_bar, c_bar, l, K at s in every interval
        k, s_all = _intervals(problem, s)
        return (*path.at(k, s_all), linear(l_samples, k, s_all), linear(K_samples, k, s_all))

    def closed_loop(s: Tensor, y: Tensor, members: Tensor | None) -> Tensor:
        x_bar, c_bar, l, K = (_rows_of(a, members) for a in closed_law(s))
        c = _affine(c_bar, l, K, y[..., : problem.n] - x_bar, gamma)
        return _interval_rates(problem, flow, y, c, s, _rows_of(params, members))

    def closed_loop_maps(X: Tensor, members: Tensor | None) -> Tensor:
        c_bar, l, K, x_bar = (_rows_of(a, members) for a in (path.c, policy.l, policy.K, nominal.x))
        c = _affine(c_bar, l, K, X - x_bar, gamma)
        F_x, F_c = _jacobians(problem, X, c, problem.times, _rows_of(params, members))
        return shooting.interval_propagators(F_x + F_c @ K, None, dt)[0]

    x_closed, _, closed_ok, nfe, stiff = shooting.shoot(closed_loop, closed_loop_maps, guess, dt, options,
                                                        skip=~finite)  # fmt: skip
    c_flown = _affine(path.c, policy.l, policy.K, x_closed - nominal.x, gamma)
    c_samples = time_major(c_flown)

    @_once_per_position
    def open_law(s: Tensor) -> Tensor:  # the controls at s in every interval
        return linear(c_samples, *_intervals(problem, s))

    def open_loop(s: Tensor, y: Tensor, members: Tensor | None) -> Tensor:
        return _interval_rates(problem, flow, y, _rows_of(open_law(s), members), s, _rows_of(params, members))

    def open_loop_maps(X: Tensor, members: Tensor | None) -> Tensor:
        F_x, _ = _jacobians(problem, X, _rows_of(c_flown, members), problem.times, _rows_of(params, members))
        return shooting.interval_propagators(F_x, None, dt)[0]

    x, integral, done, nfe_open, stiff_open = shooting.shoot(open_loop, open_loop_maps, x_closed, dt, options,
                                                             skip=~closed_ok)  # fmt: skip
    nfe += nfe_open
    cost = integral + evaluate_over_members(problem.terminal_cost, x[:, -1], params=params)
    cost = torch.where(done, cost, torch.nan)  # done: every interval within max_state (`interval_flights`)
    traj = Trajectory(x, c_flown[..., :m_u], c_flown[..., m_u:])
    rest = ~done & policy.finite
    if bool(rest.any()):  # the sequential passes decide for these members, and whether they diverged
        # by dopri5, or by rosenbrock23 where shooting found one of them stiff
        found_stiff = bool(((stiff | stiff_open) & rest).any())
        serial = dataclasses.replace(options, ode_solver="rosenbrock23" if found_stiff else "dopri5")
        flown, closed_cost, nfe_closed = policy_rollout(problem, nominal, policy, params, serial, skip=~rest)
        sequential, sequential_cost, nfe_rest = rollout(problem, nominal.x[:, 0], flown.u, flown.v, params, serial,
                                                        skip=~rest | ~torch.isfinite(closed_cost))  # fmt: skip
        nfe += nfe_closed + nfe_rest
        pairs = ((sequential.x, traj.x), (sequential.u, traj.u), (sequential.v, traj.v))
        traj = Trajectory(*(torch.where(rest.reshape(-1, 1, 1), a, b) for a, b in pairs))
        cost = torch.where(rest, sequential_cost, cost)
    return traj, cost, nfe


def _jacobians(problem: Problem, x: Tensor, c: Tensor, t: Tensor, params: Tensor | None) -> tuple[Tensor, Tensor]:
    """F_x (B, P, n, n) and F_c = [F_u, F_v] (B, P, n, m) at the states x (B, P, n) and controls
    c (B, P, m) of the times t (P,)."""
    F_x, F_u, F_v = dynamics_jacobians(problem.dynamics, x, c[..., : problem.m_u], c[..., problem.m_u :], t, params)
    return F_x, torch.cat([F_u, F_v], dim=-1)


def _once_per_position(law: Callable[[Tensor], Any]) -> Callable[[Tensor], Any]:
    """``law(s)`` computed once per position s (): the stages of every Newton integration of a
    shot flight sit at the same positions in their intervals."""
    kept: dict[float, Any] = {}

    def at(s: Tensor) -> Any:
        key = float(s)
        if key not in kept:
            kept[key] = law(s)
        return kept[key]

    return at


def _intervals(problem: Problem, s: Tensor) -> tuple[Tensor, Tensor]:
    """Every interval k (N,) and the position s (N,) in each, for `shooting`'s rates."""
    k = torch.arange(problem.num_steps, device=problem.times.device)
    return k, s.to(problem.times.dtype).expand(problem.num_steps)


def _rows_of(tensor: Tensor | None, members: Tensor | None) -> Tensor | None:
    return tensor if tensor is None or members is None else tensor[members]


def _interval_rates(problem: Problem, flow: Callable, y: Tensor, c: Tensor, s: Tensor, params: Tensor | None) -> Tensor:
    """``flow`` = `_flow_and_cost`'s [F, L] (B', N, n+1) at y's states (B', N, n+1) under the
    controls c (B', N, m), at t_k + s dt."""
    t = problem.times[:-1] + s.to(problem.times.dtype) * problem.dt
    x = y[..., : problem.n]
    return evaluate_at_knots(flow, x, c[..., : problem.m_u], c[..., problem.m_u :], t, params,
                             batched=problem.batched)  # fmt: skip


def rollout(
    problem: Problem, x0: Tensor, u: Tensor, v: Tensor, params: Tensor | None, options: SolverOptions,
    skip: Tensor | None = None,
) -> tuple[Trajectory, Tensor, int]:
    """(1) under the piecewise-linear controls u (B, N+1, m_u), v (B, N+1, m_v) from x0 (B, n).

    ``skip`` (B,): members not to integrate (cost NaN), besides those with non-finite controls.

    Returns:
        the trajectory, its cost (B,) (NaN for a member whose integration failed) and the
        number of function evaluations.
    """
    c = torch.cat([u, v], dim=-1)
    c_samples = time_major(c)

    def controls_at(t: Tensor) -> tuple[Tensor]:  # c (B, P, m) at times t (P,)
        return (linear(c_samples, *locate(t, problem.dt, problem.num_steps)),)

    skip = ~torch.isfinite(c).flatten(1).all(dim=1) | (False if skip is None else skip)
    x, cost, nfe = _integrate_with_cost(problem, controls_at, False, x0, params, options, skip=skip)
    return Trajectory(x, u, v), cost, nfe


def policy_rollout(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions,
    skip: Tensor | None = None,
) -> tuple[Trajectory, Tensor, int]:
    """The nonlinear forward pass's flight: (1) under c = c_bar + gamma*l + K (x - x_bar), c = [u, v].

    l, K and c_bar are interpolated linearly between the grid times, x_bar by `NominalPath`.
    The new controls are the policy's values at the grid times. ``skip`` (B,): members not
    to integrate (cost NaN), besides those whose policy is not finite.

    Returns:
        the trajectory, its cost (B,) and the number of function evaluations.
    """
    m_u, gamma = problem.m_u, options.gamma
    path = nominal_path(problem, nominal, params)
    l_samples, K_samples = time_major(policy.l), time_major(policy.K)

    def policy_at(t: Tensor) -> tuple[Tensor, Tensor]:  # c = offset + K x at times t (P,)
        k, s = path.locate(t)
        x_bar, c_bar = path.at(k, s)
        K = linear(K_samples, k, s)
        # c_bar + gamma*l - K x_bar, folded once per time rather than at every evaluation
        # (its rounding, eps*|K x_bar|, is far below any ODE tolerance).
        offset = c_bar + gamma * linear(l_samples, k, s) - (K @ x_bar.unsqueeze(-1)).squeeze(-1)
        return offset.unsqueeze(-1), K

    x, cost, nfe = _integrate_with_cost(
        problem, policy_at, True, nominal.x[:, 0], params, options,
        skip=~policy.finite | (False if skip is None else skip),
    )
    c = _affine(path.c, policy.l, policy.K, x - nominal.x, gamma)
    return Trajectory(x, c[..., :m_u], c[..., m_u:]), cost, nfe


def linearized_update(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Tensor, Tensor, int]:
    """Algorithm 1, lines 8-10: integrate (8) under dc = l + K dx, then c_bar + gamma*dc.

    Returns:
        the updated u (B, N+1, m_u), v (B, N+1, m_v) and the number of function evaluations.
    """
    m_u = problem.m_u
    path = nominal_path(problem, nominal, params)
    l_samples, K_samples = time_major(policy.l), time_major(policy.K)

    def linearization(t: Tensor) -> tuple[Tensor, ...]:  # F_x, F_c, l, K at times t (P,)
        k, s = path.locate(t)
        x_bar, c_bar = path.at(k, s)
        return (*_jacobians(problem, x_bar, c_bar, t, params), linear(l_samples, k, s), linear(K_samples, k, s))

    coefficients = StageCache(linearization, problem.times, nominal.x.dtype, reverse=False)

    def rates(t: Tensor, dx: Tensor) -> Tensor:  # (8) under dc = l + K dx
        F_x, F_c, l, K = coefficients(t)
        dc = l + (K @ dx.unsqueeze(-1)).squeeze(-1)
        return (F_x @ dx.unsqueeze(-1) + F_c @ dc.unsqueeze(-1)).squeeze(-1)

    field = _Field(
        rates, torch.zeros_like(nominal.x[:, 0]), options.max_state, cache=coefficients, skip=~policy.finite
    )
    dx = _integrate(field, problem.times, options).transpose(0, 1)  # (B, N+1, n)
    dc = policy.l + (policy.K @ dx.unsqueeze(-1)).squeeze(-1)
    dc = torch.where(field.failed(dx)[:, None, None], torch.nan, dc)
    c = path.c + options.gamma * dc
    return c[..., :m_u], c[..., m_u:], field.nfe


def _integrate_with_cost(
    problem: Problem,
    law: Callable[[Tensor], tuple[Tensor, ...]],
    feedback: bool,
    x0: Tensor,
    params: Tensor | None,
    options: SolverOptions,
    skip: Tensor | None = None,
) -> tuple[Tensor, Tensor, int]:
    """Integrate [x, int L dt] from [x0, 0] under the control law ``law(t)`` gives.

    ``law`` maps times (P,) to the (B, P, ...) tensors that fix the control law there (a
    `StageCache` serves them to the integrator in blocks): (c,), the controls, or with
    ``feedback`` (offset (..., m, 1), K (..., m, n)) for c = offset + K x.
    Members in ``skip`` (B,) are not integrated: they stay at x0 with cost NaN.

    Returns:
        x (B, N+1, n), J (B,) and the number of right-hand-side evaluations.
    """
    n, m_u = problem.n, problem.m_u
    cache = StageCache(law, problem.times, x0.dtype, reverse=False)
    flow = over_members(_flow_and_cost(problem), params, problem.batched)

    def control(x: Tensor, t: Tensor) -> tuple[Tensor, Tensor | None]:  # c (B, m) and dc/dx (B, m, n) or None
        here = cache(t)
        if not feedback:
            return here[0], None
        return torch.baddbmm(here[0], here[1], x.unsqueeze(-1)).squeeze(-1), here[1]

    def rates(t: Tensor, y: Tensor) -> Tensor:
        c, _ = control(y[:, :n], t)
        return flow(y[:, :n], c[:, :m_u], c[:, m_u:], t)

    def rates_and_jacobian(t: Tensor, y: Tensor) -> tuple[Tensor, rosenbrock.DenseJacobian]:
        x = y[:, :n]
        c, gain = control(x, t)
        jacobian = rosenbrock.DenseJacobian(flow_jacobian(problem, x, c, gain, t, params))
        return flow(x, c[:, :m_u], c[:, m_u:], t), jacobian

    y0 = torch.cat([x0, x0.new_zeros(x0.shape[0], 1)], dim=-1)
    field = _Field(rates, y0, options.max_state, watch=n, cache=cache, skip=skip, jacobian=rates_and_jacobian)
    y = _integrate(field, problem.times, options).transpose(0, 1)  # (B, N+1, n+1)
    x = y[..., :n]
    cost = y[:, -1, n] + evaluate_over_members(problem.terminal_cost, x[:, -1], params=params)
    return x, torch.where(field.failed(y), torch.nan, cost), field.nfe


def flow_jacobian(
    problem: Problem, x: Tensor, c: Tensor, gain: Tensor | None, t: Tensor, params: Tensor | None
) -> Tensor:
    """d[F, L]/d[x, int L dt] (B, n+1, n+1) at x (B, n) under c = offset + gain x (c (B, m) its value,
    gain (B, m, n), or None for given controls), at time t (): the chain rule through the
    problem's own F_x, F_c (`dynamics_jacobians`: the quadrotor's closed forms) and L_z."""
    n, m_u = problem.n, problem.m_u
    at = (x[:, None], c[:, None, :m_u], c[:, None, m_u:], t.reshape(1), params)
    F_x, F_u, F_v = (j[:, 0] for j in dynamics_jacobians(problem.dynamics, *at))
    L_z = cost_expansion(problem.running_cost, *at)[1][:, 0]  # (B, n+m)
    jacobian = x.new_zeros(x.shape[0], n + 1, n + 1)  # nothing depends on the cost column
    jacobian[:, :n, :n], jacobian[:, n, :n] = F_x, L_z[:, :n]
    if gain is not None:
        jacobian[:, :n, :n] += torch.bmm(torch.cat([F_u, F_v], dim=-1), gain)
        jacobian[:, n, :n] += torch.bmm(L_z[:, None, n:], gain).squeeze(1)
    return jacobian


def _flow_and_cost(problem: Problem) -> Callable:
    """[F(x, u, v, t), L(x, u, v, t)] (n+1,) per sample, or (B, n+1) for a batched problem:
    one call gives both rates."""
    dynamics, running_cost = problem.dynamics, problem.running_cost

    def flow(x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        return torch.cat([dynamics(x, u, v, t, *p), running_cost(x, u, v, t, *p).unsqueeze(-1)], dim=-1)

    flow.time_invariant = all(getattr(fn, "time_invariant", False) for fn in (dynamics, running_cost))
    return flow


def _affine(c_bar: Tensor, l: Tensor, K: Tensor, dx: Tensor, gamma: float) -> Tensor:
    """c_bar + gamma*l + K dx over any leading dims: (..., m)."""
    return c_bar + gamma * l + (K @ dx.unsqueeze(-1)).squeeze(-1)
