"""The paper's pendulum game (Sec. V.A.1) solved by discrete GT-DDP."""

import dataclasses

import pytest
import torch

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.discrete.method import initial
from torch_gtddp.models.pendulum import pendulum_problem


@pytest.mark.outcome
@pytest.mark.parametrize("dt", [0.05, 0.01])
def test_paper_pendulum_converges_to_a_saddle_point(dt):
    problem = pendulum_problem(dt=dt)
    result = solve(problem, options=SolverOptions.paper(max_iter=20, tol_control=1e-9))
    assert result.status == (Status.CONVERGED,), result.messages
    # The paper's fixed step stops on its cost-change test; a tight solve with the default
    # rule (full steps, expected-change stop) finds the same saddle point's cost.
    tight = solve(problem, options=SolverOptions(max_iter=100, tol_expected=1e-14))
    assert float(result.cost[0]) == pytest.approx(float(tight.cost[0]), rel=1e-6)
    # Both players act on one torque channel: stationarity of the Hamiltonian in u and v
    # gives R_u u = -R_v v at the saddle point.
    torch.testing.assert_close(result.v, -(0.01 / 1.0) * result.u, rtol=0, atol=1e-6)
    assert result.cost_history[0, 0] > result.cost[0]
    assert abs(float(result.x[0, -1, 0])) < 0.5  # swung up near theta = 0


def _cost_of(problem, u, v):
    """Cost of open-loop controls (P, N, .) from the problem's x0, by a fresh rollout."""
    batch = dataclasses.replace(problem, x0=problem.x0.expand(u.shape[0], -1), u_init=u, v_init=v)
    return initial(batch, SolverOptions())[1]


def test_perturbing_either_player_never_helps_that_player():
    problem = pendulum_problem(dt=0.05)
    result = solve(problem, options=SolverOptions(tol_control=1e-10))
    J = float(result.cost[0])
    P = 64
    du = 1e-2 * torch.randn(P, *result.u.shape[1:], dtype=torch.float64)
    dv = 1e-2 * torch.randn(P, *result.v.shape[1:], dtype=torch.float64)
    u, v = result.u.expand(P, -1, -1), result.v.expand(P, -1, -1)
    J_u = _cost_of(problem, u + du, v)
    J_v = _cost_of(problem, u, v + dv)
    assert (J_u >= J - 1e-12).all(), "a change of u lowered the cost"
    assert (J_v <= J + 1e-12).all(), "a change of v raised the cost"
    assert (J_u - J).max() > 1e-8 and (J - J_v).max() > 1e-8  # the perturbations were felt


def test_initial_trajectory_is_the_zero_control_rollout():
    problem = pendulum_problem(dt=0.05)
    traj, cost = initial(problem, SolverOptions())
    # With no torque the pendulum rests at the bottom: J = int theta'Q theta dt = pi^2 t_f.
    torch.testing.assert_close(traj.x[0, :, 0], torch.full((problem.num_steps + 1,), torch.pi, dtype=torch.float64))
    torch.testing.assert_close(cost, torch.tensor([torch.pi**2], dtype=torch.float64))


@pytest.mark.outcome
def test_float32_converges_to_the_float64_solution():
    double = solve(pendulum_problem(dt=0.01), options=SolverOptions())
    single = solve(pendulum_problem(dt=0.01, dtype=torch.float32), options=SolverOptions())
    assert single.status == (Status.CONVERGED,), single.messages
    assert single.x.dtype == torch.float32 and single.K_u.dtype == torch.float32
    assert abs(float(single.cost[0]) / float(double.cost[0]) - 1) < 1e-4
    torch.testing.assert_close(single.u.double(), double.u, rtol=0, atol=1e-3)
