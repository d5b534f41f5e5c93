"""Gradients through the saddle point (`solve(..., differentiable=True)`) against closed forms
and central differences of the solve itself."""

import dataclasses

import numpy as np
import pytest
import torch
from helpers import central_jacobian
from torch import nn

from tests.test_lq_game import N, _game, _riccati_reference, dt, m_u, m_v, n
from torch_gtddp import Problem, SolverOptions, solve
from torch_gtddp.differentiable import DifferentiableMPC, GTDDPLayer, saddle_value
from torch_gtddp.models.costs import QuadraticRunningCost
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem

OPTIONS = SolverOptions(max_iter=60)


def _pendulum(x0=None, R_v=None, batch=1, dtype=torch.float64):
    problem = pendulum_problem(batch=batch if x0 is None else x0.shape[0], t_f=0.5, dt=0.02, dtype=dtype)
    cost = problem.running_cost
    running = QuadraticRunningCost(cost.Q, cost.R_u, cost.R_v if R_v is None else R_v, cost.x_goal)
    return dataclasses.replace(problem, x0=problem.x0 if x0 is None else x0, running_cost=running)


def _readout(result):
    """Every differentiable output folded into one vector, so that one Jacobian checks them all."""
    return torch.cat([result.x[:, -1].flatten(), result.u[:, :3].flatten(), result.v[:, :3].flatten(),
                      result.K_u[:, 0].flatten(), result.cost])


def _check_against_differences(build, theta, eps=1e-5, rtol=1e-6):
    analytic = torch.autograd.functional.jacobian(
        lambda t: _readout(solve(build(t), options=OPTIONS, differentiable=True)), theta)
    with torch.no_grad():
        numeric = central_jacobian(
            lambda t: _readout(solve(build(t.reshape(theta.shape)), options=OPTIONS, differentiable=True)),
            theta.detach().flatten(), eps)
    analytic = analytic.reshape(numeric.shape)
    scale = numeric.abs().amax(dim=1, keepdim=True).clamp_min(1e-8)
    assert ((analytic - numeric).abs() / scale).max() < rtol


def test_pendulum_gradients_in_x0_match_central_differences():
    _check_against_differences(lambda x0: _pendulum(x0=x0), _pendulum().x0.clone())


def test_pendulum_gradients_in_the_disturbance_weight_match_central_differences():
    _check_against_differences(lambda R_v: _pendulum(R_v=R_v), torch.full((1, 1), 1.0, dtype=torch.float64))


class _DampedPendulum(nn.Module):
    """The pendulum with a per-member damping p[0] and a small learned residual force."""

    def __init__(self):
        super().__init__()
        self.pendulum = PendulumDynamics()
        self.residual = nn.Linear(2, 1, dtype=torch.float64)
        with torch.no_grad():
            self.residual.weight.copy_(torch.tensor([[0.3, -0.2]]))
            self.residual.bias.fill_(0.1)

    def forward(self, x, u, v, t, p):
        rate = self.pendulum(x, u, v, t)
        accel = rate[1] - p[0] * x[1] + torch.tanh(self.residual(x))[0]
        return torch.stack([rate[0], accel])


def _learned_problem(model, params):
    base = _pendulum(batch=params.shape[0])
    running, terminal = base.running_cost, base.terminal_cost
    return Problem(model, lambda x, u, v, t, p: running(x, u, v, t), lambda x, p: terminal(x), n=2, m_u=1, m_v=1,
                   t_f=0.5, dt=0.02, x0=base.x0, params=params)


def test_gradients_in_member_params_and_module_weights_match_central_differences():
    model = _DampedPendulum()
    params = torch.tensor([[0.2]], dtype=torch.float64)
    _check_against_differences(lambda p: _learned_problem(model, p), params)

    def with_weight(w):
        torch.nn.utils.vector_to_parameters(w, model.residual.parameters())
        return _learned_problem(model, params)

    weights = torch.nn.utils.parameters_to_vector(model.residual.parameters()).detach().clone()
    analytic_model = _DampedPendulum()
    result = solve(_learned_problem(analytic_model, params), options=OPTIONS, differentiable=True)
    grads = torch.autograd.grad(result.x[:, -1].sum() + result.cost.sum(), list(analytic_model.residual.parameters()))
    with torch.no_grad():
        numeric = central_jacobian(
            lambda w: (lambda r: r.x[:, -1].sum() + r.cost.sum())(solve(with_weight(w), options=OPTIONS,
                                                                          differentiable=True)), weights, 1e-5)
    analytic = torch.cat([g.flatten() for g in grads])
    assert ((analytic - numeric).abs() / numeric.abs().max()).max() < 1e-6


def test_lq_game_gradients_equal_the_riccati_closed_form():
    """For an LQ game the saddle is linear in x0: x_N = Phi x0, u_0 = K_0 x0, J = x0' P_0 x0 / 2."""
    arrays = _game()
    A_c, B_u, B_v, Q, Q_f, R_u, R_v, S, C = (torch.tensor(a, dtype=torch.float64) for a in arrays)
    P_0, gains = _riccati_reference(*arrays)
    A = np.eye(n) + arrays[0] * dt
    Bc = np.hstack([arrays[1], arrays[2]]) * dt
    Phi = np.eye(n)
    for K in gains:
        Phi = (A + Bc @ K) @ Phi

    def dynamics(x, u, v, t):
        return A_c @ x + B_u @ u + B_v @ v

    def running_cost(x, u, v, t):
        return x @ Q @ x + u @ R_u @ u - v @ R_v @ v + 2 * x @ S @ u + 2 * u @ C @ v

    x0 = torch.randn(3, n, dtype=torch.float64, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    problem = Problem(dynamics, running_cost, lambda x: x @ Q_f @ x, n=n, m_u=m_u, m_v=m_v, t_f=N * dt, dt=dt, x0=x0)
    result = solve(problem, options=SolverOptions(max_iter=5), differentiable=True)
    w_x, w_u = torch.arange(1.0, n + 1, dtype=torch.float64), torch.arange(1.0, m_u + m_v + 1, dtype=torch.float64)
    c_0 = torch.cat([result.u[:, 0], result.v[:, 0]], dim=-1)
    loss = (result.x[:, -1] @ w_x).sum() + (c_0 @ w_u).sum() + result.cost.sum()
    (grad,) = torch.autograd.grad(loss, x0)
    closed = Phi.T @ w_x.numpy() + gains[0].T @ w_u.numpy() + x0.detach().numpy() @ P_0
    np.testing.assert_allclose(grad.numpy(), closed, rtol=1e-9, atol=1e-9)


def test_a_member_in_a_batch_gets_the_gradient_it_gets_alone():
    x0 = _pendulum(batch=3).x0.clone().requires_grad_(True)
    result = solve(_pendulum(x0=x0), options=OPTIONS, differentiable=True)
    (grad,) = torch.autograd.grad(result.x[:, -1].sum() + result.u.pow(2).sum(), x0)
    alone = x0[1:2].detach().clone().requires_grad_(True)
    single = solve(_pendulum(x0=alone), options=OPTIONS, differentiable=True)
    (grad_alone,) = torch.autograd.grad(single.x[:, -1].sum() + single.u.pow(2).sum(), alone)
    torch.testing.assert_close(grad[1:2], grad_alone, rtol=1e-9, atol=1e-12)


def test_an_unconverged_member_is_refused_by_name_or_detached():
    """Member 0 starts at the goal (converged at once), member 1 hangs (needs several iterations)."""
    x0 = torch.tensor([[0.0, 0.0], [np.pi, 0.0]], dtype=torch.float64, requires_grad=True)
    options = SolverOptions(max_iter=2)
    result = solve(_pendulum(x0=x0), options=options, differentiable=True)
    assert [s.value for s in result.status] == ["converged", "max_iterations"]
    with pytest.raises(RuntimeError, match=r"member 1: status 'max_iterations'.*on_unconverged='detach'"):
        result.x.sum().backward()

    with pytest.warns(UserWarning, match="detached member 1"):
        detached = solve(_pendulum(x0=x0), options=options, differentiable=True, on_unconverged="detach")
    assert detached.stats["detached"] == [1]
    (grad,) = torch.autograd.grad(detached.x[:, -1].sum() + detached.cost.sum(), x0)
    assert torch.equal(grad[1], torch.zeros(2, dtype=torch.float64))
    alone = x0[:1].detach().clone().requires_grad_(True)
    single = solve(_pendulum(x0=alone), options=options, differentiable=True)
    (grad_alone,) = torch.autograd.grad(single.x[:, -1].sum() + single.cost.sum(), alone)
    torch.testing.assert_close(grad[:1], grad_alone, rtol=1e-9, atol=1e-12)


def test_float32_gradients_agree_with_float64():
    grads = []
    for dtype in (torch.float64, torch.float32):
        x0 = _pendulum(dtype=dtype).x0.clone().requires_grad_(True)
        result = solve(_pendulum(x0=x0, dtype=dtype), options=OPTIONS, differentiable=True)
        (grad,) = torch.autograd.grad(result.x[:, -1].sum() + result.cost.sum(), x0)
        assert grad.dtype == dtype
        grads.append(grad.double())
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-3, atol=1e-3)


def test_the_envelope_value_gradient_is_the_costs():
    R_v = torch.full((1, 1), 1.0, dtype=torch.float64, requires_grad=True)
    problem = _pendulum(R_v=R_v)
    with torch.no_grad():
        result = solve(problem, options=OPTIONS)
    (grad,) = torch.autograd.grad(saddle_value(problem, result, OPTIONS).sum(), R_v)
    with torch.no_grad():
        numeric = central_jacobian(lambda r: solve(_pendulum(R_v=r.reshape(1, 1)), options=OPTIONS).cost.sum(),
                                   R_v.detach().flatten(), 1e-5)
    # The solver's own point, not polished: its cost is exact to second order in its error.
    torch.testing.assert_close(grad.flatten(), numeric, rtol=1e-7, atol=0.0)


def test_the_layer_registers_its_model_and_passes_gradients_to_it():
    model = _DampedPendulum()
    base = _pendulum(batch=2)
    running, terminal = base.running_cost, base.terminal_cost
    layer = GTDDPLayer(model, lambda x, u, v, t, p: running(x, u, v, t), lambda x, p: terminal(x), n=2, m_u=1,
                       m_v=1, t_f=0.5, dt=0.02, options=OPTIONS)
    assert {id(p) for p in layer.parameters()} >= {id(p) for p in model.residual.parameters()}
    params = torch.tensor([[0.2], [0.5]], dtype=torch.float64)
    result = layer(base.x0, params)
    result.x[:, -1].sum().backward()
    direct = solve(_learned_problem(model, params), options=OPTIONS, differentiable=True)
    expected = torch.autograd.grad(direct.x[:, -1].sum(), model.residual.weight)[0]
    torch.testing.assert_close(model.residual.weight.grad, expected, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("change, match", [
    (dict(options=SolverOptions(method="continuous")), "differentiable: expected method='discrete'"),
    (dict(on_unconverged="ignore"), "on_unconverged"),
    (dict(bounds=True), "differentiable: control bounds"),
])
def test_what_cannot_be_differentiated_is_refused_by_name(change, match):
    problem = _pendulum()
    if change.pop("bounds", False):
        problem = dataclasses.replace(problem, u_bounds=(-5.0, 5.0))
    with pytest.raises(ValueError, match=match):
        solve(problem, differentiable=True, **{"options": OPTIONS, **change})


class _TunablePendulum(nn.Module):
    """The pendulum with its damping as a parameter: the model a closed loop tunes."""

    def __init__(self, damping: float):
        super().__init__()
        self.damping = nn.Parameter(torch.tensor(damping, dtype=torch.float64))

    def forward(self, x, u, v, t):
        accel = (u.sum(-1) + v.sum(-1) - self.damping * x[..., 1] + 9.81 * 0.5 * torch.sin(x[..., 0])) / 0.25
        return torch.stack([x[..., 1], accel], dim=-1)


def _closed_loop_cost(damping, x0, steps=3):
    """A flight of the differentiable MPC (horizon 0.3 s) in a torch truth with more damping."""
    model = _TunablePendulum(0.0)
    with torch.no_grad():
        model.damping.copy_(damping)
    base = _pendulum()
    truth = PendulumDynamics(damping=0.3)

    def horizon(x, t):
        return Problem(model, base.running_cost, base.terminal_cost, n=2, m_u=1, m_v=1, t_f=0.3, dt=0.02, x0=x)

    mpc = DifferentiableMPC(horizon, options=OPTIONS)
    x, cost = x0, 0.0
    for k in range(steps):
        u = mpc(x, 0.02 * k)
        x = x + 0.02 * truth(x, u, torch.zeros_like(u), 0.0)
        cost = cost + x.pow(2).sum()
    return cost, model.damping


def test_a_closed_loop_flight_of_the_mpc_step_differentiates_to_the_model_and_the_start():
    x0 = torch.tensor([[0.6, -0.5]], dtype=torch.float64, requires_grad=True)
    cost, damping = _closed_loop_cost(torch.tensor(0.1, dtype=torch.float64), x0)
    grad_x0, grad_damping = torch.autograd.grad(cost, (x0, damping))
    with torch.no_grad():
        numeric_x0 = central_jacobian(lambda z: _closed_loop_cost(torch.tensor(0.1, dtype=torch.float64),
                                                                  z.reshape(1, 2))[0], x0.detach().flatten(), 1e-5)
        numeric_damping = central_jacobian(lambda d: _closed_loop_cost(d[0], x0.detach())[0],
                                           torch.tensor([0.1], dtype=torch.float64), 1e-5)
    torch.testing.assert_close(grad_x0.flatten(), numeric_x0, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(grad_damping.reshape(1), numeric_damping, rtol=1e-6, atol=1e-9)
