"""torch.func derivatives against central finite differences (float64)."""

import torch
from helpers import central_jacobian

from torch_gtddp.core.derivatives import cost_expansion, dynamics_jacobians, terminal_expansion
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem

DT = torch.float64


def _random_knots(B, N, n, m_u, m_v):
    return (torch.randn(B, N, n, dtype=DT), torch.randn(B, N, m_u, dtype=DT),
            torch.randn(B, N, m_v, dtype=DT), torch.linspace(0, 1, N, dtype=DT))


class CoupledSystem:
    """A nonlinear system whose running cost has every cross term (L_xu, L_xv, L_uv)."""

    n, m_u, m_v = 3, 2, 2

    def __init__(self):
        g = torch.Generator().manual_seed(1)
        self.W = torch.randn(3, 3, generator=g, dtype=DT)
        self.Bu = torch.randn(3, 2, generator=g, dtype=DT)
        self.Bv = torch.randn(3, 2, generator=g, dtype=DT)
        self.C = torch.randn(2, 2, generator=g, dtype=DT)

    def dynamics(self, x, u, v, t):
        return torch.tanh(self.W @ x) * torch.cos(t) + self.Bu @ (u * x[:2]) + self.Bv @ torch.sin(v)

    def running_cost(self, x, u, v, t):
        return (x**2).sum() + (u**2).sum() - 2 * (v**2).sum() + x[0] * u[1] + torch.sin(x[1]) * v[0] \
            + u @ self.C @ v + t * (u[0] * x[2])

    def terminal_cost(self, x):
        return torch.cosh(x).sum() + x[0] * x[1] ** 2


def _check_dynamics(fn, x, u, v, t):
    fx, fu, fv = dynamics_jacobians(fn, x, u, v, t)
    for b in range(x.shape[0]):
        for k in range(x.shape[1]):
            args = (x[b, k], u[b, k], v[b, k], t[k])
            ref_x = central_jacobian(lambda z: fn(z, *args[1:]), args[0])  # noqa: B023
            ref_u = central_jacobian(lambda z: fn(args[0], z, *args[2:]), args[1])  # noqa: B023
            ref_v = central_jacobian(lambda z: fn(args[0], args[1], z, args[3]), args[2])  # noqa: B023
            torch.testing.assert_close(fx[b, k], ref_x, rtol=1e-7, atol=1e-8)
            torch.testing.assert_close(fu[b, k], ref_u, rtol=1e-7, atol=1e-8)
            torch.testing.assert_close(fv[b, k], ref_v, rtol=1e-7, atol=1e-8)


def _check_cost(fn, x, u, v, t):
    value, grad, hess = cost_expansion(fn, x, u, v, t)
    n, m_u = x.shape[-1], u.shape[-1]
    for b in range(x.shape[0]):
        for k in range(x.shape[1]):
            z = torch.cat([x[b, k], u[b, k], v[b, k]])

            def stacked(z_):
                return fn(z_[:n], z_[n:n + m_u], z_[n + m_u:], t[k])  # noqa: B023

            def gradient(z_):
                return central_jacobian(stacked, z_, eps=1e-5)

            torch.testing.assert_close(value[b, k], stacked(z))
            torch.testing.assert_close(grad[b, k], gradient(z), rtol=1e-7, atol=1e-8)
            torch.testing.assert_close(hess[b, k], central_jacobian(gradient, z, eps=1e-4), rtol=1e-5, atol=1e-6)


def test_pendulum_dynamics_jacobians_match_finite_differences():
    _check_dynamics(PendulumDynamics(), *_random_knots(2, 3, 2, 1, 1))


def test_pendulum_cost_derivatives_match_finite_differences():
    problem = pendulum_problem()
    _check_cost(problem.running_cost, *_random_knots(2, 3, 2, 1, 1))


def test_coupled_system_dynamics_jacobians_match_finite_differences():
    s = CoupledSystem()
    _check_dynamics(s.dynamics, *_random_knots(2, 3, s.n, s.m_u, s.m_v))


def test_coupled_cost_derivatives_including_cross_terms_match_finite_differences():
    s = CoupledSystem()
    x, u, v, t = _random_knots(2, 3, s.n, s.m_u, s.m_v)
    _check_cost(s.running_cost, x, u, v, t)
    _, _, hess = cost_expansion(s.running_cost, x, u, v, t)
    n, m_u = s.n, s.m_u
    assert hess[..., n:n + m_u, n + m_u:].abs().amin() > 0  # L_uv = C really is present
    assert hess[..., :n, n:n + m_u].abs().amax() > 0.5  # L_xu


def test_terminal_expansion_matches_finite_differences():
    s = CoupledSystem()
    x = torch.randn(3, s.n, dtype=DT)
    value, grad, hess = terminal_expansion(s.terminal_cost, x)
    for b in range(3):
        torch.testing.assert_close(value[b], s.terminal_cost(x[b]))
        torch.testing.assert_close(grad[b], central_jacobian(s.terminal_cost, x[b]), rtol=1e-7, atol=1e-8)
        ref = central_jacobian(lambda z: central_jacobian(s.terminal_cost, z, 1e-5), x[b], 1e-4)
        torch.testing.assert_close(hess[b], ref, rtol=1e-5, atol=1e-6)


def test_params_reach_user_functions_per_member():
    def f(x, u, v, t, p):
        return p[0] * x**2 + u.sum() + v.sum()

    x, u, v, t = _random_knots(2, 3, 2, 1, 1)
    params = torch.tensor([[1.0], [3.0]], dtype=DT)
    fx, _, _ = dynamics_jacobians(f, x, u, v, t, params)
    torch.testing.assert_close(fx, torch.diag_embed(2 * params[:, None] * x))
