"""The paper's quadrotor flip game (models/quadrotor_flip.py, Sec. V.A.2, eqs. 44-46)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.cli import main
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.quadrotor_flip import STATE_NAMES, quadrotor_flip_problem
from torch_gtddp.models.registry import PROBLEMS

F64 = torch.float64
TWO_PI = 2.0 * math.pi


def test_weights_goal_and_start_are_the_papers():
    problem = quadrotor_flip_problem()
    Q_f = problem.terminal_cost.Q_f
    expected = torch.zeros(16, dtype=F64)
    expected[[0, 1, 2, 4]] = 1e7  # the paper's 1-based 1, 2, 3, 5
    expected[[3, 5, 6, 7, 8]] = 1e6  # 4, 6, 7, 8, 9
    expected[[9, 10, 11]] = 1e5  # 10, 11, 12
    torch.testing.assert_close(Q_f, torch.diag(expected))
    running = problem.running_cost
    torch.testing.assert_close(running.Q, 0.01 * Q_f)
    torch.testing.assert_close(running.R_u, 1e-4 * torch.eye(4, dtype=F64))
    torch.testing.assert_close(running.R_v, 5e-4 * torch.eye(4, dtype=F64))
    assert running.scale == 0.5 and problem.terminal_cost.scale == 0.5

    hover = QuadrotorDynamics().hover_state()
    goal = hover.clone()
    goal[4] = TWO_PI
    torch.testing.assert_close(running.x_goal, goal)
    torch.testing.assert_close(problem.terminal_cost.x_goal, goal)
    torch.testing.assert_close(problem.x0, hover[None])
    assert (problem.n, problem.m_u, problem.m_v, problem.num_steps) == (16, 4, 4, 200)
    assert not problem.u_init.any() and not problem.v_init.any()


def test_initial_cost_is_the_closed_form_hover_cost():
    # Hover is an equilibrium, so only the pitch error 2 pi costs: 1/2 * 1e7 * (2 pi)^2 at
    # t_f plus 1/2 * 1e5 * (2 pi)^2 for t_f seconds (eq. 45).
    t_f = 1.0
    problem = quadrotor_flip_problem(dt=0.05, t_f=t_f)
    result = solve(problem, options=SolverOptions(max_iter=0))
    expected = 0.5 * 1e7 * TWO_PI**2 + 0.5 * 1e5 * TWO_PI**2 * t_f
    assert float(result.cost_history[0, 0]) == pytest.approx(expected, rel=1e-9)
    assert float((result.x[0] - problem.x0[0]).abs().max()) < 1e-9


def test_batch_of_starts_and_the_ddp_problem():
    problem = quadrotor_flip_problem(dt=0.05, t_f=0.5, batch=5, spread=0.4, adversary=False)
    assert problem.m_v == 0 and problem.batch_size == 5
    torch.testing.assert_close(problem.x0[:, 0], torch.linspace(-0.2, 0.2, 5, dtype=F64))
    assert not problem.x0[:, 1:3].any()
    starts = torch.tensor([[0.1, -0.2, 0.3], [0.0, 0.0, 1.0]], dtype=F64)
    explicit = quadrotor_flip_problem(dt=0.05, t_f=0.5, start_positions=starts)
    torch.testing.assert_close(explicit.x0[:, :3], starts)
    with pytest.raises(ValueError, match="start_positions"):
        quadrotor_flip_problem(start_positions=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="batch"):
        quadrotor_flip_problem(batch=0)
    with pytest.raises(ValueError, match="R_v"):
        quadrotor_flip_problem(R_v=-1.0)


def test_registry_entry():
    spec = PROBLEMS["quadrotor"]
    assert len(spec.state_names) == 16 and spec.state_names == STATE_NAMES
    assert spec.defaults == dict(dt=0.01, t_f=2.0, R_v=5e-4, spread=0.5, gamma=0.5, max_iter=50,
                                 step_rule="backtracking", regularization="adaptive",
                                 ode_solver="rosenbrock23", rtol=1e-4, atol=1e-6)
    # Options from the registry: the solver fields of derived, problem and method defaults, then overrides.
    options = spec.solver_options("continuous", {"dt": 0.01}, rtol=1e-3)
    assert (options.method, options.integrator, options.gamma, options.step_rule) == (
        "continuous", "euler", 0.5, "backtracking")
    assert (options.backtracks, options.max_state, options.mu_init, options.rtol) == (3, 1e4, 10.0, 1e-3)
    assert spec.solver_options("discrete", {"dt": 0.01}).mu_init == 0.0


@pytest.mark.outcome
def test_cli_solve_quadrotor_writes_json(tmp_path, capsys):
    path = tmp_path / "flip.json"
    assert main(["solve", "quadrotor", "--dt", "0.05", "--max-iter", "5", "--quiet", "--json", str(path)]) == 0
    data = json.loads(path.read_text())
    for key in ("cost", "iterations", "status", "final_state", "wall_time_s"):
        assert key in data
    assert len(data["final_state"]) == 1 and len(data["final_state"][0]) == 16
    assert all(math.isfinite(c) for c in data["cost"])
    assert "quadrotor" in capsys.readouterr().out


ROBUST = dict(step_rule="backtracking", regularization="adaptive")


def _independent_cost(problem, result):
    """eq. (45) on the returned trajectory, summed here from the weights of eq. (46)."""
    w = torch.zeros(16, dtype=F64)
    w[[0, 1, 2, 4]] = 1e7
    w[[3, 5, 6, 7, 8]] = 1e6
    w[[9, 10, 11]] = 1e5
    e = result.x[0] - problem.terminal_cost.x_goal
    running = 0.01 * (e[:-1] ** 2 * w).sum(-1) + 1e-4 * (result.u[0] ** 2).sum(-1) - 5e-4 * (result.v[0] ** 2).sum(-1)
    return 0.5 * float(running.sum()) * problem.dt + 0.5 * float((e[-1] ** 2 * w).sum())


def _check_flip(problem, result, reduction):
    cost = _independent_cost(problem, result)
    assert cost == pytest.approx(float(result.cost[0]), rel=1e-9)
    _check_loop(problem, result, cost, reduction)


def _check_loop(problem, result, cost, reduction, distance=0.1):
    """J below the hover start's by ``reduction``, pitch 2 pi and back within ``distance`` [m]
    of the origin at t_f."""
    hover = 0.5 * 1e7 * TWO_PI**2 + 0.5 * 1e5 * TWO_PI**2 * problem.t_f  # closed form, see above
    assert hover / cost > reduction
    assert abs(float(result.x[0, -1, 4]) - TWO_PI) < 0.2
    assert float(result.x[0, -1, :3].norm()) < distance  # back over the origin


def test_reduced_ddp_flip_lowers_the_cost_over_100x_and_loops_2_pi():
    problem = quadrotor_flip_problem(dt=0.05, adversary=False)
    result = solve(problem, options=SolverOptions(max_iter=30, gamma=1.0, **ROBUST))
    _check_flip(problem, result, reduction=100)


@pytest.mark.outcome
def test_reduced_gtddp_flip_loops_2_pi_against_the_adversary():
    # The game's value stays above the DDP optimum: the maximiser pushes back (docs/results.md).
    problem = quadrotor_flip_problem(dt=0.02)
    result = solve(problem, options=SolverOptions(max_iter=10, gamma=0.5, **ROBUST))
    _check_flip(problem, result, reduction=50)
    assert float(result.v.abs().max()) > 1e-3  # the maximiser is active
    assert float(result.x[0, :, 12:].min()) > 0  # no rotor reverses (the DDP optimum does: docs/results.md)
    # In discrete time Theta_vv = -R_v dt + B_v' V_xx B_v is not negative definite here, and
    # the result says so rather than hiding it behind the regularisation.
    assert result.status[0].value == "no_saddle_point" and "mu_v" in result.messages[0]


@pytest.mark.outcome
def test_reduced_continuous_flip_lowers_the_cost_over_50x_and_loops_2_pi():
    # The reduced flip: continuous GT-DDP from hover with the registry's settings for
    # the quadrotor (mu_init = 10 among them), on a 1.5 s horizon at dt = 0.03 and rtol 1e-3;
    # 12 iterations take about 65 s at one thread. The hover cost in `_check_loop` holds for
    # continuous time too: the integrand is constant along hover.
    problem = quadrotor_flip_problem(dt=0.03, t_f=1.5)
    options = PROBLEMS["quadrotor"].solver_options("continuous", {"dt": problem.dt}, rtol=1e-3, max_iter=12)
    result = solve(problem, options=options)
    assert result.method == "continuous" and result.status[0].value in ("max_iterations", "stalled")
    assert float(result.cost_history[0, 0]) == pytest.approx(
        0.5 * 1e7 * TWO_PI**2 + 0.5 * 1e5 * TWO_PI**2 * problem.t_f, rel=1e-6
    )
    # Twelve iterations are not converged: where the loop ends moves with rounding, the loop
    # itself does not (J 135x below hover's, the pitch 0.05 rad and the end 0.10 m off, at one thread).
    _check_loop(problem, result, float(result.cost[0]), reduction=50, distance=0.25)
