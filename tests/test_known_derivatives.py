"""Supplied derivatives (``jacobians``, ``expansion``) equal torch.func's, and the solver uses them."""

from __future__ import annotations

import functools
import math

import pytest
import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.core import derivatives
from torch_gtddp.discrete.discretization import STEP_MAPS
from torch_gtddp.models.costs import QuadraticRunningCost, QuadraticTerminalCost
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.quadrotor_jacobians import quadrotor_jacobians
from torch_gtddp.models.vehicles import vehicle_params

F64 = torch.float64
TOL = dict(rtol=1e-10, atol=1e-10)


def _plain(fn):
    """``fn`` without its supplied derivatives: torch.func differentiates it (the reference)."""
    return lambda *args: fn(*args)


def _knots(B, N, n, m_u, m_v, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return (scale * torch.randn(B, N, n, generator=g, dtype=F64), torch.randn(B, N, m_u, generator=g, dtype=F64),
            torch.randn(B, N, m_v, generator=g, dtype=F64), torch.rand(N, generator=g, dtype=F64))


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("m_v", [1, 0])
def test_pendulum_step_map_jacobians_equal_torch_func(integrator, m_v):
    dynamics = PendulumDynamics()
    x, u, v, t = _knots(3, 7, 2, 1, m_v, scale=3.0)
    step = STEP_MAPS[integrator](dynamics, 0.05)
    step.jacobians = derivatives.step_jacobians(dynamics, integrator, 0.05)
    reference = derivatives.dynamics_jacobians(STEP_MAPS[integrator](_plain(dynamics), 0.05), x, u, v, t)
    for got, want in zip(derivatives.dynamics_jacobians(step, x, u, v, t), reference):
        torch.testing.assert_close(got, want, **TOL)
    for got, want in zip(derivatives.dynamics_jacobians(dynamics, x, u, v, t),
                         derivatives.dynamics_jacobians(_plain(dynamics), x, u, v, t)):
        torch.testing.assert_close(got, want, **TOL)


def test_quadrotor_jacobians_use_the_models_state_layout():
    from torch_gtddp.models import quadrotor
    from torch_gtddp.models import quadrotor_jacobians as module

    for name in ("STATE_DIM", "POSITION", "EULER", "VELOCITY", "BODY_RATES", "MOTOR_SPEEDS"):
        assert getattr(module, name) == getattr(quadrotor, name), name


@pytest.mark.parametrize("vehicle", ["grasp", "rotorpy-hummingbird"])
@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_quadrotor_jacobians_equal_torch_func(vehicle, integrator):
    model = QuadrotorDynamics(vehicle_params(vehicle))
    B, N = 2, 6
    x, u, v, t = _knots(B, N, 16, 4, 4, seed=1)
    # Around hover, with rotor speeds +-10 % and angles of order 1 (the flip goes through 2 pi).
    x = x * torch.tensor([1.0] * 12 + [0.0] * 4, dtype=F64) + model.hover_state() * (1 + 0.1 * x.tanh())
    x[..., 3:6] *= 2.0
    supplied = functools.partial(quadrotor_jacobians, model)
    flat = derivatives.flatten_knots(x, u, v, t, None)
    for got, want in zip(supplied(*flat), derivatives.dynamics_jacobians(_plain(model), x, u, v, t)):
        torch.testing.assert_close(got.reshape(want.shape), want, **TOL)
    with_own = QuadrotorDynamics(vehicle_params(vehicle))
    with_own.jacobians = functools.partial(quadrotor_jacobians, with_own)
    step = STEP_MAPS[integrator](with_own, 0.01)
    step.jacobians = derivatives.step_jacobians(with_own, integrator, 0.01)
    reference = derivatives.dynamics_jacobians(STEP_MAPS[integrator](_plain(model), 0.01), x, u, v, t)
    for got, want in zip(derivatives.dynamics_jacobians(step, x, u, v, t), reference):
        torch.testing.assert_close(got, want, **TOL)


@pytest.mark.parametrize("m_v", [2, 0])
def test_quadratic_costs_expansions_equal_torch_func(m_v):
    n, m_u = 3, 2
    g = torch.Generator().manual_seed(2)
    W = lambda k: torch.randn(k, k, generator=g, dtype=F64)  # noqa: E731  not symmetric on purpose
    running = QuadraticRunningCost(W(n), W(m_u) @ W(m_u).mT + torch.eye(m_u, dtype=F64),
                                   W(m_v) @ W(m_v).mT + torch.eye(m_v, dtype=F64),
                                   torch.randn(n, generator=g, dtype=F64), scale=0.5)
    x, u, v, t = _knots(4, 5, n, m_u, m_v, seed=3)
    got = derivatives.cost_expansion(running, x, u, v, t)
    for a, b in zip(got, derivatives.cost_expansion(_plain(running), x, u, v, t)):
        torch.testing.assert_close(a, b, **TOL)
    assert got[2].stride()[:2] == (0, 0)  # the constant Hessian is broadcast, not copied
    terminal = QuadraticTerminalCost(W(n), torch.randn(n, generator=g, dtype=F64), scale=2.0)
    for a, b in zip(derivatives.terminal_expansion(terminal, x[:, 0]),
                    derivatives.terminal_expansion(_plain(terminal), x[:, 0])):
        torch.testing.assert_close(a, b, **TOL)


def test_quadratic_costs_kept_curvature_follows_their_weights():
    # The closed-form Hessians are kept between calls: weights changed in place, replaced, or
    # a new scale must reach the next expansion (checked against torch.func each time).
    n, m_u, m_v = 2, 1, 1
    running = QuadraticRunningCost(torch.eye(n, dtype=F64), torch.eye(m_u, dtype=F64), torch.eye(m_v, dtype=F64),
                                   torch.zeros(n, dtype=F64))
    terminal = QuadraticTerminalCost(torch.eye(n, dtype=F64), torch.zeros(n, dtype=F64))
    x, u, v, t = _knots(2, 3, n, m_u, m_v, seed=4)

    def check():
        for a, b in zip(derivatives.cost_expansion(running, x, u, v, t),
                        derivatives.cost_expansion(_plain(running), x, u, v, t)):
            torch.testing.assert_close(a, b, **TOL)
        for a, b in zip(derivatives.terminal_expansion(terminal, x[:, 0]),
                        derivatives.terminal_expansion(_plain(terminal), x[:, 0])):
            torch.testing.assert_close(a, b, **TOL)

    check()
    running.Q.mul_(3.0)
    running.R_v[0, 0] = 5.0
    terminal.Q_f.add_(torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=F64))
    check()
    running.R_u = torch.full((m_u, m_u), 7.0, dtype=F64)
    running.scale, terminal.scale = 0.5, 4.0
    check()
    assert derivatives.cost_expansion(running, x, u, v, t)[2][0, 0, n, n] == 7.0  # the new R_u, scale 0.5 (2 R_u / 2)


@pytest.mark.outcome
def test_a_solve_with_supplied_derivatives_equals_one_by_torch_func():
    problem = pendulum_problem(dt=0.05, batch=3)
    options = SolverOptions(gamma=1.0, step_rule="backtracking", tol_expected=1e-10)
    plain = pendulum_problem(dt=0.05, batch=3)
    object.__setattr__(plain, "dynamics", _plain(plain.dynamics))
    object.__setattr__(plain, "running_cost", _plain(plain.running_cost))
    object.__setattr__(plain, "terminal_cost", _plain(plain.terminal_cost))
    known, autodiff = solve(problem, options=options), solve(plain, options=options)
    assert known.iterations.tolist() == autodiff.iterations.tolist()
    for name in ("x", "u", "v", "K_u", "K_v", "cost"):
        torch.testing.assert_close(getattr(known, name), getattr(autodiff, name), **TOL)
    assert math.isfinite(float(known.cost.sum()))
