"""Continuous-time GT-DDP (Sec. II, Algorithm 1) as the three steps `solve` iterates.

Representation. On the grid t_k = k*dt, k = 0..N (``problem.times``) a continuous nominal is
a `Trajectory` with x (B, N+1, n), u (B, N+1, m_u) and v (B, N+1, m_v): the controls are
piecewise linear through their N+1 samples (``problem.u_init`` (B, N, m_u) gets its last row
repeated), and between grid times the state is the cubic Hermite interpolant with slopes
F(x_k, u_k, v_k, t_k) (`interpolation.NominalPath`). The gains of a backward pass are
sampled at the N+1 grid times and interpolated linearly by the forward pass.

Integration. Every pass integrates the whole batch with torchdiffeq's dopri5, or with the
stiff `rosenbrock` integrator under ``ode_solver="rosenbrock23"`` (rtol, atol from the
options): all members' states are one (B, D) tensor, so the batch shares one adaptive step,
controlled by the worst member's error (`_worst_member_rms`); no Python loop runs over
members. The interpolated nominal,
controls and gains are continuous but kinked at the grid times, so each pass is one
``odeint`` call with every grid time a ``step_t`` (`_integrate`): no step straddles a
kink. (``jump_t`` is for discontinuous right-hand sides: it would re-evaluate the rate after
every grid time, where ours is continuous.) A member whose integrated quantities turn non-finite or exceed
``options.max_state`` (for the value path: ``max_state`` times the member's largest terminal
|V|, |V_x|, |V_xx|) is stopped (zero rate from its next step on), so it neither aborts
nor steers the others, and is reported as failed.

Passes.
- backward: the value ODEs (17a-c) from the terminal conditions (18), integrated from t_f
  to 0 as one matrix Riccati equation for V_hat = [[2V, V_x'], [V_x, V_xx]], with E (the
  integral of (17a) less L, the expected change) alongside: state [E, V_hat] flattened
  (B, 1+(n+1)^2). Each evaluation solves the local game (10a-i), (12)-(16) in three small
  products (`value_rates`); what depends on t only (F_x, F_u, F_v, L's derivatives at the
  interpolated nominal, Q_cc^{-1}) a `stages.StageCache` evaluates, for the whole batch, at
  many stage times per vmapped call (`value_coefficients`).
- forward "nonlinear": (1) under u = u_bar + gamma*l_u + K_u (x - x_bar), v likewise, as
  c = offset(t) + K(t) x with the offset folded once per stage time (a `StageCache` again);
  the new controls are the policy's values at the grid times, and the new nominal is what
  they fly: (1) integrated again under them, open loop, with the running cost alongside
  (state [x, int L dt]). Between grid times the law that flew and the linear interpolant of
  its samples differ by O(dt^2): the flown states are not what the nominal's controls fly,
  and the value ODEs (which linearise about those controls) and the step rule's reference
  cost would describe two trajectories (`flown_nominal`).
- forward "linearized": Algorithm 1, lines 8-10: (8) for dx under dc = l + K dx, then
  c_bar += gamma*dc at the grid times, then an open-loop rollout of (1) with its cost.

Function evaluations of each integration are counted: ``policy.stats`` gets
``nfe_backward`` (and ``derivative_calls_backward``, the vmapped derivative calls behind
them) from the backward pass, and ``nfe_forward`` from the forward passes of the same
iteration (each adds its count to the policy it is given).
"""

from __future__ import annotations

import bisect
from typing import Callable, NamedTuple

import torch
from torch import Tensor
from torchdiffeq import odeint

from torch_gtddp.continuous import rosenbrock
from torch_gtddp.continuous.interpolation import NominalPath, linear, locate, time_major
from torch_gtddp.continuous.lyapunov import LyapunovJacobian
from torch_gtddp.continuous.stages import StageCache
from torch_gtddp.core import smallmat
from torch_gtddp.core.checks import require_definite
from torch_gtddp.core.derivatives import (
    cost_expansion,
    dynamics_jacobians,
    evaluate_at_knots,
    evaluate_over_members,
    member_jacobian,
    over_members,
    terminal_expansion,
)
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.regularization import regularize_hessian
from torch_gtddp.core.saddle import saddle_point_policy, value_expansion
from torch_gtddp.core.trajectory import Policy, Trajectory


def _refuse_bounds(problem: Problem) -> None:
    """Control bounds are the discrete method's only.

    Here the local game is solved at every evaluation of the value ODEs' right-hand side;
    on a box its active sets switch inside an integration step, so the right-hand side
    jumps there and the adaptive step control of dopri5 / rosenbrock23 (which assumes a
    smooth field) would have to locate every switch, per member, to keep its order.
    """
    for name in ("u_bounds", "v_bounds"):
        if getattr(problem, name) is not None:
            raise ValueError(
                f"{name}: control bounds are not available with method='continuous' (the box game's "
                "active sets switch inside ODE steps, a non-smooth value-ODE right-hand side the "
                "adaptive integrators cannot step over); use method='discrete'"
            )


def initial(problem: Problem, options: SolverOptions) -> tuple[Trajectory, Tensor]:
    """Roll the initial controls out from x0 and check L's curvature along the result.

    ``problem.u_init`` (B, N, m_u) and ``v_init`` get their last row repeated to N+1 samples.

    Raises:
        ValueError: naming ``running_cost`` where L_uu is not positive definite or L_vv not
            negative definite at some grid time of the initial nominal (eqs. 10e-f, 38-39).
    """
    _refuse_bounds(problem)
    u, v = _extend(problem.u_init), _extend(problem.v_init)
    traj, cost, _ = rollout(problem, problem.x0, u, v, problem.params, options)
    _require_saddle_curvature(problem, traj, traj.is_sane(options.max_state))
    return traj, cost


def initial_from(problem: Problem, warm: Trajectory, K: Tensor, options: SolverOptions) -> tuple[Trajectory, Tensor]:
    """The first nominal from a warm start: ``warm`` (controls (B, N+1, m)) tracked by
    c = c_w + K (x - x_w) from x0 = ``warm.x[:, 0]``, K (B, N+1, m, n), integrated like the
    nonlinear forward pass; and its cost. Raises like `initial`."""
    _refuse_bounds(problem)
    traj, cost, _ = flown_nominal(problem, warm, Policy.feedback(K), problem.params, options)
    _require_saddle_curvature(problem, traj, traj.is_sane(options.max_state) & torch.isfinite(cost))
    return traj, cost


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
    field = _Field(rates, y0, limit, cache=coefficients, jacobian=rates_and_jacobian)
    y = _integrate(field, times, options, reverse=True).transpose(0, 1)  # (B, N+1, D), t_0..t_N
    stats = {"nfe_backward": field.nfe, "derivative_calls_backward": coefficients.calls}
    V_hat = y[..., 1:].reshape(B, -1, n + 1, n + 1)
    return ValuePath(V_hat[..., 0, 0] / 2, V_hat[..., 1:, 0], V_hat[..., 1:, 1:], y[:, 0, 0], field.failed(y), stats)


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


def forward(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Trajectory, Tensor]:
    """The next nominal and its cost J = phi(x(t_f)) + int L dt, (B,).

    Adds its function evaluations to ``policy.stats["nfe_forward"]``.
    """
    if options.forward_pass == "nonlinear":
        traj, cost, nfe = flown_nominal(problem, nominal, policy, params, options)
    else:
        u, v, nfe_update = linearized_update(problem, nominal, policy, params, options)
        traj, cost, nfe = rollout(problem, nominal.x[:, 0], u, v, params, options)
        nfe += nfe_update
    # Summed: a step rule may run several forward passes on one policy in an iteration.
    policy.stats["nfe_forward"] = policy.stats.get("nfe_forward", 0) + nfe
    return traj, cost


def flown_nominal(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Trajectory, Tensor, int]:
    """The nominal the nonlinear forward pass leaves: `policy_rollout`'s controls, and the
    states and cost (B,) they give under `rollout`, so that the value ODEs (which linearise
    about piecewise-linear controls) and the cost describe one trajectory. A member whose
    closed-loop pass failed is not integrated again (cost NaN).

    Returns:
        the trajectory, its cost (B,) and the function evaluations of both integrations.
    """
    flown, closed_loop_cost, nfe = policy_rollout(problem, nominal, policy, params, options)
    traj, cost, nfe_open = rollout(problem, nominal.x[:, 0], flown.u, flown.v, params, options,
                                   skip=~torch.isfinite(closed_loop_cost))
    return traj, cost, nfe + nfe_open


def rollout(
    problem: Problem, x0: Tensor, u: Tensor, v: Tensor, params: Tensor | None, options: SolverOptions,
    skip: Tensor | None = None,
) -> tuple[Trajectory, Tensor, int]:
    """(1) under the piecewise-linear controls u (B, N+1, m_u), v (B, N+1, m_v) from x0 (B, n).

    ``skip`` (B,): members not to integrate (cost NaN), besides those with non-finite controls.

    Returns:
        the trajectory, its cost (B,) (NaN for a member whose integration failed) and the
        number of function evaluations.
    """
    c = torch.cat([u, v], dim=-1)
    c_samples = time_major(c)

    def controls_at(t: Tensor) -> tuple[Tensor]:  # c (B, P, m) at times t (P,)
        return (linear(c_samples, *locate(t, problem.dt, problem.num_steps)),)

    skip = ~torch.isfinite(c).flatten(1).all(dim=1) | (False if skip is None else skip)
    x, cost, nfe = _integrate_with_cost(problem, controls_at, False, x0, params, options, skip=skip)
    return Trajectory(x, u, v), cost, nfe


def policy_rollout(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Trajectory, Tensor, int]:
    """The nonlinear forward pass's flight: (1) under c = c_bar + gamma*l + K (x - x_bar), c = [u, v].

    l, K and c_bar are interpolated linearly between the grid times, x_bar by `NominalPath`.
    The new controls are the policy's values at the grid times.

    Returns:
        the trajectory, its cost (B,) and the number of function evaluations.
    """
    m_u, gamma = problem.m_u, options.gamma
    path = nominal_path(problem, nominal, params)
    l_samples, K_samples = time_major(policy.l), time_major(policy.K)

    def policy_at(t: Tensor) -> tuple[Tensor, Tensor]:  # c = offset + K x at times t (P,)
        k, s = path.locate(t)
        x_bar, c_bar = path.at(k, s)
        K = linear(K_samples, k, s)
        # c_bar + gamma*l - K x_bar, folded once per time rather than at every evaluation
        # (its rounding, eps*|K x_bar|, is far below any ODE tolerance).
        offset = c_bar + gamma * linear(l_samples, k, s) - (K @ x_bar.unsqueeze(-1)).squeeze(-1)
        return offset.unsqueeze(-1), K

    x, cost, nfe = _integrate_with_cost(
        problem, policy_at, True, nominal.x[:, 0], params, options, skip=~policy.finite
    )
    c = _affine(path.c, policy.l, policy.K, x - nominal.x, gamma)
    return Trajectory(x, c[..., :m_u], c[..., m_u:]), cost, nfe


def linearized_update(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Tensor, Tensor, int]:
    """Algorithm 1, lines 8-10: integrate (8) under dc = l + K dx, then c_bar + gamma*dc.

    Returns:
        the updated u (B, N+1, m_u), v (B, N+1, m_v) and the number of function evaluations.
    """
    m_u = problem.m_u
    path = nominal_path(problem, nominal, params)
    l_samples, K_samples = time_major(policy.l), time_major(policy.K)

    def linearization(t: Tensor) -> tuple[Tensor, ...]:  # F_x, F_c, l, K at times t (P,)
        k, s = path.locate(t)
        x_bar, c_bar = path.at(k, s)
        at = (x_bar, c_bar[..., :m_u], c_bar[..., m_u:], t, params)
        F_x, F_u, F_v = dynamics_jacobians(problem.dynamics, *at)
        return F_x, torch.cat([F_u, F_v], dim=-1), linear(l_samples, k, s), linear(K_samples, k, s)

    coefficients = StageCache(linearization, problem.times, nominal.x.dtype, reverse=False)

    def rates(t: Tensor, dx: Tensor) -> Tensor:  # (8) under dc = l + K dx
        F_x, F_c, l, K = coefficients(t)
        dc = l + (K @ dx.unsqueeze(-1)).squeeze(-1)
        return (F_x @ dx.unsqueeze(-1) + F_c @ dc.unsqueeze(-1)).squeeze(-1)

    field = _Field(
        rates, torch.zeros_like(nominal.x[:, 0]), options.max_state, cache=coefficients, skip=~policy.finite
    )
    dx = _integrate(field, problem.times, options).transpose(0, 1)  # (B, N+1, n)
    dc = policy.l + (policy.K @ dx.unsqueeze(-1)).squeeze(-1)
    dc = torch.where(field.failed(dx)[:, None, None], torch.nan, dc)
    c = path.c + options.gamma * dc
    return c[..., :m_u], c[..., m_u:], field.nfe


def _expansion_along(
    problem: Problem, path: NominalPath, t: Tensor, params: Tensor | None
) -> tuple[Tensor, ...]:
    """F_x (B, P, n, n), F_c (B, P, n, m), L (B, P), L_z (B, P, n+m), L_zz at the nominal at t (P,)."""
    m_u = problem.m_u
    x, c = path.at(*path.locate(t))
    at = (x, c[..., :m_u], c[..., m_u:], t, params)
    F_x, F_u, F_v = dynamics_jacobians(problem.dynamics, *at)
    return (F_x, torch.cat([F_u, F_v], dim=-1), *cost_expansion(problem.running_cost, *at))


def nominal_path(problem: Problem, nominal: Trajectory, params: Tensor | None) -> NominalPath:
    """``nominal`` as functions of t: Hermite states with slopes F at the grid times."""
    dxdt = evaluate_at_knots(problem.dynamics, nominal.x, nominal.u, nominal.v, problem.times, params)
    return NominalPath(problem.dt, nominal.x, dxdt, torch.cat([nominal.u, nominal.v], dim=-1))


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


class _Field:
    """An ODE right-hand side over B members that counts its evaluations and stops failures.

    A member is stopped, for good, when a step starts with its state ``y`` (its first
    ``watch`` columns for the size check) non-finite or beyond ``limit``, when its rate comes
    out non-finite, or from the start if it is in ``skip`` (B,). A stopped member has rate
    zero: it stays put and no longer steers the shared step. (Deciding at step starts keeps
    the rates of one step attempt consistent: a member stopped between its stages would be
    a discontinuity the error control could only answer by shrinking the step to nothing.)
    ``jacobian``: (t, y) -> (rates, d rates / dy as a `rosenbrock.Jacobian`) in closed form,
    for `rate_and_jacobian`; None: by autodiff (`member_jacobian`).
    """

    def __init__(
        self,
        rates: Callable,
        y0: Tensor,
        limit: float | Tensor,
        watch: int | None = None,
        cache: StageCache | None = None,
        skip: Tensor | None = None,
        jacobian: Callable[[Tensor, Tensor], tuple[Tensor, rosenbrock.Jacobian]] | None = None,
    ):
        self.rates, self.limit, self.watch, self.cache, self.nfe = rates, limit, watch, cache, 0
        self.jacobian = jacobian
        self.knots: list[float] | None = None  # the grid in tau, increasing, while `_integrate` runs dopri5
        self.knot_states: dict[int, Tensor] = {}
        self.stopped = ~torch.isfinite(y0).all(dim=1)
        if skip is not None:  # e.g. members whose policy already failed: not worth a step
            self.stopped |= skip
        self.y0 = torch.where(self.stopped[:, None], torch.zeros_like(y0), y0)
        self.idle = bool(self.stopped.all())  # updated as each step starts: one sync a step

    def __call__(self, t: Tensor, y: Tensor) -> Tensor:
        self.nfe += 1
        if self.idle:  # nothing left to integrate
            return torch.zeros_like(y)
        rate = self.rates(t, y)
        self.stopped |= ~torch.isfinite(rate).all(dim=1)
        return rate.masked_fill(self.stopped[:, None], 0.0)

    def rate_and_jacobian(self, t: Tensor, y: Tensor) -> tuple[Tensor, rosenbrock.Jacobian]:
        """The rate (B, D), as a call gives it, and d rate / dy per member at (t, y), from one
        pass; a member whose Jacobian is non-finite is stopped too."""
        self.nfe += 1
        if self.jacobian is not None:
            rate, jacobian = self.jacobian(t, y)
        else:
            rate, matrix = member_jacobian(lambda y_: self.rates(t, y_), y)
            jacobian = rosenbrock.DenseJacobian(matrix)
        self.stopped |= ~torch.isfinite(rate).all(dim=1) | ~jacobian.finite()
        return rate.masked_fill(self.stopped[:, None], 0.0), jacobian.without(self.stopped)

    def callback_step(self, t0: Tensor, y0: Tensor, dt: Tensor) -> None:
        """torchdiffeq calls this as each step attempt starts, from an accepted state ``y0``.

        ``t0`` comes in t, ``dt`` is the proposed step in tau (tau = -t when integrating
        backward). Raises `_Landing` for a step that would end exactly on a grid time.
        """
        if self.knots is not None:  # Python floats: float64 like the solver's, far cheaper per step
            tau0 = -float(t0) if self.reverse else float(t0)
            j = bisect.bisect_right(self.knots, tau0)  # the next grid time
            if tau0 == self.knots[j - 1]:
                self.knot_states[j - 1] = y0
            if j < len(self.knots) - 1 and tau0 + float(dt) == self.knots[j]:
                raise _Landing(j - 1, t0, y0, dt)
        self.start_step(y0)
        if self.cache is not None:
            self.cache.step(t0, y0, dt)

    def watch_knots(self, t: Tensor | None, reverse: bool) -> None:
        """`_integrate`'s grid (N+1,) float64 in integration order, or None when it is done."""
        self.knots = None if t is None else (-t if reverse else t).tolist()
        self.reverse, self.knot_states = reverse, {}

    def start_step(self, y: Tensor) -> None:
        """A step starts from the accepted state ``y`` (B, D): stop the members outside the limits."""
        self.stopped |= self._outside(y)
        self.idle = bool(self.stopped.all())

    def prefetch(self, t: Tensor) -> None:
        """`rosenbrock.integrate`'s notice of the times (S,) its next attempt evaluates at."""
        if self.cache is not None:
            self.cache.prefetch(t)

    def _outside(self, y: Tensor) -> Tensor:
        """(B, ...) for y (B, ..., D); ``limit`` is a number or per member, (B, 1)."""
        limit = self.limit
        if isinstance(limit, Tensor):
            limit = limit.reshape(-1, *[1] * (y.ndim - 1))
        return ~torch.isfinite(y).all(dim=-1) | (y[..., : self.watch].abs() > limit).any(dim=-1)

    def failed(self, path: Tensor) -> Tensor:
        """(B,) members that were stopped or left the limits anywhere along ``path`` (B, N+1, D)."""
        return self.stopped | self._outside(path).any(dim=1)


def _integrate(field: _Field, times: Tensor, options: SolverOptions, *, reverse: bool = False) -> Tensor:
    """Integrate from ``field.y0`` through the grid ``times`` (N+1,), no step straddling a grid time.

    ``rosenbrock23`` goes to `rosenbrock.integrate`, which keeps to the same rules. dopri5:

    One ``odeint`` call over the whole grid with every grid time a ``step_t``, so every step
    ends on or before the next grid time and none straddles a kink. torchdiffeq 0.2.5 moves
    on to the next ``step_t`` only after a step it cut short there: a step that lands on one
    exactly (t0 + dt == t_k, common on a uniform grid, where a proposal of exactly one
    interval follows a step cut to one) leaves it behind, and the later grid times would no
    longer be enforced. `_Field.callback_step` sees such a step before it is taken and stops
    the call (`_Landing`); the integration then restarts from that step's start with the
    step nudged up by 1e-6, so that it is cut at t_k. A restart costs one evaluation, at its
    start; the states at the grid times already passed are the steps' accepted starts.

    Returns (N+1, B, D) at t_0..t_N; with ``reverse`` the integration runs from t_N to t_0.
    """
    if options.ode_solver == "rosenbrock23":
        return rosenbrock.integrate(field, times, options.rtol, options.atol, _worst_member_rms, reverse=reverse)
    # float64 times (exact for float32 grids): a restart starts between grid times.
    t = (times.flip(0) if reverse else times).to(torch.float64)
    field.watch_knots(t, reverse)
    start, y_start, t_start, first_step = 0, field.y0, t[:1], None
    while True:
        step_options = dict(step_t=t[start + 1 :], norm=_worst_member_rms)
        if first_step is not None:
            step_options["first_step"] = first_step
        try:
            ys = odeint(field, y_start, torch.cat([t_start, t[start + 1 :]]), method="dopri5", rtol=options.rtol,
                        atol=options.atol, options=step_options)
            break
        except _Landing as landing:
            start, y_start, t_start = landing.interval, landing.y0, landing.t0.reshape(1)
            first_step = landing.dt * (1 + 1e-6)
    field.knot_states[start] = y_start
    y = torch.stack([field.knot_states[k] for k in range(start + 1)] + list(ys[1:]))
    field.watch_knots(None, reverse)
    return y.flip(0) if reverse else y


class _Landing(Exception):
    """A dopri5 attempt from (t0, y0) with step dt is about to end exactly on a grid time
    inside interval ``interval`` (`_integrate`)."""

    def __init__(self, interval: int, t0: Tensor, y0: Tensor, dt: Tensor):
        super().__init__(interval)
        self.interval, self.t0, self.y0, self.dt = interval, t0, y0, dt


def _worst_member_rms(scaled_error: Tensor) -> Tensor:
    """The step-size norm: the largest per-member RMS of the scaled error (B, D).

    The default RMS over the whole tensor would let B - 1 easy members dilute one hard
    member's error; taking the worst member gives each member the accuracy it would get alone.
    """
    return torch.linalg.vector_norm(scaled_error, dim=-1).max() / scaled_error.shape[-1] ** 0.5  # 2 kernels, not 4


def _integrate_with_cost(
    problem: Problem,
    law: Callable[[Tensor], tuple[Tensor, ...]],
    feedback: bool,
    x0: Tensor,
    params: Tensor | None,
    options: SolverOptions,
    skip: Tensor | None = None,
) -> tuple[Tensor, Tensor, int]:
    """Integrate [x, int L dt] from [x0, 0] under the control law ``law(t)`` gives.

    ``law`` maps times (P,) to the (B, P, ...) tensors that fix the control law there (a
    `StageCache` serves them to the integrator in blocks): (c,), the controls, or with
    ``feedback`` (offset (..., m, 1), K (..., m, n)) for c = offset + K x.
    Members in ``skip`` (B,) are not integrated: they stay at x0 with cost NaN.

    Returns:
        x (B, N+1, n), J (B,) and the number of right-hand-side evaluations.
    """
    n, m_u = problem.n, problem.m_u
    cache = StageCache(law, problem.times, x0.dtype, reverse=False)
    flow = over_members(_flow_and_cost(problem), params, problem.batched)

    def control(x: Tensor, t: Tensor) -> tuple[Tensor, Tensor | None]:  # c (B, m) and dc/dx (B, m, n) or None
        here = cache(t)
        if not feedback:
            return here[0], None
        return torch.baddbmm(here[0], here[1], x.unsqueeze(-1)).squeeze(-1), here[1]

    def rates(t: Tensor, y: Tensor) -> Tensor:
        c, _ = control(y[:, :n], t)
        return flow(y[:, :n], c[:, :m_u], c[:, m_u:], t)

    def rates_and_jacobian(t: Tensor, y: Tensor) -> tuple[Tensor, rosenbrock.DenseJacobian]:
        x = y[:, :n]
        c, gain = control(x, t)
        jacobian = rosenbrock.DenseJacobian(flow_jacobian(problem, x, c, gain, t, params))
        return flow(x, c[:, :m_u], c[:, m_u:], t), jacobian

    y0 = torch.cat([x0, x0.new_zeros(x0.shape[0], 1)], dim=-1)
    field = _Field(rates, y0, options.max_state, watch=n, cache=cache, skip=skip, jacobian=rates_and_jacobian)
    y = _integrate(field, problem.times, options).transpose(0, 1)  # (B, N+1, n+1)
    x = y[..., :n]
    cost = y[:, -1, n] + evaluate_over_members(problem.terminal_cost, x[:, -1], params=params)
    return x, torch.where(field.failed(y), torch.nan, cost), field.nfe


def flow_jacobian(
    problem: Problem, x: Tensor, c: Tensor, gain: Tensor | None, t: Tensor, params: Tensor | None
) -> Tensor:
    """d[F, L]/d[x, int L dt] (B, n+1, n+1) at x (B, n) under c = offset + gain x (c (B, m) its value,
    gain (B, m, n), or None for given controls), at time t (): the chain rule through the
    problem's own F_x, F_c (`dynamics_jacobians`: the quadrotor's closed forms) and L_z."""
    n, m_u = problem.n, problem.m_u
    at = (x[:, None], c[:, None, :m_u], c[:, None, m_u:], t.reshape(1), params)
    F_x, F_u, F_v = (j[:, 0] for j in dynamics_jacobians(problem.dynamics, *at))
    L_z = cost_expansion(problem.running_cost, *at)[1][:, 0]  # (B, n+m)
    jacobian = x.new_zeros(x.shape[0], n + 1, n + 1)  # nothing depends on the cost column
    jacobian[:, :n, :n], jacobian[:, n, :n] = F_x, L_z[:, :n]
    if gain is not None:
        jacobian[:, :n, :n] += torch.bmm(torch.cat([F_u, F_v], dim=-1), gain)
        jacobian[:, n, :n] += torch.bmm(L_z[:, None, n:], gain).squeeze(1)
    return jacobian


def _flow_and_cost(problem: Problem) -> Callable:
    """[F(x, u, v, t), L(x, u, v, t)] (n+1,) per sample, or (B, n+1) for a batched problem:
    one call gives both rates."""
    dynamics, running_cost = problem.dynamics, problem.running_cost

    def flow(x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        return torch.cat([dynamics(x, u, v, t, *p), running_cost(x, u, v, t, *p).unsqueeze(-1)], dim=-1)

    return flow


def _affine(c_bar: Tensor, l: Tensor, K: Tensor, dx: Tensor, gamma: float) -> Tensor:
    """c_bar + gamma*l + K dx over any leading dims: (..., m)."""
    return c_bar + gamma * l + (K @ dx.unsqueeze(-1)).squeeze(-1)


def _extend(controls: Tensor) -> Tensor:
    """(B, N, m) samples at t_0..t_{N-1} to (B, N+1, m): the last is held to t_N."""
    return torch.cat([controls, controls[:, -1:]], dim=1)


def _require_saddle_curvature(problem: Problem, traj: Trajectory, members: Tensor) -> None:
    """Raise unless L_uu > 0 and L_vv < 0 at every grid time of ``traj`` for the ``members`` (B,)."""
    n, m_u = problem.n, problem.m_u
    _, _, hess = cost_expansion(problem.running_cost, traj.x, traj.u, traj.v, problem.times, problem.params)
    context = " along the whole initial nominal (continuous GT-DDP takes Q_uu = L_uu, Q_vv = L_vv, eqs. 10e-f)"
    require_definite("running_cost", "L_uu", "positive", hess[..., n : n + m_u, n : n + m_u],
                     problem.times, members, context)
    if problem.m_v:
        require_definite("running_cost", "L_vv", "negative", hess[..., n + m_u :, n + m_u :],
                         problem.times, members, context)


class ContinuousMethod:
    """Continuous-time GT-DDP (Sec. II, Algorithm 1) as a `Method`.

    Every step rule and regularisation applies; ``damping`` (adaptive regularisation) is in
    control space, inside the value ODEs (`damped`). compile works on the discrete knot
    recursion only.
    """

    name = "continuous"
    fixed_settings = {"compile": False}

    @staticmethod
    def control_samples(num_steps: int) -> int:
        return num_steps + 1  # piecewise-linear controls: a sample at every grid time

    @staticmethod
    def cost_accuracy(options: SolverOptions) -> float:
        return options.rtol  # J is integrated with the states, to the ODE tolerance

    initial = staticmethod(initial)
    initial_from = staticmethod(initial_from)
    forward = staticmethod(forward)

    @staticmethod
    def backward(
        problem: Problem,
        nominal: Trajectory,
        params: Tensor | None,
        options: SolverOptions,
        damping: tuple[Tensor, Tensor] | None = None,
    ) -> Policy:
        return backward(problem, nominal, params, options, None if damping is None else maximiser_at_least(*damping))


def maximiser_at_least(mu_u: Tensor, mu_v: Tensor) -> tuple[Tensor, Tensor]:
    """(mu_u, max(mu_v, mu_u)), each (B,): the damping the continuous value ODEs apply.

    Damping the minimiser alone hands the maximiser relative authority, and in continuous
    time nothing checks the game knot by knot (Q_vv = L_vv - mu_v I is negative whatever V
    is): the loss shows up only as a conjugate point, the value escaping to infinity. On the
    flip, whose players share one channel, mu_u = 10 with mu_v = 0 escapes from hover, and
    so does mu_u = 5 with mu_v = 2.5 along the second iterate, where (5, 5) and (20, 20)
    step well (README). The
    discrete method needs no such floor: its saddle check raises mu_v knot by knot.
    """
    return mu_u, torch.maximum(mu_v, mu_u)
