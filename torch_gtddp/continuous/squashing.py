"""Smooth control limits for the continuous method: each bounded input through a squash into its box.

A player's bounded input is flown as u = s(w) = c + r tanh((w - c)/r) per component (c the
box's centre, r its half-width), applied inside the dynamics and the running cost, and the
continuous method solves for the unconstrained w. s is smooth, so the value ODEs and the
rollouts keep a smooth right-hand side (a box's active sets would switch inside ODE steps),
and it is the identity to first order at the centre, so a wide box gives the unbounded problem.
A component with no bound on either side is passed through (w = u).

The solver's local model of the squashed cost. Continuous GT-DDP takes Q_ww = L_ww: it drops
V_x'F_ww, and through the squash F_ww = F_u s'' is of the same order as the part of L_ww the
chain rule gives L, s'' L_u. Of the Hamiltonian's term s'' (L_u + F_u'V_x) keeping L's share
alone is no more exact than keeping none, and it is of either sign: on the pendulum's R u^2 it
makes L_ww < 0 wherever |u| > 0.58 r. So s'' is dropped (Gauss-Newton): L_ww = s' L_uu s',
positive wherever L_uu is, the u-space model pulled back through s's linearisation. The
gradient is exact, so the stationary points are those of the squashed problem.

A box that binds has its optimum at w = +-inf, where s' -> 0 and the Gauss-Newton step
-Q_w / L_ww ~ 1/s' runs away. A smooth convex wall in w beyond SATURATION_DEPTH half-widths
from the centre, rho(w) = kappa r^2 (sp(y - y0)^2 + sp(-y - y0)^2) / 2 with y = (w - c)/r and
sp(z) = softplus(beta z)/beta (less its value at the centre), added to L (subtracted for the
maximiser), puts the optimum at a finite depth: on the pendulum's boxed game the held inputs
sit at 98.8-99.5 % of their bounds. kappa is the running cost's own L_uu (-L_vv) diagonal at
the start, so the wall is as stiff in w as the cost is in u. Where the wall holds an input the
dropped s'' H_u is the curvature that matters, and there it is known: at a stationary point
s' H_u = -rho', so s'' H_u = 2 tanh(y) rho' / r (`held_curvature`), which the model adds.
Without it the held inputs approach their depth slowly; without the wall they never settle.
The cost J reported includes the wall's term, which at the optimum is a fraction (about
1/beta) of what the squash's shortfall from the bound costs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as functional
from torch import Tensor

from torch_gtddp.core.derivatives import cost_expansion, supplied
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveResult

SATURATION_DEPTH = 3.0  # y0: where the wall begins, in half-widths from the centre
WALL_SHARPNESS = 4.0  # beta: the wall's softplus rises over about 1/beta half-widths
# Initial and warm-start controls are moved to at most tanh(2.5) = 98.7 % of the half-width:
# at the bound itself w would be infinite; this is short of the wall, where s' = 0.027.
START_DEPTH = 2.5


@dataclass(frozen=True)
class Box:
    """One player's squash, per member and component.

    Attributes:
        centre: (B, m) c = (lo + hi) / 2; 0 where unbounded.
        half_width: (B, m) r = (hi - lo) / 2; 0 marks a component with no bound (s = identity).
        stiffness: (B, m) kappa, the wall's curvature in w (the cost's units per unit w^2).
    """

    centre: Tensor
    half_width: Tensor
    stiffness: Tensor


def _position(w: Tensor, centre: Tensor, half_width: Tensor) -> tuple[Tensor, Tensor]:
    """Where each component is bounded (r > 0), and y = (w - c)/r there (w - c elsewhere)."""
    bounded = half_width > 0
    return bounded, (w - centre) / torch.where(bounded, half_width, 1.0)


def squash(w: Tensor, centre: Tensor, half_width: Tensor) -> Tensor:
    """u = c + r tanh((w - c)/r) where r > 0, w where r = 0; any leading dims broadcast."""
    bounded, y = _position(w, centre, half_width)
    return torch.where(bounded, centre + half_width * torch.tanh(y), w)


def squash_slope(w: Tensor, centre: Tensor, half_width: Tensor) -> Tensor:
    """s'(w) = 1 - tanh((w - c)/r)^2 where r > 0, 1 where r = 0."""
    bounded, y = _position(w, centre, half_width)
    return torch.where(bounded, 1 - torch.tanh(y) ** 2, 1.0)


def unsquash(u: Tensor, centre: Tensor, half_width: Tensor, depth: float = START_DEPTH) -> Tensor:
    """w = s^-1(u), with u first moved to within tanh(``depth``) of the half-width from c."""
    bounded, y = _position(u, centre, half_width)
    limit = math.tanh(depth)
    return torch.where(bounded, centre + half_width * torch.atanh(y.clamp(-limit, limit)), u)


def _first_order_squash(w: Tensor, centre: Tensor, half_width: Tensor) -> Tensor:
    """s(w) in value and first derivative, with no second derivative: autodiff through it gives
    the Gauss-Newton L_ww = s' L_uu s' (the module's docstring says why)."""
    fixed = w.detach()
    return squash(fixed, centre, half_width) + squash_slope(fixed, centre, half_width) * (w - fixed)


def wall(w: Tensor, centre: Tensor, half_width: Tensor, stiffness: Tensor) -> Tensor:
    """rho(w) summed over the last dim: the convex wall beyond SATURATION_DEPTH (0 where r = 0)."""
    _, y = _position(w, centre, half_width)
    beta = WALL_SHARPNESS
    beyond = functional.softplus(y - SATURATION_DEPTH, beta=beta) ** 2 + functional.softplus(
        -y - SATURATION_DEPTH, beta=beta) ** 2
    # Less its value at the centre, 2 sp(-y0)^2 = 2e-12: times r^2 that is not nothing for a wide box.
    at_centre = 2 * (math.log1p(math.exp(-beta * SATURATION_DEPTH)) / beta) ** 2
    return (0.5 * stiffness * half_width**2 * (beyond - at_centre)).sum(-1)


def wall_derivatives(w: Tensor, centre: Tensor, half_width: Tensor, stiffness: Tensor) -> tuple[Tensor, Tensor]:
    """rho's gradient and the diagonal of its Hessian in w, both (..., m), in closed form:
    with sp(a) = softplus(beta a)/beta, sp' = sigmoid(beta a), sp'' = beta sp' (1 - sp'),
    d rho/dw = kappa r (sp sp'(y - y0) - sp sp'(-y - y0)), d2 rho/dw2 = kappa sum (sp'^2 + sp sp'')."""
    bounded, y = _position(w, centre, half_width)
    beta = WALL_SHARPNESS
    slope, curvature = torch.zeros_like(w), torch.zeros_like(w)
    for a, sign in ((y - SATURATION_DEPTH, 1.0), (-y - SATURATION_DEPTH, -1.0)):
        sp, rate = functional.softplus(a, beta=beta), torch.sigmoid(beta * a)
        slope = slope + sign * sp * rate
        curvature = curvature + rate**2 + sp * beta * rate * (1 - rate)
    return stiffness * half_width * slope, torch.where(bounded, stiffness * curvature, 0.0)


def held_curvature(w: Tensor, box: Box, wall_slope: Tensor) -> Tensor:
    """(..., m) the model's stand-in for the dropped s'' H_u where the wall holds an input:
    at a stationary point s' H_u = -rho', so s'' H_u = (s''/s') (-rho') = 2 tanh(y) rho' / r,
    positive (rho' has the sign of y), exact there, and nil inside the box, where rho' is."""
    bounded, y = _position(w, box.centre, box.half_width)
    return torch.where(bounded, 2 * torch.tanh(y) * wall_slope / torch.where(bounded, box.half_width, 1.0), 0.0)


def _wall_model(w: Tensor, box: Box) -> Tensor:
    """rho(w) plus a term of value and gradient 0 and Hessian `held_curvature`, summed over
    the last dim: autodiff of it gives the model the expansion gives in closed form."""
    fixed = w.detach()
    extra = held_curvature(fixed, box, wall_derivatives(fixed, box.centre, box.half_width, box.stiffness)[0])
    return wall(w, box.centre, box.half_width, box.stiffness) + (0.5 * extra * (w - fixed) ** 2).sum(-1)


@dataclass(frozen=True)
class _Layout:
    """Where each player's box sits in the squashed problem's params, and the user's own params after."""

    m_u: int
    m_v: int
    user_params: bool

    def split(self, p: Tensor) -> tuple[Box, Box, tuple[Tensor, ...]]:
        """The two players' boxes and the user's params (empty if none) from p (..., P)."""
        sizes = [self.m_u] * 3 + [self.m_v] * 3
        parts = torch.split(p[..., : sum(sizes)], sizes, dim=-1)
        rest = (p[..., sum(sizes):],) if self.user_params else ()
        return Box(*parts[:3]), Box(*parts[3:]), rest


def _flown(w: Tensor, z: Tensor, split: tuple[Box, Box, tuple[Tensor, ...]]) -> tuple:
    """(u, v, box_u, box_v, user params): the inputs flown at (w, z), through `_first_order_squash`."""
    box_u, box_v, rest = split
    u = _first_order_squash(w, box_u.centre, box_u.half_width)
    v = _first_order_squash(z, box_v.centre, box_v.half_width)
    return u, v, box_u, box_v, rest


class _SquashedDynamics:
    """F(x, s(w), s(z), t[, p]); with the user's closed-form ``jacobians``, theirs by the chain rule."""

    def __init__(self, dynamics: Callable, layout: _Layout):
        self.dynamics, self.layout = dynamics, layout
        own = supplied(dynamics, "jacobians")
        if own is not None:
            self.jacobians = self._jacobians_from(own)

    def __call__(self, x: Tensor, w: Tensor, z: Tensor, t: Tensor, p: Tensor) -> Tensor:
        u, v, _, _, rest = _flown(w, z, self.layout.split(p))
        return self.dynamics(x, u, v, t, *rest)

    def _jacobians_from(self, own: Callable) -> Callable:
        def jacobians(x: Tensor, w: Tensor, z: Tensor, t: Tensor, p: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            box_u, box_v, rest = self.layout.split(p)
            u, v = squash(w, box_u.centre, box_u.half_width), squash(z, box_v.centre, box_v.half_width)
            F_x, F_u, F_v = own(x, u, v, t, *rest)
            slope_u = squash_slope(w, box_u.centre, box_u.half_width)
            slope_v = squash_slope(z, box_v.centre, box_v.half_width)
            return F_x, F_u * slope_u[..., None, :], F_v * slope_v[..., None, :]

        return jacobians


class _SquashedRunningCost:
    """L(x, s(w), s(z), t[, p]) + rho_u(w) - rho_v(z): the flown input's cost, and the walls."""

    def __init__(self, running_cost: Callable, layout: _Layout):
        self.running_cost, self.layout = running_cost, layout
        own = supplied(running_cost, "expansion")
        if own is not None:
            self.expansion = self._expansion_from(own)

    def __call__(self, x: Tensor, w: Tensor, z: Tensor, t: Tensor, p: Tensor) -> Tensor:
        u, v, box_u, box_v, rest = _flown(w, z, self.layout.split(p))
        walls = _wall_model(w, box_u) - _wall_model(z, box_v)
        return self.running_cost(x, u, v, t, *rest) + walls

    def _expansion_from(self, own: Callable) -> Callable:
        """The user's closed-form expansion through the squash: the gradient by the chain rule,
        the Hessian S H S with S = diag(1, s'(w), s'(z)) (Gauss-Newton), the walls' exact."""

        def expansion(x: Tensor, w: Tensor, z: Tensor, t: Tensor, p: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            box_u, box_v, rest = self.layout.split(p)
            u, v = squash(w, box_u.centre, box_u.half_width), squash(z, box_v.centre, box_v.half_width)
            value, grad, hess = own(x, u, v, t, *rest)
            scale = torch.cat([torch.ones_like(x), squash_slope(w, box_u.centre, box_u.half_width),
                               squash_slope(z, box_v.centre, box_v.half_width)], dim=-1)  # (M, nz)
            g_u, h_u = wall_derivatives(w, box_u.centre, box_u.half_width, box_u.stiffness)
            g_v, h_v = wall_derivatives(z, box_v.centre, box_v.half_width, box_v.stiffness)
            h_u, h_v = h_u + held_curvature(w, box_u, g_u), h_v + held_curvature(z, box_v, g_v)
            wall_grad = torch.cat([torch.zeros_like(x), g_u, -g_v], dim=-1)
            wall_hess = torch.cat([torch.zeros_like(x), h_u, -h_v], dim=-1)
            value = value + wall(w, box_u.centre, box_u.half_width, box_u.stiffness) - wall(
                z, box_v.centre, box_v.half_width, box_v.stiffness)
            hess = scale[..., :, None] * hess * scale[..., None, :] + torch.diag_embed(wall_hess)
            return value, scale * grad + wall_grad, hess

        return expansion


class _UserParamsOnly:
    """The terminal cost phi(x[, p_user]) under the squashed problem's params."""

    def __init__(self, terminal_cost: Callable, layout: _Layout):
        self.terminal_cost, self.layout = terminal_cost, layout
        own = supplied(terminal_cost, "expansion")
        if own is not None:
            self.expansion = lambda x, p: own(x, *self.layout.split(p)[2])

    def __call__(self, x: Tensor, p: Tensor) -> Tensor:
        return self.terminal_cost(x, *self.layout.split(p)[2])


@dataclass(frozen=True)
class SquashedProblem:
    """A bounded problem as the continuous method solves it, and the way back.

    Attributes:
        problem: the unbounded problem in (w, z): dynamics and running cost at (s(w), s(z)),
            the walls added, initial controls s^-1 of the user's, the boxes in its params.
        box_u, box_v: each player's squash.
    """

    problem: Problem
    box_u: Box
    box_v: Box

    def warm_start(self, result: SolveResult) -> SolveResult:
        """A result in the user's controls (either method) as one in (w, z): w = s^-1(u) (moved
        inside first, `unsquash`), K_w = K_u / s'(w), l likewise."""
        w, K_w, l_w = self._inverse(result.u, result.K_u, result.l_u, self.box_u)
        z, K_z, l_z = self._inverse(result.v, result.K_v, result.l_v, self.box_v)
        return dataclasses.replace(result, u=w, v=z, K_u=K_w, K_v=K_z, l_u=l_w, l_v=l_z)

    def result(self, inner: SolveResult) -> SolveResult:
        """The squashed problem's result in the user's controls: u = s(w), and the policy by the
        chain rule, l_u = s'(w) l_w, K_u = s'(w) K_w (v likewise), so that u* + K_u (x - x*)
        is the solved law's linearisation, as the flight and MPC code read it."""
        u, K_u, l_u = self._forward(inner.u, inner.K_u, inner.l_u, self.box_u)
        v, K_v, l_v = self._forward(inner.v, inner.K_v, inner.l_v, self.box_v)
        return dataclasses.replace(inner, u=u, v=v, K_u=K_u, K_v=K_v, l_u=l_u, l_v=l_v)

    @staticmethod
    def _forward(w: Tensor, K: Tensor, l: Tensor, box: Box) -> tuple[Tensor, Tensor, Tensor]:
        c, r = _per_sample(box, w), _per_sample(box, w, "half_width")
        slope = squash_slope(w, c, r)
        return squash(w, c, r), slope[..., None] * K, slope * l

    @staticmethod
    def _inverse(u: Tensor, K: Tensor, l: Tensor, box: Box) -> tuple[Tensor, Tensor, Tensor]:
        c, r = _per_sample(box, u), _per_sample(box, u, "half_width")
        w = unsquash(u.to(c.dtype), c, r)
        slope = squash_slope(w, c, r)
        return w, K.to(c.dtype) / slope[..., None], l.to(c.dtype) / slope


def _per_sample(box: Box, like: Tensor, name: str = "centre") -> Tensor:
    """A box field (B, m) shaped to broadcast against ``like`` (B, S, m)."""
    return getattr(box, name).to(like.device)[:, None, :]


def squashed_problem(problem: Problem) -> SquashedProblem:
    """``problem``, with ``u_bounds`` / ``v_bounds``, as the unbounded problem in (w, z) that the
    continuous method solves.

    Raises:
        ValueError: naming ``u_bounds`` / ``v_bounds`` where a component is bounded on one side
            only (the tanh squash needs both ends), or has lo = hi (a box of no width: s would
            be constant and L_ww = 0, no local game).
    """
    n, m_u = problem.n, problem.m_u
    t0 = torch.zeros(1, dtype=problem.dtype, device=problem.device)
    _, _, hess = cost_expansion(problem.running_cost, problem.x0[:, None], problem.u_init[:, :1],
                                problem.v_init[:, :1], t0, problem.params)
    curvature = hess[:, 0].diagonal(dim1=-2, dim2=-1)[:, n:]  # (B, m_u + m_v): L_uu, L_vv diagonals
    box_u = _box("u_bounds", problem.u_bounds, problem, problem.m_u, curvature[:, :m_u])
    box_v = _box("v_bounds", problem.v_bounds, problem, problem.m_v, -curvature[:, m_u:])
    layout = _Layout(problem.m_u, problem.m_v, problem.params is not None)
    packed = [box_u.centre, box_u.half_width, box_u.stiffness, box_v.centre, box_v.half_width, box_v.stiffness]
    if problem.params is not None:
        packed.append(problem.params)
    w_init = unsquash(problem.u_init, box_u.centre[:, None], box_u.half_width[:, None])
    z_init = unsquash(problem.v_init, box_v.centre[:, None], box_v.half_width[:, None])
    inner = dataclasses.replace(
        problem,
        dynamics=_SquashedDynamics(problem.dynamics, layout),
        running_cost=_SquashedRunningCost(problem.running_cost, layout),
        terminal_cost=_UserParamsOnly(problem.terminal_cost, layout),
        u_init=w_init,
        v_init=z_init,
        params=torch.cat(packed, dim=-1),
        u_bounds=None,
        v_bounds=None,
    )
    return SquashedProblem(inner, box_u, box_v)


def _box(name: str, bounds: tuple[Tensor, Tensor] | None, problem: Problem, m: int, curvature: Tensor) -> Box:
    """One player's `Box` from its (lo, hi) (each (B, m), as `Problem` stores them) or None."""
    zeros = torch.zeros(problem.batch_size, m, dtype=problem.dtype, device=problem.device)
    if bounds is None:
        return Box(zeros, zeros, zeros)
    lo, hi = bounds
    finite, infinite = torch.isfinite(lo) & torch.isfinite(hi), torch.isinf(lo) & torch.isinf(hi)
    if not (finite | infinite).all():
        b, i = (int(j) for j in (~(finite | infinite)).nonzero()[0])
        raise ValueError(
            f"{name}: method='continuous' squashes each bounded input into its box, which needs both ends: "
            f"got lo = {float(lo[b, i])!r}, hi = {float(hi[b, i])!r} for member {b}, component {i} "
            "(give both, leave both infinite, or use method='discrete')"
        )
    if (finite & (hi <= lo)).any():
        b, i = (int(j) for j in (finite & (hi <= lo)).nonzero()[0])
        raise ValueError(
            f"{name}: method='continuous' needs lo < hi (a box of no width leaves no input to solve for), "
            f"got lo = hi = {float(lo[b, i])!r} for member {b}, component {i}; use method='discrete'"
        )
    centre = torch.where(finite, (lo + hi) / 2, zeros)
    half_width = torch.where(finite, (hi - lo) / 2, zeros)
    return Box(centre, half_width, torch.where(finite, curvature, zeros))
