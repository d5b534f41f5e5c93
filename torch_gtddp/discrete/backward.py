"""The discrete-time GT-DDP backward pass: the Theta recursion of eqs. (27), (30)-(37)."""

from __future__ import annotations

import torch
from torch import Tensor

from torch_gtddp.core import smallmat
from torch_gtddp.core.box import unclamped_box_saddle_point
from torch_gtddp.core.regularization import regularize_hessian
from torch_gtddp.core.saddle import saddle_point_policy, value_expansion
from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.discrete.compiled import chunks, compiled_chunk


def knot_step(
    F_k: Tensor,
    cost_grad_k: Tensor,
    cost_hess_k: Tensor,
    V_x: Tensor,
    V_xx: Tensor,
    m_u: int,
    xi_u: float,
    xi_v: float,
    damping: tuple[Tensor, Tensor] | None = None,
    fused: bool = False,
    box: tuple[Tensor, Tensor] | None = None,
    defect: Tensor | None = None,
    curvature: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One knot of the recursion: from V at t_{k+1} to the policy at t_k and V at t_k.

    With F = [A, B_u, B_v] all nine Theta blocks of (27d-j) are one product F' V_xx F and
    the three gradients (27a-c) one F' V_x.

    ``damping = (mu_u, mu_v)`` is state-space regularisation (Tassa, Erez and Todorov, IROS
    2012) for each player: the minimiser's rows of Theta use V_xx + mu_u I, the maximiser's
    V_xx - mu_v I, so each player's step is penalised for moving x_{k+1}. Theta_uu grows by
    mu_u B_u'B_u, Theta_vv falls by mu_v B_v'B_v (a large enough mu_v makes it negative
    definite), Theta_ux and Theta_vx change alike; Theta_uv and Theta_xx are left alone.

    The saddle test. Without a box, a member whose Theta_vv (27f) is not negative definite
    has no saddle point: (28b) has no maximiser; Remark 2 clamps Theta_vv to eigenvalues
    <= -xi_v and the knot is flagged (Theta_vv clamped, no saddle point). With a box,
    concavity is needed only of the maximiser's free components: on a face where v_i sits at
    a bound, the maximiser's problem over the free components is concave iff their block of
    Theta_vv is negative definite, and a direction of positive curvature held at its bound
    cannot be exploited (the maximum of a function convex in v_i over an interval lies at an
    end; that it is the end held is checked over the whole box, see `held_ends_no_better`).
    Such a member's game is solved again with Theta_vv unclamped (Theta_uu still as Remark 2
    leaves it), from the clamped game's active sets; where the sets reproduce themselves and
    the checks hold, the point is a saddle point of the box game: neither flag is raised
    and l, K, dV, V_x, V_xx are the unclamped game's. Elsewhere (and for every member whose
    Theta_vv is negative definite, to the bit) the results are those of the clamped game.

    Args:
        F_k: (B, n, n+m) step-map Jacobian [A, B_u, B_v] at the knot.
        cost_grad_k: (B, n+m), cost_hess_k: (B, n+m, n+m) of the stage cost L*dt in z.
        V_x: (B, n), V_xx: (B, n, n) at t_{k+1}.
        m_u: minimiser size; xi_u, xi_v: Remark 2 constants.
        damping: None, or (mu_u, mu_v), each (B,) >= 0.
        fused: small-matrix forms that torch.compile fuses (`smallmat`).
        box: None, or the box (lower, upper), each (B, m), of the step c = [du, dv] (the
            control bounds minus the nominal controls): the local game is then solved on
            it (`unclamped_box_saddle_point`), with the saddle test of the box (above).
            Not with ``fused``.
        defect: None, or (B, n) the gap f(x_k, c_k) - x_{k+1} of a multiple-shooting nominal
            (`torch_gtddp.mpc.rti`): the next state's deviation is then A dx + B dc + defect,
            so V at t_{k+1} is read at it, V_x + V_xx defect, in the gradients (27a-c).
        curvature: None, or (B, n, n+m, n+m) the step map's second derivatives f_zz at the
            knot: Theta then has DDP's second-order terms of the dynamics, + V_x' f_zz
            (`SolverOptions.second_order`), which the paper's first-order expansion leaves out.

    Returns:
        l (B, m), K (B, m, n), dV (B,), V_x (B, n), V_xx (B, n, n) at t_k and the flags
        (3, B): Theta_uu clamped, Theta_vv clamped, no saddle point (with ``box``: of the
        box game, see above); with ``box`` (6, B),
        adding: a bound of u active, a bound of v active, the box game unsolved.
    """
    n = V_x.shape[-1]
    matmul = smallmat.matmul if fused else torch.matmul
    if defect is not None:
        V_x = V_x + (V_xx * defect.unsqueeze(-2)).sum(-1)
    Theta = cost_hess_k + matmul(F_k.mT, matmul(V_xx, F_k))  # (27d-j)
    if curvature is not None:
        Theta = Theta + (V_x[:, :, None, None] * curvature).sum(1)
    theta = cost_grad_k + (F_k * V_x.unsqueeze(-1)).sum(-2)  # (27a-c)
    g_x, g_c = theta[:, :n], theta[:, n:]
    H_xx, H_cx, H_cc = Theta[:, :n, :n], Theta[:, n:, :n], Theta[:, n:, n:]
    if damping is not None:
        mu_u, mu_v = damping
        m = F_k.shape[-1] - n
        B_c = F_k[:, :, n:]
        rows = torch.cat([mu_u.unsqueeze(-1).expand(-1, m_u), -mu_v.unsqueeze(-1).expand(-1, m - m_u)], dim=-1)
        own = torch.zeros(m, m, dtype=F_k.dtype, device=F_k.device)  # 1 on each player's own block
        own[:m_u, :m_u] = 1
        own[m_u:, m_u:] = 1
        shift = rows.unsqueeze(-1) * matmul(B_c.mT, F_k)  # (B, m, n+m): +-mu B_c' F
        H_cx = H_cx + shift[:, :, :n]
        H_cc = H_cc + shift[:, :, n:] * own
    Theta_vv = H_cc[:, m_u:, m_u:]  # (27f), damped, before Remark 2
    H_cc, clamped_u, clamped_v, no_saddle = regularize_hessian(H_cc, m_u, xi_u, xi_v)  # Remark 2
    if box is None:
        l, K = saddle_point_policy(H_cc, g_c, H_cx, fused)  # (29)-(33)
        dV, V_x, V_xx = value_expansion(g_x, H_xx, g_c, H_cx, l, K, fused)  # (34)-(36)
        return l, K, dV, V_x, V_xx, torch.stack([clamped_u, clamped_v, no_saddle])
    # (28b) needs a maximiser only over the components the box leaves free: retry the members
    # whose Theta_vv is not negative definite with it unclamped.
    l, K, dV, active, solved, on_box = unclamped_box_saddle_point(
        H_cc, Theta_vv, g_c, H_cx, *box, m_u, no_saddle > 0
    )
    clamped_v = torch.where(on_box, torch.zeros_like(clamped_v), clamped_v)
    no_saddle = torch.where(on_box, torch.zeros_like(no_saddle), no_saddle)
    # (35)-(36) keep their collapsed forms: K is zero on the clamped rows and the free rows
    # satisfy H_FF l_F + H_Fc l_c = -g_F (of the game solved, unclamped where on_box), so
    # K'(g_c + H_cc l) = 0 and K'H_cc K = -K'H_cx still.
    _, V_x, V_xx = value_expansion(g_x, H_xx, g_c, H_cx, l, K, fused)
    extra = torch.stack([active[:, :m_u].any(-1), active[:, m_u:].any(-1), ~solved]).to(H_cc.dtype)
    return l, K, dV, V_x, V_xx, torch.stack([clamped_u, clamped_v, no_saddle, *extra])


def knot_chunk(
    F: Tensor,
    cost_grad: Tensor,
    cost_hess: Tensor,
    V_x: Tensor,
    V_xx: Tensor,
    m_u: int,
    xi_u: float,
    xi_v: float,
    damping: tuple[Tensor, Tensor] | None,
    fused: bool,
    box: tuple[Tensor, Tensor] | None = None,
    defects: Tensor | None = None,
    curvature: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """`knot_step` over a chunk of C knots, last to first, in one call (one compiled call
    a chunk with ``fused``; the whole horizon as one chunk without).

    Args:
        F: (B, C, n, n+m), cost_grad: (B, C, n+m), cost_hess: (B, C, n+m, n+m): the chunk's knots.
        V_x (B, n), V_xx (B, n, n): at the knot after the chunk.
        box: None, or the chunk's boxes (lower, upper), each (B, C, m); see `knot_step`.
        defects: None, or the chunk's defects (B, C, n); see `knot_step`.
        curvature: None, or the chunk's f_zz (B, C, n, n+m, n+m); see `knot_step`.

    Returns:
        l (B, C, m), K (B, C, m, n), dV (B,) summed over the chunk, V_x and V_xx at its first
        knot, and the flags (3, B), or (6, B) with ``box``, summed over the chunk.
    """
    ls, Ks, dVs, flags = [], [], [], []
    for k in reversed(range(F.shape[1])):
        box_k = None if box is None else (box[0][:, k], box[1][:, k])
        defect = None if defects is None else defects[:, k]
        l, K, dV, V_x, V_xx, flag = knot_step(
            F[:, k], cost_grad[:, k], cost_hess[:, k], V_x, V_xx, m_u, xi_u, xi_v, damping, fused, box_k, defect,
            None if curvature is None else curvature[:, k],
        )
        ls.append(l)
        Ks.append(K)
        dVs.append(dV)
        flags.append(flag)
    return (torch.stack(ls[::-1], dim=1), torch.stack(Ks[::-1], dim=1), torch.stack(dVs).sum(0), V_x, V_xx,
            torch.stack(flags).sum(0))


def backward_pass(
    A: Tensor,
    B_c: Tensor,
    cost_grad: Tensor,
    cost_hess: Tensor,
    V_x: Tensor,
    V_xx: Tensor,
    m_u: int,
    xi_u: float,
    xi_v: float,
    damping: tuple[Tensor, Tensor] | None = None,
    fused: bool = False,
    bounds: tuple[Tensor, Tensor] | None = None,
    chunk: int = 1,
    defects: Tensor | None = None,
    curvature: Tensor | None = None,
) -> Policy:
    """Sweep eqs. (27) and (34)-(36) from t_N back to t_0.

    Args:
        A: (B, N, n, n) state Jacobians of the step map (eq. 25).
        B_c: (B, N, n, m) control Jacobians [B_u, B_v] of the step map, m = m_u + m_v.
        cost_grad: (B, N, n+m) gradient of the stage cost L*dt in z = [x, u, v].
        cost_hess: (B, N, n+m, n+m) its Hessian, cross blocks included.
        V_x: (B, n), V_xx: (B, n, n) the terminal conditions (37b-c).
        m_u: minimiser size, to split the control blocks.
        xi_u, xi_v: Remark 2 constants.
        damping: None, or per-member state-space regularisation (mu_u, mu_v), each (B,);
            see `knot_step`.
        fused: run the knots through torch.compile, a chunk of knots per call (`knot_chunk`,
            `torch_gtddp.discrete.compiled`; same values).
        chunk: with ``fused``, knots per compiled call.
        bounds: None, or the box (lower, upper), each (B, N, m), of each knot's step
            c = [du, dv]; see `knot_step`. Not with ``fused``.
        defects: None, or (B, N, n) the gaps of a multiple-shooting nominal; see `knot_step`.
        curvature: None, or (B, N, n, n+m, n+m) the step map's second derivatives; see `knot_step`.

    Returns:
        the policy at the N knots, with per-member regularisation counts (and, with
        ``bounds``, per-member counts of knots with an active bound and unsolved box games).
    """
    if fused and bounds is not None:
        raise ValueError(
            "compile: control bounds (u_bounds / v_bounds) are not available with compile=True: "
            "the box game's active-set iterations stop on data, which torch.compile cannot fuse"
        )
    N = A.shape[1]
    F = torch.cat([A, B_c], dim=-1)
    run_chunk = compiled_chunk(knot_chunk, F.device, chunk) if fused else knot_chunk
    ls, Ks, dVs, flags = [], [], [], []
    for start, end in chunks(N, chunk, reverse=True) if fused else [(0, N)]:
        box = None if bounds is None else (bounds[0][:, start:end], bounds[1][:, start:end])
        gaps = None if defects is None else defects[:, start:end]
        second = None if curvature is None else curvature[:, start:end]
        l, K, dV, V_x, V_xx, flag = run_chunk(F[:, start:end], cost_grad[:, start:end], cost_hess[:, start:end],
                                          V_x, V_xx, m_u, xi_u, xi_v, damping, fused, box, gaps, second)
        ls.append(l)
        Ks.append(K)
        dVs.append(dV)
        flags.append(flag)
    l, K = torch.cat(ls[::-1], dim=1), torch.cat(Ks[::-1], dim=1)
    counts = torch.stack(flags).sum(dim=0).round().long()
    clamped_u, clamped_v, no_saddle = counts[:3]
    active = {} if bounds is None else dict(active_u=counts[3], active_v=counts[4], box_unsolved=counts[5])
    finite = torch.isfinite(l).flatten(1).all(1) & torch.isfinite(K).flatten(1).all(1)
    finite &= torch.isfinite(V_x).all(1) & torch.isfinite(V_xx).flatten(1).all(1)
    expected = torch.stack(dVs).sum(dim=0)
    return Policy(l, K, expected, clamped_u, clamped_v, no_saddle, finite, stats={}, **active)


def step_box(nominal: Trajectory) -> tuple[Tensor, Tensor] | None:
    """Each knot's box of the step c = [du, dv]: the control bounds less the nominal controls.

    Returns None without bounds, else (lower, upper), each (B, N, m); 0 lies inside as the
    nominal is feasible (the problem clips the initial controls, the rollouts clamp).
    """
    if nominal.bounds is None:
        return None
    c_bar = torch.cat([nominal.u, nominal.v], dim=-1)
    return nominal.bounds[0].unsqueeze(1) - c_bar, nominal.bounds[1].unsqueeze(1) - c_bar
