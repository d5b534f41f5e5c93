"""Evaluate a costly function of time in blocks, at the times dopri5 is going to ask for.

The continuous passes need F_x, F_u, F_v (and, backward, L's derivatives) at the
interpolated nominal at every dopri5 stage. Each vmapped torch.func call has a fixed
overhead of milliseconds whatever B is, and a pass makes hundreds of evaluations, so one
call per stage would dominate the solve. These coefficients depend on t only, and the
times a step evaluates at are known when it starts: torchdiffeq reports each attempt's
(t0, dt) through ``callback_step``, and with every grid time a ``step_t`` a step that
spans one whole grid interval (the usual case once dopri5's step exceeds dt) has stage
times known for the whole horizon in advance. `StageCache` replays that arithmetic bit for
bit, evaluates a block of intervals (or one attempt's stages) in one call and serves the
stages from it. It assumes what `integration._integrate` does: one ``odeint`` call over the grid, every
grid time a ``step_t`` (dopri5 is FSAL: a step's first stage is the last one's end). A
time it did not foresee (the first evaluation, the initial-step probe, the first
evaluation of a restart after `integration._Landing`) is evaluated on its own: a
prediction that misses costs a call, never accuracy.
"""

from __future__ import annotations

import bisect
from typing import Callable

import torch
from torch import Tensor

# torchdiffeq's Dormand-Prince nodes strictly inside a step (`_DORMAND_PRINCE_SHAMPINE_TABLEAU`);
# its last two stages sit at the step's end, evaluated just before it (`Perturb.PREV`).
_INNER_NODES = (1 / 5, 3 / 10, 4 / 5, 8 / 9)
TIMES_PER_INTERVAL = len(_INNER_NODES) + 1  # the inner nodes, just before its end


def stage_times(t0: Tensor, h: Tensor, t1: Tensor, dtype: torch.dtype, reverse: bool) -> Tensor:
    """The times, as the right-hand side receives them, of dopri5 steps of size h from t0 to t1.

    Replays torchdiffeq 0.2.5's arithmetic. It integrates in tau = t (tau = -t when
    ``reverse``) and holds times in float64, but a step casts t0, h and t1 to the state's
    ``dtype`` and evaluates at t0 + c*h for the inner nodes c, and at the ``dtype`` number
    just below t1 for its last two stages. (h is the solver's own step: t1 - t0 for a step
    cut short at a ``step_t``, else the proposed step, which t1 - t0 need not reproduce.)

    Args:
        t0, h, t1: (S,) float64, in tau.

    Returns:
        (S, 5) times in t, in ``dtype``.
    """
    nodes = torch.tensor(_INNER_NODES, dtype=torch.float64, device=t0.device).to(dtype)
    t0, h, t1 = (a.to(dtype)[:, None] for a in (t0, h, t1))
    stages = torch.cat([t0 + nodes * h, torch.nextafter(t1, t1 - 1)], dim=1)
    return -stages if reverse else stages


class StageCache:
    """``evaluate`` at many times in one call, memoised over the stage times of dopri5 steps.

    Args:
        evaluate: maps times (P,) to a tuple of (B, P, ...) tensors.
        times: (N+1,) grid times, increasing, in the integration's dtype, each a ``step_t``
            of the ``odeint`` call.
        dtype: the integrated state's dtype; reverse: whether it runs from t_N to t_0.
        budget: the most elements a block of results may hold (2**24: 128 MiB in float64).

    Pass its `step` as the right-hand side's ``callback_step``; calling it with a time ()
    returns the tuple of (B, ...) values there. ``calls`` counts calls to ``evaluate``.
    """

    def __init__(
        self,
        evaluate: Callable[[Tensor], tuple[Tensor, ...]],
        times: Tensor,
        dtype: torch.dtype,
        reverse: bool,
        budget: int = 2**24,
    ):
        self.evaluate, self.dtype, self.reverse, self.budget, self.calls = evaluate, dtype, reverse, budget, 0
        # The grid in tau as torchdiffeq holds it: negated in the input dtype, then float64.
        self.knots = (-times.flip(0) if reverse else times).to(torch.float64)
        start, end = self.knots[:-1], self.knots[1:]
        # (An interval's start is the last stage of the step before: dopri5 is FSAL.)
        self.grid = stage_times(start, end - start, end, dtype, reverse)
        self.rows = self.grid.tolist()
        self.order = {key: j for j, row in enumerate(self.rows) for key in row}  # (N, 5)
        self.knot_list = self.knots.tolist()
        self.blocks: list[tuple[dict[float, int], tuple[Tensor, ...]]] = []  # the grid block, one attempt
        self.intervals_per_block: int | None = None

    def step(self, t0: Tensor, y0: Tensor, dt: Tensor) -> None:
        """torchdiffeq's ``callback_step``: evaluate the attempt's stages unless already held.

        ``t0`` comes in t, ``dt`` is the proposed step in tau, before the solver shortens
        it to end on the next ``step_t``.
        """
        # Python floats (float64, as the solver's arithmetic): a few microseconds a step.
        tau0, h = (-float(t0) if self.reverse else float(t0)), float(dt)
        j = bisect.bisect_right(self.knot_list, tau0)
        tau1 = tau0 + h
        if j < len(self.knot_list) and tau0 < self.knot_list[j] < tau1:
            tau1 = self.knot_list[j]
            h = tau1 - tau0
        if j >= 1 and tau0 == self.knot_list[j - 1] and tau1 == self.knot_list[j]:  # a whole interval
            if all(self._find(key) is not None for key in self.rows[j - 1]):
                return
            if self.intervals_per_block is not None:
                self._fill(j - 1)
                return
        tau0_h_tau1 = torch.tensor([[tau0], [h], [tau1]], dtype=torch.float64, device=self.knots.device)
        stages = stage_times(*tau0_h_tau1, self.dtype, self.reverse)[0]
        if any(self._find(key) is None for key in stages.tolist()):
            self.blocks = self.blocks[:1] + [self._memo(stages)]

    def prefetch(self, t: Tensor) -> None:
        """Evaluate at the times ``t`` (S,) in one call, unless all are held already.

        For integrators other than dopri5, which say where their next attempt evaluates.
        """
        if any(self._find(key) is None for key in t.tolist()):
            self.blocks = self.blocks[:1] + [self._memo(t)]

    def __call__(self, t: Tensor) -> tuple[Tensor, ...]:
        key = float(t)
        found = self._find(key)
        if found is None and key in self.order and self.intervals_per_block is not None:
            self._fill(self.order[key])
            found = self._find(key)
        if found is not None:
            column, values = found
            return tuple(value[:, column] for value in values)
        values = self._evaluate(t.reshape(1))
        if self.intervals_per_block is None:  # size the blocks from the first result
            per_time = sum(value[:, 0].numel() for value in values)
            self.intervals_per_block = max(1, self.budget // (TIMES_PER_INTERVAL * per_time))
        return tuple(value[:, 0] for value in values)

    def _fill(self, first: int) -> None:
        """Make the grid block the intervals first, first+1, ... (in integration order)."""
        self.blocks = [self._memo(self.grid[first : first + self.intervals_per_block].flatten())]

    def _find(self, key: float) -> tuple[int, tuple[Tensor, ...]] | None:
        for columns, values in self.blocks:
            if key in columns:
                return columns[key], values
        return None

    def _memo(self, t: Tensor) -> tuple[dict[float, int], tuple[Tensor, ...]]:
        return {key: i for i, key in enumerate(t.tolist())}, self._evaluate(t)

    def _evaluate(self, t: Tensor) -> tuple[Tensor, ...]:
        self.calls += 1
        return self.evaluate(t)
