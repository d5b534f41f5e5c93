"""The saddle point of one knot's quadratic game when each player's step lies in a box.

The local game of a knot (Theta in discrete time, eqs. 27) with stacked steps c = [du, dv],

    min_{du in [a_u, b_u]}  max_{dv in [a_v, b_v]}   g_c'c + c'H_cc c / 2,

is, with H_uu > 0 and H_vv < 0 (after Remark 2), strictly convex in du and strictly concave
in dv, so it has exactly one saddle point on the box. Both players' optimality conditions
together are the box variational inequality of the monotone map

    F(c) = S (H_cc c + g_c),   S = diag(I_{m_u}, -I_{m_v}):

each c_i is at its lower bound with F_i >= 0, at its upper bound with F_i <= 0, or strictly
inside with F_i = 0 (the minimiser's gradient for u, the maximiser's negated gradient for v).

It is solved jointly for both players by the primal-dual active-set method (Hintermueller,
Ito and Kunisch, SIAM J. Optim. 13(3), 2003), which is projected Newton on this map: fix
the guessed active variables at their bounds, solve the saddle-point system (28a-b) of the
free ones exactly, and guess again from the projection of c - F(c) / |diag H_cc|. Like the
box-QP of Tassa, Mansard and Todorov (ICRA 2014) it ends when neither player's active set
changes; then every condition above holds exactly. The feedback gain is Tassa et al.'s:
-H_FF^-1 H_Fx on the free rows F and zero on the clamped ones, so the policy does not push
a clamped control further out of its box. Alternating the two players' box-QPs instead
need not converge when their coupling H_uv is strong (the flip's u and v enter through the
same G), whence the joint method.

Where the box binds, concavity is needed only of the maximiser's free components: a knot
whose Theta_vv is not negative definite but whose offending directions are held at their
bounds still has a saddle point on the box, which `unclamped_box_saddle_point` finds with
Theta_vv left unclamped and checks (`free_block_concave`, `held_ends_no_better`).
"""

from __future__ import annotations

import torch
from torch import Tensor


def _solve_free(H: Tensor, rhs_c: Tensor, rhs_x: Tensor, fixed: Tensor, c_fixed: Tensor) -> Tensor:
    """Solve the saddle system of the free controls with the ``fixed`` ones held.

    The rows and columns of the fixed controls are replaced by the identity, so one batched
    solve serves every member's own active set; the free part is a principal submatrix of
    the quasi-definite H, hence nonsingular. With nothing fixed this is exactly the solve of
    `saddle_point_policy`.

    Args:
        H: (B, m, m); rhs_c: (B, m) = -g_c; rhs_x: (B, m, n) = -H_cx.
        fixed: (B, m) bool; c_fixed: (B, m), the fixed controls' values (0 on free rows).

    Returns:
        (B, m, 1 + n): [c, K], with c = c_fixed and K = 0 on the fixed rows.
    """
    free = ~fixed
    both_free = free.unsqueeze(-1) & free.unsqueeze(-2)
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    matrix = torch.where(both_free, H, eye)
    held = (H * c_fixed.unsqueeze(-2)).sum(-1)  # H c_fixed: the fixed controls' pull on the free rows
    rhs = torch.cat([
        torch.where(free, rhs_c - held, c_fixed).unsqueeze(-1),
        torch.where(free.unsqueeze(-1), rhs_x, torch.zeros_like(rhs_x)),
    ], dim=-1)
    return torch.linalg.solve_ex(matrix, rhs, check_errors=False).result


def _active_set_method(
    H: Tensor, g: Tensor, H_cx: Tensor, lower: Tensor, upper: Tensor, sign: Tensor,
    at_lower: Tensor, at_upper: Tensor, max_iter: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Primal-dual active-set iterations from the guess (``at_lower``, ``at_upper``) (B, m).

    Returns the last solve [c, K] (B, m, 1 + n), the sets it held (two (B, m) bool) and
    whether they reproduced themselves (B,) bool, i.e. whether c is the saddle point.
    """
    # Newton scaling of the guess: each control's own curvature, > 0 by Remark 2 (a
    # diverging member's NaN becomes 1 so that the guess stays defined).
    scale = torch.nan_to_num(sign * torch.diagonal(H, dim1=-2, dim2=-1), nan=1.0).clamp_min(
        torch.finfo(H.dtype).tiny
    )
    for _ in range(max_iter):
        c_fixed = torch.where(at_lower, lower, torch.where(at_upper, upper, torch.zeros_like(lower)))
        solution = _solve_free(H, -g, -H_cx, at_lower | at_upper, c_fixed)
        c = solution[..., 0]
        F = sign * ((H * c.unsqueeze(-2)).sum(-1) + g)
        guess = c - F / scale
        new_lower, new_upper = guess < lower, guess > upper
        solved = ((new_lower == at_lower) & (new_upper == at_upper)).all(-1)
        if bool(solved.all()):
            break
        # A solved member's guess reproduces its sets, so updating all members is safe.
        held = (at_lower, at_upper)
        at_lower, at_upper = new_lower, new_upper
    else:
        at_lower, at_upper = held
    return solution, at_lower, at_upper, solved


def _interior_point_guess(
    H: Tensor, g: Tensor, lower: Tensor, upper: Tensor, sign: Tensor, iterations: int = 40
) -> tuple[Tensor, Tensor]:
    """Active sets (two (B, m) bool) guessed by a primal-dual interior-point method.

    The fallback for members whose active-set iterations cycle (possible when the players'
    coupling H_uv is strong, as the box VI's matrix S H is then far from an M-matrix). A
    path-following method converges on any monotone complementarity problem, here with
    multipliers z_lo, z_hi >= 0 of c >= lower and c <= upper: F(c) = z_lo - z_hi and
    z (c - bound) = mu -> 0. Its Newton system, eliminated down to c, is the quasi-definite
    H + S diag(z_lo / s_lo + z_hi / s_hi). Controls with lower == upper are held there.
    """
    B, m = g.shape
    pinned = lower == upper
    has_lo, has_hi = torch.isfinite(lower) & ~pinned, torch.isfinite(upper) & ~pinned
    curvature = torch.nan_to_num(sign * torch.diagonal(H, dim1=-2, dim2=-1), nan=1.0).clamp_min(
        torch.finfo(H.dtype).tiny
    )
    # Start strictly inside: the middle of a finite box, else one unit (in the control's own
    # curvature scale, 1/sqrt(curvature)) inside its one finite bound.
    unit = curvature.rsqrt()
    c = torch.where(has_lo & has_hi, 0.5 * (lower + upper),
                    torch.where(has_lo, lower + unit, torch.where(has_hi, upper - unit, torch.zeros_like(g))))
    c = torch.where(pinned, lower, c)
    ones = torch.ones_like(g)
    z_lo = torch.where(has_lo, curvature * unit, 0 * ones)
    z_hi = torch.where(has_hi, curvature * unit, 0 * ones)
    eye = torch.eye(m, dtype=H.dtype, device=H.device)
    bounded = (has_lo | has_hi).to(H.dtype)
    count = bounded.sum(-1).clamp_min(1.0)
    first_gap = None
    for _ in range(iterations):
        s_lo = torch.where(has_lo, c - lower, ones)
        s_hi = torch.where(has_hi, upper - c, ones)
        gap = ((z_lo * s_lo * has_lo + z_hi * s_hi * has_hi).sum(-1) / count).unsqueeze(-1)
        first_gap = gap if first_gap is None else first_gap
        mu = 0.1 * gap
        F = sign * ((H * c.unsqueeze(-2)).sum(-1) + g)
        d_lo, d_hi = z_lo / s_lo * has_lo, z_hi / s_hi * has_hi
        rhs = -F + torch.where(has_lo, mu / s_lo, 0 * ones) - torch.where(has_hi, mu / s_hi, 0 * ones)
        matrix = sign.unsqueeze(-1) * H + torch.diag_embed(d_lo + d_hi)  # S H + D, the VI's Jacobian
        free = ~pinned
        matrix = torch.where(free.unsqueeze(-1) & free.unsqueeze(-2), matrix, eye)
        rhs = torch.where(free, rhs, 0 * ones)
        dc = torch.linalg.solve_ex(matrix, rhs.unsqueeze(-1), check_errors=False).result.squeeze(-1)
        dz_lo = torch.where(has_lo, (mu - z_lo * s_lo - z_lo * dc) / s_lo, 0 * ones)
        dz_hi = torch.where(has_hi, (mu - z_hi * s_hi + z_hi * dc) / s_hi, 0 * ones)
        # Fraction to the boundary: every slack and multiplier stays positive.
        ratios = torch.cat([
            torch.where(has_lo & (dc < 0), -s_lo / dc, torch.inf * ones),
            torch.where(has_hi & (dc > 0), s_hi / dc, torch.inf * ones),
            torch.where(dz_lo < 0, -z_lo / dz_lo, torch.inf * ones),
            torch.where(dz_hi < 0, -z_hi / dz_hi, torch.inf * ones),
        ], dim=-1)
        alpha = (0.995 * ratios.amin(-1, keepdim=True)).clamp(max=1.0)
        # A member whose gap is down 1e-14 stops: further steps would divide by slacks of 0.
        alpha = torch.nan_to_num(torch.where(gap > 1e-14 * first_gap, alpha, 0.0), nan=0.0)
        c, z_lo, z_hi = c + alpha * dc, z_lo + alpha * dz_lo, z_hi + alpha * dz_hi
    s_lo = torch.where(has_lo, c - lower, torch.inf * ones)
    s_hi = torch.where(has_hi, upper - c, torch.inf * ones)
    # Each complementary pair: the bound is active where its multiplier outweighs its slack,
    # both measured in the control's curvature (z against curvature * s).
    at_lower = pinned | (has_lo & (z_lo > curvature * s_lo))
    at_upper = has_hi & (z_hi > curvature * s_hi)
    return at_lower, at_upper & ~at_lower


def _signs(H_cc: Tensor, m_u: int) -> Tensor:
    """S's diagonal (m,): +1 on the minimiser's rows, -1 on the maximiser's."""
    sign = torch.ones(H_cc.shape[-1], dtype=H_cc.dtype, device=H_cc.device)
    sign[m_u:] = -1.0
    return sign


def _box_sets(
    H_cc: Tensor, g_c: Tensor, H_cx: Tensor, lower: Tensor, upper: Tensor, sign: Tensor, max_iter: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """`_active_set_method` from nothing clamped, and from the interior-point guess for the
    members still unsolved. Returns [c, K] (B, m, 1 + n), at_lower, at_upper (B, m), solved (B,)."""
    none = torch.zeros_like(g_c, dtype=torch.bool)
    solution, at_lower, at_upper, solved = _active_set_method(
        H_cc, g_c, H_cx, lower, upper, sign, none, none, max_iter
    )
    if not bool(solved.all()):
        retry = (~solved).nonzero().flatten()
        guess = _interior_point_guess(H_cc[retry], g_c[retry], lower[retry], upper[retry], sign)
        again = _active_set_method(H_cc[retry], g_c[retry], H_cx[retry], lower[retry], upper[retry], sign,
                                   *guess, max_iter)
        solution, at_lower, at_upper, solved = (
            whole.index_put((retry,), part) for whole, part in zip((solution, at_lower, at_upper, solved), again)
        )
    return solution, at_lower, at_upper, solved


def _box_policy(
    H_cc: Tensor, g_c: Tensor, lower: Tensor, upper: Tensor, solution: Tensor, active: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """l (B, m) in the box, K (B, m, n) and dV (B,) of the game H_cc from an active-set solve."""
    l = torch.minimum(torch.maximum(solution[..., 0], lower), upper)
    K = solution[..., 1:]
    quadratic = (l * (H_cc * l.unsqueeze(-2)).sum(-1)).sum(-1)
    dV = (l * g_c).sum(-1) + 0.5 * quadratic
    # Where nothing is clamped, H_cc l = -g_c and (34) collapses to l'g_c / 2: take that
    # form there, so a box that does not bind gives today's solver's figures to the bit.
    dV = torch.where(active.any(-1), dV, 0.5 * (l * g_c).sum(-1))
    return l, K, dV


def box_saddle_point(
    H_cc: Tensor,
    g_c: Tensor,
    H_cx: Tensor,
    lower: Tensor,
    upper: Tensor,
    m_u: int,
    max_iter: int | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Feed-forward and feedback gains of the box-constrained local game, both players jointly.

    The active-set method starts from nothing clamped, so its first solve is the
    unconstrained saddle point of `saddle_point_policy`; a member whose sets still change
    after ``max_iter`` solves restarts from the sets an interior-point method identifies
    (`_interior_point_guess`), again for at most ``max_iter`` solves.

    Args:
        H_cc: (B, m, m) with H_uu > 0, H_vv < 0 (Remark 2 applied); g_c: (B, m); H_cx: (B, m, n).
        lower, upper: (B, m) the box of the step c (control bounds minus the nominal
            controls, so 0 is inside); entries may be -inf / +inf.
        m_u: minimiser size, to tell the players' rows apart.
        max_iter: most active-set solves per attempt (default m + 5).

    Returns:
        l (B, m), rows [u, v], inside the box; K (B, m, n), zero on clamped rows; dV (B,) the
        model's change g_c'l + l'H_cc l / 2 (eq. 34 without the collapse that needs
        H_cc l = -g_c, which fails on clamped rows); active (B, m) bool, the clamped
        controls; solved (B,) bool, False where the active sets still changed (then l is
        projected into the box and K is that of the last guess).
    """
    if max_iter is None:
        max_iter = g_c.shape[-1] + 5
    solution, at_lower, at_upper, solved = _box_sets(H_cc, g_c, H_cx, lower, upper, _signs(H_cc, m_u), max_iter)
    active = at_lower | at_upper
    l, K, dV = _box_policy(H_cc, g_c, lower, upper, solution, active)
    return l, K, dV, active, solved


def free_block_concave(H_vv: Tensor, free_v: Tensor) -> Tensor:
    """Whether the maximiser's curvature on its free components is negative definite.

    One batched Cholesky of -H_vv with the rows and columns of the held components replaced
    by the identity's: that matrix is, up to a permutation, diag(-H_FF, I), positive definite
    exactly when the free block H_FF is negative definite.

    Args:
        H_vv: (B, m_v, m_v) symmetric (its lower triangle is read); free_v: (B, m_v) bool.

    Returns:
        (B,) bool: True where H_vv's principal submatrix on the free rows and columns is
        negative definite and finite (True where no component is free).
    """
    both_free = free_v.unsqueeze(-1) & free_v.unsqueeze(-2)
    eye = torch.eye(H_vv.shape[-1], dtype=H_vv.dtype, device=H_vv.device)
    matrix = torch.where(both_free, -H_vv, eye)
    return (torch.linalg.cholesky_ex(matrix).info == 0) & torch.isfinite(matrix).flatten(1).all(-1)


def held_ends_no_better(H_vv: Tensor, grad_v: Tensor, held_v: Tensor, width_v: Tensor) -> Tensor:
    """Whether no move of the held components across their boxes can raise the maximiser's value.

    At a point where the free components' gradient vanishes and each held component's
    gradient G_i points out of the box (the KKT conditions), a step d in the box changes the
    maximiser's value by G_A'd_A + d'H_vv d / 2 <= -sum_i |G_i||d_i| + lambda+ |d_A|^2 / 2,
    the maximum over the free steps d_F of the quadratic (H_FF < 0) being d_A'S d_A / 2 with
    S = H_AA - H_AF H_FF^-1 H_FA, and lambda+ = max(lambda_max(S), 0). As |d_i| <= w_i, the
    width of the i-th box, the change is <= 0 when |G_i| >= lambda+ w_i / 2 for every held i:
    a sufficient condition that the point maximises over the whole box, not only over the
    face. It fails where a held direction of positive curvature has a bound on one side
    only (the maximiser's value is then unbounded) or a far other end that may pay more.

    Args:
        H_vv: (B, m_v, m_v) the maximiser's curvature, its free block negative definite.
        grad_v: (B, m_v) its gradient H c + g at the point (its rows of the game's gradient).
        held_v: (B, m_v) bool, the components at a bound.
        width_v: (B, m_v) upper - lower, may be +inf.

    Returns:
        (B,) bool.
    """
    free = ~held_v
    eye = torch.eye(H_vv.shape[-1], dtype=H_vv.dtype, device=H_vv.device)
    H_vv = torch.nan_to_num(H_vv)  # a diverging member is refused by its other checks; keep LAPACK clean
    free_block = torch.where(free.unsqueeze(-1) & free.unsqueeze(-2), H_vv, eye)
    coupling = torch.where(free.unsqueeze(-1) & held_v.unsqueeze(-2), H_vv, torch.zeros_like(H_vv))
    # X = H_FF^-1 H_FA on the free rows and held columns, zero elsewhere, so that on the held
    # rows and columns H_vv - H_vv X = H_AA - H_AF H_FF^-1 H_FA.
    X = torch.linalg.solve_ex(free_block, coupling, check_errors=False).result
    S = torch.where(held_v.unsqueeze(-1) & held_v.unsqueeze(-2), H_vv - H_vv @ X, torch.zeros_like(H_vv))
    S = torch.nan_to_num(0.5 * (S + S.mT))
    top = torch.linalg.eigvalsh(S)[..., -1].clamp_min(0.0).unsqueeze(-1)
    enough = (top == 0) | (2.0 * grad_v.abs() >= top * width_v) | free
    return enough.all(-1)


def unclamped_box_saddle_point(
    H_cc: Tensor,
    H_vv: Tensor,
    g_c: Tensor,
    H_cx: Tensor,
    lower: Tensor,
    upper: Tensor,
    m_u: int,
    retry: Tensor,
    max_iter: int | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """`box_saddle_point`, retried with the maximiser's curvature as it was before Remark 2.

    Remark 2 asks Theta_vv (27f) to be negative definite so that (28b) has a maximiser. On
    a face of the box where the held components v_A sit at their bounds, the maximiser's
    problem over its free components v_F is concave iff their block H_FF is negative
    definite; a direction along which Theta_vv is convex but that is held at its bound
    cannot be exploited near the point, as the maximum of a function convex in v_i over an
    interval lies at an end. Which end, the KKT sign of the held gradient says locally and
    `held_ends_no_better` over the whole box. The point found then is a saddle point of the
    box game with Theta_vv unclamped (and Theta_uu as Remark 2 leaves it): u minimises the
    convex minimiser's problem, v maximises over the box.

    For the ``retry`` members, the active-set method runs again on H_cc with its maximiser
    block replaced by ``H_vv``, started from the active sets of the clamped game's saddle
    point. A member is accepted where these sets reproduce themselves, ``H_vv``'s block on
    the free components is negative definite (`free_block_concave`) and `held_ends_no_better`
    holds; its l, K and dV are then those of the unclamped game. Every other member's
    results are `box_saddle_point`'s on H_cc, to the bit.

    Args:
        H_cc: (B, m, m) Remark 2 applied; H_vv: (B, m_v, m_v) the maximiser's block before it.
        g_c, H_cx, lower, upper, m_u, max_iter: as `box_saddle_point`.
        retry: (B,) bool, the members to retry (where ``H_vv`` is not negative definite).

    Returns:
        l, K, dV, active, solved as `box_saddle_point`, and accepted (B,) bool.
    """
    if max_iter is None:
        max_iter = g_c.shape[-1] + 5
    sign = _signs(H_cc, m_u)
    solution, at_lower, at_upper, solved = _box_sets(H_cc, g_c, H_cx, lower, upper, sign, max_iter)
    accepted = torch.zeros_like(solved)
    H = H_cc
    if bool(retry.any()):
        idx = retry.nonzero().flatten()
        H_try = H_cc[idx].clone()
        H_try[:, m_u:, m_u:] = H_vv[idx]
        lo, hi = lower[idx], upper[idx]
        part, part_lower, part_upper, part_solved = _active_set_method(
            H_try, g_c[idx], H_cx[idx], lo, hi, sign, at_lower[idx], at_upper[idx], max_iter
        )
        held_v = (part_lower | part_upper)[:, m_u:]
        c = torch.minimum(torch.maximum(part[..., 0], lo), hi)
        grad_v = ((H_try * c.unsqueeze(-2)).sum(-1) + g_c[idx])[:, m_u:]
        ok = part_solved & torch.isfinite(part).flatten(1).all(-1) & torch.isfinite(grad_v).all(-1)
        ok &= free_block_concave(H_vv[idx], ~held_v)
        ok &= held_ends_no_better(H_vv[idx], grad_v, held_v, (hi - lo)[:, m_u:])
        keep = idx[ok]
        accepted = accepted.index_put((keep,), torch.ones_like(keep, dtype=torch.bool))
        solution = solution.index_put((keep,), part[ok])
        at_lower = at_lower.index_put((keep,), part_lower[ok])
        at_upper = at_upper.index_put((keep,), part_upper[ok])
        solved = solved.index_put((keep,), part_solved[ok])
        H = H_cc.index_put((keep,), H_try[ok])
    active = at_lower | at_upper
    l, K, dV = _box_policy(H, g_c, lower, upper, solution, active)
    return l, K, dV, active, solved, accepted
