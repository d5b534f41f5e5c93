"""`SolveResult.raise_if_failed`: scripts stop on a member that did not converge, and learn which."""

from __future__ import annotations

import pytest

from torch_gtddp import SolveFailed, SolverOptions, Status, solve
from torch_gtddp.models.pendulum import pendulum_problem


@pytest.mark.outcome
def test_raise_if_failed_names_every_member_that_did_not_converge():
    problem = pendulum_problem(dt=0.05, batch=3)
    cut_short = solve(problem, options=SolverOptions(max_iter=1))
    assert all(s is Status.MAX_ITERATIONS for s in cut_short.status)
    with pytest.raises(SolveFailed, match=r"^3 of 3 members failed:\nmember 0: .*\nmember 1: .*\nmember 2: "):
        cut_short.raise_if_failed()
    converged = solve(problem, options=SolverOptions(max_iter=50))
    assert converged.raise_if_failed() is converged
