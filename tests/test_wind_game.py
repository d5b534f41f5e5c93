"""The budgeted wind game: the maximiser is the wind, inside a box (figure8_problem/_task with v_bounds)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import rotor_drag_model

from torch_gtddp import SolverOptions, solve
from torch_gtddp.discrete.discretization import rk4_step
from torch_gtddp.models.figure8 import figure8_problem, figure8_task

VEHICLE = "rotorpy-hummingbird"
DT = 0.01
# A few iterations: what is asserted holds at every iterate (the line search on this 0.3 s horizon
# takes steps of 1/4 to 1/2, DDP's as the game's).
OPTIONS = SolverOptions(integrator="rk4", max_iter=15)


@pytest.fixture(scope="module")
def model():
    return rotor_drag_model(VEHICLE)


def _problem(model, budget: float | None, adversary: bool = True):
    problem = figure8_problem(t_f=0.3, dt=DT, model=model, vehicle=VEHICLE, adversary=adversary,
                              adversary_kind="wind", R_v=1.0, start_errors=torch.tensor([[0.0, 0.03, -0.03]]))
    if budget is None:
        return problem
    return dataclasses.replace(problem, v_bounds=((-budget,) * 3, (budget,) * 3))


def _rollout_cost(problem, u, v) -> torch.Tensor:
    """The discrete game's cost sum_k L(x_k, u_k, v_k, t_k) dt + phi(x_N), x by RK4 from x0 (open loop)."""
    step = rk4_step(problem.dynamics, DT)
    x, total = problem.x0[0], torch.zeros((), dtype=torch.float64)
    for k in range(u.shape[0]):
        t = torch.tensor(k * DT, dtype=torch.float64)
        total = total + problem.running_cost(x, u[k], v[k], t) * DT
        x = step(x, u[k], v[k], t)
    return total + problem.terminal_cost(x)


def test_where_the_box_binds_the_wind_sits_on_it_and_pushes_out_with_zero_gain(model):
    budget = 0.005
    problem = _problem(model, budget)
    result = solve(problem, options=OPTIONS)
    unbounded = solve(_problem(model, None), options=OPTIONS)
    assert float(unbounded.v.abs().max()) > 10 * budget  # without the box the wind would go far beyond it
    v, K_v = result.v[0], result.K_v[0]
    on_box = v.abs() >= budget * (1 - 1e-12)
    assert int(on_box.sum()) >= 3
    assert float(v.abs().max()) <= budget * (1 + 1e-12)
    # The gain of a clamped component is zero, so the policy does not push the wind off its box.
    assert torch.equal(K_v[on_box], torch.zeros_like(K_v[on_box]))
    # The cost's derivative in a clamped component, by central differences of open-loop rollouts:
    # the maximiser would go further out, or (a multiplier of zero, to the rounding of an iterate
    # short of convergence) is indifferent; none pulls inward.
    u = result.u[0]
    cost = _rollout_cost(problem, u, v)
    torch.testing.assert_close(cost, result.cost[0], rtol=1e-9, atol=0)

    def slope(k: int, i: int) -> float:
        eps = 1e-6
        plus, minus = v.clone(), v.clone()
        plus[k, i] += eps
        minus[k, i] -= eps
        return float(_rollout_cost(problem, u, plus) - _rollout_cost(problem, u, minus)) / (2 * eps)

    clamped = on_box.nonzero().tolist()
    slopes = torch.tensor([slope(k, i) * float(torch.sign(v[k, i])) for k, i in clamped[:: max(1, len(clamped) // 8)]])
    assert float(slopes.max()) > 0 and float((slopes > 0).float().mean()) >= 0.75
    assert float(slopes.min()) > -0.01 * float(slopes.abs().max())


@pytest.mark.outcome
def test_a_budget_of_zero_gives_ddps_solution(model):
    # Solved to convergence: the cost on this horizon creeps by ~3e-5 an iteration after the first
    # few, so a 1e-4 relative cost change and a 1e-2 control step stop both within about 12.
    options = dataclasses.replace(OPTIONS, max_iter=40, tol_cost=1e-4, tol_control=1e-2)
    game = solve(_problem(model, 0.0), options=options)
    ddp = solve(_problem(model, None, adversary=False), options=options)
    assert game.converged.all() and ddp.converged.all()
    # A wind held at zero is no player: the game takes DDP's steps, so it stops where DDP does,
    # and the iterates agree to rounding (5e-11 measured on u with two threads), far inside 1e-8.
    assert game.iterations.tolist() == ddp.iterations.tolist()
    assert torch.equal(game.v, torch.zeros_like(game.v))
    torch.testing.assert_close(game.u, ddp.u, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(game.x, ddp.x, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(game.cost, ddp.cost, rtol=1e-8, atol=0)
    torch.testing.assert_close(game.K_u, ddp.K_u, rtol=1e-5, atol=1e-7)


def test_the_task_plays_the_winds_deviation_from_the_estimate(model):
    task = figure8_task(duration=1.0, model=model, vehicle=VEHICLE, adversary_kind="wind", R_v=1.0,
                        v_bounds=((-2.0,) * 3, (2.0,) * 3))
    assert task.m_v == 3 and task.wind is not None
    x, u = task.reference(torch.tensor([0.3], dtype=torch.float64))
    v = torch.tensor([[0.3, -0.2, 0.1]], dtype=torch.float64)
    w = torch.tensor([[1.0, 2.0, -0.5]], dtype=torch.float64)
    # G(x, u, v, t, w): the model under the wind w + v; G(., 0) is the task's own dynamics.
    torch.testing.assert_close(task.wind.dynamics(x, u, v, 0.0, w), model.state_derivative(x, u, w + v))
    torch.testing.assert_close(task.wind.dynamics(x, u, v, 0.0, torch.zeros_like(w)), task.dynamics(x, u, v, 0.0))
    control = figure8_task(duration=1.0, model=model, vehicle=VEHICLE)  # the control channel: v adds to u
    v4 = torch.full((1, 4), 0.01, dtype=torch.float64)
    torch.testing.assert_close(control.wind.dynamics(x, u, v4, 0.0, w), model.state_derivative(x, u + v4, w))
