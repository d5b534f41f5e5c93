"""The continuous method's fast paths against slow references.

- `value_rates` (the value ODEs (17) as one matrix Riccati equation in z = [1, dx]) against
  the local game solved term by term (`_LocalGame`, `saddle.value_expansion`).
- The rosenbrock integrator's closed-form Jacobians against autodiff: `flow_jacobian`, and
  `value_rates_and_jacobian` through the shifted solves (Bartels-Stewart) it serves.
- `_integrate`'s single dopri5 call over the grid: no step straddles a grid time, and the
  result matches a closed form.
- The pendulum's J at the default tolerance against a tight-tolerance solve and today's J.
"""

from __future__ import annotations

import pytest
import torch

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.continuous.forward import _flow_and_cost, flow_jacobian
from torch_gtddp.continuous.integration import _Field, _integrate, _Landing
from torch_gtddp.continuous.value_odes import (
    _LocalGame,
    augmented,
    value_coefficients,
    value_rates,
    value_rates_and_jacobian,
)
from torch_gtddp.core.derivatives import member_jacobian, over_members
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem

F64 = torch.float64


def _random_game(B: int, n: int, m_u: int, m_v: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    m = m_u + m_v

    def randn(*shape):
        return torch.randn(*shape, dtype=F64, generator=g)

    F_x, F_c, L, L_z = randn(B, n, n), randn(B, n, m), randn(B), randn(B, n + m)
    a = randn(B, n + m, n + m)
    L_zz = 0.2 * (a + a.mT)
    L_zz[:, n : n + m_u, n : n + m_u] += 3 * torch.eye(m_u, dtype=F64)
    L_zz[:, n + m_u :, n + m_u :] -= 3 * torch.eye(m_v, dtype=F64)
    L_zz[-1, n + m_u :, n + m_u :] = torch.eye(m_v, dtype=F64)  # the last point lacks (39): Remark 2
    V, V_x, b = randn(B), randn(B, n), randn(B, n, n)
    return (F_x, F_c, L, L_z, L_zz), (V, V_x, b @ b.mT)


@pytest.mark.parametrize("regularize", [False, True])
def test_value_rates_equal_the_local_game_term_by_term(regularize):
    B, n, m_u, m_v = 5, 3, 2, 2
    (F_x, F_c, L, L_z, L_zz), (V, V_x, V_xx) = _random_game(B, n, m_u, m_v)
    flags = torch.tensor([False] * (B - 1) + [True]) if regularize else None
    if not regularize:
        L_zz[-1] = L_zz[0]  # definite everywhere
    # The plain right-hand side: (10a-i), (12)-(16), (17) term by term.
    _, _, dV, V_x_rate, V_xx_rate = _LocalGame(n, m_u, flags, 1e-8, 1e-8)(F_x, F_c, L_z, L_zz, V_x, V_xx)
    coefficients = value_coefficients(
        F_x[:, None], F_c[:, None], L[:, None], L_z[:, None], L_zz[:, None], flags, m_u, 1e-8, 1e-8
    )
    y = torch.cat([torch.zeros(B, 1, dtype=F64), augmented(V, V_x, V_xx).flatten(1)], -1)
    rates = value_rates(*(c[:, 0] for c in coefficients), y)
    E_rate, V_hat_rate = rates[:, 0], rates[:, 1:].reshape(B, n + 1, n + 1)
    for fused, plain in [
        (E_rate, -dV),
        (V_hat_rate[:, 0, 0], -2 * (L + dV)),
        (V_hat_rate[:, 1:, 0], -V_x_rate),
        (V_hat_rate[:, 0, 1:], -V_x_rate),
        (V_hat_rate[:, 1:, 1:], -V_xx_rate),
    ]:
        torch.testing.assert_close(fused, plain, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("c", [1e-3, -0.4, 3.0])
def test_value_jacobian_solves_the_shifted_systems_of_the_autodiff_jacobian(c, dtype):
    # The rosenbrock step's (I - c J) x = r, by Bartels-Stewart on the Lyapunov operator,
    # against a dense solve with J from autodiff; both signs of c (backward passes step
    # with h < 0), a large one where the shifted operator is far from I. The integrator's
    # right-hand sides are symmetric in V_hat, as are y and r here.
    B, n, m_u, m_v = 5, 3, 2, 2
    (F_x, F_c, L, L_z, L_zz), _ = _random_game(B, n, m_u, m_v)
    L_zz[-1] = L_zz[0]
    coefficients = value_coefficients(
        F_x[:, None], F_c[:, None], L[:, None], L_z[:, None], L_zz[:, None], None, m_u, 1e-8, 1e-8
    )
    coefficients = [c_[:, 0] for c_ in coefficients]
    g = torch.Generator().manual_seed(1)

    def symmetric():
        W = torch.randn(B, n + 1, n + 1, dtype=F64, generator=g)
        return torch.cat([torch.randn(B, 1, dtype=F64, generator=g), (W + W.mT).flatten(1)], dim=-1)

    y = symmetric()
    rates, jacobian = value_rates_and_jacobian(*coefficients, y)
    reference_rates, reference = member_jacobian(lambda y_: value_rates(*coefficients, y_), y)
    torch.testing.assert_close(rates, reference_rates, rtol=0, atol=0)
    r = symmetric()
    expected = torch.linalg.solve(torch.eye(r.shape[1], dtype=F64) - c * reference, r)
    if dtype != F64:  # the same game in float32: the Schur form and the solves in single precision
        jacobian = value_rates_and_jacobian(*[c_.to(dtype) for c_ in coefficients], y.to(dtype))[1]
    x = jacobian.shifted_solver(c)(r.to(dtype))
    assert x.dtype == dtype
    tolerance = 1e-10 if dtype == F64 else 1e-4
    torch.testing.assert_close(x.to(F64), expected, rtol=tolerance, atol=tolerance * float(expected.abs().max()))
    # A stopped member's rows are zero, even where its Jacobian was not finite: (I - c 0) x = r.
    stopped = torch.tensor([False, True, False, False, False])
    jacobian.M_t[1, 0, 0] = float("nan")
    assert jacobian.finite().tolist() == [True, False, True, True, True]
    jacobian = type(jacobian)(jacobian.M_t, jacobian.g)  # a fresh one: no Schur form computed yet
    torch.testing.assert_close(jacobian.without(stopped).shifted_solver(c)(r.to(dtype))[1], r[1].to(dtype),
                               rtol=tolerance, atol=tolerance)


@pytest.mark.parametrize("problem", ["quadrotor", "pendulum"])
@pytest.mark.parametrize("feedback", [True, False])
def test_flow_jacobian_equals_autodiff_through_the_control_law(problem, feedback):
    # The quadrotor's F_x, F_c are its closed forms, the pendulum's come from torch.func.
    problem = quadrotor_flip_problem(dt=0.01, t_f=0.1, batch=3) if problem == "quadrotor" else pendulum_problem(batch=3)
    g = torch.Generator().manual_seed(0)
    B, n, m_u = problem.batch_size, problem.n, problem.m_u
    m = m_u + problem.m_v
    x = problem.x0 + 0.1 * torch.randn(B, n, dtype=F64, generator=g)
    offset = 10 * torch.randn(B, m, dtype=F64, generator=g)
    K = torch.randn(B, m, n, dtype=F64, generator=g) if feedback else torch.zeros(B, m, n, dtype=F64)
    t = torch.tensor(0.03, dtype=F64)
    flow = over_members(_flow_and_cost(problem), problem.params, problem.batched)

    def rates(y):
        c = offset + (K @ y[:, :n, None]).squeeze(-1)
        return flow(y[:, :n], c[:, :m_u], c[:, m_u:], t)

    _, reference = member_jacobian(rates, torch.cat([x, torch.zeros(B, 1, dtype=F64)], -1))
    c = offset + (K @ x[..., None]).squeeze(-1)
    jacobian = flow_jacobian(problem, x, c, K if feedback else None, t, problem.params)
    torch.testing.assert_close(jacobian, reference, rtol=1e-10, atol=1e-12 * float(reference.abs().max()))


class _Recording(_Field):
    """A field that records each evaluation time with the start of the step it belongs to."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.step_start, self.evaluations, self.landings = None, [], 0

    def callback_step(self, t0, y0, dt):
        try:
            super().callback_step(t0, y0, dt)
        except _Landing:
            self.landings += 1
            raise
        self.step_start = float(t0)

    def __call__(self, t, y):
        self.evaluations.append((self.step_start, float(t)))
        return super().__call__(t, y)


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("rtol", [1e-8, 1e-4])
def test_one_odeint_call_never_steps_over_a_grid_time(reverse, rtol):
    # A right-hand side kinked at every grid time, (dy/dt = -|sin(pi t/dt)| y): its exact
    # solution is known, and a step that straddled a kink would show in the times.
    dt, N = 0.01, 60
    times = torch.arange(N + 1, dtype=F64) * dt

    def rates(t, y):
        return -(10.0 * torch.sin(torch.pi * t / dt).abs()) * y

    field = _Recording(rates, torch.ones(2, 3, dtype=F64), 1e8)
    options = SolverOptions(method="continuous", rtol=rtol, atol=rtol / 100)
    y = _integrate(field, times, options, reverse=reverse)
    # int_0^t |sin(pi s/dt)| ds = (2 dt/pi) per whole interval: the grid values are exact.
    G = 10.0 * (2 * dt / torch.pi) * torch.arange(N + 1, dtype=F64)
    exact = torch.exp(G[-1] - G) if reverse else torch.exp(-G)
    torch.testing.assert_close(y[:, 0, 0], exact, rtol=300 * rtol, atol=0)
    for start, t in field.evaluations:
        if start is None:  # the first evaluation and the initial-step probe
            continue
        k = round(start / dt)
        if reverse:
            k_low = k - 1 if abs(start - k * dt) < 1e-12 else int(start // dt)
        else:
            k_low = k if abs(start - k * dt) < 1e-12 else int(start // dt)
        assert k_low * dt - 1e-12 <= t <= (k_low + 1) * dt + 1e-12, (start, t)


@pytest.mark.outcome
def test_default_tolerance_keeps_J():
    problem = pendulum_problem(dt=0.02)
    default = solve(problem, options=SolverOptions(method="continuous"))
    assert default.status == (Status.CONVERGED,)
    J = float(default.cost[0])
    # The same game solved with the value and state ODEs integrated at rtol 1e-10.
    reference = solve(problem, options=SolverOptions(method="continuous", rtol=1e-10, atol=1e-12))
    assert abs(J - float(reference.cost[0])) <= 1e-6 * abs(float(reference.cost[0])), J


@pytest.mark.parametrize("reverse", [False, True])
def test_a_member_escaping_faster_than_its_limit_is_stopped_and_the_others_finish(reverse):
    # y' = y^2 from y(0) = y0 escapes at t = 1 / y0: member 0 inside the grid, member 1 not.
    # Under a limit far above rounding's reach the escaping member drives dopri5's shared
    # step below rounding; it must be stopped and reported, and member 1 keep its closed form.
    y0 = torch.tensor([[1.0], [0.1]], dtype=torch.float64)
    sign = -1.0 if reverse else 1.0  # backward in t is forward in tau = -t
    field = _Field(lambda t, y: sign * y * y, y0, 1e30)
    times = torch.linspace(0.0, 2.0, 21, dtype=torch.float64)
    y = _integrate(field, times, SolverOptions(method="continuous", rtol=1e-8, atol=1e-10), reverse=reverse)
    path = y.flip(0) if reverse else y  # integration order: y0 first
    assert field.failed(path.transpose(0, 1)).tolist() == [True, False]
    tau = times - times[0]
    torch.testing.assert_close(path[:, 1, 0], 0.1 / (1.0 - 0.1 * tau), rtol=1e-6, atol=0.0)
