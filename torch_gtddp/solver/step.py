"""The step rule: which multiplier gamma of the feed-forward terms each member takes.

"fixed" is the paper's: gamma as given (the paper's 0.8). "backtracking" suits a game, where a plain
cost-decrease test is wrong (the maximiser's step raises the cost): it halves gamma until
the rollout is sane and the actual change of J agrees with the local model's prediction
gamma*(2 - gamma)*E (eq. 34's terms, E = `Policy.expected_change`; its linear and quadratic
parts are 2*gamma*E and -gamma^2*E) to within ``options.model_agreement`` of the size of
those parts, or to the accuracy of J (`Method.cost_accuracy`: rounding for the discrete
method, the integration tolerance rtol for the continuous one).
As gamma shrinks the model error falls like gamma^2 while the terms fall like gamma, so a
smooth problem accepts some step; a member that accepts none keeps its nominal and is
reported stalled: the local model no longer predicts its game (with
``regularization="adaptive"`` it first retries under a larger mu_u, `torch_gtddp.solver.damping`).

From ``gamma = 1`` it takes the full step wherever the model agrees, and near the optimum
it always does: the iteration then converges quadratically, as Newton's method does,
where the fixed gamma = 0.8 leaves 20 % of the correction each time (linear convergence).
With ``tol_expected`` (`SolverOptions`) the pendulum reaches the fixed rule's optimum to
1e-8 in 4-5 iterations instead of 14 (tests/test_step_and_stop.py).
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
    # Agreement to rounding, or to the integration error of a continuous J: below it the
    # actual change is noise, and asking for more would stall a member at that noise.
    floor = max(100 * torch.finfo(cost.dtype).eps, method.cost_accuracy(options))
    for attempt in range(options.backtracks + 1):
        gamma = options.gamma * 0.5**attempt
        # The first try is for every member: no copies of the nominal and the policy.
        everyone = attempt == 0
        trial, trial_cost = method.forward(
            problem, nominal if everyone else nominal.select(pending), policy if everyone else policy.select(pending),
            params if everyone or params is None else params[pending], dataclasses.replace(options, gamma=gamma),
        )
        predicted = gamma * (2 - gamma) * E[pending]
        size = gamma * (2 + gamma) * E[pending].abs()
        error = (trial_cost - cost[pending] - predicted).abs()
        sane = trial.is_sane(options.max_state) & torch.isfinite(trial_cost)
        accept = sane & (error <= options.model_agreement * size + floor * cost[pending].abs())
        if everyone and bool(accept.all()):  # the usual case near the optimum: the full step for all
            return trial, trial_cost, torch.full_like(cost, gamma)
        chosen = pending[accept]
        new = new.scatter(chosen, trial.select(accept))
        new_cost[chosen] = trial_cost[accept]
        taken[chosen] = gamma
        pending = pending[~accept]
        if pending.numel() == 0:
            break
    return new, new_cost, taken
