"""``solve(..., warm_start=result)``: the first nominal tracks a previous solve's trajectory."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.models.pendulum import pendulum_problem

DISCRETE = SolverOptions(max_iter=50)


@pytest.fixture(scope="module")
def swing_up():
    problem = pendulum_problem(dt=0.01, batch=3)
    return problem, solve(problem, options=DISCRETE)


@pytest.mark.outcome
def test_a_solution_warm_started_from_itself_is_already_converged(swing_up):
    problem, solved = swing_up
    assert all(s is Status.CONVERGED for s in solved.status), solved.messages
    again = solve(problem, options=DISCRETE, warm_start=solved)
    # Tracking a trajectory from its own start leaves x - x_w = 0: the same rollout exactly.
    torch.testing.assert_close(again.cost_history[:, 0], solved.cost, rtol=1e-14, atol=0)
    assert again.iterations.tolist() == [1, 1, 1]
    # The expected-change stop (1e-10) leaves a last step of order sqrt(1e-10) in u; one more
    # iteration moves u by no more than that, and lowers the cost by no more than the tolerance.
    torch.testing.assert_close(again.u, solved.u, rtol=0, atol=1e-5)
    assert bool((again.cost >= solved.cost - 1e-9).all())


def test_warm_start_from_another_start_state_begins_at_this_problems_x0(swing_up):
    problem, solved = swing_up
    moved = dataclasses.replace(problem, x0=problem.x0 + torch.tensor([0.05, 0.0], dtype=problem.dtype))
    from_scratch = solve(moved, options=DISCRETE)
    warm = solve(moved, options=DISCRETE, warm_start=solved)
    torch.testing.assert_close(warm.x[:, 0], moved.x0, rtol=0, atol=0)
    # The tracked neighbour starts far closer to the optimum than the zero-control guess ...
    gap = lambda result: result.cost_history[:, 0] - from_scratch.cost  # noqa: E731
    assert bool((gap(warm) < 0.05 * gap(from_scratch)).all())
    # ... and reaches the same solution.
    torch.testing.assert_close(warm.cost, from_scratch.cost, rtol=1e-9, atol=0)


def test_warm_start_of_another_grid_is_refused(swing_up):
    _, solved = swing_up
    with pytest.raises(ValueError, match=r"^warm_start: expected x of shape \(B=3, N\+1, 2\) with N=50"):
        solve(pendulum_problem(dt=0.02, batch=3), options=DISCRETE, warm_start=solved)
