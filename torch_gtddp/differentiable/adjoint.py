"""The sensitivities' linear-quadratic game: factorised once along the saddle, solved per gradient.

Differentiating the stationarity of the Lagrangian (`lagrangian`) gives, for an incoming
gradient r on (x_1..x_N, u, v), the stationary point of the LQ game
``sum_k 1/2 [dx; dc]' M_k [dx; dc] - r_k' [dx; dc] + 1/2 dx_N' P_N dx_N - r_N' dx_N``
under ``dx_{k+1} = A_k dx_k + B_k dc_k``, ``dx_0 = 0`` (c = [u, v]); its multipliers are the
costates' part. The Riccati factors (K, the control block's factorisation) depend on M, A, B
and P_N only, so they are computed once, and every gradient costs one linear sweep back and
one forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class AdjointGame:
    """The LQ game's Riccati factors for B members over N knots (c = [u, v], m = m_u + m_v).

    Attributes:
        F: (B, N, n, n+m) [A_k, B_k].
        M: (B, N, n+m, n+m) each stage's Lagrangian curvature.
        P_N: (B, n, n) the terminal Hessian.
        K: (B, N, m, n) the feedback of the stationary controls.
        Q_xc: (B, N, n, m).
        Q_cc: (B, N, m, m) the control blocks, and lu, pivots: their LU factors.
    """

    F: Tensor
    M: Tensor
    P_N: Tensor
    K: Tensor
    Q_xc: Tensor
    Q_cc: Tensor
    lu: Tensor
    pivots: Tensor


def first_indefinite_knot(game: AdjointGame, m_u: int) -> Tensor:
    """(B,) the first knot whose Q_uu is not positive definite or whose Schur complement
    Q_vv - Q_vu Q_uu^-1 Q_uv is not negative definite (the local game has a stationary point
    but no saddle there); -1 where every knot has its saddle."""
    Q_cc = game.Q_cc
    Q_uu, Q_uv, Q_vv = Q_cc[..., :m_u, :m_u], Q_cc[..., :m_u, m_u:], Q_cc[..., m_u:, m_u:]
    chol, info = torch.linalg.cholesky_ex(Q_uu)
    ok = info == 0
    if Q_vv.shape[-1] > 0:
        schur = Q_vv - Q_uv.mT @ torch.cholesky_solve(Q_uv, chol)
        ok = ok & (torch.linalg.cholesky_ex(-schur)[1] == 0)
    N = ok.shape[1]
    first = torch.where(~ok, torch.arange(N, device=ok.device), N).min(dim=1).values
    return torch.where(first < N, first, -1)


def factorize(F: Tensor, M: Tensor, P_N: Tensor) -> AdjointGame:
    """The Riccati sweep of the sensitivities' game, t_N to t_0.

    Args:
        F: (B, N, n, n+m); M: (B, N, n+m, n+m); P_N: (B, n, n).
    """
    N, n = F.shape[1:3]
    P = P_N
    K, Q_xc, Q_cc, lu, pivots = [None] * N, [None] * N, [None] * N, [None] * N, [None] * N
    for k in range(N - 1, -1, -1):
        Q = M[:, k] + F[:, k].mT @ P @ F[:, k]
        Q = 0.5 * (Q + Q.mT)
        Q_cc[k], Q_cx = Q[:, n:, n:], Q[:, n:, :n]
        lu[k], pivots[k] = torch.linalg.lu_factor(Q_cc[k])
        K[k] = -torch.linalg.lu_solve(lu[k], pivots[k], Q_cx)
        Q_xc[k] = Q_cx.mT
        P = Q[:, :n, :n] + Q_xc[k] @ K[k]
        P = 0.5 * (P + P.mT)
    return AdjointGame(F=F, M=M, P_N=P_N, K=torch.stack(K, 1), Q_xc=torch.stack(Q_xc, 1), Q_cc=torch.stack(Q_cc, 1),
                       lu=torch.stack(lu, 1), pivots=torch.stack(pivots, 1))


def _times(matrix: Tensor, vector: Tensor) -> Tensor:
    return (matrix @ vector.unsqueeze(-1)).squeeze(-1)


def feedforward(game: AdjointGame, r_x: Tensor, r_c: Tensor) -> Tensor:
    """The stationary controls' feed-forward l (B, N, m) for the gradient r (r_x (B, N, n) on
    x_1..x_N, r_c (B, N, m)): dc_k = l_k + K_k dx_k."""
    F, Q_xc = game.F, game.Q_xc
    N, n = F.shape[1:3]
    p = -r_x[:, -1]
    l = [None] * N
    for k in range(N - 1, -1, -1):
        q = _times(F[:, k].mT, p)
        q_c = q[:, n:] - r_c[:, k]
        l[k] = -torch.linalg.lu_solve(game.lu[:, k], game.pivots[:, k], q_c.unsqueeze(-1)).squeeze(-1)
        if k > 0:
            p = q[:, :n] - r_x[:, k - 1] + _times(Q_xc[:, k], l[k])
    return torch.stack(l, dim=1)


def solve_adjoint(game: AdjointGame, r_x: Tensor, r_c: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The sensitivities' game for the incoming gradient r: H s = r with H the Lagrangian's
    Hessian in (x_1..x_N, c, lam).

    Args:
        r_x: (B, N, n) on x_1..x_N; r_c: (B, N, m) on the controls.

    Returns:
        s_x (B, N, n) on x_1..x_N, s_c (B, N, m), s_lam (B, N, n) on lam_1..lam_N.
    """
    F, M, K = game.F, game.M, game.K
    N, n = F.shape[1:3]
    l = feedforward(game, r_x, r_c)
    dx = torch.zeros_like(r_x[:, 0])
    s_x, s_c, stage = [], [], []
    for k in range(N):
        dc = l[:, k] + _times(K[:, k], dx)
        dz = torch.cat([dx, dc], dim=-1)
        s_c.append(dc)
        stage.append(_times(M[:, k, :n], dz))  # the stage curvature's x rows applied to [dx; dc]
        dx = _times(F[:, k], dz)
        s_x.append(dx)
    s_lam = [_times(game.P_N, s_x[-1]) - r_x[:, -1]]
    for k in range(N - 1, 0, -1):
        s_lam.append(stage[k] + _times(F[:, k, :, :n].mT, s_lam[-1]) - r_x[:, k - 1])
    return torch.stack(s_x, 1), torch.stack(s_c, 1), torch.stack(s_lam[::-1], 1)
