"""A nominal trajectory between its grid times, as the continuous method represents it.

On the uniform grid t_k = k*dt (k = 0..N) the controls, and the gains of a policy, are
piecewise linear through their N+1 samples; the state is the cubic Hermite interpolant
through x_k with slopes F(x_k, u_k, v_k, t_k), which is C^1 and, for a state that solves
(1) under those controls, accurate to O(dt^4). Everything is continuous in t: the only
irregularities are kinks at the grid times, where the integrators end their steps (see
`integration`). All functions take P query times at once and return (B, P, ...).

Samples are held time-major, (N+1, B, ...), contiguous (`time_major`): the samples of all
members at one grid time are then one block of memory, which ``index_select`` copies
quickly; selecting along dim 1 of a batch-first tensor is far slower for large B.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from torch_gtddp.core.derivatives import evaluate_at_knots
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.trajectory import Trajectory


def time_major(samples: Tensor) -> Tensor:
    """Batch-first samples (B, N+1, ...) as a contiguous (N+1, B, ...)."""
    return samples.transpose(0, 1).contiguous()


def locate(t: Tensor, dt: float, num_steps: int) -> tuple[Tensor, Tensor]:
    """The grid intervals holding the times ``t`` (P,) and the positions in them.

    Returns:
        k (P,) long, the interval indices clamped to 0..N-1 (computed on the device: no
        host sync), and s = t/dt - k (P,), in [0, 1] inside the horizon.
    """
    position = t / dt
    k = position.floor().clamp(0, num_steps - 1)
    return k.long(), position - k


def _ends(samples: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
    """Time-major samples at the interval ends k and k+1: two (P, B, ...)."""
    both = samples.index_select(0, torch.cat([k, k + 1]))
    return both[: k.numel()], both[k.numel() :]


def _weights(s: Tensor, like: Tensor) -> Tensor:
    """s (P,) shaped to broadcast against (P, B, ...) ``like``."""
    return s.to(like.dtype).reshape(-1, *[1] * (like.ndim - 1))


def linear(samples: Tensor, k: Tensor, s: Tensor) -> Tensor:
    """The piecewise-linear interpolant of time-major ``samples`` (N+1, B, ...) at (k, s): (B, P, ...)."""
    left, right = _ends(samples, k)
    return (left + _weights(s, left) * (right - left)).movedim(0, 1)


def hermite(values: Tensor, slopes: Tensor, k: Tensor, s: Tensor, dt: float) -> Tensor:
    """The cubic Hermite interpolant of time-major ``values`` with ``slopes`` (N+1, B, n) at (k, s): (B, P, n)."""
    y0, y1 = _ends(values, k)
    f0, f1 = _ends(slopes, k)
    s = _weights(s, y0)
    s2, s3 = s * s, s * s * s
    h00, h01 = 2 * s3 - 3 * s2 + 1, 3 * s2 - 2 * s3
    h10, h11 = (s3 - 2 * s2 + s) * dt, (s3 - s2) * dt
    return (h00 * y0 + h10 * f0 + h01 * y1 + h11 * f1).movedim(0, 1)


@dataclass(frozen=True)
class NominalPath:
    """A nominal (x_bar, u_bar, v_bar) as functions of t.

    Attributes:
        dt: grid spacing.
        x: (B, N+1, n) states at the grid times.
        dxdt: (B, N+1, n) F(x_k, u_k, v_k, t_k), the Hermite slopes.
        c: (B, N+1, m_u+m_v) stacked controls [u, v] at the grid times.
    """

    dt: float
    x: Tensor
    dxdt: Tensor
    c: Tensor
    _x: Tensor = field(init=False, repr=False)
    _dxdt: Tensor = field(init=False, repr=False)
    _c: Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("x", "dxdt", "c"):
            object.__setattr__(self, f"_{name}", time_major(getattr(self, name)))

    def locate(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """`locate` on this grid, for times t (P,)."""
        return locate(t, self.dt, self.x.shape[1] - 1)

    def at(self, k: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
        """x_bar (B, P, n) and c_bar (B, P, m) at the points (k, s) from `locate`."""
        return hermite(self._x, self._dxdt, k, s, self.dt), linear(self._c, k, s)


def nominal_path(problem: Problem, nominal: Trajectory, params: Tensor | None) -> NominalPath:
    """``nominal`` as functions of t: Hermite states with slopes F at the grid times."""
    dxdt = evaluate_at_knots(problem.dynamics, nominal.x, nominal.u, nominal.v, problem.times, params)
    return NominalPath(problem.dt, nominal.x, dxdt, torch.cat([nominal.u, nominal.v], dim=-1))
