"""Smooth control limits in continuous time: u_bounds / v_bounds through the squash u = s(w).

The pendulum game (paper eq. 42) on a short horizon, with torque boxes that bind: the flown
inputs stay in the box at every integrator stage, a wide box gives the unbounded solution, and
the discrete method's box solutions approach the continuous one as dt shrinks.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp
from torch._C._functorch import is_functorch_wrapped_tensor

from torch_gtddp import Problem, SolverOptions, solve
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem

U_MAX, V_MAX = 5.0, 0.5  # the free game's u reaches 27: with u held, the maximiser's v binds too
T_F, DT = 0.5, 0.05
CONTINUOUS = SolverOptions(method="continuous", max_iter=30, rtol=1e-6, atol=1e-8)


class RecordingPendulum(PendulumDynamics):
    """The pendulum, keeping every (u, v) it is evaluated at outside autodiff: the inputs the
    integrators fly, at every stage of every rollout."""

    def __init__(self) -> None:
        super().__init__()
        self.flown: list[torch.Tensor] = []

    def forward(self, x, u, v, t):
        if not is_functorch_wrapped_tensor(u):
            self.flown.append(torch.cat([u, v], dim=-1).detach().reshape(-1, 2).clone())
        return super().forward(x, u, v, t)


def _game(dt: float = DT, **changes) -> Problem:
    return dataclasses.replace(pendulum_problem(dt=dt, t_f=T_F), **changes)


@pytest.fixture(scope="module")
def bounded():
    """The boxed game solved in continuous time, with the inputs its rollouts flew."""
    dynamics = RecordingPendulum()
    problem = _game(dynamics=dynamics, u_bounds=(-U_MAX, U_MAX), v_bounds=(-V_MAX, V_MAX))
    dynamics.flown.clear()  # the Problem's own checks called it once at the initial controls
    return problem, solve(problem, options=CONTINUOUS), torch.cat(dynamics.flown)


def test_bounded_inputs_stay_in_the_box_at_every_grid_time_and_integrator_stage(bounded):
    problem, result, flown = bounded
    assert result.u.shape == (1, problem.num_steps + 1, 1)
    for controls, bound in ((result.u, U_MAX), (result.v, V_MAX), (flown[:, :1], U_MAX), (flown[:, 1:], V_MAX)):
        assert controls.abs().max() < bound
        # The box binds: somewhere the input is within 2 % of its bound (the free game's are far beyond).
        assert controls.abs().max() > 0.98 * bound
    assert flown.shape[0] > 100 * problem.num_steps  # every stage of every rollout, not the grid alone


def test_the_trajectory_is_what_the_squashed_inputs_fly(bounded):
    # Independently of the solver's integrators: the pendulum under u(t) = s(w(t)), w piecewise
    # linear through s^-1 of the returned grid inputs, integrated by scipy, gives the returned states.
    problem, result, _ = bounded
    times = problem.times.numpy()
    w = [bound * np.arctanh(c[0, :, 0].numpy() / bound) for c, bound in ((result.u, U_MAX), (result.v, V_MAX))]
    pendulum = PendulumDynamics()

    def rates(t, x):
        u, v = (bound * np.tanh(np.interp(t, times, wi) / bound) for wi, bound in zip(w, (U_MAX, V_MAX)))
        as_tensor = lambda a: torch.tensor([a], dtype=torch.float64)  # noqa: E731
        return pendulum(torch.tensor(x), as_tensor(u), as_tensor(v), None).numpy()

    flight = solve_ivp(rates, (0.0, T_F), result.x[0, 0].numpy(), t_eval=times, rtol=1e-10, atol=1e-12,
                       method="DOP853")
    np.testing.assert_allclose(flight.y.T, result.x[0].numpy(), atol=1e-5)


def test_gains_are_in_the_users_inputs_and_vanish_where_the_box_holds(bounded):
    # Where the input sits at its bound, a small state error does not move it (the box holds
    # it): the discrete box solver's gains are zero there, and so must the returned K_u be,
    # K_u = s'(w) K_w, while they act where the input is free.
    problem, result, _ = bounded
    for controls, K, bound in ((result.u, result.K_u, U_MAX), (result.v, result.K_v, V_MAX)):
        size = K[0].flatten(1).abs().amax(dim=1)  # (N+1,)
        held, free = controls[0, :, 0].abs() > 0.98 * bound, controls[0, :, 0].abs() < 0.9 * bound
        assert held.any() and free[:-1].any()
        # s' <= 0.04 where |u| > 0.98 r: unmapped gains K_w = K_u / s' would be 25x these.
        assert size[held].max() < 0.05 * size[free].max()


def test_a_wide_box_gives_the_unbounded_solution():
    # s(w) = w - (w - c)^3 / (3 r^2) + ..., so a box of half-width r moves a solution whose
    # inputs reach |u| <= 28 by O((28 / r)^2) relative: 1e-5 for r = 1e4, and J, stationary
    # there, by its square; the wall, 3 half-widths out, is flat to 1e-7 of its stiffness here.
    free = solve(_game(), options=CONTINUOUS)
    wide = solve(_game(u_bounds=(-1e4, 1e4), v_bounds=(-1e4, 1e4)), options=CONTINUOUS)
    assert free.u.abs().max() > 10  # the free game's torque: this box is wide, not just loose
    torch.testing.assert_close(wide.cost, free.cost, rtol=1e-6, atol=0)
    torch.testing.assert_close(wide.u, free.u, rtol=0, atol=1e-3 * float(free.u.abs().max()))
    torch.testing.assert_close(wide.K_u, free.K_u, rtol=0, atol=1e-3 * float(free.K_u.abs().max()))


def test_the_discrete_box_solutions_approach_the_continuous_one_as_dt_shrinks(bounded):
    # The discrete method (Euler steps, inputs held over each step) is O(dt) from the
    # continuous game; the squash leaves the continuous solution within 0.2 % of the bound,
    # which changes J by far less than the discrete method's error at these steps.
    problem, result, _ = bounded
    gaps = []
    for dt in (0.05, 0.025, 0.0125):
        discrete = solve(_game(dt, u_bounds=(-U_MAX, U_MAX), v_bounds=(-V_MAX, V_MAX)),
                         options=SolverOptions(max_iter=50))
        gaps.append(float(discrete.cost - result.cost))
    assert abs(gaps[1]) < 0.7 * abs(gaps[0]) and abs(gaps[2]) < 0.7 * abs(gaps[1])
    # First order: the error at dt/2 is half that at dt, so 2 J(dt/2) - J(dt) is second order.
    extrapolated = 2 * gaps[2] - gaps[1]
    assert abs(extrapolated) < 0.3 * abs(gaps[2])


def test_a_saturated_start_still_solves(bounded):
    # The minimiser starts at its bound at every grid time (s^-1 is infinite there: it starts
    # 98.7 % of the way). Through the squash the exact L_ww = s'^2 L_uu + s'' L_u is negative
    # there (the initial curvature check would refuse it): the solver's model must still be
    # definite, and reach the same saddle point, J stationary there.
    problem, result, _ = bounded
    start = dataclasses.replace(problem, dynamics=PendulumDynamics(), u_init=torch.full_like(problem.u_init, -U_MAX))
    saturated = solve(start, options=CONTINUOUS)
    torch.testing.assert_close(saturated.cost, result.cost, rtol=1e-6, atol=0)
    torch.testing.assert_close(saturated.u, result.u, rtol=0, atol=1e-3 * U_MAX)


def test_bad_boxes_are_refused_by_name():
    with pytest.raises(ValueError, match="u_bounds: expected lo <= hi"):
        _game(u_bounds=(1.0, -1.0))
    for box, name, match in (((0.0, 0.0), "u_bounds", "lo < hi"), ((-1.0, float("inf")), "u_bounds", "both ends"),
                             ((-float("inf"), 0.5), "v_bounds", "both ends")):
        with pytest.raises(ValueError, match=f"{name}: method='continuous' .*{match}"):
            solve(_game(**{name: box}), options=CONTINUOUS)
