"""The figure-eight tracking problem: its flatness target against closed forms, and games on a learned model."""

from __future__ import annotations

import math

import pytest
import torch

from torch_gtddp import Problem, SolverOptions, solve
from torch_gtddp.models.adversary import with_adversary_kind
from torch_gtddp.models.costs import QuadraticRunningCost, QuadraticTerminalCost
from torch_gtddp.models.figure8 import (
    CIRCLE_OMEGA,
    OMEGA,
    ReferenceTable,
    figure8_period,
    figure8_position,
    figure8_problem,
    flat_reference,
    inclined_circle_position,
)
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params

HUMMINGBIRD = vehicle_params("rotorpy-hummingbird")
OPTIONS = SolverOptions(integrator="rk4", max_iter=6, gamma=1.0, step_rule="backtracking", regularization="adaptive")


def test_flat_reference_is_a_trajectory_of_the_analytic_model():
    times = torch.linspace(0.0, 2.0, 401, dtype=torch.float64)
    x, u = flat_reference(figure8_position, times, HUMMINGBIRD)
    # The path itself, and its closed-form velocity.
    w = OMEGA
    assert torch.allclose(x[:, :3], figure8_position(times), atol=1e-12)
    velocity = torch.stack((-0.4 * w * torch.sin(0.5 * w * times), 0.6 * w * torch.cos(w * times), 0 * times), -1)
    assert torch.allclose(x[:, 6:9], velocity, atol=1e-12)
    # At t = 0 the acceleration is (-0.8 w^2 / 4, 0, 0): pitched back by atan(a_x / g), level in roll.
    assert x[0, 4].item() == pytest.approx(math.atan2(-0.8 * w**2 / 4, HUMMINGBIRD.gravity), abs=1e-12)
    assert abs(x[0, 3].item()) < 1e-12
    # The model's derivative at (x_ref, u_ref) matches central differences of x_ref: the target is flyable.
    model = QuadrotorDynamics(HUMMINGBIRD)
    derivative = model(x, u, torch.zeros_like(u))
    h = float(times[1] - times[0])
    differences = (x[2:] - x[:-2]) / (2 * h)
    scale = differences.abs().amax(0).clamp_min(1.0)
    # Central differences are O(h^2) accurate: |x'''| h^2 / 6 ~ 1e-5 relative here.
    assert ((derivative[1:-1] - differences).abs() / scale).max() < 1e-4


def test_reference_table_interpolates_linearly_and_holds_its_ends():
    x = torch.tensor([[0.0], [1.0], [4.0]], dtype=torch.float64)
    table = ReferenceTable(x, 2 * x, 0.5)
    t = torch.tensor([-1.0, 0.25, 0.5, 0.75, 2.0], dtype=torch.float64)
    xs, us = table(t)
    assert torch.allclose(xs[:, 0], torch.tensor([0.0, 0.5, 1.0, 2.5, 4.0], dtype=torch.float64))
    assert torch.allclose(us, 2 * xs)


def test_problem_defaults_and_validation():
    problem = figure8_problem(t_f=0.2, batch=3, spread=0.2)
    assert (problem.n, problem.m_u, problem.m_v, problem.num_steps) == (16, 4, 4, 20)
    assert torch.allclose(problem.x0[:, 1], torch.tensor([-0.1, 0.0, 0.1], dtype=torch.float64))
    assert figure8_period() == pytest.approx(10.0050, abs=1e-4)
    assert figure8_problem(dt=0.02, t_f=None, R_v=1.0, adversary=False).t_f == pytest.approx(10.0)
    with pytest.raises(ValueError, match="adversary_kind"):
        figure8_problem(t_f=0.2, adversary_kind="wind")  # the analytic model has no wind input
    with pytest.raises(ValueError, match="R_u"):
        figure8_problem(t_f=0.2, R_u=-1.0)
    with pytest.raises(ValueError, match="start_errors"):
        figure8_problem(t_f=0.2, start_errors=torch.zeros(2, 2))


def test_ddp_started_on_the_path_stays_on_it():
    # The flatness feedforward flies the analytic model along the path; DDP has nothing to fix.
    problem = figure8_problem(t_f=0.5, adversary=False)
    result = solve(problem, options=OPTIONS)
    times = problem.dt * torch.arange(problem.num_steps + 1, dtype=torch.float64)
    error = (result.x[0, :, :3] - figure8_position(times)).norm(dim=-1)
    assert error.max() < 1e-5


# ------------------------------------------------------------------ learned models
def drag_model(drag: float = 0.5):
    """A learned model whose network is exactly linear drag, a = -drag R^T (vel - wind) (body frame).

    One hidden layer of 6 SiLU units holding +-airspeed: silu(z) - silu(-z) = z, so the network
    is linear in the airspeed without any training; the world-frame acceleration is -drag (vel - wind).
    """
    from torch_gtddp.training.model import LearnedModelConfig, LearnedQuadrotorDynamics, freeze

    model = LearnedQuadrotorDynamics(LearnedModelConfig(hidden_sizes=(6,), wind_input=True, adversary="control"))
    first, last = model.network[0], model.network[2]
    with torch.no_grad():
        first.weight.zero_()
        first.bias.zero_()
        last.weight.zero_()
        last.bias.zero_()
        for i in range(3):
            first.weight[2 * i, i] = 1.0
            first.weight[2 * i + 1, i] = -1.0
            last.weight[i, 2 * i] = -drag
            last.weight[i, 2 * i + 1] = drag
    return freeze(model)


def hover_to_goal(model, goal_x: float = 0.2, t_f: float = 0.4, dt: float = 0.01, R_v: float = 1.0, adversary=True):
    """From hover at the origin to hover at (goal_x, 0, 0) in t_f: the cost of eq. (45) with tracking weights."""
    analytic = QuadrotorDynamics(HUMMINGBIRD)
    x0 = analytic.hover_state().unsqueeze(0)
    goal = analytic.hover_state()
    goal[0] = goal_x
    q = torch.zeros(16, dtype=torch.float64)
    q[0:3], q[3:6], q[6:9], q[9:12] = 100.0, 1.0, 10.0, 0.01
    m_v = model.m_v if adversary else 0
    R_u = torch.diag(torch.tensor([0.1, 10.0, 10.0, 10.0], dtype=torch.float64))
    running = QuadraticRunningCost(torch.diag(q), R_u, R_v * torch.eye(m_v, dtype=torch.float64), goal, scale=0.5)
    terminal = QuadraticTerminalCost(10 * torch.diag(q), goal, scale=0.5)
    dynamics = model
    if not adversary:
        def dynamics(x, u, v, t):
            return model(x, u, torch.zeros(*u.shape[:-1], model.m_v, dtype=u.dtype), t)
    return Problem(dynamics, running, terminal, n=16, m_u=4, m_v=m_v, t_f=t_f, dt=dt, x0=x0)


@pytest.mark.outcome
def test_gt_ddp_on_a_learned_model_in_both_channels():
    pytest.importorskip("torch_gtddp.training.model")
    control = drag_model()
    wind = with_adversary_kind(control, "wind")
    assert (control.m_v, wind.m_v) == (4, 3)
    assert control.config.adversary == "control"  # the original is left alone
    options = SolverOptions(integrator="rk4", max_iter=6, gamma=1.0, step_rule="backtracking",
                            regularization="adaptive")

    # R_v = 1000 I in the control channel (R_u = diag(0.1, 10, 10, 10)); the wind's R_v = 1 I.
    game_control = solve(hover_to_goal(control, R_v=1000.0), options=options)
    game_wind = solve(hover_to_goal(wind, R_v=1.0), options=options)
    for result in (game_control, game_wind):
        # One knot of the control game is flagged "no saddle point" even at R_v = 1e4 R_u on the
        # thrust (seen on the analytic model too, figure8 at R_v <= 10 R_u); the solver's
        # Remark 2 handles it. Anything beyond that one knot fails the test.
        assert result.status[0].value in ("converged", "max_iterations", "no_saddle_point"), result.messages
        assert int(result.no_saddle_knots[0]) <= 1, result.messages
        assert result.cost_history[0, -1] < 0.2 * result.cost_history[0, 0]
        assert result.x[0, -1, 0] > 0.1  # each gets most of the way to the goal at x = 0.2
    # The worst wind blows from the goal (+x) back towards the start: with drag
    # -drag (vel - wind) it pushes the vehicle away from the goal.
    assert game_wind.v[0, :, 0].mean() < -0.01
    # And it raises the cost: the game's value min_u max_v J is at least the control problem's
    # min_u J(u, 0) (v = 0 is one of the maximiser's choices), here strictly.
    ddp = solve(hover_to_goal(control, adversary=False), options=options)
    assert float(game_wind.cost[0]) > float(ddp.cost[0]) + 1e-6
    assert float(game_control.cost[0]) > float(ddp.cost[0])



def test_command_line_solves_on_a_saved_learned_model(tmp_path):
    import argparse

    from torch_gtddp.cli import solve as cli
    from torch_gtddp.models.registry import PROBLEMS
    from torch_gtddp.training.checkpoint import save_model

    path = save_model(drag_model(), tmp_path / "drag.pt")
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    spec = PROBLEMS["figure8"]
    args = parser.parse_args(["solve", "figure8", "--tf", "0.1", "--model", str(path), "--adversary", "wind"])
    problem = cli.build_problem(spec, args)
    assert problem.m_v == 3 and problem.dynamics.config.adversary == "wind"
    assert float(problem.running_cost.R_v[0, 0]) == 1.0  # the wind channel's own default, not the control one's
    assert cli.build_options(spec, args).integrator == "rk4"  # rotorpy's 5 ms motors at dt = 0.01
    args = parser.parse_args(["solve", "quadrotor", "--model", str(path)])
    with pytest.raises(ValueError, match="^model: it was built for vehicle 'rotorpy-hummingbird'"):
        cli.build_problem(PROBLEMS["quadrotor"], args)  # the flip's default vehicle is GRASP's
    args = parser.parse_args(["solve", "quadrotor", "--model", str(path), "--vehicle", "rotorpy-hummingbird"])
    flip = cli.build_problem(PROBLEMS["quadrotor"], args)
    assert flip.m_v == 4 and flip.dynamics.config.adversary == "control"


def test_the_inclined_circle_is_flyable_and_solves_as_its_own_problem():
    times = torch.linspace(0.0, 2.0, 401, dtype=torch.float64)
    x, u = flat_reference(inclined_circle_position, times, HUMMINGBIRD)
    w = CIRCLE_OMEGA
    velocity = torch.stack((-0.9 * w * torch.sin(w * times), 0.8 * w * torch.cos(w * times),
                            -0.45 * w * torch.sin(w * times)), -1)
    assert torch.allclose(x[:, 6:9], velocity, atol=1e-12)
    derivative = QuadrotorDynamics(HUMMINGBIRD)(x, u, torch.zeros_like(u))
    h = float(times[1] - times[0])
    differences = (x[2:] - x[:-2]) / (2 * h)
    scale = differences.abs().amax(0).clamp_min(1.0)
    assert ((derivative[1:-1] - differences).abs() / scale).max() < 1e-4
    problem = figure8_problem(path="inclined_circle", t_f=0.5, adversary=False)
    assert problem.num_steps == 50
    torch.testing.assert_close(problem.x0[0, :3], torch.tensor([0.9, 0.0, 2.45], dtype=torch.float64))
    with pytest.raises(ValueError, match="^path:"):
        figure8_problem(path="square", t_f=0.5)
