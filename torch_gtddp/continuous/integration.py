"""The integration driver: the whole batch through the grid with one adaptive step, a failing member frozen.

Every pass integrates the whole batch with torchdiffeq's dopri5, or with the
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
nor steers the others, and is reported as failed (`_Field`).
"""

from __future__ import annotations

import bisect
from typing import Callable

import torch
from torch import Tensor
from torchdiffeq import odeint

from torch_gtddp.continuous import rosenbrock
from torch_gtddp.continuous.stages import StageCache
from torch_gtddp.core.derivatives import member_jacobian
from torch_gtddp.core.options import SolverOptions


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
        self.last_start = y0
        if self.knots is not None:  # Python floats: float64 like the solver's, far cheaper per step
            tau0 = -float(t0) if self.reverse else float(t0)
            j = bisect.bisect_right(self.knots, tau0)  # the next grid time
            self.last_interval = j - 1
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
        self.last_start, self.last_interval = None, None

    def stop_runaway(self, options: SolverOptions) -> None:
        """Stop the member that grew most, relative to the tolerance, from the grid time that
        opens the last step's interval to that step's start: the one whose escape shrank the
        shared step below rounding (dopri5's "underflow in dt").

        Raises:
            RuntimeError: when no member is left to stop (nothing ran away: the step underflowed
                for another reason).
        """
        start, last = self.knot_states.get(self.last_interval), self.last_start
        if start is None or last is None or bool(self.stopped.all()):
            raise RuntimeError("dopri5: the step underflowed with no member left to stop")
        growth = ((last - start).abs() / (options.atol + options.rtol * start.abs())).amax(dim=1)
        growth = growth.masked_fill(self.stopped, -1.0).nan_to_num(nan=torch.inf)
        self.stopped[int(growth.argmax())] = True
        self.idle = bool(self.stopped.all())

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
        except AssertionError as error:
            # A member whose value escapes to infinity faster than the limit catches it
            # (a conjugate point under a tight tolerance) drives the shared step to nothing:
            # stop it, as the limit would have, and integrate its interval again without it.
            if "underflow in dt" not in str(error):
                raise
            field.stop_runaway(options)
            start = field.last_interval
            y_start, t_start, first_step = field.knot_states[start], t[start : start + 1], None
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
