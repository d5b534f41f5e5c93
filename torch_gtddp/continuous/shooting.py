"""A forward flight by shooting: every grid interval integrated at once (``ode_solver="exponential"``).

A sequential dopri5 pass over the grid takes hundreds of small steps one after another,
each a few milliseconds of Python whatever the batch. Here the flight's states at the grid
times are unknowns X_0..X_N (X_0 = x0), and each interval is integrated from its own X_k,
all N intervals of all members as one batch over [0, dt] (`interval_flights`): a handful
of dopri5 steps, each over B*N rows.

- **Guess.** The interval linearisation of the flow, Phi_k = exp(dt (A_k + A_{k+1}) / 2)
  from the Jacobians A at the grid times (`interval_propagators`), flies the first guess
  (`linear_flight`).
- **Newton.** The same maps about the current states give the Newton step of the shooting
  equations X_{k+1} = flight_k(X_k) (`newton_sweep`): X'_{k+1} = flight_k(X_k) +
  Phi_k (X'_k - X_k), one sequential sweep of small products. Near a solver's convergence
  the guess is close, and one correction leaves the defects within the tolerance.
- **Done.** A member is done when every defect |flight_k(X_k) - X_{k+1}| is within the
  integration's own tolerance (atol + rtol |x|, RMS over the state). Its flight is then
  x0 followed by the intervals' end states, and its cost the sum of the intervals'
  integrals of L (plus phi, added by the caller). A member that does not get there in
  `MAX_INTEGRATIONS` integrations, or whose interval integration fails, is left to the
  sequential pass (`forward`), which decides whether it diverged.
- **Stiff flights.** An integration on which dopri5 spends more than `STIFF_EVALUATIONS`
  is split between halves of its members, down to the one that blows the budget alone:
  that member is stiff and is integrated by rosenbrock23, as are its later integrations.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor
from torchdiffeq import odeint

from torch_gtddp.continuous import rosenbrock
from torch_gtddp.continuous.integration import _Field, _worst_member_rms
from torch_gtddp.core.options import SolverOptions

# Integrations of all intervals before a member is left to the sequential pass: each costs
# a few dopri5 steps, where the sequential pass takes hundreds.
MAX_INTEGRATIONS = 6
# dopri5 evaluations of one integration of the intervals before it is taken as stiff and
# done again by rosenbrock23: an interval of a smooth flight takes one to four steps of 6.
STIFF_EVALUATIONS = 600


def interval_propagators(A: Tensor, b: Tensor | None, dt: float) -> tuple[Tensor, Tensor | None]:
    """The interval maps of dx' = A(t) dx + b(t), its coefficients frozen at each interval's mean.

    Args:
        A: (B, N+1, n, n) at the grid times.
        b: (B, N+1, n) at the grid times, or None for dx' = A dx.

    Returns:
        Phi (B, N, n, n) and the affine term psi (B, N, n) (None without b):
        dx_{k+1} = Phi_k dx_k + psi_k, from one batched ``matrix_exp``.
    """
    mean_A = 0.5 * (A[:, :-1] + A[:, 1:])
    if b is None:
        return torch.linalg.matrix_exp(dt * mean_A), None
    n = A.shape[-1]
    augmented = mean_A.new_zeros(*mean_A.shape[:2], n + 1, n + 1)
    augmented[..., :n, :n] = mean_A
    augmented[..., :n, n] = 0.5 * (b[:, :-1] + b[:, 1:])
    flow = torch.linalg.matrix_exp(dt * augmented)
    return flow[..., :n, :n], flow[..., :n, n]


def linear_flight(dx0: Tensor, Phi: Tensor, psi: Tensor | None) -> Tensor:
    """dx at the grid times (B, N+1, n) from dx0 (B, n) under dx_{k+1} = Phi_k dx_k + psi_k."""
    states = [dx0]
    for k in range(Phi.shape[1]):
        step = torch.bmm(Phi[:, k], states[-1].unsqueeze(-1)).squeeze(-1)
        states.append(step if psi is None else step + psi[:, k])
    return torch.stack(states, dim=1)


def newton_sweep(X: Tensor, ends: Tensor, Phi: Tensor) -> Tensor:
    """The shooting equations' Newton step: X' (B, N+1, n) from the states X (B, N+1, n), the
    intervals' end states ``ends`` = flight_k(X_k) (B, N, n) and their sensitivities Phi (B, N, n, n)."""
    states = [X[:, 0]]
    for k in range(Phi.shape[1]):
        shift = torch.bmm(Phi[:, k], (states[-1] - X[:, k]).unsqueeze(-1)).squeeze(-1)
        states.append(ends[:, k] + shift)
    return torch.stack(states, dim=1)


def interval_flights(
    rates: Callable[[Tensor, Tensor, Tensor | None], Tensor],
    starts: Tensor,
    dt: float,
    options: SolverOptions,
    stiff: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, int, Tensor]:
    """Integrate [x, int L] over every interval at once from [X_k, 0]: by dopri5, or by
    rosenbrock23 for the members found stiff.

    A dopri5 integration that spends more than `STIFF_EVALUATIONS` is split into two halves
    of its members, each integrated again, down to single members: one hard member (stiff, or
    escaping, which also shrinks the shared step) then costs its own integrations, not every
    member's accuracy. A member that blows the budget alone is stiff, and is integrated by
    rosenbrock23 with the others found so.

    Args:
        rates: (s (), y (B', N, n+1), members) -> dy/dt (B', N, n+1) at t_k + s*dt in
            interval k, for the members (indices into ``starts``' B, or None for all).
        starts: X_k (B, N, n), the states each interval starts from.
        stiff: (B,) members known to be stiff (integrated by rosenbrock23 at once).

    Returns:
        the end states (B, N, n), each interval's integral of L (B, N), (B,) True where a
        member's interval failed (non-finite or beyond ``options.max_state``), the number of
        evaluations, and (B,) the members integrated as stiff. Each interval gets the step
        control it would get alone (`integration._worst_member_rms` over the rows).
    """
    B, N, n = starts.shape
    stiff = torch.zeros(B, dtype=torch.bool, device=starts.device) if stiff is None else stiff.clone()
    ends, pieces = starts.clone(), starts.new_full((B, N), torch.nan)
    failed = torch.zeros(B, dtype=torch.bool, device=starts.device)
    nfe, pending = 0, [(~stiff).nonzero().flatten()]
    while pending:
        members = pending.pop()
        if members.numel() == 0:
            continue
        result, calls = _integrate_members(rates, starts, members, dt, options, budget=STIFF_EVALUATIONS)
        nfe += calls
        if result is None and members.numel() > 1:
            half = members.numel() // 2
            pending += [members[:half], members[half:]]
        elif result is None:
            stiff[members] = True
        else:
            ends[members], pieces[members], failed[members] = result
    if bool(stiff.any()):
        members = stiff.nonzero().flatten()
        result, calls = _integrate_members(rates, starts, members, dt, options, budget=None)
        nfe += calls
        ends[members], pieces[members], failed[members] = result
    return ends, pieces, failed, nfe, stiff


def _integrate_members(
    rates: Callable, starts: Tensor, members: Tensor, dt: float, options: SolverOptions, budget: int | None
) -> tuple[tuple[Tensor, Tensor, Tensor] | None, int]:
    """`interval_flights` for the ``members`` (indices): by dopri5 within ``budget`` evaluations
    (None: over it), or by rosenbrock23 where ``budget`` is None.

    Returns:
        (end states (B', N, n), integrals (B', N), failed (B',)) and the evaluations.
    """
    n = starts.shape[-1]
    B, N = members.numel(), starts.shape[1]
    y0 = torch.cat([starts[members], starts.new_zeros(B, N, 1)], dim=-1).reshape(B * N, n + 1)
    span = torch.tensor([0.0, dt], dtype=torch.float64, device=starts.device)
    subset = None if B == starts.shape[0] else members

    def row_rates(tau: Tensor, y: Tensor) -> Tensor:
        if budget is not None and field.nfe > budget:
            raise _Stiff
        return rates(tau / dt, y.reshape(B, N, n + 1), subset).reshape(B * N, n + 1)

    field = _Field(row_rates, y0, options.max_state, watch=n)
    if budget is None:
        y = rosenbrock.integrate(field, span, options.rtol, options.atol, _worst_member_rms)[-1]
    else:
        try:
            y = odeint(field, y0, span, method="dopri5", rtol=options.rtol, atol=options.atol,
                       options=dict(norm=_worst_member_rms, first_step=dt))[-1]  # fmt: skip
        except _Stiff:
            return None, field.nfe
        except AssertionError as error:  # a row that escapes shrinks the shared step to nothing
            if "underflow in dt" not in str(error):
                raise
            nan = starts.new_full((B, N), torch.nan)
            return (starts[members], nan, torch.ones(B, dtype=torch.bool, device=starts.device)), field.nfe
    failed = field.failed(y.unsqueeze(1)).reshape(B, N).any(dim=1)
    y = y.reshape(B, N, n + 1)
    return (y[..., :n], y[..., n], failed), field.nfe


class _Stiff(Exception):
    """dopri5 spent its budget of evaluations on one integration of the intervals."""


def defects_within_tolerance(X: Tensor, ends: Tensor, options: SolverOptions) -> Tensor:
    """(B,) True where every interval's end state meets the next state X_{k+1} to the
    integration's tolerance: RMS over the state of |end - X_{k+1}| / (atol + rtol max(|end|, |X_{k+1}|)) <= 1."""
    scale = options.atol + options.rtol * torch.maximum(ends.abs(), X[:, 1:].abs())
    scaled = (ends - X[:, 1:]) / scale
    rms = scaled.pow(2).mean(dim=-1).sqrt()
    return (rms <= 1.0).all(dim=1)


def shoot(
    rates: Callable[[Tensor, Tensor, Tensor | None], Tensor],
    sensitivities: Callable[[Tensor, Tensor], Tensor],
    guess: Tensor,
    dt: float,
    options: SolverOptions,
    skip: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, int, Tensor]:
    """The flight through the grid by shooting from ``guess`` (B, N+1, n), its first row x0.

    ``rates(s, y, members)``: `interval_flights`' rates of the members ``members`` (indices,
    or None for all B) at y (len(members), N, n+1). A member is integrated until its defects
    are within tolerance, at most `MAX_INTEGRATIONS` times. ``sensitivities(X, members)``:
    the interval maps Phi (B', N, n, n) of the flow linearised about the states X
    (B', N+1, n) of those members, for the Newton step. Members in ``skip`` (B,) are not
    integrated (not converged).

    Returns:
        x (B, N+1, n), the integral of L over the horizon (B,), converged (B,) (where False,
        x and the integral are not to be used), the number of evaluations, and (B,) the
        members found stiff (`interval_flights`).
    """
    B, nfe = guess.shape[0], 0
    x_out, integral = guess.clone(), guess.new_full((B,), torch.nan)
    converged = torch.zeros(B, dtype=torch.bool, device=guess.device)
    active = torch.arange(B, device=guess.device)
    if skip is not None:
        active = active[~skip]
    X = guess[active]
    stiff_found = torch.zeros(B, dtype=torch.bool, device=guess.device)
    for attempt in range(MAX_INTEGRATIONS):
        if active.numel() == 0:
            break
        ends, pieces, failed, calls, stiff = interval_flights(_rows(rates, active, B), X[:, :-1], dt, options,
                                                              stiff_found[active])  # fmt: skip
        stiff_found[active] = stiff
        nfe += calls
        done = defects_within_tolerance(X, ends, options) & ~failed
        x_out[active[done], 1:] = ends[done]
        integral[active[done]] = pieces[done].sum(dim=1)
        converged[active[done]] = True
        going = ~done & ~failed
        if attempt == MAX_INTEGRATIONS - 1 or not bool(going.any()):
            break
        X, active = X[going], active[going]
        X = newton_sweep(X, ends[going], sensitivities(X, None if active.numel() == B else active))
    return x_out, integral, converged, nfe, stiff_found


def _rows(rates: Callable, active: Tensor, B: int) -> Callable:
    """``rates(s, y, members)`` of the whole batch as `interval_flights` calls it for the
    members ``active`` (B',): its indices (into the B') mapped back to the batch's, None
    where they are the whole batch."""

    def of_active(s: Tensor, y: Tensor, members: Tensor | None) -> Tensor:
        chosen = active if members is None else active[members]
        return rates(s, y, None if chosen.numel() == B else chosen)

    return of_active
