"""The receding-horizon game falls back to the DDP step where its horizon game has no saddle point."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg
import torch

from torch_gtddp import SolverOptions
from torch_gtddp.flight.runner import fly
from torch_gtddp.flight.truths import TorchTruth
from torch_gtddp.models.costs import QuadraticTerminalCost
from torch_gtddp.mpc import AnyTime, MPCController, MPCOptions, Task

F64 = torch.float64
DT, N = 0.05, 20  # a 1 s horizon
XI = 1e-8  # Remark 2's constants (SolverOptions' defaults)
PUSH = 0.3  # an unmodelled constant force on the plant, so that the measured states leave the plans


class Force(torch.nn.Module):
    """A unit mass, x = [position, velocity], pushed by both players' forces."""

    def forward(self, x, u, v, t):
        return torch.stack([x[..., 1], u.sum(-1) + v.sum(-1)], dim=-1)


class WeakMaximiser(torch.nn.Module):
    """x'Qx + 0.1 u^2 - r_v v^2, with r_v = 3 (a saddle point) except 1e-5 where ``weak`` (t, x) is
    True: there the maximiser's curvature no longer outweighs B_v' V_xx B_v and the game has none."""

    def __init__(self, weak):
        super().__init__()
        self.weak = weak

    def forward(self, x, u, v, t):
        r_v = torch.where(self.weak(t, x), x.new_tensor(1e-5), x.new_tensor(3.0))
        return x[0] ** 2 + 0.1 * x[1] ** 2 + 0.1 * u[0] ** 2 - r_v * v[0] ** 2


def _matrices():
    """The Euler step (A, b), the stage cost's Hessian blocks times dt (Q, R_u), and P, the stationary
    value of DDP (the maximiser removed): the horizons' terminal Hessian, so that DDP's gain is the
    same at every knot."""
    A = np.eye(2) + DT * np.array([[0.0, 1.0], [0.0, 0.0]])
    b = DT * np.array([[0.0], [1.0]])
    Q, R_u = 2 * np.diag([1.0, 0.1]) * DT, 2 * 0.1 * DT
    return A, b, Q, R_u, scipy.linalg.solve_discrete_are(A, b, Q, np.array([[R_u]]))


def _task(weak) -> Task:
    P = _matrices()[-1]
    terminal = AnyTime(QuadraticTerminalCost(torch.tensor(P / 2, dtype=F64), torch.zeros(2, dtype=F64)))
    return Task(Force(), WeakMaximiser(weak), terminal, n=2, m_u=1, m_v=1, dt=DT)


def _game_window(r_v: list[float]) -> tuple[int, np.ndarray]:
    """The discrete LQ game's Riccati recursion over one horizon whose knots have the maximiser weights
    ``r_v`` (N,), Theta_vv clamped to -xi as Remark 2 does: the knots without a saddle point (Theta_vv
    not negative) and the minimiser's first gain K_u (1, 2)."""
    A, b, Q, R_u, V = _matrices()
    B = np.hstack([b, b])
    knots = 0
    for k in reversed(range(N)):
        H_xx, H_cx = Q + A.T @ V @ A, B.T @ V @ A
        H_cc = np.diag([R_u, -2 * r_v[k] * DT]) + B.T @ V @ B
        if -H_cc[1, 1] <= 0:
            knots += 1
        H_cc[1, 1] = min(H_cc[1, 1], -XI)
        K = -np.linalg.solve(H_cc, H_cx)
        V = H_xx + H_cx.T @ K
        V = (V + V.T) / 2
    return knots, K[:1]


def _ddp_gain() -> np.ndarray:
    """DDP's gain K (1, 2), u = K x: the LQR of the horizon without the maximiser."""
    A, b, Q, R_u, P = _matrices()
    return -np.linalg.solve(R_u + b.T @ P @ b, b.T @ P @ A)


def _plant() -> TorchTruth:
    def rates(s, command, exogenous, t):
        return torch.stack([s[:, 1], command[:, 0] + PUSH], dim=-1)

    return TorchTruth(rates, integrator="euler", name="pushed unit mass")


SOLVER = SolverOptions(gamma=1.0, integrator="euler", max_iter=10, step_rule="backtracking", tol_expected=1e-14)
# The maximiser is weak over t in [1.5, 2.5] (the bounds half a knot off, clear of the knot times).
WEAK_FROM, WEAK_UNTIL = 1.525, 2.525


@pytest.mark.parametrize("how", ["numba", "torch", "solve"])
def test_steps_whose_horizon_game_has_no_saddle_point_fly_the_ddp_step(how):
    # A linear-quadratic game: one real-time iteration is exact (a Newton step), and so is
    # the solve, so each step's control is the Riccati solution of its horizon from the
    # measured state: the game's saddle-point policy while every knot of the horizon has a
    # saddle point, the LQR of the same horizon with the maximiser removed once some knot
    # has none. Which horizons those are follows from the knot times alone.
    # Three seconds: the steps from 0.5 s to 2.5 s meet the weak knots, those before and after do not.
    task = _task(lambda t, x: (t >= WEAK_FROM) & (t < WEAK_UNTIL))
    solver = dataclasses.replace(SOLVER, regularization="remark2")
    if how == "solve":
        options = MPCOptions(horizon=N * DT, estimator=None, solver=solver, iterations=None, first_iterations=None)
    else:
        options = MPCOptions(horizon=N * DT, estimator=None, solver=solver, kernel=how, first_iterations=1)
    x0 = torch.tensor([[1.0, -0.5], [-0.3, 0.2]], dtype=F64)
    flight = fly(MPCController(task, options, runs=2), _plant(), x0, duration=3.0, rate=1 / DT)

    steps = flight.command.shape[1]
    windows = [_game_window([1e-5 if WEAK_FROM <= (s + k) * DT < WEAK_UNTIL else 3.0 for k in range(N)])
               for s in range(steps)]
    no_saddle = torch.tensor([knots > 0 for knots, _ in windows])
    gains = [_ddp_gain() if knots else K_game for knots, K_game in windows]
    assert 0 < int(no_saddle.sum()) < steps and not no_saddle[0] and not no_saddle[-1]

    assert not flight.crashed.any()
    assert flight.stats["failures"] == [0, 0]
    assert flight.stats["fallbacks"] == [int(no_saddle.sum())] * 2
    assert torch.equal(flight.stats["fallback_steps"], no_saddle.expand(2, steps))
    x = flight.x[:, :-1].numpy()
    expected = torch.from_numpy(np.einsum("sij,rsj->rsi", np.stack(gains), x))
    tol = dict(rtol=1e-9, atol=1e-10) if how != "solve" else dict(rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(flight.command, expected, **tol)
    # What Remark 2's clamped game would fly there is far from the DDP step.
    clamped = torch.from_numpy(np.einsum("sij,rsj->rsi", np.stack([K for _, K in windows]), x))
    assert float((clamped - expected)[:, no_saddle].abs().max()) > 0.1


@pytest.mark.parametrize("kernel", ["numba", "torch"])
def test_runs_with_a_saddle_point_are_unchanged_bit_for_bit_when_another_run_falls_back(kernel):
    # The maximiser is weak beyond position 1.5: run 1 starts there (and falls back, at the first
    # solve by `solve` as well as in the real-time iterations that follow), run 0 never gets there.
    task = _task(lambda t, x: x[0] > 1.5)
    options = MPCOptions(horizon=N * DT, estimator=None, solver=dataclasses.replace(SOLVER, regularization="remark2"),
                         kernel=kernel)
    starts = torch.tensor([[-0.5, 0.2], [3.0, 0.0]], dtype=F64)
    both = fly(MPCController(task, options, runs=2), _plant(), starts, duration=2.0, rate=1 / DT)
    alone = fly(MPCController(task, options, runs=1), _plant(), starts[:1], duration=2.0, rate=1 / DT)

    assert not both.crashed.any() and both.stats["failures"] == [0, 0]
    assert both.stats["fallbacks"][0] == 0 and both.stats["fallbacks"][1] > 0
    assert bool(both.stats["fallback_steps"][1, 0])  # the first solve's
    first = float((_ddp_gain() @ starts[1].numpy())[0])
    assert float(both.command[1, 0, 0]) == pytest.approx(first, rel=1e-7)
    for name in ("x", "command"):
        assert torch.equal(getattr(both, name)[:1], getattr(alone, name)), name
    assert torch.equal(both.stats["planned_v"][:1], alone.stats["planned_v"])
