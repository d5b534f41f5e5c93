"""The backward pass by interval exponentials (``ode_solver="exponential"``) against the game's
own value equations, integrated here independently.

- A constant-coefficient affine LQ game: one interval gives V, V_x, V_xx and E exactly.
- A time-varying affine LQ game: the error at t = 0 falls at order 4 (two-sample Magnus) and
  order 2 (midpoint) as the grid is refined.
- A conjugate point: the escaping member fails alone; the other matches its closed form.
- The pendulum: the same policy as dopri5's value ODEs.

The reference for the LQ games is the Hamilton-Jacobi-Bellman-Isaacs equation of the
game in the original coordinates: with V(x, t) = x'Px + 2p'x + s, L = x'Qx + q'x + u'R_u u
+ r'u - v'R_v v + c(t), dx/dt = Ax + B_u u + B_v v + d and S = B_u R_u^-1 B_u' - B_v R_v^-1 B_v',

    -dP/dt = Q + A'P + PA - PSP,
    -dp/dt = q/2 + A'p + Pd - PSp - P B_u R_u^-1 r/2,
    -ds/dt = c + 2p'd - p'Sp - r'R_u^-1 B_u'p - r'R_u^-1 r/4,

from P = Q_f, p = q_f/2, s = 0 at t_f, by scipy's DOP853 at rtol 1e-13. The game is linear-
quadratic, so GT-DDP's expansion about any nominal is exact: V_bar = V(x_bar, t),
V_x = 2(P x_bar + p), V_xx = 2P, and E = V(x_0, 0) - J(nominal).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torch_gtddp import Problem, SolverOptions, solve
from torch_gtddp.continuous import method as continuous
from torch_gtddp.continuous.exponential import integrate_value_riccati
from torch_gtddp.continuous.value_odes import augmented, backward, value_coefficients, value_path
from torch_gtddp.core.trajectory import Trajectory
from torch_gtddp.models.pendulum import pendulum_problem

F64 = torch.float64
EXPONENTIAL = SolverOptions(method="continuous", ode_solver="exponential")


class _AffineGame:
    """An affine LQ game with coefficients ``A(t)``, ... given as functions of t (numpy)."""

    def __init__(self, A, B_u, B_v, Q, q, R_u, r, R_v, d, Q_f, q_f, c=lambda t: 0.0):
        self.A, self.B_u, self.B_v, self.Q, self.q = A, B_u, B_v, Q, q
        self.R_u, self.r, self.R_v, self.d = R_u, r, R_v, d
        self.Q_f, self.q_f, self.c = Q_f, q_f, c  # c: L's term free of x, u, v

    def value(self, t_f: float, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """P, p, s at t, integrated back from t_f."""
        n = self.Q_f.shape[0]

        def rates(tau, y):
            P, p = y[: n * n].reshape(n, n), y[n * n : n * n + n]
            A, B_u, B_v, R_u, R_v = self.A(tau), self.B_u(tau), self.B_v(tau), self.R_u(tau), self.R_v(tau)
            r, d = self.r(tau), self.d(tau)
            S = B_u @ np.linalg.solve(R_u, B_u.T) - B_v @ np.linalg.solve(R_v, B_v.T)
            Ru_r = np.linalg.solve(R_u, r)
            dP = self.Q(tau) + A.T @ P + P @ A - P @ S @ P
            dp = self.q(tau) / 2 + A.T @ p + P @ d - P @ S @ p - P @ B_u @ Ru_r / 2
            ds = self.c(tau) + 2 * p @ d - p @ S @ p - r @ np.linalg.solve(R_u, B_u.T @ p) - r @ Ru_r / 4
            return -np.concatenate([dP.ravel(), dp, [ds]])

        y_f = np.concatenate([self.Q_f.ravel(), self.q_f / 2, [0.0]])
        sol = solve_ivp(rates, (t_f, t), y_f, method="DOP853", rtol=1e-13, atol=1e-15)
        assert sol.success
        y = sol.y[:, -1]
        return y[: n * n].reshape(n, n), y[n * n : n * n + n], float(y[-1])


def _relative(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.abs(a - b).max() / np.abs(b).max())


# ---------------------------------------------------------------------------------------
# Constant coefficients: one interval is exact.
# ---------------------------------------------------------------------------------------

def _constant_game(seed: int = 3):
    rng = np.random.default_rng(seed)
    n, m_u, m_v = 3, 2, 1
    A = rng.normal(size=(n, n)) * 0.6
    B_u, B_v = rng.normal(size=(n, m_u)), rng.normal(size=(n, m_v)) * 0.5
    Q, Q_f = np.diag(rng.uniform(0.5, 2.0, n)), np.diag(rng.uniform(1.0, 3.0, n))
    R_u, R_v = np.diag(rng.uniform(0.5, 1.0, m_u)), np.diag(rng.uniform(4.0, 6.0, m_v))
    q, r, q_f = rng.normal(size=n), rng.normal(size=m_u), rng.normal(size=n)
    x0 = rng.normal(size=(3, n))
    return (n, m_u, m_v), (A, B_u, B_v, Q, q, R_u, r, R_v, Q_f, q_f), x0


def test_one_interval_of_a_constant_game_is_its_exact_value_expansion():
    # Each member's drift d = -A x0 makes x0 an equilibrium under zero controls, so the
    # nominal is constant and so are all coefficients of (17a-c): the Magnus exponential of
    # the single interval [0, t_f] is then the exact flow of the value Riccati equation.
    (n, m_u, m_v), (A, B_u, B_v, Q, q, R_u, r, R_v, Q_f, q_f), x0 = _constant_game()
    t_f = 0.7
    T = {name: torch.tensor(a, dtype=F64) for name, a in dict(A=A, B_u=B_u, B_v=B_v, Q=Q, q=q, R_u=R_u, r=r,
                                                             R_v=R_v, Q_f=Q_f, q_f=q_f).items()}
    problem = Problem(
        lambda x, u, v, t, d: T["A"] @ x + T["B_u"] @ u + T["B_v"] @ v + d,
        lambda x, u, v, t, d: x @ T["Q"] @ x + T["q"] @ x + u @ T["R_u"] @ u + T["r"] @ u - v @ T["R_v"] @ v,
        lambda x, d: x @ T["Q_f"] @ x + T["q_f"] @ x,
        n=n, m_u=m_u, m_v=m_v, t_f=t_f, dt=t_f, x0=torch.tensor(x0, dtype=F64),
        params=torch.tensor(-x0 @ A.T, dtype=F64),
    )
    nominal, nominal_cost = continuous.initial(problem, EXPONENTIAL)
    values = value_path(problem, nominal, problem.params, EXPONENTIAL)
    assert values.stats["backward_intervals"] == 1 and values.stats["nfe_backward"] == 3
    assert not values.failed.any()
    for b in range(x0.shape[0]):
        constant = lambda value: (lambda t: value)  # noqa: E731
        game = _AffineGame(*map(constant, (A, B_u, B_v, Q, q, R_u, r, R_v, -A @ x0[b])), Q_f, q_f)
        P, p, s = game.value(t_f, 0.0)
        V0 = x0[b] @ P @ x0[b] + 2 * p @ x0[b] + s
        assert _relative(values.V_xx[b, 0], 2 * P) < 1e-10
        assert _relative(values.V_x[b, 0], 2 * (P @ x0[b] + p)) < 1e-10
        assert _relative(values.V[b, 0], V0) < 1e-10
        assert _relative(values.expected[b], V0 - float(nominal_cost[b])) < 1e-10
        # At t_f the conditions (18) themselves.
        assert _relative(values.V_xx[b, 1], 2 * Q_f) < 1e-14


# ---------------------------------------------------------------------------------------
# Time-varying coefficients: the order of each scheme.
# ---------------------------------------------------------------------------------------

def _varying_game():
    """n = 2, m_u = m_v = 1, coefficients that vary on the scale of the horizon; x_bar = 0
    (d = 0), along which L = c(t) = cos 4t."""
    A0, A1 = np.array([[0.0, 1.0], [-2.0, -0.3]]), np.array([[0.3, -0.5], [0.8, 0.2]])
    return _AffineGame(
        A=lambda t: A0 + np.sin(3 * t) * A1,
        B_u=lambda t: np.array([[0.2 * np.cos(2 * t)], [1.0]]),
        B_v=lambda t: np.array([[0.3], [0.4 + 0.2 * t]]),
        Q=lambda t: np.diag([1.0 + 0.5 * np.cos(4 * t), 0.5]),
        q=lambda t: np.array([np.sin(5 * t), 0.3]),
        R_u=lambda t: np.array([[0.5 + 0.2 * t]]),
        r=lambda t: np.array([0.4 * np.cos(3 * t)]),
        R_v=lambda t: np.array([[3.0]]),
        d=lambda t: np.zeros(2),
        Q_f=np.diag([2.0, 1.0]),
        q_f=np.array([0.5, -1.0]),
        c=lambda t: np.cos(4 * t),
    )


def _varying_coefficients(game: _AffineGame):
    """`value_coefficients` at times t (P,) along x_bar = 0, u_bar = v_bar = 0 (B = 1)."""

    def at(t: torch.Tensor):
        rows = []
        for tau in t.tolist():
            F_c = np.concatenate([game.B_u(tau), game.B_v(tau)], axis=1)
            L_z = np.concatenate([game.q(tau), game.r(tau), [0.0]])
            L_zz = np.zeros((4, 4))
            L_zz[:2, :2] = 2 * game.Q(tau)
            L_zz[2:3, 2:3] = 2 * game.R_u(tau)
            L_zz[3:, 3:] = -2 * game.R_v(tau)
            rows.append((game.A(tau), F_c, game.c(tau), L_z, L_zz))
        F_x, F_c, L, L_z, L_zz = (torch.tensor(np.array(column), dtype=F64)[None] for column in zip(*rows))
        return value_coefficients(F_x, F_c, L, L_z, L_zz, None, 1, 1e-8, 1e-8)

    return at


def _error_at_zero(game: _AffineGame, num_steps: int, scheme: str) -> float:
    t_f = 1.0
    times = torch.linspace(0.0, t_f, num_steps + 1, dtype=F64)
    final = augmented(torch.zeros(1, dtype=F64), torch.tensor(game.q_f, dtype=F64)[None],
                      2 * torch.tensor(game.Q_f, dtype=F64)[None])
    solution = integrate_value_riccati(_varying_coefficients(game), times, final, 1e-8, 1e-10,
                                       torch.full((1,), 1e8, dtype=F64), scheme=scheme, max_bisections=0)
    P, p, s = game.value(t_f, 0.0)
    exact = augmented(torch.tensor([s]), torch.tensor(2 * p)[None], torch.tensor(2 * P)[None])[0]
    errors = (solution.V_hat[0, 0] - exact).abs().max()
    # x_bar = 0, L(0, 0, 0, t) = cos 4t: the nominal's cost is sin(4)/4 and E = s - sin(4)/4.
    errors = max(float(errors), abs(float(solution.expected[0]) - (s - math.sin(4.0) / 4)))
    return errors / float(exact.abs().max())


@pytest.mark.parametrize("scheme, order", [("magnus4", 4), ("midpoint", 2)])
def test_the_error_at_t0_falls_at_each_schemes_order(scheme, order):
    game = _varying_game()
    steps = np.array([4, 8, 16, 32])
    errors = np.array([_error_at_zero(game, int(N), scheme) for N in steps])
    slope = -np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert order - 0.5 <= slope <= order + 1.0, (errors, slope)
    assert errors[-1] < (1e-8 if order == 4 else 1e-3)


# ---------------------------------------------------------------------------------------
# A conjugate point, and the pendulum.
# ---------------------------------------------------------------------------------------

def test_a_member_past_a_conjugate_point_fails_alone():
    # dx/dt = u + v, L = x^2 + u^2 - r v^2, no terminal cost: V_xx = 2P with
    # -dP/dt = 1 - (1 - 1/r) P^2, P(t_f) = 0. r = 5: P = tanh(c tau)/c, c = sqrt(0.8);
    # r = 0.2: P = tan(2 tau)/2, which escapes at tau = pi/4 < t_f.
    problem = Problem(
        lambda x, u, v, t, p: u + v,
        lambda x, u, v, t, p: x @ x + u @ u - p[0] * (v @ v),
        lambda x, p: 0.0 * (x @ x),
        n=1, m_u=1, m_v=1, t_f=1.0, dt=0.05, x0=torch.ones(2, 1, dtype=F64),
        params=torch.tensor([[5.0], [0.2]], dtype=F64),
    )
    options = SolverOptions(method="continuous", ode_solver="exponential", max_state=1e4)
    nominal, _ = continuous.initial(problem, options)
    values = value_path(problem, nominal, problem.params, options)
    assert values.failed.tolist() == [False, True]
    tau = problem.t_f - problem.times.numpy()
    c = math.sqrt(0.8)
    np.testing.assert_allclose(values.V_xx[0, :, 0, 0].numpy(), 2 * np.tanh(c * tau) / c, rtol=1e-9, atol=1e-12)
    # The escaping member neither poisons the batch nor steers the refinement of the other.
    assert torch.isfinite(values.V_xx).all()
    assert values.stats["backward_error_estimate"] < float("inf")


def test_the_pendulum_backward_pass_gives_dopri5s_policy():
    # Along the pendulum's first iterate (a nominal whose coefficients vary at every grid
    # time), against dopri5 at rtol 1e-10: the gains at the grid times and the expected
    # change, which is all the forward pass and the step rule take from a backward pass.
    problem = pendulum_problem(dt=0.01)
    first = solve(problem, options=SolverOptions(method="continuous", max_iter=1))
    nominal = Trajectory(first.x, first.u, first.v)
    reference = backward(problem, nominal, None, SolverOptions(method="continuous", rtol=1e-10, atol=1e-12))
    policy = backward(problem, nominal, None, EXPONENTIAL)
    assert bool(policy.finite.all())
    for ours, theirs in [(policy.l, reference.l), (policy.K, reference.K)]:
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-7 * float(theirs.abs().max()))
    torch.testing.assert_close(policy.expected_change, reference.expected_change, rtol=1e-7, atol=0)
    # Three coefficient samples per interval computed, one call per round; a bisected
    # interval's samples count with its halves'.
    stats = policy.stats
    assert stats["nfe_backward"] % 3 == 0 and stats["nfe_backward"] >= 3 * stats["backward_intervals"] >= 3 * 100
    assert 1 <= stats["derivative_calls_backward"] <= 2
