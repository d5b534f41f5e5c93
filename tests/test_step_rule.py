"""The backtracking step rule: same saddle point, smaller steps where the model is poor."""

import pytest
import torch

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.models.pendulum import pendulum_problem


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

