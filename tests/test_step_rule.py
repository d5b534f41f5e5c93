"""The step rules: same saddle point, smaller steps where the model is poor, no rise of a DDP cost."""

import dataclasses

import pytest
import torch
from helpers import cartpole_problem

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.solver.step import sufficient_decrease


@pytest.mark.outcome
def test_backtracking_reaches_the_same_saddle_point_as_fixed_steps():
    problem = pendulum_problem(dt=0.05, batch=3)
    fixed = solve(problem, options=SolverOptions.paper(tol_control=1e-9))
    back = solve(problem, options=SolverOptions(gamma=1.0, step_rule="backtracking", tol_control=1e-9))
    assert all(s is Status.CONVERGED for s in back.status), back.messages
    torch.testing.assert_close(back.cost, fixed.cost, rtol=1e-9, atol=0)
    torch.testing.assert_close(back.u, fixed.u, rtol=0, atol=1e-6)
    assert all(0 < g <= 1.0 for g in back.stats["gamma_mean"])


@pytest.mark.outcome
def test_backtracking_shortens_steps_where_fixed_steps_diverge():
    # The quadrotor flip from hover: the full first DDP step plans rotor speeds far outside
    # the local model, and fixed steps blow up on the second rollout.
    from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem

    problem = quadrotor_flip_problem(dt=0.05, adversary=False)
    fixed = solve(problem, options=SolverOptions(gamma=1.0, max_iter=3, step_rule="fixed"))
    back = solve(problem, options=SolverOptions(gamma=1.0, max_iter=3, step_rule="backtracking"))
    assert fixed.status == (Status.DIVERGED,)
    assert back.status[0] is not Status.DIVERGED
    assert min(back.stats["gamma_mean"]) < 1.0
    assert float(back.cost[0]) < 0.5 * float(back.cost_history[0, 0])



# The cart-pole swing-up over 1 s from hanging: the old model-agreement rule accepts a rise
# of J at its 9th iteration (+1.3), which the default rule must not.
SWING_UP = dict(batch=1, num_steps=50)
SWING_UP_ITERATIONS = 12


def test_ddp_cost_never_rises_under_the_default_step_rule():
    result = solve(cartpole_problem(**SWING_UP), options=SolverOptions(max_iter=SWING_UP_ITERATIONS))
    change = result.cost_history[:, 1:] - result.cost_history[:, :-1]
    assert bool((change <= 0).all()), change.max()
    assert float(result.cost[0]) < 0.2 * float(result.cost_history[0, 0])  # and it does descend


@pytest.mark.outcome
def test_the_model_agreement_rule_lets_the_same_ddp_cost_rise():
    # The problem above discriminates: with "backtracking" the same iterations raise J.
    options = SolverOptions(max_iter=SWING_UP_ITERATIONS, step_rule="backtracking")
    result = solve(cartpole_problem(**SWING_UP), options=options)
    change = result.cost_history[:, 1:] - result.cost_history[:, :-1]
    assert float(change.max()) > 0.1


def test_sufficient_decrease_asks_a_fraction_of_the_model_decrease():
    E = torch.tensor([-1.0, -1.0, -1.0, 0.0], dtype=torch.float64)
    boxed = torch.tensor([False, False, True, False])
    # gamma = 0.5: the unboxed model predicts 0.75 E, the boxed test asks for 0.5 E; 10 % of each.
    change = torch.tensor([-0.076, -0.074, -0.051, -1.0], dtype=torch.float64)
    accepted = sufficient_decrease(change, E, 0.5, boxed, 0.1)
    assert accepted.tolist() == [True, False, True, False]  # E = 0 predicts no decrease: no step


@pytest.mark.outcome
def test_a_game_under_the_default_rule_takes_the_model_agreement_steps():
    # From the minimiser's own optimum the maximiser's step raises J: a decrease test would
    # refuse it, so a game keeps "backtracking"'s test and reaches its saddle point.
    alone = solve(pendulum_problem(dt=0.05, batch=3, adversary=False))
    problem = dataclasses.replace(pendulum_problem(dt=0.05, batch=3), u_init=alone.u)
    default = solve(problem, options=SolverOptions(max_iter=8))
    agreement = solve(problem, options=SolverOptions(max_iter=8, step_rule="backtracking"))
    assert bool((default.cost_history[:, 1] > default.cost_history[:, 0] + 1e-3).all())
    assert all(s is Status.CONVERGED for s in default.status), default.messages
    assert torch.equal(default.cost_history, agreement.cost_history)
    assert torch.equal(default.u, agreement.u) and torch.equal(default.v, agreement.v)


@pytest.mark.outcome
def test_ddp_at_its_optimum_converges_without_a_rise_of_rounding_size():
    # Restarted at its optimum, DDP's trial steps change J by rounding only, up or down: a
    # member keeps its nominal there, converged, rather than rise by that noise or stall.
    problem = pendulum_problem(dt=0.05, batch=8, adversary=False)
    optimum = solve(problem, options=SolverOptions(tol_expected=0.0))
    again = solve(problem, options=SolverOptions(max_iter=3), warm_start=optimum)
    assert all(s is Status.CONVERGED for s in again.status), again.messages
    assert again.iterations.tolist() == [1] * 8
    assert bool((again.cost_history[:, 1] <= again.cost_history[:, 0]).all())
