"""``regularization="adaptive"``: per-member, per-player state-space regularisation mu_u, mu_v.

`backward.knot_step` applies a given (mu_u, mu_v); this module decides them. mu_v goes up
until the local game has a saddle point, mu_u until the step rule accepts a step; both come
down after steps (the rules are in `SolverOptions`' docstring).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torch_gtddp.core.method import Method
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.solver.step import take_step


def raised_damping(mu: Tensor, mu_min: float) -> Tensor:
    """The next, larger state-space regularisation after a failure: 10 mu, at least mu_min. (B,)."""
    return torch.clamp(10.0 * mu, min=mu_min)


def lowered_damping(mu: Tensor, mu_min: float) -> Tensor:
    """The regularisation after an accepted step: mu / 2, or 0 once below mu_min. (B,)."""
    half = 0.5 * mu
    return torch.where(half < mu_min, torch.zeros_like(half), half)


def relax_after_step(
    mu_u: Tensor, mu_v: Tensor, idx: Tensor, accepted: Tensor, gamma: Tensor, options: SolverOptions
) -> None:
    """Lower mu_v of members ``idx[accepted]`` and mu_u of those that took the full gamma, in place."""
    full = idx[accepted & (gamma == options.gamma)]
    mu_u[full] = lowered_damping(mu_u[full], options.mu_min)
    mu_v[idx[accepted]] = lowered_damping(mu_v[idx[accepted]], options.mu_min)


def damped_step(
    method: Method,
    problem: Problem,
    old: Trajectory,
    cost: Tensor,
    params: Tensor | None,
    options: SolverOptions,
    idx: Tensor,
    mu_u: Tensor,
    mu_v: Tensor,
) -> tuple[Policy, Trajectory, Tensor, Tensor]:
    """One iteration of members ``idx`` under ``regularization="adaptive"``.

    Backward pass (with mu_v raised until there is a saddle point) and step; a member whose
    step rule accepts no gamma gets a raised mu_u and tries again, until it steps or its
    mu_u passes ``mu_max`` (then gamma is 0: stalled). Updates ``mu_u``, ``mu_v`` in place.

    Returns what `take_step` returns, with the policy the accepted step used.
    """
    pending = torch.arange(idx.numel(), device=idx.device)
    policy = new = new_cost = gamma = None
    while True:
        members = idx[pending]
        sub_params = None if params is None else params[pending]
        sub_old = old.select(pending)
        trial_policy = backward_with_saddle(method, problem, sub_old, sub_params, options, members, mu_u, mu_v)
        trial, trial_cost, trial_gamma = take_step(
            method, problem, sub_old, cost[pending], trial_policy, sub_params, options
        )
        if policy is None:
            policy, new, new_cost, gamma = trial_policy, trial, trial_cost, trial_gamma
        else:
            # A retry whose pass is not finite (even under Remark 2 or mu_v = mu_max) leaves the
            # member as the first try did: finite, no step accepted, so stalled, not diverged.
            kept = trial_policy.finite
            policy = policy.scatter(pending[kept], trial_policy.select(kept))
            new = new.scatter(pending[kept], trial.select(kept))
            new_cost[pending[kept]], gamma[pending[kept]] = trial_cost[kept], trial_gamma[kept]
        retry = trial_policy.finite & (trial_gamma == 0) & (mu_u[members] <= options.mu_max)
        if not bool(retry.any()):
            return policy, new, new_cost, gamma
        mu_u[members[retry]] = raised_damping(mu_u[members[retry]], options.mu_min)
        pending = pending[retry]


def backward_with_saddle(
    method: Method,
    problem: Problem,
    old: Trajectory,
    params: Tensor | None,
    options: SolverOptions,
    idx: Tensor,
    mu_u: Tensor,
    mu_v: Tensor,
    until_saddle: bool = True,
) -> Policy:
    """The backward pass of members ``idx`` with mu_v raised until it is finite and, with
    ``until_saddle``, Theta_vv < 0 at every knot.

    A game's backward pass turns non-finite at a conjugate point, where the maximiser's
    curvature no longer bounds its gain (the continuous flip under mu_u = 10 and mu_v = 0,
    whose maximiser then outweighs the minimiser in their shared channel): more mu_v
    is the remedy there too. Without a maximiser (m_v = 0) a non-finite pass is not retried.
    Raises ``mu_v[idx]`` in place; a member that reaches ``mu_max`` keeps Remark 2's clamp,
    or its non-finite pass.
    """
    policy = method.backward(problem, old, params, options, (mu_u[idx], mu_v[idx]))
    while True:
        wanted = (policy.finite & (policy.no_saddle > 0)) if until_saddle else torch.zeros_like(policy.finite)
        if problem.m_v:
            wanted = wanted | ~policy.finite
        retry = (wanted & (mu_v[idx] < options.mu_max)).nonzero().flatten()
        if retry.numel() == 0:
            return policy
        members = idx[retry]
        mu_v[members] = raised_damping(mu_v[members], options.mu_min).clamp(max=options.mu_max)
        again = method.backward(
            problem, old.select(retry), None if params is None else params[retry], options,
            (mu_u[members], mu_v[members]),
        )
        policy = policy.scatter(retry, again)
