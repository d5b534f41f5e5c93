"""The value expansion (34)-(36) after regularisation, against a literal numpy implementation.

`value_expansion` keeps the collapsed identities of the matrix that was solved (the
regularised H~, see its docstring). Checked here: (i) they are the literal (34)-(36) with H~;
(ii) they differ from the literal (34)-(36) with the unregularised H by exactly
l'(H~ - H)l / 2, K'(H~ - H)l and K'(H~ - H)K; (iii) their V_x is g_x + K'g_c, the gradient of
the cost-to-go under the feedback applied, whatever the regularisation; (iv) on the
pendulum where Remark 2 clamps, the step rule's linear term sum l'g_c = 2E is the actual
rollout's slope dJ/dgamma at gamma = 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.core.trajectory import Trajectory
from torch_gtddp.discrete.backward import knot_step
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.solver.methods import method_named

F64 = torch.float64
N_X, M_U, M_V = 4, 2, 2


def literal_34_36(theta: np.ndarray, Theta: np.ndarray, l: np.ndarray, K: np.ndarray):
    """Eqs. (34)-(36) term by term, for one knot; theta (n+m,), Theta (n+m, n+m) in z = [x, u, v]."""
    n, u, v = N_X, slice(N_X, N_X + M_U), slice(N_X + M_U, N_X + M_U + M_V)
    T = Theta
    l_u, l_v, K_u, K_v = l[: M_U], l[M_U:], K[: M_U], K[M_U:]
    dV = (l_u @ theta[u] + l_v @ theta[v]
          + 0.5 * (l_u @ T[u, u] @ l_u + l_v @ T[v, v] @ l_v + l_u @ T[u, v] @ l_v + l_v @ T[v, u] @ l_u))  # (34)
    V_x = (theta[:n] + K_u.T @ theta[u] + K_v.T @ theta[v] + T[:n, u] @ l_u + T[:n, v] @ l_v
           + K_u.T @ T[u, u] @ l_u + K_v.T @ T[v, v] @ l_v + K_u.T @ T[u, v] @ l_v + K_v.T @ T[v, u] @ l_u)  # (35)
    V_xx = (T[:n, :n] + K_u.T @ T[u, :n] + T[:n, u] @ K_u + K_v.T @ T[v, :n] + T[:n, v] @ K_v
            + K_u.T @ T[u, u] @ K_u + K_v.T @ T[v, v] @ K_v + K_u.T @ T[u, v] @ K_v + K_v.T @ T[v, u] @ K_u)  # (36)
    return dV, V_x, V_xx


def regularised_blocks(F, hess, grad, V_x, V_xx, mu_u, mu_v, xi=1e-8):
    """The local game a knot solves, built here in numpy from its definition: Theta (27) with
    each player's rows on V_xx + mu_u I / V_xx - mu_v I (`knot_step`), then Remark 2's clamps."""
    n, m = N_X, M_U + M_V
    u, v = slice(n, n + M_U), slice(n + M_U, n + m)
    theta = grad + F.T @ V_x
    Theta = hess + F.T @ V_xx @ F
    up = hess + F.T @ (V_xx + mu_u * np.eye(n)) @ F
    down = hess + F.T @ (V_xx - mu_v * np.eye(n)) @ F
    H = Theta.copy()
    H[u, :n], H[u, u] = up[u, :n], up[u, u]
    H[v, :n], H[v, v] = down[v, :n], down[v, v]
    H[:n, u], H[:n, v] = H[u, :n].T, H[v, :n].T
    for block, sign in ((u, 1.0), (v, -1.0)):  # Remark 2: Theta_uu >= xi, Theta_vv <= -xi
        lam, Q = np.linalg.eigh(sign * H[block, block])
        H[block, block] = sign * (Q * np.maximum(lam, xi)) @ Q.T
    return theta, Theta, H


@pytest.mark.parametrize("damped", [False, True])
def test_collapsed_expansion_is_the_literal_one_with_the_matrix_solved(damped):
    B, n, m = 6, N_X, M_U + M_V
    F = torch.randn(B, n, n + m, dtype=F64)
    V_x = torch.randn(B, n, dtype=F64)
    a = torch.randn(B, n, n, dtype=F64)
    V_xx = a @ a.mT  # positive: B_v'V_xx B_v can outweigh -R_v, so Theta_vv fails at some knots
    hess = torch.zeros(B, n + m, n + m, dtype=F64)
    hess[:, :n, :n] = torch.eye(n)
    hess[:, n : n + M_U, n : n + M_U] = torch.eye(M_U)
    hess[:, n + M_U :, n + M_U :] = -0.1 * torch.eye(M_V)
    grad = torch.randn(B, n + m, dtype=F64)
    mu_u = torch.full((B,), 0.5 if damped else 0.0, dtype=F64)
    mu_v = torch.full((B,), 3.0 if damped else 0.0, dtype=F64)
    l, K, dV, V_x_new, V_xx_new, flags = knot_step(
        F, grad, hess, V_x, V_xx, M_U, 1e-8, 1e-8, damping=(mu_u, mu_v) if damped else None
    )
    changed = 0
    for b in range(B):
        theta, Theta, H = regularised_blocks(
            F[b].numpy(), hess[b].numpy(), grad[b].numpy(), V_x[b].numpy(), V_xx[b].numpy(),
            float(mu_u[b]), float(mu_v[b]),
        )
        Hs = Theta.copy()  # the solved game: H~ in the control rows
        Hs[n:, :] = H[n:, :]
        Hs[:, n:] = H[:, n:]
        reference = -np.linalg.solve(Hs[n:, n:], np.column_stack([theta[n:], Hs[n:, :n]]))
        lb, Kb = reference[:, 0], reference[:, 1:]
        np.testing.assert_allclose(l[b].numpy(), lb, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(K[b].numpy(), Kb, rtol=1e-9, atol=1e-11)
        # (i) the literal (34)-(36) with the solved blocks: the documented choice.
        dV_s, V_x_s, V_xx_s = literal_34_36(theta, Hs, lb, Kb)
        assert float(dV[b]) == pytest.approx(dV_s, rel=1e-9, abs=1e-11)
        np.testing.assert_allclose(V_x_new[b].numpy(), V_x_s, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(V_xx_new[b].numpy(), 0.5 * (V_xx_s + V_xx_s.T), rtol=1e-9, atol=1e-10)
        # (ii) against the literal (34)-(36) with the unregularised Theta, the difference is
        # the regularisation seen through the policy, nothing else.
        dV_t, V_x_t, V_xx_t = literal_34_36(theta, Theta, lb, Kb)
        D = Hs - Theta  # zero outside the control rows and columns
        full_l = np.concatenate([np.zeros(n), lb])
        full_K = np.vstack([np.eye(n), Kb])
        assert dV_s - dV_t == pytest.approx(0.5 * full_l @ D @ full_l, rel=1e-8, abs=1e-10)
        np.testing.assert_allclose(V_x_s - V_x_t, full_K.T @ D @ full_l, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(V_xx_s - V_xx_t, full_K.T @ D @ full_K, rtol=1e-8, atol=1e-9)
        changed += int(np.abs(D).max() > 1e-6)
        # (iii) V_x is the cost-to-go's gradient under the feedback applied, g_x + K'g_c.
        np.testing.assert_allclose(V_x_new[b].numpy(), theta[:n] + Kb.T @ theta[n:], rtol=1e-9, atol=1e-10)
    assert int(flags[1].sum()) > 0  # Theta_vv failed somewhere: the comparison is not vacuous
    assert changed > 0


def test_linear_term_of_the_step_rule_is_the_rollouts_slope_where_remark2_clamps():
    # dt = 0.05, R_v = 0.011: Theta_vv is not negative definite at 17 knots and Remark 2 clamps.
    problem = pendulum_problem(dt=0.05, R_v=0.011)
    options = SolverOptions()
    method = method_named("discrete")
    start = solve(problem, options=dataclasses.replace(options, max_iter=3))
    nominal = Trajectory(start.x, start.u, start.v)
    policy = method.backward(problem, nominal, None, options)
    assert int(policy.clamped_v[0]) > 0
    J = {}
    for gamma in (1e-3, 2e-3):
        J[gamma] = float(method.forward(problem, nominal, policy, None, dataclasses.replace(options, gamma=gamma))[1])
    J0 = float(start.cost[0])
    slope = 2 * (J[1e-3] - J0) / 1e-3 - (J[2e-3] - J0) / 2e-3  # Richardson: O(gamma^2)
    E = float(policy.expected_change[0])
    # gamma*(2 - gamma)*E has slope 2E at 0; the literal (34) with the unregularised blocks
    # would predict a slope differing from the rollout's by 15-30 % here.
    assert slope == pytest.approx(2 * E, rel=1e-4)
