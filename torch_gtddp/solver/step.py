"""The step rule: which multiplier gamma of the feed-forward terms each member takes.

"fixed" is the paper's: gamma as given (the paper's 0.8). The other two halve gamma, up to
``options.backtracks`` times, until a step is acceptable; they differ in what that means.

The local model predicts that a step gamma changes J by gamma*g'l + gamma^2 l'Hl/2 summed
over the knots; E = `Policy.expected_change` is its value at gamma = 1, and where no control
bound is active H l = -g, so the prediction is gamma*(2 - gamma)*E (eq. 34's terms).

"armijo" (the default), for DDP (m_v = 0, or a maximiser boxed to one point): sufficient
decrease. J must fall by at least ``options.armijo`` of the predicted decrease
(`sufficient_decrease`), so no accepted step raises the cost. E < 0 for a minimiser (H > 0
after Remark 2), and as gamma shrinks the actual change approaches the prediction, so a
smooth problem accepts some step. A member whose E is at J's rounding has reached its
optimum: it keeps its nominal (a null step, which converges) rather than take a rise of
rounding size or be reported stalled.

For a game (m_v > 0) a decrease test is wrong: the maximiser's step raises J, the
minimiser's lowers it, and the saddle point is where neither can gain, not where J is
least. There "armijo" keeps "backtracking"'s test: the actual change of J must agree with
the prediction gamma*(2 - gamma)*E (linear and quadratic parts 2*gamma*E and -gamma^2*E)
to within ``options.model_agreement`` of the size of those parts, or to the accuracy of J
(`Method.cost_accuracy`: rounding for the discrete method, the integration tolerance rtol
for the continuous one) (`model_agrees`). As gamma shrinks the model error falls like
gamma^2 while the terms fall like gamma, so a smooth game accepts some step: one on which
the local game predicts both players' parts. "backtracking" asks that agreement of DDP too,
which accepts a rise of J wherever the model predicted it.

A member that accepts no gamma keeps its nominal and is reported stalled: the local model
no longer predicts its problem (with ``regularization="adaptive"`` it first retries under a
larger mu_u, `torch_gtddp.solver.damping`).

From ``gamma = 1`` it takes the full step wherever the test passes, and near the optimum it
always does: the iteration then converges at the rate of the backward pass's own model
(quadratically where it is exact), where the fixed gamma = 0.8 leaves 20 % of the
correction each time. With
``tol_expected`` (`SolverOptions`) the pendulum reaches the fixed rule's optimum to 1e-8 in
4-5 iterations instead of 14 (tests/test_step_and_stop.py).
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
    pending = torch.arange(B, device=cost.device)
    E = policy.expected_change
    # Agreement to rounding, or to the integration error of a continuous J: below it the
    # actual change is noise, and asking for more would stall a member at that noise.
    floor = max(100 * torch.finfo(cost.dtype).eps, method.cost_accuracy(options))
    descent = minimiser_only(nominal) & (options.step_rule == "armijo")  # (B,)
    boxed = policy.active_u if policy.active_u is not None else torch.zeros_like(cost, dtype=torch.long)
    for attempt in range(options.backtracks + 1):
        gamma = options.gamma * 0.5**attempt
        # The first try is for every member: no copies of the nominal and the policy.
        everyone = attempt == 0
        trial, trial_cost = method.forward(
            problem, nominal if everyone else nominal.select(pending), policy if everyone else policy.select(pending),
            params if everyone or params is None else params[pending], dataclasses.replace(options, gamma=gamma),
        )
        part = slice(None) if everyone else pending
        sane = trial.is_sane(options.max_state) & torch.isfinite(trial_cost)
        change = trial_cost - cost[part]
        accept = sane & torch.where(
            descent[part], sufficient_decrease(change, E[part], gamma, boxed[part] > 0, options.armijo),
            model_agrees(change, E[part], gamma, cost[part], floor, options.model_agreement))
        if everyone:
            if bool(accept.all()):  # the usual case near the optimum: the full step for all
                return trial, trial_cost, torch.full_like(cost, gamma)
            taken = torch.zeros_like(cost)
            new, new_cost = nominal, cost.clone()
        chosen = pending[accept]
        new = new.scatter(chosen, trial.select(accept))
        new_cost[chosen] = trial_cost[accept]
        taken[chosen] = gamma
        pending = pending[~accept]
        if pending.numel() == 0:
            break
    if pending.numel():
        # A member whose model predicts no change beyond J's rounding has reached its optimum:
        # its trials differ from the nominal by noise, so it keeps the nominal (a null step,
        # which converges) rather than take a rise or be reported stalled.
        settled = pending[descent[pending] & (E[pending].abs() <= floor * cost[pending].abs())]
        taken[settled] = options.gamma
    return new, new_cost, taken


def minimiser_only(nominal: Trajectory) -> Tensor:
    """(B,) True for each member of ``nominal`` with no maximiser that can move: m_v = 0, or a
    maximiser held by a box of zero width on every axis (a budget of zero), whose steps are DDP's."""
    B, m_u, m_v = nominal.x.shape[0], nominal.u.shape[-1], nominal.v.shape[-1]
    if m_v == 0:
        return torch.ones(B, dtype=torch.bool, device=nominal.x.device)
    if nominal.bounds is None:
        return torch.zeros(B, dtype=torch.bool, device=nominal.x.device)
    lower, upper = (side[:, m_u:] for side in nominal.bounds)
    return (upper - lower == 0).all(dim=-1)


def model_agrees(change: Tensor, expected: Tensor, gamma: float, cost: Tensor, floor: float,
                 agreement: float) -> Tensor:
    """(B,) True where the actual change of J agrees with the local model's gamma*(2 - gamma)*E
    to within ``agreement`` of the size of its terms, or to ``floor`` |J| (J's accuracy)."""
    predicted = gamma * (2 - gamma) * expected
    size = gamma * (2 + gamma) * expected.abs()
    return (change - predicted).abs() <= agreement * size + floor * cost.abs()


def sufficient_decrease(change: Tensor, expected: Tensor, gamma: float, boxed: Tensor, fraction: float) -> Tensor:
    """(B,) True where J fell by at least ``fraction`` of the decrease the local model predicts.

    The model's change for a step gamma is gamma*g'l + gamma^2 l'Hl/2 summed over the knots
    (E its value at gamma = 1). Where no bound is active H l = -g, so it is gamma*(2 - gamma)*E.
    Where the box clamps some control (``boxed``) the two terms are not E's fixed parts:
    as l minimises the convex box model with 0 feasible, 0 <= l'Hl/2 <= -E, and the change
    lies between gamma*(2 - gamma)*E and gamma*E; the test asks for the smaller decrease,
    gamma*E. A model that predicts no decrease (E >= 0) accepts no step.
    """
    predicted = torch.where(boxed, gamma * expected, gamma * (2 - gamma) * expected)
    return (predicted < 0) & (change <= fraction * predicted)
