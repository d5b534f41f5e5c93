"""A solved policy read at any time: ``u(t, x) = u*(t) + K_u(t) (x - x*(t))``, for B members at once.

The closed-loop runner flies it through `torch_gtddp.flight.controllers.PolicyController`,
in any truth.

How the stored trajectories are read between knots: x*(t) is linear between knots. The
discrete method's u*_k and K_u,k act over [t_k, t_k+1) (its dynamics hold u over the step), so
they are held per interval; the continuous method stores u*, K_u at all N+1 knots as
piecewise-linear functions of t, and they are linear too. Past t_f the last values are held.
On a knot, the knot's own interval applies, so a controller sampling at the knot rate plays
the solver's own ``u_k + K_u,k (x_k - x*_k)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from torch import Tensor

from torch_gtddp.core.result import SolveResult

# A sample that rounding puts a hair before its knot belongs to that knot's interval.
_KNOT_SLACK = 1e-9


@dataclass(frozen=True)
class FeedbackPolicy:
    """The feedback policies of B solved members (or B runs, each flying one of them).

    Attributes:
        times: (N+1,) grid times, from the solve.
        x: (B, N+1, n) the solved trajectories x*.
        u: (B, S, m_u) their controls: S = N (held over each interval) or N+1 (linear in time).
        K: (B, S, m_u, n) the feedback gains K_u, read like u.
    """

    times: Tensor
    x: Tensor
    u: Tensor
    K: Tensor

    @staticmethod
    def from_result(result: SolveResult | str | Path, members=None, *, feedback: bool = True) -> "FeedbackPolicy":
        """The policies of a solve's members (or of a file written by ``SolveResult.save``).

        Args:
            members: an int, a sequence of ints, or None (every member).
            feedback: False zeroes K_u: the open-loop policy u*(t).

        Raises:
            ValueError: a member out of range.
        """
        if isinstance(result, (str, Path)):
            result = SolveResult.load(result)
        B = result.x.shape[0]
        picked = range(B) if members is None else [members] if isinstance(members, int) else list(members)
        for m in picked:
            if not isinstance(m, int) or isinstance(m, bool) or not 0 <= m < B:
                raise ValueError(f"member: expected an int in [0, {B}), got {m!r}")
        rows = torch.as_tensor(list(picked), dtype=torch.long, device=result.x.device)
        K = result.K_u[rows]
        return FeedbackPolicy(result.times, result.x[rows], result.u[rows], K if feedback else torch.zeros_like(K))

    @staticmethod
    def concatenate(policies: list["FeedbackPolicy"]) -> "FeedbackPolicy":
        """The members of several policies on the same grid, in order."""
        first = policies[0]
        for p in policies[1:]:
            if not torch.equal(p.times, first.times) or p.u.shape[1:] != first.u.shape[1:]:
                raise ValueError("policies: expected policies on the same grid with the same sizes")
        return FeedbackPolicy(first.times, *(torch.cat([getattr(p, f) for p in policies]) for f in ("x", "u", "K")))

    def take(self, members: Tensor) -> "FeedbackPolicy":
        """One row per entry of ``members`` (R,): the policy that run flies."""
        return FeedbackPolicy(self.times, self.x[members], self.u[members], self.K[members])

    @property
    def num_steps(self) -> int:
        return self.times.shape[0] - 1

    @property
    def dt(self) -> float:
        return float(self.times[1] - self.times[0])

    @property
    def t_f(self) -> float:
        return float(self.times[-1])

    @property
    def held(self) -> bool:
        """True for a discrete solution: controls held over each knot interval."""
        return self.u.shape[1] == self.num_steps

    def interval(self, t: float) -> int:
        """The knot interval k (0 .. N-1) whose [t_k, t_k+1) holds t, clamped to the grid."""
        k = int(torch.searchsorted(self.times, torch.tensor(t + _KNOT_SLACK, dtype=self.times.dtype),
                                   right=True)) - 1
        return min(max(k, 0), self.num_steps - 1)

    def _fraction(self, t: float, k: int) -> float:
        w = (t - float(self.times[k])) / (float(self.times[k + 1]) - float(self.times[k]))
        return min(max(w, 0.0), 1.0)

    def _read(self, values: Tensor, t: float, k: int | None, held: bool) -> Tensor:
        k = self.interval(t) if k is None else k
        if held:
            return values[:, k]
        w = self._fraction(t, k)
        return values[:, k] if w == 0.0 else (1.0 - w) * values[:, k] + w * values[:, k + 1]

    def nominal(self, t: float, k: int | None = None) -> Tensor:
        """x*(t) (B, n), linear between knots."""
        return self._read(self.x, t, k, held=False)

    def feedforward(self, t: float, k: int | None = None) -> Tensor:
        """u*(t) (B, m_u); ``k`` fixes the interval (an integrator's stage at t_k+1 still in interval k)."""
        return self._read(self.u, t, k, held=self.held)

    def gain(self, t: float, k: int | None = None) -> Tensor:
        """K_u(t) (B, m_u, n)."""
        return self._read(self.K, t, k, held=self.held)

    def feedback(self, t: float, x: Tensor, wrap: Callable[[Tensor], Tensor] | None = None,
                 k: int | None = None) -> Tensor:
        """K_u(t) (x - x*(t)) (B, m_u) for states x (B, n); ``wrap`` maps the state error first
        (e.g. angles known only modulo 2 pi); ``k`` as in `feedforward`."""
        k = self.interval(t) if k is None else k
        dx = x - self.nominal(t, k)
        if wrap is not None:
            dx = wrap(dx)
        return (self.gain(t, k) @ dx.unsqueeze(-1)).squeeze(-1)

    def control(self, t: float, x: Tensor, wrap: Callable[[Tensor], Tensor] | None = None) -> Tensor:
        """u(t, x) = u*(t) + K_u(t) (x - x*(t)) (B, m_u) for states x (B, n)."""
        k = self.interval(t)
        return self.feedforward(t, k) + self.feedback(t, x, wrap, k)
