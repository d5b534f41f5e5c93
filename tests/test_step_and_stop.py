"""Full steps from gamma = 1 with the expected-change stop: the fixed rule's optimum in fewer iterations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from torch import Tensor

from torch_gtddp import Problem, SolverOptions, Status, solve
from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.solver.state import expected_change_converged
from torch_gtddp.solver.step import take_step

F64 = torch.float64
FAST = SolverOptions(gamma=1.0, step_rule="backtracking", tol_expected=1e-10)
MPC_ITERATIONS_AT_PI = 9  # mpc.pytorch's iLQR on the same DDP pendulum from x0 = [pi, 0] (benchmarks/)


@pytest.mark.outcome
@pytest.mark.parametrize("adversary", [True, False])
def test_pendulum_reaches_the_fixed_rules_optimum_in_fewer_iterations(adversary):
    theta0 = math.pi + torch.tensor([0.0, -0.25, 0.25], dtype=F64)
    problem = pendulum_problem(dt=0.01, theta0=theta0, adversary=adversary)
    # The paper's fixed gamma = 0.8, run far past its own tolerances: the reference optimum.
    paper = solve(problem, options=SolverOptions.paper(max_iter=200, tol_cost=1e-15, tol_control=1e-12))
    fast = solve(problem, options=FAST)
    assert all(s is Status.CONVERGED for s in fast.status), fast.messages
    torch.testing.assert_close(fast.cost, paper.cost, rtol=1e-8, atol=0)
    torch.testing.assert_close(fast.u, paper.u, rtol=0, atol=1e-5)
    assert int(fast.iterations.max()) <= MPC_ITERATIONS_AT_PI < int(paper.iterations.min())
    assert fast.stats["gamma_mean"] == [1.0] * len(fast.stats["gamma_mean"])  # the model agreed: full steps
    # Without the expected-change stop the same iterates go on until another test stops them:
    # one more way to stop never stops a member later, and the optimum is the same.
    slower = solve(problem, options=SolverOptions(gamma=1.0, step_rule="backtracking", tol_expected=0.0))
    assert (fast.iterations <= slower.iterations).all()
    torch.testing.assert_close(fast.cost, slower.cost, rtol=1e-8, atol=0)


@pytest.mark.outcome
def test_the_expected_change_stop_also_applies_to_the_fixed_rule():
    problem = pendulum_problem(dt=0.05)
    paper = solve(problem, options=SolverOptions.paper(max_iter=200, tol_cost=1e-15, tol_control=1e-12))
    stopped = solve(problem, options=SolverOptions.paper(tol_expected=1e-10))
    assert stopped.status == (Status.CONVERGED,)
    torch.testing.assert_close(stopped.cost, paper.cost, rtol=1e-8, atol=0)


@pytest.mark.outcome
def test_lq_game_reaches_the_riccati_saddle_point_and_stops():
    # The LQ game of test_lq_game.py (its Riccati recursion is the independent reference),
    # here from non-zero initial controls so that the first step has work to do.
    from tests.test_lq_game import N, _game, _riccati_reference, dt, m_u, m_v, n

    A_c, B_u, B_v, Q, Q_f, R_u, R_v, S, C = (torch.tensor(a, dtype=F64) for a in _game())
    x0 = torch.randn(3, n, dtype=F64)
    u_init = torch.randn(3, N, m_u, dtype=F64)
    v_init = torch.randn(3, N, m_v, dtype=F64)
    problem = Problem(
        lambda x, u, v, t: A_c @ x + B_u @ u + B_v @ v,
        lambda x, u, v, t: x @ Q @ x + u @ R_u @ u - v @ R_v @ v + 2 * x @ S @ u + 2 * u @ C @ v,
        lambda x: x @ Q_f @ x,
        n=n, m_u=m_u, m_v=m_v, t_f=N * dt, dt=dt, x0=x0, u_init=u_init, v_init=v_init,
    )
    P0, _ = _riccati_reference(*_game())
    value = 0.5 * torch.einsum("bi,ij,bj->b", x0, torch.tensor(np.asarray(P0)), x0)
    fixed = solve(problem, options=SolverOptions.paper(max_iter=200, tol_cost=1e-15, tol_control=1e-12))
    fast = solve(problem, options=FAST)
    assert all(s is Status.CONVERGED for s in fast.status), fast.messages
    torch.testing.assert_close(fast.cost, value, rtol=1e-8, atol=0)
    torch.testing.assert_close(fast.cost, fixed.cost, rtol=1e-8, atol=0)
    # One full step is exact; the second backward pass predicts no change and the solve stops.
    assert fast.iterations.tolist() == [2, 2, 2]


def test_a_small_prediction_alone_does_not_stop_a_member():
    cost = torch.tensor([10.0, 10.0, 10.0], dtype=F64)
    expected = torch.tensor([1e-12, 1e-12, 1e-3], dtype=F64)
    change = torch.tensor([1e-12, 1e-4, 1e-12], dtype=F64)  # member 1: the cost still moved
    assert expected_change_converged(expected, cost, change, 1e-10).tolist() == [True, False, False]


@pytest.mark.parametrize("value", [-1e-3, 1.0, "1e-10"])
def test_tol_expected_is_checked(value):
    with pytest.raises(ValueError, match="^tol_expected:"):
        SolverOptions(tol_expected=value)


class _ScriptedMethod:
    """A `Method` whose forward pass misses the local model by a set relative amount: the
    trial cost at gamma is J + gamma (2 - gamma) E + miss * |J| (member by member)."""

    def __init__(self, accuracy: float, miss: Tensor):
        self.accuracy, self.miss = accuracy, miss

    def cost_accuracy(self, options):
        return self.accuracy

    def forward(self, problem, nominal, policy, params, options):
        J, E = nominal.x[:, 0, 0], policy.expected_change
        miss = self.miss[nominal.x[:, 0, 1].long()]  # which member: its index rides in x
        return nominal, J + options.gamma * (2 - options.gamma) * E + miss * J.abs()


def test_backtracking_accepts_agreement_to_the_methods_cost_accuracy_and_no_closer():
    # A prediction far below the accuracy of J (E = -1e-9 J): only the floor can accept the
    # step. A continuous method's J is integrated to rtol, so its floor is rtol (1e-4 here);
    # a miss of 0.5e-4 J is accepted at the first gamma, 2e-4 J at none; a discrete method
    # (exact J) accepts neither.
    B = 2
    J = torch.tensor([1e6, 1e6], dtype=F64)
    nominal = Trajectory(torch.stack([J, torch.arange(B, dtype=F64)], -1)[:, None, :],
                         torch.zeros(B, 1, 1, dtype=F64), torch.zeros(B, 1, 0, dtype=F64))
    policy = Policy.feedback(torch.zeros(B, 1, 1, 2, dtype=F64))
    policy = dataclasses.replace(policy, expected_change=-1e-9 * J)
    options = SolverOptions(step_rule="backtracking", gamma=1.0, backtracks=2)
    miss = torch.tensor([0.5e-4, 2e-4], dtype=F64)
    for accuracy, accepted in ((1e-4, [True, False]), (0.0, [False, False])):
        _, _, gamma = take_step(_ScriptedMethod(accuracy, miss), None, nominal, J, policy, None, options)
        assert (gamma > 0).tolist() == accepted
        assert gamma[0] == (1.0 if accepted[0] else 0.0)
