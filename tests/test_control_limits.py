"""Control limits for both players: the box game of one knot, control-limited DDP
and GT-DDP, the flip in rotor-speed coordinates with the vehicle's limits.

References are independent of the code under test: every active set of a small box game
enumerated and checked against the KKT conditions, a scalar one-step problem's clamped
closed form, the unbounded solver, and the rotor speeds of the returned trajectory.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch

from torch_gtddp import SolveResult, SolverOptions, solve
from torch_gtddp.core.box import box_saddle_point
from torch_gtddp.core.problem import Problem
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.models.quadrotor import MOTOR_SPEEDS
from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem

F64 = torch.float64


def _enumerated_saddle(H, g, Hx, lo, hi, m_u):
    """The box game's saddle point by trying every assignment (lower, upper, free) of each
    control, numpy, one member: the one whose solution satisfies the KKT conditions."""
    m = len(g)
    sign = np.where(np.arange(m) < m_u, 1.0, -1.0)
    found = []
    for assignment in itertools.product((0, 1, 2), repeat=m):
        a = np.array(assignment)
        if np.any((a == 0) & ~np.isfinite(lo)) or np.any((a == 1) & ~np.isfinite(hi)):
            continue
        c = np.where(a == 0, lo, np.where(a == 1, hi, 0.0))
        free = a == 2
        c[free] = np.linalg.solve(H[np.ix_(free, free)], -(g[free] + H[np.ix_(free, ~free)] @ c[~free]))
        F = sign * (H @ c + g)
        tol = 1e-9 * (1 + np.abs(F).max())
        inside = np.all(c >= lo - 1e-12) and np.all(c <= hi + 1e-12)
        ok = np.all(np.where(a == 0, F >= -tol, np.where(a == 1, F <= tol, np.abs(F) <= tol)))
        if inside and ok:
            K = np.zeros((m, Hx.shape[1]))
            K[free] = -np.linalg.solve(H[np.ix_(free, free)], Hx[free])
            found.append((c, K, ~free))
    assert found, "no assignment satisfies the KKT conditions"
    return found[0]


@pytest.mark.outcome
@pytest.mark.parametrize("coupling", [0.3, 30.0])
def test_box_game_of_one_knot_matches_enumerated_kkt_solution(coupling):
    # Strong coupling (30) makes the active-set iterations cycle on many members: the
    # interior-point restart must still land on the exact saddle point.
    B, m_u, m_v, n = 60, 2, 2, 3
    m = m_u + m_v
    A = torch.randn(B, m_u, m_u, dtype=F64)
    C = torch.randn(B, m_v, m_v, dtype=F64)
    H_uv = coupling * torch.randn(B, m_u, m_v, dtype=F64)
    H = torch.cat([torch.cat([A @ A.mT + 0.1 * torch.eye(m_u, dtype=F64), H_uv], -1),
                   torch.cat([H_uv.mT, -(C @ C.mT + 0.1 * torch.eye(m_v, dtype=F64))], -1)], -2)
    g = 3 * torch.randn(B, m, dtype=F64)
    Hx = torch.randn(B, m, n, dtype=F64)
    lo, hi = -torch.rand(B, m, dtype=F64), torch.rand(B, m, dtype=F64)
    lo[::3, 0] = -math.inf  # one-sided and pinned controls too
    hi[1::3, 3] = math.inf
    lo[2::5, 1] = hi[2::5, 1] = 0.0
    l, K, dV, active, solved = box_saddle_point(H, g, Hx, lo, hi, m_u)
    assert solved.all()
    for b in range(B):
        c_ref, K_ref, active_ref = _enumerated_saddle(*(t[b].numpy() for t in (H, g, Hx, lo, hi)), m_u)
        np.testing.assert_allclose(l[b].numpy(), c_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(K[b].numpy(), K_ref, rtol=1e-8, atol=1e-9)
        # The active sets agree except at a degenerate tie: a control on its bound whose
        # multiplier is zero, which either set describes.
        mismatch = active[b].numpy() != active_ref
        on_bound = np.isclose(c_ref, lo[b].numpy(), atol=1e-9) | np.isclose(c_ref, hi[b].numpy(), atol=1e-9)
        assert not (mismatch & ~on_bound).any(), (b, active[b], active_ref)
        q = float(g[b] @ l[b] + 0.5 * l[b] @ H[b] @ l[b])
        assert dV[b].item() == pytest.approx(q, rel=1e-10, abs=1e-12)


def test_box_game_is_a_saddle_point_against_scipy():
    # One knot, min over u of (max over v in its box): scipy's bounded solvers, nested.
    scipy_optimize = pytest.importorskip("scipy.optimize")
    H = torch.tensor([[2.0, 0.5, 1.5, 0.0], [0.5, 1.0, 0.0, 1.0], [1.5, 0.0, -1.0, 0.2], [0.0, 1.0, 0.2, -0.5]],
                     dtype=F64)
    g = torch.tensor([1.0, -2.0, 0.5, 0.3], dtype=F64)
    lo = torch.tensor([-0.3, -0.4, -0.2, -0.1], dtype=F64)
    hi = torch.tensor([0.3, 0.4, 0.2, 0.1], dtype=F64)
    l, _, _, _, solved = box_saddle_point(H[None], g[None], torch.zeros(1, 4, 1, dtype=F64), lo[None], hi[None], 2)
    Hn, gn, lon, hin = (t.numpy() for t in (H, g, lo, hi))

    def game(c):
        return gn @ c + 0.5 * c @ Hn @ c

    def inner(u):
        result = scipy_optimize.minimize(lambda v: -game(np.r_[u, v]), np.zeros(2), method="L-BFGS-B",
                                         bounds=list(zip(lon[2:], hin[2:])), options=dict(ftol=1e-15, gtol=1e-12))
        return -result.fun, result.x

    outer = scipy_optimize.minimize(lambda u: inner(u)[0], np.zeros(2), method="L-BFGS-B",
                                    bounds=list(zip(lon[:2], hin[:2])), options=dict(ftol=1e-15, gtol=1e-10))
    assert solved.all()
    np.testing.assert_allclose(l[0, :2].numpy(), outer.x, atol=1e-5)
    np.testing.assert_allclose(l[0, 2:].numpy(), inner(outer.x)[1], atol=1e-5)


def _scalar_problem(bounds=None, x0=(1.0,), N=1):
    """x' = x + dt u, J = sum r u^2 dt / 2 + q x_N^2 / 2: DDP (m_v = 0)."""
    q, r, dt = 10.0, 0.5, 0.1
    return Problem(
        dynamics=lambda x, u, v, t: u,
        running_cost=lambda x, u, v, t: 0.5 * r * (u * u).sum(),
        terminal_cost=lambda x: 0.5 * q * (x * x).sum(),
        n=1, m_u=1, m_v=0, t_f=N * dt, dt=dt, x0=torch.tensor(x0, dtype=F64)[:, None],
        u_bounds=bounds,
    )


def test_scalar_control_limited_ddp_matches_clamped_closed_form():
    q, r, dt = 10.0, 0.5, 0.1
    options = SolverOptions(gamma=1.0, max_iter=20)
    free = solve(_scalar_problem(), options=options)
    loose = solve(_scalar_problem((-1e3, 1e3)), options=options)
    # A bound that does not bind: today's solver, to the bit.
    for name in ("x", "u", "l_u", "K_u", "cost", "cost_history"):
        assert torch.equal(getattr(free, name), getattr(loose, name)), name
    assert int(loose.active_u[0]) == 0
    # Binding: u* = clamp(-q dt x0 / (r dt + q dt^2), lo, hi), its gain zero, the cost higher.
    unconstrained = -q * dt * 1.0 / (r * dt + q * dt * dt)
    tight = solve(_scalar_problem((-2.0, 2.0)), options=options)
    assert unconstrained < -2.0
    assert tight.u[0, 0, 0].item() == pytest.approx(-2.0, abs=1e-12)
    assert tight.K_u[0, 0].abs().max().item() == 0.0 and free.K_u[0, 0].abs().max().item() > 0
    assert tight.cost[0] > free.cost[0]
    x1 = 1.0 + dt * -2.0
    assert tight.cost[0].item() == pytest.approx(0.5 * r * 4.0 * dt + 0.5 * q * x1 * x1, rel=1e-12)
    assert int(tight.active_u[0]) == 1 and "bounds active at 1 knots for u" in tight.messages[0]


def test_pendulum_game_with_both_boxes_respects_them_and_isolates_members():
    base = pendulum_problem(dt=0.05, batch=3)
    lo = torch.tensor([[-2.0], [-math.inf], [-1.0]], dtype=F64)
    hi = torch.tensor([[2.0], [math.inf], [1.0]], dtype=F64)
    problem = dataclasses.replace(base, u_bounds=(lo, hi), v_bounds=((-0.3,), (0.3,)))
    options = SolverOptions(max_iter=60)
    result = solve(problem, options=options)
    assert (result.u >= lo[:, None] - 1e-12).all() and (result.u <= hi[:, None] + 1e-12).all()
    assert result.v.abs().max() <= 0.3 + 1e-12
    assert result.converged.all()
    assert int(result.active_u[0]) > 0 and int(result.active_v[0]) > 0
    # Member 1 (no u bound) ends as it would alone; members 0 and 2 bind.
    one = dataclasses.replace(base, x0=base.x0[1:2], u_init=base.u_init[1:2], v_init=base.v_init[1:2],
                              u_bounds=(lo[1:2], hi[1:2]), v_bounds=((-0.3,), (0.3,)))
    alone = solve(one, options=options)
    torch.testing.assert_close(result.u[1:2], alone.u, rtol=0, atol=1e-12)
    torch.testing.assert_close(result.cost[1:2], alone.cost, rtol=1e-13, atol=0)
    # The unbounded game pays less for the minimiser's freedom but more for the adversary's.
    loose = solve(dataclasses.replace(base, u_bounds=(lo, hi)), options=options)
    assert loose.v.abs().max() > 0.3


def test_bounds_are_validated_and_initial_controls_clipped(tmp_path):
    base = pendulum_problem(dt=0.05, batch=2)
    for bad, match in (((1.0, -1.0), "lo <= hi"), ((float("nan"), 1.0), "NaN"), ((math.inf, math.inf), "lo < \\+inf"),
                       ((torch.zeros(3, 1), 1.0), "shape"), ((0.0,), "pair")):
        with pytest.raises(ValueError, match=f"u_bounds: .*{match}"):
            dataclasses.replace(base, u_bounds=bad)
    with pytest.warns(UserWarning, match="u_init: members \\[0, 1\\] start outside u_bounds"):
        clipped = dataclasses.replace(base, u_init=torch.full_like(base.u_init, 5.0), u_bounds=(-1.0, 1.0))
    assert clipped.u_init.max() == 1.0
    with pytest.raises(ValueError, match="u_bounds: .*continuous"):  # a box of no width: nothing to squash
        solve(dataclasses.replace(clipped, u_bounds=(1.0, 1.0)), options=SolverOptions(method="continuous", max_iter=1))
    with pytest.raises(ValueError, match="compile: .*u_bounds"):
        solve(clipped, options=SolverOptions(compile=True, max_iter=1))
    result = solve(clipped, options=SolverOptions(max_iter=3))
    loaded = SolveResult.load(result.save(tmp_path / "r.pt"))
    assert torch.equal(loaded.active_u, result.active_u) and torch.equal(loaded.active_v, result.active_v)


def test_flip_in_rotor_speeds_is_the_wrench_game_and_keeps_rotors_in_limits():
    options = SolverOptions(max_iter=4, gamma=0.5, step_rule="backtracking", regularization="adaptive")
    wrench = solve(quadrotor_flip_problem(dt=0.05, adversary=False), options=options)
    rotors = quadrotor_flip_problem(dt=0.05, adversary=False, input="rotor_speeds")
    same = solve(rotors, options=options)
    # Newton steps are invariant under the linear change of input coordinates.
    torch.testing.assert_close(same.cost, wrench.cost, rtol=1e-6, atol=0)
    model = rotors.dynamics.model
    w_h = model.hover_motor_speed
    w_max = 2.0 * w_h  # GRASP has no w_max: the flip takes twice the hover speed
    for adversary in (False, True):
        problem = quadrotor_flip_problem(dt=0.05, adversary=adversary, input="rotor_speeds", rotor_limits=True)
        result = solve(problem, options=options)
        command = w_h + result.u + (result.v if adversary else 0.0)
        speeds = result.x[..., MOTOR_SPEEDS]
        for w in (command, speeds):
            assert w.min() >= -1e-9 and w.max() <= w_max + 1e-9
        assert bool(torch.isfinite(result.cost).all())
