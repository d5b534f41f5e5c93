"""`solve`: the GT-DDP iteration over a batch, each member with its own convergence and status."""

from __future__ import annotations

import time
from types import ModuleType
from typing import Callable

import torch
from torch import Tensor

from torch_gtddp import continuous, discrete
from torch_gtddp.damping import damped_step, relax_after_step
from torch_gtddp.options import SolverOptions
from torch_gtddp.problem import Problem
from torch_gtddp.result import SolveResult, Status
from torch_gtddp.step import take_step
from torch_gtddp.trajectory import Policy, Trajectory

# Each method module provides initial(problem, options) -> (Trajectory, cost),
# initial_from(problem, warm Trajectory, K, options) -> (Trajectory, cost),
# backward(problem, nominal, params, options) -> Policy and
# forward(problem, nominal, policy, params, options) -> (Trajectory, cost).
METHODS: dict[str, ModuleType] = {"discrete": discrete, "continuous": continuous}

_RUNNING, _CONVERGED, _MAX_ITER, _DIVERGED, _STALLED = 0, 1, 2, 3, 4

Progress = Callable[[int, Tensor, int], None]  # (iteration, cost (B,), members still running)


def solve(
    problem: Problem,
    *,
    options: SolverOptions = SolverOptions(),
    progress: Progress | None = None,
    warm_start: SolveResult | None = None,
) -> SolveResult:
    """Solve every member of ``problem`` by GT-DDP (DDP when ``problem.m_v == 0``).

    Each iteration runs a backward pass and a forward pass on the members still running
    only; a member stops when it converges (both ``tol_cost`` and ``tol_control`` met) or
    diverges (a non-finite pass or a state beyond ``max_state``: it keeps its last sane
    iterate), so it ends exactly as it would have alone.

    ``warm_start``: a result on the same grid (either method) to start from instead of
    rolling out ``u_init``: its trajectory, tracked from this problem's x0 by its feedback
    gains, u = u_w + K_u (x - x_w), v likewise, under this problem's dynamics and method.
    Tracking, not replaying the controls open loop, keeps an unstable manoeuvre on course
    (the discrete flip's controls replayed in continuous time miss the goal by 5.9 m).
    """
    if options.method not in METHODS:
        raise ValueError(f"options.method: {options.method!r} is not available; have {tuple(METHODS)}")
    method = METHODS[options.method]
    started = time.perf_counter()
    B, device = problem.batch_size, problem.device
    eps = torch.finfo(problem.dtype).eps
    tol_cost, tol_control = max(options.tol_cost, 100 * eps), max(options.tol_control, 100 * eps)

    if warm_start is None:
        nominal, cost = method.initial(problem, options)
    else:
        nominal, cost = method.initial_from(problem, *_warm_start(problem, warm_start, options.method), options)
    sane = nominal.is_sane(options.max_state) & torch.isfinite(cost)
    code = torch.where(sane, _RUNNING, _DIVERGED).to(device)
    stopped_at = torch.zeros(B, dtype=torch.long, device=device)
    change = torch.full((B,), float("inf"), dtype=problem.dtype, device=device)
    step = change.clone()
    iterations = torch.zeros(B, dtype=torch.long, device=device)
    clamped_u = torch.zeros(B, dtype=torch.long, device=device)
    clamped_v = clamped_u.clone()
    adaptive = options.regularization == "adaptive"
    mu_u = torch.zeros(B, dtype=problem.dtype, device=device)
    mu_v = mu_u.clone()
    history, iteration_times, method_stats = [cost.clone()], [], []

    for it in range(1, options.max_iter + 1):
        idx = (code == _RUNNING).nonzero().flatten()
        if idx.numel() == 0:
            break
        tic = time.perf_counter()
        params = None if problem.params is None else problem.params[idx]
        old = nominal.select(idx)
        if adaptive:
            policy, new, new_cost, gamma = damped_step(method, problem, old, cost[idx], params, options, idx, mu_u, mu_v)
        else:
            policy = method.backward(problem, old, params, options)
            new, new_cost, gamma = take_step(method, problem, old, cost[idx], policy, params, options)
        diverged = ~policy.finite | ~(new.is_sane(options.max_state) & torch.isfinite(new_cost))
        stalled = ~diverged & (gamma == 0)
        accepted = ~diverged & ~stalled
        if adaptive:
            relax_after_step(mu_u, mu_v, idx, accepted, gamma, options)

        nominal = nominal.scatter(idx[accepted], new.select(accepted))
        change[idx] = (new_cost - cost[idx]).abs() / cost[idx].abs().clamp_min(torch.finfo(problem.dtype).tiny)
        step[idx] = _largest_step(old, new)
        cost[idx[accepted]] = new_cost[accepted]
        iterations[idx] = it
        clamped_u[idx] += policy.clamped_u
        clamped_v[idx] += policy.clamped_v
        done = accepted & (change[idx] <= tol_cost) & (step[idx] <= tol_control)
        code[idx[done]] = _CONVERGED
        code[idx[stalled]] = _STALLED
        code[idx[diverged]] = _DIVERGED
        stopped_at[idx[diverged]] = it

        history.append(cost.clone())
        iteration_times.append(time.perf_counter() - tic)
        method_stats.append({**policy.stats, "gamma_mean": float(gamma.mean())})
        if progress is not None:
            progress(it, cost, int((code == _RUNNING).sum()))
    code[code == _RUNNING] = _MAX_ITER

    # The gains are those of the game the last steps were taken in (regularised if adaptive);
    # the saddle-point check is on the game itself, without the regularisation.
    bare = method.backward(problem, nominal, problem.params, options)
    final = method.backward(problem, nominal, problem.params, options, (mu_u, mu_v)) if adaptive else bare
    code[~final.finite] = _DIVERGED
    messages, status = _describe(code, bare.no_saddle, iterations, stopped_at, change, step, mu_v, options)
    m_u = problem.m_u
    return SolveResult(
        x=nominal.x,
        u=nominal.u,
        v=nominal.v,
        l_u=final.l[..., :m_u],
        K_u=final.K[..., :m_u, :],
        l_v=final.l[..., m_u:],
        K_v=final.K[..., m_u:, :],
        times=problem.times,
        cost=cost,
        cost_history=torch.stack(history, dim=1),
        iterations=iterations,
        status=status,
        messages=messages,
        clamped_u=clamped_u,
        clamped_v=clamped_v,
        no_saddle_knots=bare.no_saddle,
        wall_time_s=time.perf_counter() - started,
        method=options.method,
        stats={"iteration_time_s": iteration_times, **_collect(method_stats),
               **({"mu_u": mu_u.tolist(), "mu_v": mu_v.tolist()} if adaptive else {})},
    )


def _warm_start(problem: Problem, result: SolveResult, method: str) -> tuple[Trajectory, Tensor]:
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
    samples = N + 1 if method == "continuous" else N

    def resampled(a: Tensor) -> Tensor:
        a = a.to(dtype=problem.dtype, device=problem.device)
        return torch.cat([a, a[:, -1:]], dim=1) if a.shape[1] < samples else a[:, :samples]

    u, v = resampled(result.u), resampled(result.v)
    K = resampled(torch.cat([result.K_u, result.K_v], dim=-2))
    x = result.x.to(dtype=problem.dtype, device=problem.device)
    return Trajectory(torch.cat([problem.x0[:, None], x[:, 1:]], dim=1), u, v), K


def _largest_step(old: Trajectory, new: Trajectory) -> Tensor:
    """max_k |u_new - u_old| + max_k |v_new - v_old| per member, (B,)."""
    total = torch.zeros(old.u.shape[0], dtype=old.u.dtype, device=old.u.device)
    for a, b in ((old.u, new.u), (old.v, new.v)):
        if a.shape[-1]:
            total = total + (b - a).abs().flatten(1).amax(dim=1)
    return torch.nan_to_num(total, nan=float("inf"))


def _collect(stats: list[dict]) -> dict:
    """Per-iteration method stats, one list per key."""
    keys = {k for s in stats for k in s}
    return {k: [s.get(k) for s in stats] for k in sorted(keys)}


def _describe(
    code: Tensor,
    no_saddle_knots: Tensor,
    iterations: Tensor,
    stopped_at: Tensor,
    change: Tensor,
    step: Tensor,
    mu_v: Tensor,
    options: SolverOptions,
) -> tuple[tuple[str, ...], tuple[Status, ...]]:
    messages, status = [], []
    for b, c in enumerate(code.tolist()):
        it, dJ, dc = int(iterations[b]), float(change[b]), float(step[b])
        no_saddle = int(no_saddle_knots[b])
        if c == _STALLED:
            status.append(Status.STALLED)
            damped = f" even with mu_u above mu_max={options.mu_max:g}" if options.regularization == "adaptive" else ""
            messages.append(
                f"stalled at iteration {it}: no gamma down to {options.gamma * 0.5**options.backtracks:.1e} "
                f"gave a cost change that the local model predicts{damped}; returned the last accepted iterate"
            )
            continue
        if c == _DIVERGED:
            status.append(Status.DIVERGED)
            at = int(stopped_at[b])
            messages.append(
                f"diverged: the pass at iteration {at} gave a non-finite value or |x| > {options.max_state:g}; "
                f"returned the last sane iterate" if at else
                "diverged: the initial rollout (or the backward pass along it) is non-finite or beyond max_state"
            )
            continue
        ending = (
            f"converged in {it} iterations (relative cost change {dJ:.1e}, control step {dc:.1e})"
            if c == _CONVERGED
            else f"reached max_iter={options.max_iter} (relative cost change {dJ:.1e}, control step {dc:.1e})"
        )
        if no_saddle:
            status.append(Status.NO_SADDLE_POINT)
            how = (
                f"the returned gains are those of the regularised game, mu_v = {float(mu_v[b]):.2g}"
                if options.regularization == "adaptive" else "Remark 2 regularised it"
            )
            messages.append(
                f"no saddle point: Theta_vv is not negative definite at {no_saddle} knots of the returned "
                f"trajectory ({how}); {ending}"
            )
        else:
            status.append(Status.CONVERGED if c == _CONVERGED else Status.MAX_ITERATIONS)
            messages.append(ending)
    return tuple(messages), tuple(status)
