"""regularization="adaptive": state-space regularisation per player, checked against its definition."""

import dataclasses

import numpy as np
import pytest
import torch

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.discrete.backward import knot_step
from torch_gtddp.models.pendulum import pendulum_problem

F64 = torch.float64


def test_damped_knot_uses_each_players_shifted_value_hessian():
    B, n, m_u, m_v = 3, 4, 2, 2
    m = m_u + m_v
    F = torch.randn(B, n, n + m, dtype=F64)
    V_x = torch.randn(B, n, dtype=F64)
    a = torch.randn(B, n, n, dtype=F64)
    V_xx = 0.1 * a @ a.mT
    hess = torch.zeros(B, n + m, n + m, dtype=F64)
    hess[:, :n, :n] = torch.eye(n)
    hess[:, n : n + m_u, n : n + m_u] = torch.eye(m_u)
    hess[:, n + m_u :, n + m_u :] = -torch.eye(m_v)
    grad = torch.randn(B, n + m, dtype=F64)
    mu_u = torch.tensor([0.0, 0.5, 3.0], dtype=F64)
    mu_v = torch.tensor([40.0, 50.0, 60.0], dtype=F64)  # large enough for Theta_vv < 0
    l, K, *_ = knot_step(F, grad, hess, V_x, V_xx, m_u, 1e-8, 1e-8, damping=(mu_u, mu_v))

    for b in range(B):
        Fb, Hb, gb = F[b].numpy(), hess[b].numpy(), grad[b].numpy()
        V = V_xx[b].numpy()
        theta = gb + Fb.T @ V_x[b].numpy()
        plain = Hb + Fb.T @ V @ Fb
        up = Hb + Fb.T @ (V + float(mu_u[b]) * np.eye(n)) @ Fb  # minimiser: V_xx + mu_u I
        down = Hb + Fb.T @ (V - float(mu_v[b]) * np.eye(n)) @ Fb  # maximiser: V_xx - mu_v I
        u, v = slice(n, n + m_u), slice(n + m_u, n + m)
        H_cc = np.block([[up[u, u], plain[u, v]], [plain[v, u], down[v, v]]])
        H_cx = np.vstack([up[u, :n], down[v, :n]])
        assert np.linalg.eigvalsh(down[v, v]).max() < 0
        reference = -np.linalg.solve(H_cc, np.column_stack([theta[n:], H_cx]))
        np.testing.assert_allclose(l[b].numpy(), reference[:, 0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(K[b].numpy(), reference[:, 1:], rtol=1e-10, atol=1e-12)


@pytest.mark.outcome
def test_adaptive_leaves_a_well_posed_game_as_the_paper_solves_it():
    problem = pendulum_problem(batch=4)
    options = SolverOptions(max_iter=40, step_rule="backtracking")
    paper = solve(problem, options=options)
    adaptive = solve(problem, options=dataclasses.replace(options, regularization="adaptive"))
    assert all(s is Status.CONVERGED for s in adaptive.status)
    assert adaptive.stats["mu_u"] == [0.0] * 4 and adaptive.stats["mu_v"] == [0.0] * 4
    iterations = int(adaptive.iterations.max())
    assert adaptive.stats["mu_u_max"] == adaptive.stats["mu_v_max"] == [0.0] * iterations  # per iteration
    for name in ("x", "u", "v", "K_u", "K_v", "cost"):
        torch.testing.assert_close(getattr(adaptive, name), getattr(paper, name), rtol=1e-12, atol=1e-12)


@pytest.mark.outcome
def test_adaptive_damps_the_maximiser_where_the_discrete_game_has_no_saddle_point():
    # dt = 0.05, R_v = 0.0082: Theta_vv is not negative definite (docs/results.md, R_v sweep).
    problem = pendulum_problem(dt=0.05, R_v=0.0082)
    paper = solve(problem, options=SolverOptions(max_iter=40))
    assert paper.status[0] is Status.NO_SADDLE_POINT
    result = solve(problem, options=SolverOptions(max_iter=40, step_rule="backtracking", regularization="adaptive"))
    assert result.stats["mu_v"][0] > 0
    assert result.status[0] is Status.NO_SADDLE_POINT and "mu_v" in result.messages[0]
    assert torch.isfinite(result.cost).all() and torch.isfinite(result.K_v).all()


def test_adaptive_options_are_checked():
    with pytest.raises(ValueError, match="regularization"):
        SolverOptions(regularization="levenberg")
    with pytest.raises(ValueError, match="mu_max"):
        SolverOptions(mu_min=1.0, mu_max=0.5)


def test_a_well_posed_member_returns_its_own_gains_not_the_damped_ones():
    # Half a second of the figure-eight on rotorpy's hummingbird: the damping started at mu_min
    # leaves mu_u = 0.01 behind, and mu B'B (B_u ~ 75 rad/s per N a step) dwarfs R_u dt. The game
    # has its saddle point, so the returned gains must be its own: a fixed-rule solve's at
    # the same optimum, not the damped ones.
    from torch_gtddp.models.figure8 import figure8_problem

    problem = figure8_problem(t_f=0.5, adversary=False)
    adaptive = solve(problem, options=SolverOptions(integrator="rk4", max_iter=5, gamma=1.0, step_rule="backtracking",
                                                    regularization="adaptive", mu_init=0.01))
    plain = solve(problem, options=SolverOptions(integrator="rk4", max_iter=5, gamma=1.0))
    assert adaptive.stats["mu_u"][0] > 0
    torch.testing.assert_close(adaptive.x, plain.x, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(adaptive.K_u, plain.K_u, rtol=1e-6, atol=1e-6)
    assert float(adaptive.K_u.abs().max()) > 100  # N per unit state error: a gain that can fly


def test_mu_init_must_be_zero_or_within_the_mu_range():
    with pytest.raises(ValueError, match="^mu_init:"):
        SolverOptions(mu_init=1e-3)  # below mu_min = 1e-2
    with pytest.raises(ValueError, match="^mu_init:"):
        SolverOptions(mu_init=1e11)


@pytest.mark.outcome
def test_mu_init_starts_the_damping_and_leaves_the_optimum_alone():
    problem = pendulum_problem()
    options = dict(step_rule="backtracking", regularization="adaptive", gamma=1.0, tol_expected=1e-10, max_iter=60)
    plain = solve(problem, options=SolverOptions(**options))
    damped = solve(problem, options=SolverOptions(**options, mu_init=10.0))
    # mu_u is halved after a full step only: the first iteration runs under 10, ends at 5 or 10.
    assert plain.stats["mu_u_max"][0] == 0.0 and damped.stats["mu_u_max"][0] in (5.0, 10.0)
    assert damped.status[0] is Status.CONVERGED and plain.status[0] is Status.CONVERGED
    torch.testing.assert_close(damped.cost, plain.cost, rtol=1e-8, atol=0)
    assert damped.iterations[0] > plain.iterations[0]  # the damped steps are shorter
