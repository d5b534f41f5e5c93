"""Continuous-time GT-DDP (Sec. II): against the game Riccati equation, the discrete solver
as dt -> 0, and bad input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import torchdiffeq
from scipy.integrate import solve_ivp

from torch_gtddp import Problem, SolverOptions, Status, solve
from torch_gtddp.continuous import method as continuous
from torch_gtddp.continuous.forward import policy_rollout, rollout
from torch_gtddp.continuous.integration import _Field, _integrate
from torch_gtddp.continuous.stages import StageCache
from torch_gtddp.continuous.value_odes import value_path
from torch_gtddp.models.pendulum import pendulum_problem

DT = torch.float64


# ---------------------------------------------------------------------------------------
# A continuous LQ zero-sum game against the game Riccati differential equation.
#
# With L = x'Qx + u'R_u u - v'R_v v, phi = x'Q_f x and dx/dt = Ax + B_u u + B_v v, the value
# is V(x, t) = x'P(t)x: minimising and maximising x'Qx + u'R_u u - v'R_v v + 2x'P(Ax + B_u u
# + B_v v) gives u = -R_u^-1 B_u'P x, v = R_v^-1 B_v'P x and
#     -dP/dt = A'P + PA + Q - P (B_u R_u^-1 B_u' - B_v R_v^-1 B_v') P,   P(t_f) = Q_f,
# so V_xx = 2P, V_x = 2P x, K_u = -R_u^-1 B_u'P and K_v = R_v^-1 B_v'P.
# ---------------------------------------------------------------------------------------

n, m_u, m_v, T_F = 4, 2, 2, 1.0


class _LQGame:
    def __init__(self, seed: int = 7):
        rng = np.random.default_rng(seed)
        self.A = rng.normal(size=(n, n)) * 0.5
        self.B_u = rng.normal(size=(n, m_u))
        self.B_v = rng.normal(size=(n, m_v)) * 0.5
        self.Q = np.diag(rng.uniform(0.5, 2.0, n))
        self.Q_f = np.diag(rng.uniform(1.0, 3.0, n))
        self.R_u = np.diag(rng.uniform(0.5, 1.0, m_u))
        self.R_v = np.diag(rng.uniform(4.0, 6.0, m_v))  # large enough for a saddle point on [0, 1]
        self.x0 = rng.normal(size=(3, n))
        S = self.B_u @ np.linalg.solve(self.R_u, self.B_u.T) - self.B_v @ np.linalg.solve(self.R_v, self.B_v.T)

        def riccati(t, p):
            P = p.reshape(n, n)
            return -(self.A.T @ P + P @ self.A + self.Q - P @ S @ P).ravel()

        self._P = solve_ivp(
            riccati, (T_F, 0.0), self.Q_f.ravel(), method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True
        )
        assert self._P.success and np.isfinite(self._P.y).all()
        self._x = [
            solve_ivp(
                lambda t, x: (self.A + self.B_u @ self.gains(t)[0] + self.B_v @ self.gains(t)[1]) @ x,
                (0.0, T_F), x0, method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True,
            )
            for x0 in self.x0
        ]

    def P(self, t: float) -> np.ndarray:
        return self._P.sol(t).reshape(n, n)

    def gains(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        P = self.P(t)
        return -np.linalg.solve(self.R_u, self.B_u.T @ P), np.linalg.solve(self.R_v, self.B_v.T @ P)

    def saddle_controls(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The closed-loop saddle-point controls of each member at ``times``: (3, T, m_u), (3, T, m_v)."""
        u = [[self.gains(t)[0] @ traj.sol(t) for t in times] for traj in self._x]
        v = [[self.gains(t)[1] @ traj.sol(t) for t in times] for traj in self._x]
        return np.array(u), np.array(v)

    def problem(self, dt: float) -> Problem:
        A, B_u, B_v, Q, Q_f, R_u, R_v = (torch.tensor(a, dtype=DT) for a in (
            self.A, self.B_u, self.B_v, self.Q, self.Q_f, self.R_u, self.R_v))
        return Problem(
            lambda x, u, v, t: A @ x + B_u @ u + B_v @ v,
            lambda x, u, v, t: x @ Q @ x + u @ R_u @ u - v @ R_v @ v,
            lambda x: x @ Q_f @ x,
            n=n, m_u=m_u, m_v=m_v, t_f=T_F, dt=dt, x0=torch.tensor(self.x0, dtype=DT),
        )


@pytest.fixture(scope="module")
def game() -> _LQGame:
    return _LQGame()


def _relative(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / np.abs(b).max())


# Each integrator's tolerances, and the relative error those leave on this game's value
# (the second-order Rosenbrock's error estimate is less sharp than dopri5's).
ODE_SOLVERS = {"dopri5": dict(rtol=1e-8, atol=1e-10), "rosenbrock23": dict(rtol=1e-7, atol=1e-9)}
VALUE_ERROR = {"dopri5": 1e-6, "rosenbrock23": 1e-5}


@pytest.mark.parametrize("ode_solver", ODE_SOLVERS)
def test_value_odes_integrate_the_game_riccati_equation(game, ode_solver):
    problem = game.problem(dt=0.01)
    options = SolverOptions(method="continuous", ode_solver=ode_solver, **ODE_SOLVERS[ode_solver])
    nominal, nominal_cost = continuous.initial(problem, options)  # zero controls
    values = value_path(problem, nominal, None, options)
    times = problem.times.numpy()
    P = np.stack([game.P(t) for t in times])
    x_bar = nominal.x.numpy()
    error = VALUE_ERROR[ode_solver]
    assert _relative(values.V_xx.numpy(), 2 * P[None]) < error
    assert _relative(values.V_x.numpy(), 2 * np.einsum("kij,bkj->bki", P, x_bar)) < error
    V0 = np.einsum("bi,ij,bj->b", game.x0, game.P(0.0), game.x0)
    assert _relative(values.V[:, 0].numpy(), V0) < error
    # In an LQ game the local model is exact: a full step changes J from the nominal's
    # cost to the saddle value, and E must predict that change.
    assert _relative(values.expected.numpy(), V0 - nominal_cost.numpy()) < error
    assert not values.failed.any()


@pytest.mark.parametrize("forward_pass", ["nonlinear", "linearized"])
def test_one_iteration_from_zero_controls_reaches_the_saddle_point(game, forward_pass):
    options = SolverOptions(method="continuous", gamma=1.0, max_iter=1, forward_pass=forward_pass)
    errors, cost_errors = {}, {}
    for dt in (0.02, 0.01):
        problem = game.problem(dt=dt)
        result = solve(problem, options=options)
        K_u0, K_v0 = game.gains(0.0)
        assert _relative(result.K_u[:, 0].numpy(), K_u0[None]) < 1e-6
        assert _relative(result.K_v[:, 0].numpy(), K_v0[None]) < 1e-6
        V0 = np.einsum("bi,ij,bj->b", game.x0, game.P(0.0), game.x0)
        cost_errors[dt] = _relative(result.cost.numpy(), V0)
        u_ref, v_ref = game.saddle_controls(problem.times.numpy())
        errors[dt] = max(_relative(result.u.numpy(), u_ref), _relative(result.v.numpy(), v_ref))
        assert int(result.clamped_u.sum() + result.clamped_v.sum() + result.no_saddle_knots.sum()) == 0
    # The controls match the Riccati feedback up to the linear interpolation of the gains
    # between grid times: second order in dt. The cost is stationary at the saddle point,
    # so that control error costs only O(dt^4).
    assert errors[0.01] < 1.5e-3, errors
    assert 3.0 < errors[0.02] / errors[0.01] < 5.0, errors
    assert cost_errors[0.01] < 1e-6, cost_errors
    assert cost_errors[0.02] / cost_errors[0.01] > 10, cost_errors


def test_stiff_integrator_takes_the_same_iteration_to_the_saddle_point(game):
    options = SolverOptions(method="continuous", gamma=1.0, max_iter=1, ode_solver="rosenbrock23",
                            **ODE_SOLVERS["rosenbrock23"])
    problem = game.problem(dt=0.01)
    result = solve(problem, options=options)
    K_u0, K_v0 = game.gains(0.0)
    assert _relative(result.K_u[:, 0].numpy(), K_u0[None]) < VALUE_ERROR["rosenbrock23"]
    assert _relative(result.K_v[:, 0].numpy(), K_v0[None]) < VALUE_ERROR["rosenbrock23"]
    V0 = np.einsum("bi,ij,bj->b", game.x0, game.P(0.0), game.x0)
    assert _relative(result.cost.numpy(), V0) < 1e-6
    u_ref, v_ref = game.saddle_controls(problem.times.numpy())
    assert max(_relative(result.u.numpy(), u_ref), _relative(result.v.numpy(), v_ref)) < 1.5e-3


def _conjugate_point_game() -> Problem:
    """dx/dt = u + v, L = x^2 + u^2 - r v^2, no terminal cost: member 0 has r = 5, member 1
    r = 0.2, whose value escapes to infinity at t_f - pi/4 (a conjugate point)."""
    return Problem(
        lambda x, u, v, t, p: u + v,
        lambda x, u, v, t, p: x @ x + u @ u - p[0] * (v @ v),
        lambda x, p: 0.0 * (x @ x),
        n=1, m_u=1, m_v=1, t_f=1.0, dt=0.05, x0=torch.ones(2, 1, dtype=DT),
        params=torch.tensor([[5.0], [0.2]], dtype=DT),
    )


@pytest.mark.outcome
def test_a_member_without_a_saddle_point_fails_alone():
    # dx/dt = u + v, L = x^2 + u^2 - r v^2: -dP/dt = 1 - (1 - 1/r) P^2. For r = 0.2 the value
    # escapes to infinity at t_f - pi/4 (a conjugate point, no saddle point); r = 5 is fine.
    problem = _conjugate_point_game()
    # A low max_state freezes the escaping member early: closing in on the pole takes steps
    # that the whole batch shares.
    options = SolverOptions(method="continuous", gamma=1.0, max_iter=5, tol_control=1e-5, max_state=1e4)
    result = solve(problem, options=options)
    assert result.status[1] is Status.DIVERGED, result.messages
    assert result.status[0] is Status.CONVERGED, result.messages
    one = dict(x0=problem.x0[:1], u_init=problem.u_init[:1], v_init=problem.v_init[:1], params=problem.params[:1])
    alone = solve(dataclasses.replace(problem, **one), options=options)
    torch.testing.assert_close(result.u[0], alone.u[0], rtol=0, atol=1e-6)
    torch.testing.assert_close(result.cost[0], alone.cost[0], rtol=1e-8, atol=0)


# ---------------------------------------------------------------------------------------
# The paper's pendulum game (Sec. V.A.1).
# ---------------------------------------------------------------------------------------

CONTINUOUS = SolverOptions.paper(method="continuous", max_iter=20)  # default tolerances
DISCRETE_DTS = (0.01, 0.005, 0.0025)


@pytest.fixture(scope="module")
def continuous_pendulum():
    return solve(pendulum_problem(dt=0.01), options=CONTINUOUS)


@pytest.fixture(scope="module")
def discrete_pendulums():
    options = SolverOptions.paper(method="discrete", max_iter=50)
    return {dt: solve(pendulum_problem(dt=dt), options=options) for dt in DISCRETE_DTS}


@pytest.mark.outcome
def test_pendulum_converges_within_ten_iterations(continuous_pendulum):
    result = continuous_pendulum
    assert result.status == (Status.CONVERGED,), result.messages
    # gamma = 0.8 shrinks the error about five-fold per iteration, as in the discrete solver:
    # the cost (which the paper's Fig. 2 reads convergence off) has settled to 1e-8 within
    # 10 iterations; the default control-step tolerance 1e-7 takes a few more.
    history = result.cost_history[0]
    assert abs(float(history[10] - history[-1])) <= 1e-8 * abs(float(history[-1]))
    assert int(result.iterations[0]) <= 16
    assert result.u.shape == (1, 101, 1) and result.x.shape == (1, 101, 2)
    # Both players push the same torque channel: H_u = H_v = 0 gives R_u u = -R_v v.
    torch.testing.assert_close(result.v, -(0.01 / 1.0) * result.u, rtol=0, atol=1e-7)
    assert abs(float(result.x[0, -1, 0])) < 0.5  # swung up near theta = 0
    assert int(result.no_saddle_knots[0]) == 0 and int(result.clamped_v[0]) == 0
    nfe_b, nfe_f = result.stats["nfe_backward"], result.stats["nfe_forward"]
    assert len(nfe_b) == len(nfe_f) == int(result.iterations[0])
    assert min(nfe_b) >= 6 * 100 and min(nfe_f) >= 6 * 100  # dopri5 steps end on every grid time
    # The stage cache serves most evaluations from a few vmapped derivative calls.
    assert max(c / e for c, e in zip(result.stats["derivative_calls_backward"], nfe_b)) < 0.1


@pytest.mark.outcome
def test_discrete_value_approaches_the_continuous_one_at_first_order(continuous_pendulum, discrete_pendulums):
    J_c = float(continuous_pendulum.cost[0])
    for result in discrete_pendulums.values():
        assert result.status == (Status.CONVERGED,), result.messages
    errors = [float(discrete_pendulums[dt].cost[0]) - J_c for dt in DISCRETE_DTS]
    assert errors[0] > errors[1] > errors[2] > 0, errors  # monotonically, from above
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(1.7 < r < 2.3 for r in ratios), (errors, ratios)


def test_discrete_and_continuous_controls_agree_within_the_discretisation_error(
    continuous_pendulum, discrete_pendulums
):
    # Compare at the continuous grid's times t = 0, 0.01, ..., 0.99; the discrete error at
    # dt = 0.0025 is estimated by its first-order Richardson difference to dt = 0.005.
    fine, coarse = discrete_pendulums[0.0025], discrete_pendulums[0.005]
    for name in ("u", "v", "x"):
        c = getattr(continuous_pendulum, name)[0, :100]
        d_fine = getattr(fine, name)[0, ::4][:100]
        d_coarse = getattr(coarse, name)[0, ::2][:100]
        discretisation = float((d_coarse - d_fine).abs().max())
        assert float((d_fine - c).abs().max()) <= 1.5 * discretisation, name
        assert discretisation < 0.05 * float(c.abs().max()), name


# ---------------------------------------------------------------------------------------
# The stage cache against torchdiffeq's own stage times.
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("reverse", [True, False])
def test_stage_cache_foresees_every_dopri5_stage(dtype, reverse):
    times = torch.arange(51, dtype=dtype) * 0.01
    asked = []

    def evaluate(t):  # (P,) -> ((B, P),): the time itself, so that a wrong hit would show
        asked.append(t.numel())
        return (t.expand(2, -1),)

    cache = StageCache(evaluate, times, dtype, reverse=reverse)

    def rates(t, y):
        (value,) = cache(t)
        assert torch.equal(value, t.expand(2))
        return -(1.0 + 5.0 * t) * y

    tolerances = dict(rtol=1e-8, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-7)
    field = _Field(rates, torch.ones(2, 3, dtype=dtype), 1e8, cache=cache)
    y = _integrate(field, times, SolverOptions(method="continuous", **tolerances), reverse=reverse)
    G = times + 2.5 * times**2  # dy/dt = -G'(t) y
    exact = torch.exp(G[-1] - G) if reverse else torch.exp(-G)
    torch.testing.assert_close(y[:, 0, 0], exact, rtol=1e-4, atol=0)
    # Only the first evaluation and the first interval's initial-step probe are not foreseen;
    # the other > 300 evaluations come out of a few calls (one per block, one per step
    # attempt that does not span its whole interval).
    assert field.nfe > 6 * 50
    # stages.py replays torchdiffeq's private step arithmetic: if a torchdiffeq release
    # changes it, the replay stops foreseeing the stages, and this says so.
    foreseen = asked.count(1) <= 2 and len(asked) < field.nfe / 20
    assert foreseen, (
        f"torchdiffeq {torchdiffeq.__version__}'s dopri5 evaluates at times that "
        f"torch_gtddp/continuous/stages.py does not predict: {len(asked)} calls for {field.nfe} "
        f"evaluations, {asked.count(1)} unforeseen; update stage_times to its arithmetic"
    )


# ---------------------------------------------------------------------------------------
# Bad input.
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("block", ["L_uu", "L_vv"])
def test_curvature_that_turns_indefinite_along_the_trajectory_is_rejected(block):
    # A double integrator moving at unit speed: p(t) = t. The weight (1 - p) keeps the
    # problem valid at t = 0 (the Problem constructor's check) but flips sign at t = 1.
    def running_cost(x, u, v, t):
        weight = 1.0 - x[0]
        if block == "L_uu":
            return x @ x + weight * (u @ u) - v @ v
        return x @ x + u @ u - weight * (v @ v)

    problem = Problem(
        lambda x, u, v, t: torch.stack([x[1], (u + v)[0]]),
        running_cost,
        lambda x: x @ x,
        n=2, m_u=1, m_v=1, t_f=2.0, dt=0.05, x0=torch.tensor([0.0, 1.0], dtype=DT),
    )
    with pytest.raises(ValueError, match=rf"running_cost: expected {block} .* at t = 1[ .]"):
        solve(problem, options=SolverOptions(method="continuous"))


@pytest.mark.outcome
def test_warm_start_from_the_discrete_solution_reaches_the_continuous_one(continuous_pendulum, discrete_pendulums):
    warm = solve(pendulum_problem(dt=0.01), options=CONTINUOUS, warm_start=discrete_pendulums[0.01])
    assert warm.status == (Status.CONVERGED,), warm.messages
    assert warm.u.shape == (1, 101, 1)
    torch.testing.assert_close(warm.cost, continuous_pendulum.cost, rtol=1e-8, atol=0)
    # The discrete optimum is within O(dt) of the continuous one: a far better first nominal.
    optimum = continuous_pendulum.cost
    first_gap = (warm.cost_history[:, 0] - optimum) / (continuous_pendulum.cost_history[:, 0] - optimum)
    assert float(first_gap) < 0.05
    assert int(warm.iterations[0]) < int(continuous_pendulum.iterations[0])


# ---------------------------------------------------------------------------------------
# Regularisation in the value ODEs: L_uu + mu_u I and L_vv - mu_v I.
# With L = x'Qx + u'R_u u - v'R_v v, L_uu = 2 R_u, so the damped game is the LQ game with
# R_u + mu_u/2 I and R_v + mu_v/2 I, whose Riccati equation is solved here independently.
# ---------------------------------------------------------------------------------------


def _regularised_riccati(game: _LQGame, mu_u: float, mu_v: float):
    R_u, R_v = game.R_u + 0.5 * mu_u * np.eye(m_u), game.R_v + 0.5 * mu_v * np.eye(m_v)
    S = game.B_u @ np.linalg.solve(R_u, game.B_u.T) - game.B_v @ np.linalg.solve(R_v, game.B_v.T)

    def riccati(t, p):
        P = p.reshape(n, n)
        return -(game.A.T @ P + P @ game.A + game.Q - P @ S @ P).ravel()

    solution = solve_ivp(riccati, (T_F, 0.0), game.Q_f.ravel(), method="DOP853", rtol=1e-12, atol=1e-14,
                         dense_output=True)
    return lambda t: solution.sol(t).reshape(n, n), R_u


def test_damping_in_the_value_odes_solves_the_regularised_game(game):
    problem = game.problem(dt=0.01)
    options = SolverOptions(method="continuous")
    nominal, _ = continuous.initial(problem, options)
    plain = continuous.backward(problem, nominal, None, options)
    zero = torch.zeros(3, dtype=DT)
    undamped = continuous.backward(problem, nominal, None, options, damping=(zero, zero))
    for name in ("l", "K", "expected_change"):
        torch.testing.assert_close(getattr(undamped, name), getattr(plain, name), rtol=0, atol=1e-10)

    mu_u, mu_v = torch.tensor([0.0, 0.6, 1.5], dtype=DT), torch.tensor([0.0, 2.0, 0.5], dtype=DT)
    damped = continuous.backward(problem, nominal, None, options, damping=(mu_u, mu_v))
    values = value_path(problem, nominal, None, options, damping=(mu_u, mu_v))
    times = problem.times.numpy()
    for b in range(3):
        P, R_u = _regularised_riccati(game, float(mu_u[b]), float(mu_v[b]))
        P_t = np.stack([P(t) for t in times])
        assert _relative(values.V_xx[b].numpy(), 2 * P_t) < 1e-6
        K_u = np.stack([-np.linalg.solve(R_u, game.B_u.T @ P(t)) for t in times])
        assert _relative(damped.K[b, :, :m_u].numpy(), K_u) < 1e-6
    # A damped member is a different game: its gains differ from the undamped ones.
    assert _relative(damped.K[1].numpy(), plain.K[1].numpy()) > 1e-2


@pytest.mark.outcome
def test_backtracking_accepts_full_steps_on_the_lq_game_and_the_pendulum(game, continuous_pendulum):
    lq = solve(game.problem(dt=0.01), options=SolverOptions(method="continuous", gamma=1.0,
                                                             step_rule="backtracking", max_iter=3))
    assert lq.stats["gamma_mean"][0] == 1.0
    pendulum = solve(pendulum_problem(dt=0.01), options=SolverOptions(
        method="continuous", gamma=1.0, step_rule="backtracking", regularization="adaptive"))
    assert pendulum.status == (Status.CONVERGED,)
    assert all(g == 1.0 for g in pendulum.stats["gamma_mean"])
    # The paper's fixed gamma = 0.8 reaches the same saddle point, in more iterations.
    paper = continuous_pendulum
    assert float(pendulum.cost[0]) == pytest.approx(float(paper.cost[0]), rel=1e-6)
    assert int(pendulum.iterations[0]) < int(paper.iterations[0])


@pytest.mark.outcome
def test_adaptive_regularisation_damps_a_conjugate_point_away_and_says_so():
    # The game of `test_a_member_without_a_saddle_point_fails_alone`, r = 0.2: its value
    # escapes at t_f - pi/4. Damped (L_uu = 2 + mu_u, L_vv = -2 r - mu_v), with V = p x^2,
    # -dp/dt = 1 - a p^2, a = 1/(1 + mu_u/2) - 1/(r + mu_v/2), p(t_f) = 0: for a < 0,
    # p(0) = tan(sqrt(-a) t_f) / sqrt(-a), finite while sqrt(-a) t_f < pi/2; for a > 0, tanh.
    problem = _conjugate_point_game()
    options = SolverOptions(method="continuous", gamma=1.0, max_iter=5, tol_control=1e-5, max_state=1e4,
                            step_rule="backtracking", regularization="adaptive")
    result = solve(problem, options=options)
    assert result.status[0] is Status.CONVERGED and result.stats["mu_v"][0] == 0.0, result.messages
    assert result.status[1] is Status.NO_SADDLE_POINT and "conjugate point" in result.messages[1]
    mu_u, mu_v = result.stats["mu_u"][1], result.stats["mu_v"][1]
    assert mu_v > 0
    a = 1 / (1 + mu_u / 2) - 1 / (0.2 + max(mu_u, mu_v) / 2)  # the maximiser at least as damped
    assert a > -((math.pi / 2) ** 2)  # the damped game has no conjugate point on [0, t_f]
    p0 = math.tan(math.sqrt(-a)) / math.sqrt(-a) if a < 0 else math.tanh(math.sqrt(a)) / math.sqrt(a)
    # The returned gain is the damped game's saddle point u = -p x / (1 + mu_u/2) at t = 0.
    assert float(result.K_u[1, 0, 0, 0]) == pytest.approx(-p0 / (1 + mu_u / 2), rel=1e-4)
    assert torch.isfinite(result.cost).all() and torch.isfinite(result.K_v).all()


def test_the_continuous_method_damps_the_maximiser_at_least_as_much_as_the_minimiser(game):
    problem = game.problem(dt=0.05)
    options = SolverOptions(method="continuous")
    nominal, _ = continuous.initial(problem, options)
    mu_u, mu_v = torch.tensor([0.0, 0.6, 1.5], dtype=DT), torch.tensor([0.0, 2.0, 0.5], dtype=DT)
    through_method = continuous.ContinuousMethod.backward(problem, nominal, None, options, (mu_u, mu_v))
    floor = continuous.backward(problem, nominal, None, options, damping=(mu_u, torch.maximum(mu_u, mu_v)))
    as_given = continuous.backward(problem, nominal, None, options, damping=(mu_u, mu_v))
    for name in ("l", "K", "expected_change"):
        torch.testing.assert_close(getattr(through_method, name), getattr(floor, name), rtol=0, atol=0)
    # Members 0 and 1 already have mu_v >= mu_u (equal to the shared step's tolerance: the
    # batch shares dopri5's step); member 2 gets mu_v = 1.5, not 0.5.
    torch.testing.assert_close(through_method.K[:2], as_given.K[:2], rtol=1e-6, atol=1e-8)
    assert (through_method.K[2] - as_given.K[2]).abs().max() > 1e-3


def test_the_forward_pass_leaves_the_nominal_its_own_controls_fly():
    # The closed loop's states are not what the linear interpolant of its control samples
    # flies (the law is not linear between grid times): on the pendulum they differ by
    # 0.04 rad. The nominal the forward pass returns, and its cost, are those controls' own
    # flight, here against a rollout 1e4 times tighter.
    problem = pendulum_problem(batch=2)
    options = SolverOptions(method="continuous")
    nominal, _ = continuous.initial(problem, options)
    policy = continuous.backward(problem, nominal, problem.params, options)
    flown, _, _ = policy_rollout(problem, nominal, policy, problem.params, options)
    new, cost = continuous.forward(problem, nominal, policy, problem.params, options)
    tight = dataclasses.replace(options, rtol=1e-12, atol=1e-14)
    reference, reference_cost, _ = rollout(problem, problem.x0, new.u, new.v, problem.params, tight)
    torch.testing.assert_close(new.x, reference.x, rtol=0, atol=1e-6)
    torch.testing.assert_close(cost, reference_cost, rtol=1e-7, atol=0)
    assert torch.equal(new.u, flown.u) and torch.equal(new.v, flown.v)
    assert float((flown.x - reference.x).abs().max()) > 1e-2
