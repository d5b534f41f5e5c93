"""A control task over absolute time, and the fixed-size horizon problem a receding-horizon controller cuts from it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from torch_gtddp.core.checks import require_int, require_positive
from torch_gtddp.core.derivatives import supplied
from torch_gtddp.core.problem import Problem

# A reference of the task: times t (T,) -> (x_ref (T, n), u_ref (T, m_u)).
Reference = Callable[[Tensor], tuple[Tensor, Tensor]]


@dataclass(frozen=True, eq=False)
class Task:
    """What a receding-horizon controller tracks, in absolute time.

    Attributes:
        dynamics: ``F(x, u, v, t) -> (n,)``, as for `Problem`.
        running_cost: ``L(x, u, v, t) -> ()`` at absolute times t.
        terminal_cost: ``phi(x, t) -> ()``, the terminal cost of a horizon that ends at t
            (a tracking task's error from the reference at t; a fixed goal ignores t).
        n, m_u, m_v: sizes, as for `Problem` (m_v = 0: DDP).
        dt: knot spacing [s], the controller's rate.
        reference: ``t (T,) -> (x_ref (T, n), u_ref (T, m_u))``, the target the horizons'
            tails and the first guess are filled from; None holds the last knot instead.
        batched: the functions broadcast over leading dims (see `Problem.batched`).
        u_bounds, v_bounds: control boxes, as for `Problem` (shared, (m,) or numbers).
        state_difference: ``(x, x_bar) -> x - x_bar`` (..., n) for states measured only up
            to an equivalence (angles modulo 2 pi); None: plain subtraction.
        disturbance_rows: the state rows a disturbance estimate acts on as a rate (the
            accelerations of a mechanical system), for `torch_gtddp.mpc.estimator`.
    """

    dynamics: Callable[..., Tensor]
    running_cost: Callable[..., Tensor]
    terminal_cost: Callable[..., Tensor]
    n: int
    m_u: int
    m_v: int
    dt: float
    reference: Reference | None = None
    batched: bool = False
    u_bounds: tuple | None = None
    v_bounds: tuple | None = None
    state_difference: Callable[[Tensor, Tensor], Tensor] | None = None
    disturbance_rows: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for name in ("n", "m_u", "m_v"):
            require_int(name, getattr(self, name), 0 if name == "m_v" else 1)
        require_positive("dt", self.dt)
        rows = tuple(self.disturbance_rows)
        if not all(isinstance(r, int) and 0 <= r < self.n for r in rows) or len(set(rows)) != len(rows):
            raise ValueError(f"disturbance_rows: expected distinct state indices in [0, {self.n}), got {rows!r}")
        object.__setattr__(self, "disturbance_rows", rows)

    def difference(self, x: Tensor, x_bar: Tensor) -> Tensor:
        """x - x_bar (..., n), through ``state_difference`` when the task has one."""
        return x - x_bar if self.state_difference is None else self.state_difference(x, x_bar)


class AnyTime(nn.Module):
    """A terminal cost ``phi(x)`` of a fixed goal as a task's ``phi(x, t)``, which ignores t
    (its ``expansion`` is passed on when it has one)."""

    def __init__(self, terminal_cost: Callable[[Tensor], Tensor]):
        super().__init__()
        self.terminal_cost = terminal_cost
        own = supplied(terminal_cost, "expansion")
        if own is not None:
            self.expansion = lambda x, t: own(x)

    def forward(self, x: Tensor, t: Tensor) -> Tensor:
        return self.terminal_cost(x)


class _AtClock(nn.Module):
    """``fn(x, u, v, t + clock)``: a task function read on a horizon that starts at ``clock``.

    The derivative methods the solver looks for (``jacobians``, ``expansion``) are passed on
    when ``fn`` has them, shifted alike. With ``disturbance`` (n_d, n), the dynamics' rows it
    selects gain the member's estimate d, the Problem's params: F + d E (whose Jacobians
    are F's: d is a known input).
    """

    def __init__(self, fn: Callable, clock: Tensor, disturbance: Tensor | None = None):
        super().__init__()
        self.fn, self.clock, self.disturbance = fn, clock, disturbance
        for name in ("jacobians", "expansion"):
            own = supplied(fn, name)
            if own is not None:
                setattr(self, name, lambda x, u, v, t, *p, own=own: own(x, u, v, t + self.clock))

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        out = self.fn(x, u, v, t + self.clock)
        if self.disturbance is not None:
            out = out + p[0] @ self.disturbance.to(out.dtype)
        return out


class _TerminalAtClock(nn.Module):
    """``phi(x, clock + span)``: the task's terminal cost at the end of a horizon of ``span`` seconds."""

    def __init__(self, fn: Callable, clock: Tensor, span: float):
        super().__init__()
        self.fn, self.clock, self.span = fn, clock, span
        own = supplied(fn, "expansion")
        if own is not None:
            self.expansion = lambda x, *p: own(x, self.clock + self.span)

    def forward(self, x: Tensor, *p: Tensor) -> Tensor:
        return self.fn(x, self.clock + self.span)


@dataclass(frozen=True, eq=False)
class Horizon:
    """A fixed-size horizon problem over [clock, clock + steps dt], updated in place as it slides.

    The Problem is built once: every step moves its start (``x0``), its time offset
    (``clock``) and, with a disturbance estimate, the estimate (``params``), so that the
    same shapes and functions are solved at every step.

    Attributes:
        problem: the horizon Problem (B members, ``steps`` knots, t_f = steps dt).
        clock: 0-d tensor, the absolute time of the horizon's first knot.
        disturbance_rows: the rows the estimate acts on (the trailing ``len`` params).
    """

    problem: Problem
    clock: Tensor
    disturbance_rows: tuple[int, ...]

    def move_to(self, t0: float, x0: Tensor, disturbance: Tensor | None = None) -> None:
        """Slide the horizon to start at ``t0`` from states ``x0`` (B, n), with the
        disturbance estimate (B, n_d) when the horizon has one."""
        self.clock.fill_(t0)
        self.problem.x0.copy_(x0)
        if disturbance is not None:
            self.problem.params.copy_(disturbance)

    @property
    def times(self) -> Tensor:
        """The absolute knot times (N+1,)."""
        return self.problem.times + self.clock


def horizon_problem(task: Task, steps: int, x0: Tensor, *, estimate_disturbance: bool = False) -> Horizon:
    """The horizon of ``steps`` knots of ``task`` for the B starts ``x0`` (B, n), at clock 0.

    With ``estimate_disturbance`` the dynamics gain the known input ``E d`` on
    ``task.disturbance_rows`` (d per member, the Problem's params (B, n_d), zero at first).
    The first guess of the controls is the reference's u_ref (zeros without a reference).
    """
    require_int("steps", steps, 1)
    x0 = torch.as_tensor(x0)
    if x0.ndim == 1:
        x0 = x0.unsqueeze(0)
    factory = dict(dtype=x0.dtype, device=x0.device)
    clock = torch.zeros((), **factory)
    rows = task.disturbance_rows if estimate_disturbance else ()
    if estimate_disturbance and not rows:
        raise ValueError("estimate_disturbance: the task names no disturbance_rows to estimate on")
    params, selection = None, None
    if rows:
        params = torch.zeros(x0.shape[0], len(rows), **factory)
        selection = torch.zeros(len(rows), task.n, **factory)
        selection[torch.arange(len(rows)), torch.tensor(rows)] = 1.0
    u_init = None
    if task.reference is not None:
        _, u_ref = task.reference(task.dt * torch.arange(steps, **factory))
        u_init = u_ref.to(**factory).expand(x0.shape[0], steps, task.m_u).clone()
    problem = Problem(
        dynamics=_AtClock(task.dynamics, clock, selection),
        running_cost=_AtClock(task.running_cost, clock),
        terminal_cost=_TerminalAtClock(task.terminal_cost, clock, steps * task.dt),
        n=task.n, m_u=task.m_u, m_v=task.m_v, t_f=steps * task.dt, dt=task.dt, x0=x0.clone(),
        u_init=u_init, params=params, batched=task.batched, u_bounds=task.u_bounds, v_bounds=task.v_bounds,
    )
    return Horizon(problem, clock, rows)
