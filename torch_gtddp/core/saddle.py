"""The saddle point of one knot's quadratic game and the value expansion it leaves behind.

Shared by both formulations: in discrete time the blocks are Theta (eqs. 27), in continuous
time Q (eqs. 10). Controls are stacked c = [u, v] (m = m_u + m_v), so that the paper's
pair of stationarity conditions (28a-b) / (11a-b) is one symmetric linear system.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torch_gtddp.core import smallmat


def saddle_point_policy(H_cc: Tensor, g_c: Tensor, H_cx: Tensor, fused: bool = False) -> tuple[Tensor, Tensor]:
    """Feed-forward and feedback gains of the local game (eqs. 29-33, or 12-16).

    Solving ``H_cc [l, K] = -[g_c, H_cx]`` is (28a-b) with both players' conditions at once;
    its block elimination is exactly (30)-(33). ``H_cc`` must have H_uu > 0 and H_vv < 0
    (after `regularize_hessian`), which makes it nonsingular.

    Args:
        H_cc: (B, m, m); g_c: (B, m); H_cx: (B, m, n).
        fused: solve by `smallmat.solve_quasidefinite` (for torch.compile) instead of LAPACK.

    Returns:
        l (B, m) and K (B, m, n), rows ordered [u, v].
    """
    rhs = torch.cat([g_c.unsqueeze(-1), H_cx], dim=-1)
    if fused:
        solution = smallmat.solve_quasidefinite(H_cc, -rhs)
    else:
        solution = torch.linalg.solve_ex(H_cc, -rhs, check_errors=False).result
    return solution[..., 0], solution[..., 1:]


def value_expansion(
    g_x: Tensor, H_xx: Tensor, g_c: Tensor, H_cx: Tensor, l: Tensor, K: Tensor, fused: bool = False
) -> tuple[Tensor, Tensor, Tensor]:
    """Zeroth-, first- and second-order change of the value under the policy (eqs. 34-36, 17a-c).

    With l and K from `saddle_point_policy`, H_cc l = -g_c and H_cc K = -H_cx, so the
    paper's terms collapse: in (34) l'g_c + l'H_cc l/2 = l'g_c/2; in (35) K'g_c + K'H_cc l = 0
    leaves g_x + H_xc l; in (36) K'H_cx + K'H_cc K = 0 leaves H_xx + H_xc K. Same values,
    four small matrix products a knot fewer.

    After regularisation (Remark 2's clamps, `knot_step`'s damping) the blocks passed are the
    regularised ones, so this is (34)-(36) of the game that was solved, not of the
    unregularised Theta as in Tassa, Erez and Todorov (2012), eq. (11); the two differ by
    l'(H~ - H)l/2, K'(H~ - H)l and K'(H~ - H)K. Kept so because (a) V_x = g_x + H~_xc l
    = g_x + K'g_c is then exactly the gradient of the cost-to-go under the feedback K
    applied, for any regularisation, so the step rule's linear term sum l'g_c is the
    rollout's true slope at gamma = 0 (the literal form adds (H_xc + K'H)l, a full-step
    extrapolation: on the pendulum at R_v = 0.011, dt = 0.05 its prediction misses the
    rollout by 15-30 % as gamma -> 0, this one by O(gamma)); (b) the step rule's
    gamma*(2 - gamma)*E is this form's own prediction; (c) a fixed point (l = 0, g_c = 0)
    is the same under both, so the saddle point returned does not depend on the choice; and
    (d) on the flip (dt = 0.05, 50 iterations) the literal form ends at cost 1.88e6 against
    1.13e6 (tests/test_value_expansion.py).

    Args:
        g_x (B, n), H_xx (B, n, n), g_c (B, m), H_cx (B, m, n): the local game.
        l (B, m), K (B, m, n): its saddle-point policy.
        fused: products as `smallmat.matmul` (for torch.compile).

    Returns:
        dV (B,): the expected change of the value beyond the nominal; V_x (B, n);
        V_xx (B, n, n), symmetrised.
    """
    matmul = smallmat.matmul if fused else torch.matmul
    dV = 0.5 * (l * g_c).sum(-1)
    V_x = g_x + (H_cx * l.unsqueeze(-1)).sum(-2)
    V_xx = H_xx + matmul(H_cx.mT, K)
    return dV, V_x, 0.5 * (V_xx + V_xx.mT)
