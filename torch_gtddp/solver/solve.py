"""`solve`: the GT-DDP iteration over a batch, each member with its own convergence and status."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import torch
from torch import Tensor

from torch_gtddp.core.method import Method, require_supported
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveResult
from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.solver.damping import backward_with_saddle, damped_step, relax_after_step
from torch_gtddp.solver.messages import describe_members
from torch_gtddp.solver.methods import method_named
from torch_gtddp.solver.state import SolverState
from torch_gtddp.solver.step import take_step

Progress = Callable[[int, Tensor, int], None]  # (iteration, cost (B,), members still running)


def solve(
    problem: Problem,
    *,
    options: SolverOptions = SolverOptions(),
    progress: Progress | None = None,
    warm_start: SolveResult | None = None,
    differentiable: bool = False,
    on_unconverged: str = "raise",
) -> SolveResult:
    """Solve every member of ``problem`` by GT-DDP (DDP when ``problem.m_v == 0``).

    Each iteration runs a backward pass and a forward pass on the members still running
    only; a member stops when it converges (both ``tol_cost`` and ``tol_control`` met) or
    diverges (a non-finite pass or a state beyond ``max_state``: it keeps its last sane
    iterate). With the discrete method each member so ends exactly as it would alone; the
    continuous method's members share the adaptive ODE step, so they end as they would
    alone to within the integration tolerance.

    ``warm_start``: a result on the same grid (either method) to start from instead of
    rolling out ``u_init``: its trajectory, tracked from this problem's x0 by its feedback
    gains, u = u_w + K_u (x - x_w), v likewise, under this problem's dynamics and method.
    Tracking, not replaying the controls open loop, keeps an unstable manoeuvre on course
    (the discrete flip's controls replayed in continuous time miss the goal by 5.9 m).

    ``differentiable``: the returned x, u, v, gains and cost carry gradients to x0,
    ``params`` and whatever the problem's functions depend on (an nn.Module's weights, tensor
    cost weights), by implicit differentiation at the converged saddle point
    (`torch_gtddp.differentiable`); discrete method, no control bounds. ``on_unconverged``:
    "raise" (a backward through a member that did not converge raises naming it) or "detach".
    """
    if differentiable:
        # Imported here: torch_gtddp.differentiable's layer imports this module.
        from torch_gtddp.differentiable.implicit import attach_gradients, require_differentiable

        require_differentiable(problem, options, on_unconverged)
        with torch.no_grad():
            result = solve(problem, options=options, progress=progress, warm_start=warm_start)
        return attach_gradients(problem, result, options, on_unconverged)
    method = method_named(options.method)
    require_supported(method, options)  # before any work: a refused setting costs nothing
    squash = getattr(method, "squashed", None)
    if squash is not None and problem.control_bounds() is not None:
        # A method that takes bounds as a smooth change of inputs (the continuous one's squash
        # into the box) solves the unbounded problem in those inputs; its result is mapped back.
        squashed = squash(problem)
        inner = solve(squashed.problem, options=options, progress=progress,
                      warm_start=None if warm_start is None else squashed.warm_start(warm_start))
        return squashed.result(inner)
    if options.compile and problem.control_bounds() is not None:
        # Before any compilation starts: the refusal should not cost a compile.
        raise ValueError(
            "compile: control bounds (u_bounds / v_bounds) are not available with compile=True: "
            "the box game's active-set iterations stop on data, which torch.compile cannot fuse"
        )
    started = time.perf_counter()
    eps = torch.finfo(problem.dtype).eps
    tol_cost, tol_control = max(options.tol_cost, 100 * eps), max(options.tol_control, 100 * eps)
    rounding = 10 * problem.num_steps * eps  # a sum of N stage costs rounds to about N eps of itself
    adaptive = options.regularization == "adaptive"

    if warm_start is None:
        nominal, cost = method.initial(problem, options)
    else:
        nominal, cost = method.initial_from(problem, *_warm_start(problem, warm_start, method), options)
    state = SolverState.start(nominal, cost, options.max_state, options.mu_init if adaptive else 0.0)
    history, iteration_times, method_stats = [cost.clone()], [], []

    for it in range(1, options.max_iter + 1):
        idx = state.running()
        if idx.numel() == 0:
            break
        tic = time.perf_counter()
        if idx.numel() == problem.batch_size:  # everyone running: no copies of the nominal
            params, old, old_cost = problem.params, state.nominal, state.cost.clone()
        else:
            params = None if problem.params is None else problem.params[idx]
            old, old_cost = state.nominal.select(idx), state.cost[idx]
        if adaptive:
            policy, new, new_cost, gamma = damped_step(
                method, problem, old, old_cost, params, options, idx, state.mu_u, state.mu_v
            )
        else:
            policy = method.backward(problem, old, params, options)
            new, new_cost, gamma = take_step(method, problem, old, old_cost, policy, params, options)
            if options.second_order and bool((gamma == 0).any()):
                policy, new, new_cost, gamma = _first_order_retry(method, problem, old, old_cost, params, options,
                                                                  policy, new, new_cost, gamma)
        accepted = state.update(idx, it, policy, new, new_cost, gamma, options.max_state, tol_cost, tol_control,
                                options.tol_expected, rounding)
        if adaptive:
            relax_after_step(state.mu_u, state.mu_v, idx, accepted, gamma, options)

        history.append(state.cost.clone())
        iteration_times.append(time.perf_counter() - tic)
        method_stats.append({**policy.stats, "gamma_mean": float(gamma.mean()),
                             **({"mu_u_max": float(state.mu_u[idx].max()), "mu_v_max": float(state.mu_v[idx].max())}
                                if adaptive else {})})
        if progress is not None:
            progress(it, state.cost, int(state.running().numel()))

    # The saddle-point check is on the game itself, without the regularisation; so are the
    # gains, except where only the regularisation gives the game a saddle point.
    bare = confirmed_escapes(method, problem, state.nominal,
                             method.backward(problem, state.nominal, problem.params, options), options)
    final = bare
    if adaptive:
        # A member whose own game has a saddle point along the returned trajectory gets its
        # own gains. The regularised ones are damped by mu B'B, which can dwarf R dt (on
        # rotorpy's hummingbird mu_u = 0.1 shrinks the tracking gains 1000-fold): too weak to fly.
        # mu_v relaxed after the last steps can be too little for a conjugate point along the
        # final nominal: raised again where the damped pass is not finite.
        everyone = torch.arange(problem.batch_size, device=state.cost.device)
        damped = backward_with_saddle(method, problem, state.nominal, problem.params, options, everyone,
                                      state.mu_u, state.mu_v, until_saddle=False)
        needs_damping = ~bare.finite | (bare.no_saddle > 0)
        final = bare.scatter(needs_damping.nonzero().flatten(), damped.select(needs_damping))
    state.finish(final.finite)
    status, messages = describe_members(state, bare.no_saddle, options, final.active_u, final.active_v,
                                        final.box_unsolved, escaped=~bare.finite & final.finite)
    m_u = problem.m_u
    return SolveResult(
        x=state.nominal.x,
        u=state.nominal.u,
        v=state.nominal.v,
        l_u=final.l[..., :m_u],
        K_u=final.K[..., :m_u, :],
        l_v=final.l[..., m_u:],
        K_v=final.K[..., m_u:, :],
        times=problem.times,
        cost=state.cost,
        cost_history=torch.stack(history, dim=1),
        iterations=state.iterations,
        status=status,
        messages=messages,
        clamped_u=state.clamped_u,
        clamped_v=state.clamped_v,
        no_saddle_knots=bare.no_saddle,
        wall_time_s=time.perf_counter() - started,
        method=options.method,
        stats={"iteration_time_s": iteration_times, **_collect(method_stats),
               **({"mu_u": state.mu_u.tolist(), "mu_v": state.mu_v.tolist()} if adaptive else {})},
        options=options,
        problem_sizes=dict(n=problem.n, m_u=problem.m_u, m_v=problem.m_v, num_steps=problem.num_steps,
                           dt=problem.dt, t_f=problem.t_f),
        active_u=final.active_u,
        active_v=final.active_v,
    )


def _warm_start(problem: Problem, result: SolveResult, method: Method) -> tuple[Trajectory, Tensor]:
    """``result``'s trajectory, starting at this problem's x0, and its stacked feedback gains,
    with as many control samples as ``method`` keeps (discrete N, continuous N+1: the last
    is held or dropped)."""
    B, N = problem.batch_size, problem.num_steps
    shapes = (("x", problem.n, (N + 1,)), ("u", problem.m_u, (N, N + 1)), ("v", problem.m_v, (N, N + 1)))
    for name, width, rows in shapes:
        got = tuple(getattr(result, name).shape)
        if got not in [(B, r, width) for r in rows]:
            raise ValueError(
                f"warm_start: expected {name} of shape (B={B}, {'N+1' if name == 'x' else 'N or N+1'}, "
                f"{width}) with N={N}, got {got}: a result of a problem on the same grid"
            )
    samples = method.control_samples(N)

    def resampled(a: Tensor) -> Tensor:
        a = a.to(dtype=problem.dtype, device=problem.device)
        return torch.cat([a, a[:, -1:]], dim=1) if a.shape[1] < samples else a[:, :samples]

    u, v = resampled(result.u), resampled(result.v)
    K = resampled(torch.cat([result.K_u, result.K_v], dim=-2))
    x = result.x.to(dtype=problem.dtype, device=problem.device)
    return Trajectory(torch.cat([problem.x0[:, None], x[:, 1:]], dim=1), u, v), K


def _first_order_retry(method: Method, problem: Problem, old: Trajectory, old_cost: Tensor, params: Tensor | None,
                       options: SolverOptions, policy: Policy, new: Trajectory, new_cost: Tensor, gamma: Tensor
                       ) -> tuple[Policy, Trajectory, Tensor, Tensor]:
    """The members whose second-order step no gamma made acceptable (``gamma`` 0) retried with the
    first-order pass (Gauss-Newton's curvature of the dynamics), the step the solver takes without
    ``second_order``: far from a solution the full model can predict a change no step achieves."""
    retry = (gamma == 0).nonzero().flatten()
    first = dataclasses.replace(options, second_order=False)
    part = None if params is None else params[retry]
    again = method.backward(problem, old.select(retry), part, first)
    new_r, cost_r, gamma_r = take_step(method, problem, old.select(retry), old_cost[retry], again, part, first)
    new_cost, gamma = new_cost.clone(), gamma.clone()
    new_cost[retry], gamma[retry] = cost_r, gamma_r
    return policy.scatter(retry, again), new.scatter(retry, new_r), new_cost, gamma


def confirmed_escapes(
    method: Method, problem: Problem, nominal: Trajectory, policy: Policy, options: SolverOptions
) -> Policy:
    """``policy``, a backward pass along ``nominal``, with each member whose pass is not finite
    integrated again at a tolerance ten times tighter, and kept from there where it is finite.

    A game's value that escapes to infinity marks a conjugate point: the game has no saddle
    point there. An integrated pass (``method.cost_accuracy`` > 0) can also escape because the
    integrator failed: on the continuous flip the undamped value ODEs have a boundary layer of
    about 1e-9 s at t_f (Q_uu = R_u = 1e-4 against V_xx = 1e7), where at rtol = 1e-3 ode23s
    accepts a spurious growth of 1.5x a step with error estimates at 0.98-0.99 of the
    tolerance, and escapes to 3e15 within 0.5 ms; at rtol = 1e-4 the same ODEs stay below
    1e7 along the same trajectory. Whether those estimates land below or above 1 is a matter
    of the last bits, and so was the verdict. A true conjugate point escapes at any tolerance.
    A pass exact to rounding (the discrete method's) is returned as it is.
    """
    failed = (~policy.finite).nonzero().flatten()
    if failed.numel() == 0 or method.cost_accuracy(options) == 0:
        return policy
    tighter = dataclasses.replace(options, rtol=options.rtol / 10, atol=options.atol / 10)
    params = None if problem.params is None else problem.params[failed]
    again = method.backward(problem, nominal.select(failed), params, tighter)
    kept = again.finite
    return policy.scatter(failed[kept], again.select(kept))


def _collect(stats: list[dict]) -> dict:
    """Per-iteration method stats, one list per key."""
    keys = {k for s in stats for k in s}
    return {k: [s.get(k) for s in stats] for k in sorted(keys)}
