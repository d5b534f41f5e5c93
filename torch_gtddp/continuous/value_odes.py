"""The backward pass: the value ODEs (17a-c) integrated from t_f to 0, and the policy (12)-(16) at the grid times.

The value ODEs (17a-c) from the terminal conditions (18) are integrated from t_f to 0 as one
matrix Riccati equation for V_hat = [[2V, V_x'], [V_x, V_xx]], with E (the integral of (17a)
less L, the expected change) alongside: state [E, V_hat] flattened (B, 1+(n+1)^2). Each
evaluation solves the local game (10a-i), (12)-(16) in three small products
(`value_rates`); what depends on t only (F_x, F_u, F_v, L's derivatives at the interpolated
nominal, Q_cc^{-1}) a `stages.StageCache` evaluates, for the whole batch, at many stage times
per vmapped call (`value_coefficients`). The integration is `integration._integrate`'s, or
under ``ode_solver="exponential"`` `exponential.integrate_value_riccati`'s: since H does not
depend on V, the same coefficients make (17a-c) a Riccati equation solved interval by
interval by matrix exponentials.

The backward pass gives ``policy.stats`` its ``nfe_backward``, the function evaluations of the
value ODEs (for "exponential": the coefficient samples), and ``derivative_calls_backward``, the
vmapped derivative calls behind them; "exponential" adds ``backward_error_estimate`` and
``backward_intervals`` (`exponential.ExponentialValues`).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch
from torch import Tensor

from torch_gtddp.continuous.exponential import integrate_value_riccati
from torch_gtddp.continuous.integration import _Field, _integrate
from torch_gtddp.continuous.interpolation import NominalPath, nominal_path
from torch_gtddp.continuous.lyapunov import LyapunovJacobian
from torch_gtddp.continuous.stages import StageCache
from torch_gtddp.core import smallmat
from torch_gtddp.core.derivatives import cost_expansion, dynamics_jacobians, terminal_expansion
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.regularization import regularize_hessian
from torch_gtddp.core.saddle import saddle_point_policy, value_expansion
from torch_gtddp.core.trajectory import Policy, Trajectory


class ValuePath(NamedTuple):
    """The value expansion along a nominal at the grid times, from (17a-c) and (18).

    Attributes:
        V (B, N+1), V_x (B, N+1, n), V_xx (B, N+1, n, n): V_bar and its derivatives.
        expected: (B,) the integral over [0, t_f] of (17a)'s terms beyond L, integrated with
            the value (a boundary layer at t_f, as in stiff games, escapes a grid quadrature).
        failed: (B,) members whose integration turned non-finite or beyond the limit.
        stats: ``nfe_backward`` and ``derivative_calls_backward``, the vmapped derivative
            calls that served those evaluations (see `stages`).
    """

    V: Tensor
    V_x: Tensor
    V_xx: Tensor
    expected: Tensor
    failed: Tensor
    stats: dict


def value_path(
    problem: Problem,
    nominal: Trajectory,
    params: Tensor | None,
    options: SolverOptions,
    *,
    regularize: Tensor | None = None,
    damping: tuple[Tensor, Tensor] | None = None,
) -> ValuePath:
    """Integrate (17a-c) from t_f to 0 along ``nominal``, from the terminal conditions (18).

    The state is [E, V_hat] (B, 1+(n+1)^2), V_hat = [[2V, V_x'], [V_x, V_xx]] flattened
    (`augmented`) and E the integral of (17a) less L: the batch shares one adaptive step.
    Each evaluation is `value_rates`, three small products; what it needs of the local
    game that depends on t only (F_x, F_c, L's derivatives, Q_cc^{-1}) a `StageCache`
    evaluates in blocks (`value_coefficients`).
    ``regularize`` (B,) bool: the members to which Remark 2 is applied (to L_cc, at every
    evaluation); None: none.
    """
    n, m_u, times = problem.n, problem.m_u, problem.times
    B = nominal.x.shape[0]
    path = nominal_path(problem, nominal, params)
    if regularize is not None and not bool(regularize.any()):
        regularize = None  # nobody needs it: skip the eigendecompositions

    def game_at(t: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # `value_coefficients` at times t (P,)
        F_x, F_c, L, L_z, L_zz = _expansion_along(problem, path, t, params)
        return value_coefficients(F_x, F_c, L, L_z, damped(L_zz, damping, n, m_u), regularize, m_u,
                                  options.xi_u, options.xi_v)

    coefficients = StageCache(game_at, times, nominal.x.dtype, reverse=True)

    def rates(t: Tensor, y: Tensor) -> Tensor:  # -[(17a) less L, (17a-c)] for [E, V_hat]
        return value_rates(*coefficients(t), y)

    def rates_and_jacobian(t: Tensor, y: Tensor) -> tuple[Tensor, LyapunovJacobian]:
        return value_rates_and_jacobian(*coefficients(t), y)

    V, V_x, V_xx = terminal_expansion(problem.terminal_cost, nominal.x[:, -1], params)  # (18a-c)
    y0 = torch.cat([torch.zeros_like(V)[:, None], augmented(V, V_x, V_xx).flatten(1)], dim=-1)
    # The value escapes to infinity at a conjugate point; what counts as escaping is relative
    # to the member's terminal value, since a stiff cost (the quadrotor's Q_f = 1e7) starts
    # with |V| far above any state bound.
    limit = options.max_state * y0.abs().amax(dim=-1, keepdim=True).clamp_min(1.0)
    if options.ode_solver == "exponential":
        return _exponential_value_path(game_at, times, augmented(V, V_x, V_xx), limit[:, 0], options)
    field = _Field(rates, y0, limit, cache=coefficients, jacobian=rates_and_jacobian)
    y = _integrate(field, times, options, reverse=True).transpose(0, 1)  # (B, N+1, D), t_0..t_N
    stats = {"nfe_backward": field.nfe, "derivative_calls_backward": coefficients.calls}
    V_hat = y[..., 1:].reshape(B, -1, n + 1, n + 1)
    return ValuePath(V_hat[..., 0, 0] / 2, V_hat[..., 1:, 0], V_hat[..., 1:, 1:], y[:, 0, 0], field.failed(y), stats)


def _exponential_value_path(
    game_at: Callable[[Tensor], tuple[Tensor, Tensor, Tensor]], times: Tensor, V_hat_final: Tensor, limit: Tensor,
    options: SolverOptions,
) -> ValuePath:
    """`value_path` by interval exponentials (`exponential.integrate_value_riccati`): the
    coefficients sampled three times per interval in one call per refinement round, which
    ``nfe_backward`` and ``derivative_calls_backward`` count."""
    solution = integrate_value_riccati(game_at, times, V_hat_final, options.rtol, options.atol, limit)
    stats = {"nfe_backward": solution.samples, "derivative_calls_backward": solution.calls,
             "backward_error_estimate": solution.error_estimate, "backward_intervals": solution.intervals}
    V_hat = solution.V_hat
    return ValuePath(V_hat[..., 0, 0] / 2, V_hat[..., 1:, 0], V_hat[..., 1:, 1:], solution.expected, solution.failed,
                     stats)


def damped(L_zz: Tensor, damping: tuple[Tensor, Tensor] | None, n: int, m_u: int) -> Tensor:
    """L_zz (B, ..., n+m, n+m) with each member's control block regularised: L_uu + mu_u I,
    L_vv - mu_v I (``damping`` = (mu_u, mu_v), each (B,)); unchanged for None."""
    if damping is None:
        return L_zz
    mu_u, mu_v = damping
    m = L_zz.shape[-1] - n
    shift = torch.cat([mu_u[:, None].expand(-1, m_u), -mu_v[:, None].expand(-1, m - m_u)], dim=-1)
    shift = torch.diag_embed(torch.cat([torch.zeros_like(shift[:, :1]).expand(-1, n), shift], dim=-1))
    return L_zz + shift.reshape(shift.shape[0], *([1] * (L_zz.dim() - 3)), *shift.shape[1:])


def augmented(V: Tensor, V_x: Tensor, V_xx: Tensor) -> Tensor:
    """The value expansion as one symmetric matrix V_hat = [[2V, V_x'], [V_x, V_xx]] (..., n+1, n+1).

    With z = [1, dx], V + V_x'dx + dx'V_xx dx/2 = z'V_hat z/2, and (17a-c) become one
    matrix Riccati equation for V_hat (`value_rates`).
    """
    top = torch.cat([2 * V[..., None, None], V_x[..., None, :]], -1)
    return torch.cat([top, torch.cat([V_x[..., None], V_xx], -1)], -2)


def value_coefficients(
    F_x: Tensor,
    F_c: Tensor,
    L: Tensor,
    L_z: Tensor,
    L_zz: Tensor,
    regularize: Tensor | None,
    m_u: int,
    xi_u: float,
    xi_v: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """The parts of the local game (10a-i) that depend on t only, as `value_rates` takes them.

    In z = [1, dx] the linearised dynamics are dz/dt = F_hat z + G_hat dc with
    F_hat = [[0, 0], [0, F_x]], G_hat = [[0], [F_c]], and L's expansion is
    z'L_hat z/2 + [L_c, L_cx] z dc + dc'L_cc dc/2 with L_hat = [[2L, L_x'], [L_x, L_xx]].

    Args:
        F_x (B, P, n, n), F_c (B, P, n, m), L (B, P), L_z (B, P, n+m), L_zz (B, P, n+m, n+m):
            along the nominal at P times; regularize: (B,) bool, the members whose
            Q_cc = L_cc gets Remark 2, or None.

    Returns:
        minus_T (B, P, n+1+m, n+1): -[F_hat, G_hat]'; minus_L_tilde (B, P, n+1+m, n+1):
        -[[L_hat/2], [L_c, L_cx]]; H (B, P, m, m): Q_cc^{-1} (10e, f, i), Remark 2 applied
        where asked.
    """
    n, m = F_c.shape[-2:]
    B, P = L.shape
    Q_cc = L_zz[..., n:, n:]  # (10e, f, i)
    if regularize is not None:
        # torch.where, not the clamp for all: a member alone would not be clamped at all.
        clamped = regularize_hessian(Q_cc.flatten(0, 1), m_u, xi_u, xi_v)[0].reshape(Q_cc.shape)
        Q_cc = torch.where(regularize[:, None, None, None], clamped, Q_cc)
    minus_T = F_x.new_zeros(B, P, n + 1 + m, n + 1)
    minus_T[..., 1 : n + 1, 1:] = -F_x.mT
    minus_T[..., n + 1 :, 1:] = -F_c.mT
    minus_L_tilde = torch.empty_like(minus_T)
    rows = minus_L_tilde[..., 1:, :]
    rows[..., 0] = -L_z
    rows[..., 1:] = -L_zz[..., :n]
    rows[..., :n, :] *= 0.5  # the x rows hold L_hat/2
    minus_L_tilde[..., 0, 0] = -L
    minus_L_tilde[..., 0, 1:] = rows[..., :n, 0]
    # Unrolled elimination: a few kernels for all B*P matrices, where LAPACK's batched
    # inverse runs a call per matrix. Not after Remark 2: a clamped Q_cc has eigenvalues
    # near xi, where pivoted LU is the safer choice.
    if m <= 4 and regularize is None:
        eye = torch.eye(m, dtype=Q_cc.dtype, device=Q_cc.device).expand(B * P, m, m)
        H = smallmat.solve_quasidefinite(Q_cc.reshape(B * P, m, m), eye).reshape(B, P, m, m)
    else:
        H = torch.linalg.inv_ex(Q_cc).inverse
    return minus_T, minus_L_tilde, H


def value_rates(minus_T: Tensor, minus_L_tilde: Tensor, H: Tensor, y: Tensor) -> Tensor:
    """d[E, V_hat]/dt: minus (17a) less L, and minus (17a-c) for V_hat (`augmented`).

    The local game (10a-i) in z = [1, dx] (`value_coefficients`): with R = [Q_c, Q_cx] =
    [L_c, L_cx] + G_hat'V_hat (10b-c, g-h) and H = Q_cc^{-1}, the saddle point
    [l, K] = -H R (12)-(16) turns (17a-c) into

        -dV_hat/dt = A + A',  A = L_hat/2 + F_hat'V_hat - R'HR/2,

    whose corner is 2(L + dV) with dV = -Q_c'HQ_c/2 = l'Q_c/2 (17a), its first column
    Q_x - Q_xc H Q_c = Q_x + Q_xc l (17b), and its lower block Q_xx + Q_xc K with
    Q_xx = L_xx + F_x'V_xx + V_xx F_x (17c). The same values as `_LocalGame` with
    `saddle.value_expansion`, to rounding, from three small products.

    Args:
        minus_T, minus_L_tilde, H: (B, ...) slices at one time of `value_coefficients`'
            results; y (B, 1+(n+1)^2): E, then V_hat flattened.

    Returns:
        (B, 1+(n+1)^2): -dV, then -(A + A') flattened.
    """
    B, k = y.shape[0], minus_T.shape[-1]
    minus_P = torch.baddbmm(minus_L_tilde, minus_T, y[:, 1:].reshape(B, k, k))  # -[L_hat/2 + F_hat'V_hat; R]
    minus_R = minus_P[:, k:]
    H_R = torch.bmm(H, minus_R)
    minus_A = torch.baddbmm(minus_P[:, :k], minus_R.mT, H_R, alpha=0.5)
    dV = -0.5 * (minus_R[:, :, 0] * H_R[:, :, 0]).sum(-1, keepdim=True)  # -Q_c'HQ_c/2
    return torch.cat([-dV, (minus_A + minus_A.mT).flatten(1)], dim=-1)


def value_rates_and_jacobian(
    minus_T: Tensor, minus_L_tilde: Tensor, H: Tensor, y: Tensor
) -> tuple[Tensor, LyapunovJacobian]:
    """`value_rates` (B, D) and its Jacobian d rates / d y, D = 1+(n+1)^2, in closed form.

    With M = F_hat + G_hat [l, K] the closed loop of the local game, a change W of V_hat
    changes R by G_hat'W, and since the saddle point makes the rates stationary in [l, K],
    -d(A + A') = -(M'W + W'M): a Lyapunov operator, held as M' (`LyapunovJacobian`, whose
    shifted solves take a Schur form of M' where a dense J would take an LU of D x D). The
    corner rate Q_c'HQ_c/2 changes by (G_hat H Q_c)'W[:, 0]; nothing depends on E.
    """
    B, k = y.shape[0], minus_T.shape[-1]
    minus_G_t = minus_T[:, k:]  # -G_hat' (B, m, k)
    H_R = torch.bmm(H, torch.baddbmm(minus_L_tilde[:, k:], minus_G_t, y[:, 1:].reshape(B, k, k)))  # -HR
    M_t = -minus_T[:, :k] - torch.bmm(H_R.mT, minus_G_t)  # M' (B, k, k)
    g = torch.bmm(minus_G_t.mT, H_R[:, :, :1]).squeeze(-1)  # the E row, on W[:, 0]
    return value_rates(minus_T, minus_L_tilde, H, y), LyapunovJacobian(M_t, g)


def backward(
    problem: Problem, nominal: Trajectory, params: Tensor | None, options: SolverOptions,
    damping: tuple[Tensor, Tensor] | None = None,
) -> Policy:
    """`value_path` along ``nominal``, then the policy (12)-(16) at the grid times.

    ``damping``: None, or per-member (mu_u, mu_v), each (B,): the game with L_uu + mu_u I and
    L_vv - mu_v I (`damped`), in the value ODEs and in the policy alike.

    Returns:
        a `Policy` with l (B, N+1, m), K (B, N+1, m, n); ``expected_change`` is
        `ValuePath.expected`; clamped_u/clamped_v
        and no_saddle count grid times where L_uu / L_vv lack the definiteness (38)-(39)
        ask for (Remark 2 then regularises L_cc; along a checked nominal they are zero).
    """
    n, m_u, times = problem.n, problem.m_u, problem.times
    B = nominal.x.shape[0]
    F_x, F_u, F_v = dynamics_jacobians(problem.dynamics, nominal.x, nominal.u, nominal.v, times, params)
    _, L_z, L_zz = cost_expansion(problem.running_cost, nominal.x, nominal.u, nominal.v, times, params)
    L_zz = damped(L_zz, damping, n, m_u)
    # Q_cc = L_cc (10e, f, i) does not involve V: its definiteness is a property of the
    # nominal, checked here at the grid times once per pass rather than at every evaluation.
    _, clamped_u, clamped_v, no_saddle = regularize_hessian(
        L_zz[..., n:, n:].flatten(0, 1), m_u, options.xi_u, options.xi_v
    )
    # Remark 2 per member: a member whose L_cc has (38)-(39) everywhere is solved exactly as
    # it would be alone, unregularised, whatever the others need (flags are 0/1 in the dtype).
    regularize = (clamped_u + clamped_v).reshape(B, -1).amax(dim=1) > 0  # (B,)
    values = value_path(problem, nominal, params, options, regularize=regularize, damping=damping)

    # The policy at the B*(N+1) grid points, flattened member-major: each member's switch
    # repeated over its N+1 grid times.
    at_knots = regularize.repeat_interleave(times.numel())
    game = _LocalGame(n, m_u, at_knots, options.xi_u, options.xi_v)
    l, K, _, _, _ = game(
        F_x.flatten(0, 1),
        torch.cat([F_u, F_v], -1).flatten(0, 1),
        L_z.flatten(0, 1),
        L_zz.flatten(0, 1),
        values.V_x.flatten(0, 1),
        values.V_xx.flatten(0, 1),
    )
    l, K = l.reshape(B, -1, l.shape[-1]), K.reshape(B, -1, *K.shape[1:])
    finite = ~values.failed & torch.isfinite(l).flatten(1).all(1) & torch.isfinite(K).flatten(1).all(1)
    counts = [flag.reshape(B, -1).sum(1).round().long() for flag in (clamped_u, clamped_v, no_saddle)]
    return Policy(l, K, values.expected, *counts, finite, stats=dict(values.stats))


def _expansion_along(
    problem: Problem, path: NominalPath, t: Tensor, params: Tensor | None
) -> tuple[Tensor, ...]:
    """F_x (B, P, n, n), F_c (B, P, n, m), L (B, P), L_z (B, P, n+m), L_zz at the nominal at t (P,)."""
    m_u = problem.m_u
    x, c = path.at(*path.locate(t))
    at = (x, c[..., :m_u], c[..., m_u:], t, params)
    F_x, F_u, F_v = dynamics_jacobians(problem.dynamics, *at)
    return (F_x, torch.cat([F_u, F_v], dim=-1), *cost_expansion(problem.running_cost, *at))


class _LocalGame:
    """The local game (10a-i) at R points, its saddle-point policy (12)-(16) and value rates (17).

    ``regularize``: (R,) bool, the points whose L_cc gets Remark 2, or None for none.
    """

    def __init__(self, n: int, m_u: int, regularize: Tensor | None, xi_u: float, xi_v: float):
        if regularize is not None and not bool(regularize.any()):
            regularize = None  # nobody needs it: skip the eigendecompositions
        self.n, self.m_u, self.regularize, self.xi_u, self.xi_v = n, m_u, regularize, xi_u, xi_v

    def __call__(
        self, F_x: Tensor, F_c: Tensor, L_z: Tensor, L_zz: Tensor, V_x: Tensor, V_xx: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """
        Args:
            F_x (R, n, n), F_c (R, n, m): dynamics Jacobians; L_z (R, n+m), L_zz (R, n+m, n+m):
            L's gradient and Hessian in z = [x, u, v]; V_x (R, n), V_xx (R, n, n).

        Returns:
            l (R, m), K (R, m, n), and dV (R,), V_x rate (R, n), V_xx rate (R, n, n): the
            right-hand sides of (17a) less L, (17b), (17c).
        """
        n = self.n
        Q_x = L_z[:, :n] + (F_x.mT @ V_x.unsqueeze(-1)).squeeze(-1)  # (10a)
        Q_c = L_z[:, n:] + (F_c.mT @ V_x.unsqueeze(-1)).squeeze(-1)  # (10b-c)
        V_xx_F_x = V_xx @ F_x
        Q_xx = L_zz[:, :n, :n] + V_xx_F_x + V_xx_F_x.mT  # (10d)
        Q_cc = L_zz[:, n:, n:]  # (10e, f, i)
        Q_cx = L_zz[:, n:, :n] + F_c.mT @ V_xx  # (10g-h)
        if self.regularize is not None:  # Remark 2, only for members whose L_cc lacks (38)-(39)
            # torch.where, not the clamp for all: eigh's reconstruction of a definite L_cc
            # differs from it by rounding, and a member alone would not be clamped at all.
            clamped = regularize_hessian(Q_cc, self.m_u, self.xi_u, self.xi_v)[0]
            Q_cc = torch.where(self.regularize[:, None, None], clamped, Q_cc)
        l, K = saddle_point_policy(Q_cc, Q_c, Q_cx)  # (12)-(16)
        return (l, K, *value_expansion(Q_x, Q_xx, Q_c, Q_cx, l, K))  # (17a-c)


def maximiser_at_least(mu_u: Tensor, mu_v: Tensor) -> tuple[Tensor, Tensor]:
    """(mu_u, max(mu_v, mu_u)), each (B,): the damping the continuous value ODEs apply.

    Damping the minimiser alone hands the maximiser relative authority, and in continuous
    time nothing checks the game knot by knot (Q_vv = L_vv - mu_v I is negative whatever V
    is): the loss shows up only as a conjugate point, the value escaping to infinity. On the
    flip, whose players share one channel, mu_u = 10 with mu_v = 0 escapes from hover, and
    so does mu_u = 5 with mu_v = 2.5 along the second iterate, where (5, 5) and (20, 20)
    step well (docs/results.md). The
    discrete method needs no such floor: its saddle check raises mu_v knot by knot.
    """
    return mu_u, torch.maximum(mu_v, mu_u)
