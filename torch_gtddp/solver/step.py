"""The step rule: which multiplier gamma of the feed-forward terms each member takes.

"fixed" is the paper's: gamma as given. "backtracking" suits a game, where a plain
cost-decrease test is wrong (the maximiser's step raises the cost): it halves gamma until
the rollout is sane and the actual change of J agrees with the local model's prediction
gamma*(2 - gamma)*E (eq. 34's terms, E = `Policy.expected_change`; its linear and quadratic
parts are 2*gamma*E and -gamma^2*E) to within ``options.model_agreement`` of the size of
those parts.
As gamma shrinks the model error falls like gamma^2 while the terms fall like gamma, so a
smooth problem accepts some step; a member that accepts none keeps its nominal and is
reported stalled: the local model no longer predicts its game (with
``regularization="adaptive"`` it first retries under a larger mu_u, `torch_gtddp.solver.damping`).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from torch_gtddp.core.method import Method
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.trajectory import Policy, Trajectory


def take_step(
    method: Method,
    problem: Problem,
    nominal: Trajectory,
    cost: Tensor,
    policy: Policy,
    params: Tensor | None,
    options: SolverOptions,
) -> tuple[Trajectory, Tensor, Tensor]:
    """The next nominal of every member, its cost (B,) and the gamma it took (B,; 0: stalled)."""
    if options.step_rule == "fixed":
        new, new_cost = method.forward(problem, nominal, policy, params, options)
        return new, new_cost, torch.full_like(cost, options.gamma)

    B = cost.shape[0]
    taken = torch.zeros_like(cost)
    new, new_cost = nominal, cost.clone()
    pending = torch.arange(B, device=cost.device)
    E = policy.expected_change
    eps = torch.finfo(cost.dtype).eps
    for attempt in range(options.backtracks + 1):
        gamma = options.gamma * 0.5**attempt
        sub = policy.select(pending)
        trial, trial_cost = method.forward(
            problem, nominal.select(pending), sub, None if params is None else params[pending],
            dataclasses.replace(options, gamma=gamma),
        )
        predicted = gamma * (2 - gamma) * E[pending]
        size = gamma * (2 + gamma) * E[pending].abs()
        error = (trial_cost - cost[pending] - predicted).abs()
        sane = trial.is_sane(options.max_state) & torch.isfinite(trial_cost)
        accept = sane & (error <= options.model_agreement * size + 100 * eps * cost[pending].abs())
        chosen = pending[accept]
        new = new.scatter(chosen, trial.select(accept))
        new_cost[chosen] = trial_cost[accept]
        taken[chosen] = gamma
        pending = pending[~accept]
        if pending.numel() == 0:
            break
    return new, new_cost, taken
