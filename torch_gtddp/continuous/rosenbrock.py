"""A batched stiff integrator: the modified Rosenbrock triple of MATLAB's ode23s.

Shampine and Reichelt, "The MATLAB ODE Suite", SIAM J. Sci. Comput. 18 (1997), Sec. 4.1:
an L-stable linearly implicit method of order 2 with a third-order error estimate. Each step
solves three linear systems with W = I - h d J (J = df/dy at the step's start), so its step
size is set by accuracy alone, where an explicit method such as dopri5 is held to
|h lambda| < 3.3 by the fastest mode. Continuous GT-DDP needs this for stiff games: the
quadrotor flip's value ODEs (17) have modes near 1e4 1/s, which hold dopri5 to 2e-4 s steps.

The members of a batch are independent, so J is block diagonal: one (D, D) block per member.
The field hands it over as a `Jacobian`, which solves the shifted systems itself: a
`DenseJacobian` (B, D, D) by a batched LU, the value ODEs' Lyapunov operator by
Bartels-Stewart (`lyapunov`). As in dopri5 the batch shares one step, set by the worst
member's error.
"""

from __future__ import annotations

import math
from typing import Callable, Protocol

import torch
from torch import Tensor

_D = 1 / (2 + math.sqrt(2))
_E32 = 6 + math.sqrt(2)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.8, 0.2, 5.0


class Jacobian(Protocol):
    """df/dy of a batch at a step's start, in whatever form solves its shifted systems best."""

    def finite(self) -> Tensor: ...  # (B,) members whose Jacobian is finite

    def without(self, stopped: Tensor) -> Jacobian: ...  # the stopped (B,) members' rows zero

    def shifted_solver(self, c: float) -> Callable[[Tensor], Tensor]: ...  # r (B, D) -> (I - c J)^{-1} r


class DenseJacobian:
    """A `Jacobian` held as its matrices (B, D, D), solved by a batched LU."""

    def __init__(self, matrix: Tensor):
        self.matrix = matrix

    def finite(self) -> Tensor:
        return torch.isfinite(self.matrix).flatten(1).all(1)

    def without(self, stopped: Tensor) -> DenseJacobian:
        return DenseJacobian(torch.where(stopped[:, None, None], torch.zeros_like(self.matrix), self.matrix))

    def shifted_solver(self, c: float) -> Callable[[Tensor], Tensor]:
        eye = torch.eye(self.matrix.shape[-1], dtype=self.matrix.dtype, device=self.matrix.device)
        lu, pivots = torch.linalg.lu_factor(eye - c * self.matrix)
        return lambda rhs: torch.linalg.lu_solve(lu, pivots, rhs.unsqueeze(-1)).squeeze(-1)


class StiffField(Protocol):
    """The right-hand side `integrate` drives (`integration._Field` is one).

    ``y0`` (B, D) is the initial state; ``stopped`` (B,) bool marks members that are no longer
    integrated (their rates and Jacobian rows are zero).
    """

    y0: Tensor
    stopped: Tensor

    def __call__(self, t: Tensor, y: Tensor) -> Tensor: ...  # (B, D)

    def rate_and_jacobian(self, t: Tensor, y: Tensor) -> tuple[Tensor, Jacobian]: ...  # (B, D) and df/dy

    def start_step(self, y: Tensor) -> None: ...  # a step begins at the accepted state y

    def prefetch(self, t: Tensor) -> None: ...  # the times (S,) the coming attempt evaluates at


def integrate(
    field: StiffField,
    times: Tensor,
    rtol: float,
    atol: float,
    norm: Callable[[Tensor], Tensor],
    *,
    reverse: bool = False,
) -> Tensor:
    """Integrate ``field`` from ``field.y0`` through the grid ``times`` (N+1,), increasing.

    Every step ends on or before the next grid time, so none straddles a grid time (the
    continuous method's right-hand sides are kinked there). ``norm`` maps the scaled error
    (B, D) to the number the step control keeps below 1.

    A member whose step error is non-finite is stopped. Where the step shrinks to rounding
    level, the members whose error still exceeds the tolerance are stopped (they fail) and
    the others go on.

    Returns (N+1, B, D) at t_0..t_N; with ``reverse`` the integration runs from t_N to t_0.
    """
    grid = (times.flip(0) if reverse else times).tolist()
    dtype, device = field.y0.dtype, field.y0.device
    eps = torch.finfo(dtype).eps
    y, h = field.y0, None
    ys = [y]
    for a, b in zip(grid[:-1], grid[1:]):
        t0, span = a, b - a
        h = span if h is None else math.copysign(min(abs(h), abs(span)), span)
        while t0 != b:
            field.start_step(y)
            jacobian, f0 = None, None
            while True:
                last = abs(h) >= abs(b - t0) * (1 - 1e-9)
                step = b - t0 if last else h
                shift = math.copysign(math.sqrt(eps) * max(abs(t0), abs(step)), step)
                t = torch.tensor([t0, t0 + shift, t0 + step / 2, b if last else t0 + step], dtype=dtype,
                                 device=device)
                field.prefetch(t)
                if jacobian is None:
                    f0, jacobian = field.rate_and_jacobian(t[0], y)
                y1, error = _attempt(field, t, y, f0, jacobian, float(t[3] - t[0]), float(t[1] - t[0]))
                scale = atol + rtol * torch.maximum(y.abs(), y1.abs())
                scaled = error / scale
                bad = ~torch.isfinite(scaled).all(dim=1)
                if bool(bad.any()):
                    field.stopped |= bad
                    y1 = torch.where(bad[:, None], y, y1)
                    scaled = torch.where(bad[:, None], torch.zeros_like(scaled), scaled)
                size = float(norm(scaled))
                if size <= 1 or abs(step) <= 64 * eps * max(abs(t0), abs(span)):
                    if size > 1:  # rounding-level step and still too inaccurate: give up on those members
                        field.stopped |= scaled.pow(2).mean(dim=1).sqrt() > 1
                    break
                h = step * max(_MIN_FACTOR, _SAFETY * size ** (-1 / 3))
            y, t0 = y1, b if last else t0 + step
            growth = _MAX_FACTOR if size == 0 else min(_MAX_FACTOR, max(_MIN_FACTOR, _SAFETY * size ** (-1 / 3)))
            h = step * growth
        ys.append(y)
    out = torch.stack(ys)
    return out.flip(0) if reverse else out


def _attempt(
    field: StiffField, t: Tensor, y: Tensor, f0: Tensor, jacobian: Jacobian, h: float, shift: float
) -> tuple[Tensor, Tensor]:
    """One ode23s step of size h from (t[0], y) (B, D); returns y_new and its error estimate.

    t = [t0, t0 + shift, t0 + h/2, t0 + h]; the time derivative of f is a forward difference
    over ``shift``.
    """
    solve = jacobian.shifted_solver(h * _D)
    f_t = (field(t[1], y) - f0) / shift
    k1 = solve(f0 + (h * _D) * f_t)
    f1 = field(t[2], y + (0.5 * h) * k1)
    k2 = solve(f1 - k1) + k1
    y_new = y + h * k2
    f2 = field(t[3], y_new)
    k3 = solve(f2 - _E32 * (k2 - f1) - 2 * (k1 - f0) + (h * _D) * f_t)
    return y_new, (h / 6) * (k1 - 2 * k2 + k3)
