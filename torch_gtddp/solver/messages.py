"""Each member's status and the sentence that explains it, from the solver's final state."""

from __future__ import annotations

from typing import NamedTuple

from torch import Tensor

from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.result import Status
from torch_gtddp.solver.state import CODES, REASONS, SolverState


def describe_members(
    state: SolverState,
    no_saddle_knots: Tensor,
    options: SolverOptions,
    active_u: Tensor | None = None,
    active_v: Tensor | None = None,
    box_unsolved: Tensor | None = None,
    escaped: Tensor | None = None,
) -> tuple[tuple[Status, ...], tuple[str, ...]]:
    """The B statuses and messages of a finished solve.

    ``no_saddle_knots`` (B,): knots of the returned trajectory where the unregularised
    Theta_vv is not negative definite; a member that converged or ran out of iterations
    there is reported `Status.NO_SADDLE_POINT`. With control bounds, ``active_u``,
    ``active_v`` and ``box_unsolved`` (B,) count the returned trajectory's knots with an
    active bound of each player and with a box game whose active sets did not settle; the
    message then ends with them. ``escaped`` (B,) bool: members whose own game's value
    escapes to infinity along the returned trajectory (a conjugate point: no saddle point)
    while the regularised game's does not; reported `Status.NO_SADDLE_POINT` too.
    """
    # Every figure as a Python list, once: reading B members' values one tensor element at a
    # time cost about 13 us a member (13 ms of a solve at B = 1024).
    rows = _MemberFigures(*(getattr(state, name).detach().tolist() for name in _MemberFigures._fields))
    no_saddle = no_saddle_knots.tolist()
    conjugate = [False] * len(no_saddle) if escaped is None else escaped.tolist()
    bounds = None if active_u is None else list(zip(active_u.tolist(), active_v.tolist(), box_unsolved.tolist()))
    statuses, messages = [], []
    for b, code in enumerate(rows.code):
        status, message = _describe(CODES[code], b, rows, int(no_saddle[b]), options, bool(conjugate[b]))
        if bounds is not None:
            message += _bounds(*(int(count) for count in bounds[b]))
        statuses.append(status)
        messages.append(message)
    return tuple(statuses), tuple(messages)


class _MemberFigures(NamedTuple):
    """The `SolverState` fields the messages quote, each a list over the members."""

    code: list
    iterations: list
    stopped_at: list
    change: list
    step: list
    mu_u: list
    mu_v: list
    reason: list


def _describe(
    status: Status, b: int, state: _MemberFigures, no_saddle: int, options: SolverOptions, conjugate: bool = False
) -> tuple[Status, str]:
    if status is Status.STALLED:
        return status, _stalled(options, int(state.iterations[b]))
    if status is Status.DIVERGED:
        return status, _diverged(options, int(state.stopped_at[b]))
    ending = _ending(status, b, state, options)
    if conjugate:
        return Status.NO_SADDLE_POINT, (
            "no saddle point: the game's own value escapes to infinity along the returned trajectory "
            f"(a conjugate point); the returned gains are those of the regularised game, mu_u = "
            f"{float(state.mu_u[b]):.2g}, mu_v = {float(state.mu_v[b]):.2g}; {ending}"
        )
    if no_saddle:
        return Status.NO_SADDLE_POINT, _no_saddle(no_saddle, float(state.mu_v[b]), options, ending)
    return status, ending


def _bounds(active_u: int, active_v: int, unsolved: int) -> str:
    unsettled = f"; at {unsolved} knots the box game's active sets did not settle" if unsolved else ""
    return f"; bounds active at {active_u} knots for u, {active_v} for v{unsettled}"


def _stalled(options: SolverOptions, iteration: int) -> str:
    damped = f" even with mu_u above mu_max={options.mu_max:g}" if options.regularization == "adaptive" else ""
    return (
        f"stalled at iteration {iteration}: no gamma down to {options.gamma * 0.5**options.backtracks:.1e} "
        f"gave a cost change that the local model predicts{damped}; returned the last accepted iterate"
    )


def _diverged(options: SolverOptions, iteration: int) -> str:
    if iteration == 0:
        return "diverged: the initial rollout (or the backward pass along it) is non-finite or beyond max_state"
    return (
        f"diverged: the pass at iteration {iteration} gave a non-finite value or |x| > {options.max_state:g}; "
        "returned the last sane iterate"
    )


def _ending(status: Status, b: int, state: _MemberFigures, options: SolverOptions) -> str:
    figures = f"relative cost change {float(state.change[b]):.1e}, control step {float(state.step[b]):.1e}"
    if status is Status.CONVERGED:
        test = REASONS[int(state.reason[b])]
        return f"converged in {int(state.iterations[b])} iterations by the {test} test ({figures})"
    return f"reached max_iter={options.max_iter} ({figures})"


def _no_saddle(knots: int, mu_v: float, options: SolverOptions, ending: str) -> str:
    how = (
        f"the returned gains are those of the regularised game, mu_v = {mu_v:.2g}"
        if options.regularization == "adaptive" else "Remark 2 regularised it"
    )
    return (
        f"no saddle point: Theta_vv is not negative definite at {knots} knots of the returned "
        f"trajectory ({how}); {ending}"
    )
