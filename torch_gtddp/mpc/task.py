"""A control task over absolute time, and the fixed-size horizon problem a receding-horizon controller cuts from it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from torch_gtddp.core.checks import require_choice, require_int, require_positive
from torch_gtddp.core.derivatives import supplied
from torch_gtddp.core.problem import Problem

# A reference of the task: times t (T,) -> (x_ref (T, n), u_ref (T, m_u)).
Reference = Callable[[Tensor], tuple[Tensor, Tensor]]

# Where an estimated disturbance enters the horizon's model: as rates on the task's
# disturbance_rows, or as the model's own wind input.
ENTRIES = ("rates", "wind")


@dataclass(frozen=True, eq=False)
class WindInput:
    """The task's model with the wind as one of its inputs (a learned model trained with it).

    Attributes:
        dynamics: ``G(x, u, v, t, w) -> (n,)`` with w (3,) the wind [m/s, world frame] in
            addition to what the model's own input already carries: ``G(x, u, v, t, 0)`` is
            the task's dynamics. Broadcasts like them.
        rows: the state rows whose measured change a wind estimate is fitted to (the
            translational velocity: the wind acts through the drag on it).
    """

    dynamics: Callable[..., Tensor]
    rows: tuple[int, ...]
    size: int = 3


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
        tracked_rows: the state rows held on the reference despite the estimated disturbance
            (the position of a vehicle): the controller moves the cost's target to the
            steady state that does so (`torch_gtddp.mpc.target`); () for none. Needs a
            reference.
        wind: the model with the wind as an input, for an estimate of the wind itself
            (`torch_gtddp.mpc.wind_estimator`); None for a model without one.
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
    tracked_rows: tuple[int, ...] = ()
    wind: WindInput | None = None

    def __post_init__(self) -> None:
        for name in ("n", "m_u", "m_v"):
            require_int(name, getattr(self, name), 0 if name == "m_v" else 1)
        require_positive("dt", self.dt)
        for name in ("disturbance_rows", "tracked_rows"):
            rows = tuple(getattr(self, name))
            if not all(isinstance(r, int) and 0 <= r < self.n for r in rows) or len(set(rows)) != len(rows):
                raise ValueError(f"{name}: expected distinct state indices in [0, {self.n}), got {rows!r}")
            object.__setattr__(self, name, rows)
        if self.tracked_rows and self.reference is None:
            raise ValueError("tracked_rows: a task without a reference has no target to hold them on")
        if self.wind is not None:
            if not isinstance(self.wind, WindInput):
                raise ValueError(f"wind: expected a WindInput or None, got {type(self.wind).__name__}")
            if not self.wind.rows or not all(isinstance(r, int) and 0 <= r < self.n for r in self.wind.rows):
                raise ValueError(f"wind.rows: expected state indices in [0, {self.n}), got {self.wind.rows!r}")

    def disturbance_size(self, enters: str) -> int:
        """The size n_d of a disturbance that ``enters`` ("rates" or "wind") the model."""
        require_choice("enters", enters, ENTRIES)
        if enters == "wind":
            if self.wind is None:
                raise ValueError("enters: 'wind' needs a task whose model takes the wind (Task.wind), got None")
            return self.wind.size
        if not self.disturbance_rows:
            raise ValueError("enters: 'rates' needs the task's disturbance_rows, got none")
        return len(self.disturbance_rows)

    def disturbed_dynamics(self, enters: str) -> Callable[..., Tensor]:
        """``(x, u, v, t, d) -> (n,)``: the dynamics under a disturbance d (n_d,) that ``enters``
        as rates on the disturbance_rows (F + E d, `RateDisturbance`) or as the model's wind
        input (G); each passes on its model's own Jacobians where it has them."""
        self.disturbance_size(enters)
        if enters == "wind":
            return self.wind.dynamics
        return RateDisturbance(self.dynamics, self.disturbance_rows, self.n)

    def difference(self, x: Tensor, x_bar: Tensor) -> Tensor:
        """x - x_bar (..., n), through ``state_difference`` when the task has one."""
        return x - x_bar if self.state_difference is None else self.state_difference(x, x_bar)


class RateDisturbance(nn.Module):
    """``F(x, u, v, t) + d E``: the dynamics F with a disturbance d (..., n_d) added to the state
    rows ``rows`` as rates. Its Jacobians are F's (d is a known input): F's own are passed on
    when it has them, and F's ``linearized_step`` with d E as its rate offset."""

    def __init__(self, fn: Callable, rows: tuple[int, ...], n: int):
        super().__init__()
        self.fn = fn
        self.register_buffer("selection", torch.eye(n, dtype=torch.float64)[list(rows)], persistent=False)
        own = supplied(fn, "jacobians")
        if own is not None:
            self.jacobians = lambda x, u, v, t, d: own(x, u, v, t)
        own_step = supplied(fn, "linearized_step")
        if own_step is not None:  # d moves the stages of a step, as a rate added to F
            self.linearized_step = lambda x, u, v, t, d, **step: own_step(x, u, v, t, rate_offset=self._rates(d),
                                                                          **step)
        self.time_invariant = bool(getattr(fn, "time_invariant", False))

    def _rates(self, d: Tensor) -> Tensor:
        """d E (..., n): the disturbance as rates on the state."""
        return d @ self.selection.to(dtype=d.dtype, device=d.device)

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor, d: Tensor) -> Tensor:
        return self.fn(x, u, v, t) + self._rates(d)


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


@dataclass(frozen=True)
class _Layout:
    """Where a horizon member's params (P,) keep what the controller moves in place: the
    disturbance estimate d, and the target's deviation (dx, du) from the reference."""

    disturbance: slice
    target_x: slice
    target_u: slice

    @staticmethod
    def of(task: Task, enters: str | None) -> _Layout | None:
        if enters is None:
            return None
        n_d = task.disturbance_size(enters)
        n_target = task.n if task.tracked_rows else 0
        m_target = task.m_u if task.tracked_rows else 0
        return _Layout(slice(0, n_d), slice(n_d, n_d + n_target), slice(n_d + n_target, n_d + n_target + m_target))

    @property
    def size(self) -> int:
        return self.target_u.stop


class _Dynamics(nn.Module):
    """The task's dynamics on a horizon that starts at ``clock``: ``F(x, u, v, t + clock)``, or with
    the member's disturbance d (its params at ``layout.disturbance``) ``D(x, u, v, t + clock, d)``,
    D the task's `Task.disturbed_dynamics` (F + E d, or the model with its wind input). The
    Jacobians of F or D, and their ``linearized_step``, are passed on where they have their own,
    shifted alike."""

    def __init__(self, fn: Callable, clock: Tensor, layout: _Layout | None, disturbed: Callable | None):
        super().__init__()
        self.fn, self.clock, self.layout, self.disturbed = fn, clock, layout, disturbed
        if disturbed is None:
            own = supplied(fn, "jacobians")
            if own is not None:
                self.jacobians = lambda x, u, v, t, *p: own(x, u, v, t + self.clock)
            own_step = supplied(fn, "linearized_step")
            if own_step is not None:
                self.linearized_step = lambda x, u, v, t, *p, **step: own_step(x, u, v, t + self.clock, **step)
        else:
            own = supplied(disturbed, "jacobians")
            if own is not None:
                self.jacobians = lambda x, u, v, t, *p: own(x, u, v, t + self.clock, self._disturbance(p))
            own_step = supplied(disturbed, "linearized_step")
            if own_step is not None:
                self.linearized_step = lambda x, u, v, t, *p, **step: own_step(x, u, v, t + self.clock,
                                                                               self._disturbance(p), **step)
        self.time_invariant = bool(getattr(fn, "time_invariant", False))

    def _disturbance(self, p: tuple) -> Tensor:
        return p[0][..., self.layout.disturbance]

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        if self.disturbed is None:
            return self.fn(x, u, v, t + self.clock)
        return self.disturbed(x, u, v, t + self.clock, self._disturbance(p))


class _RunningCost(nn.Module):
    """``L(x - dx, u - du, v, t + clock)``: the task's running cost on a horizon that starts at
    ``clock``, about the member's target (the reference moved by (dx, du), zero without one)."""

    def __init__(self, fn: Callable, clock: Tensor, layout: _Layout | None):
        super().__init__()
        self.fn, self.clock, self.layout = fn, clock, layout
        own = supplied(fn, "expansion")
        if own is not None:
            self.expansion = lambda x, u, v, t, *p: own(*self._about_target(x, u, p), v, t + self.clock)

    def _about_target(self, x: Tensor, u: Tensor, p: tuple) -> tuple[Tensor, Tensor]:
        layout = self.layout
        if layout is None or layout.target_x.stop == layout.target_x.start:
            return x, u
        return x - p[0][..., layout.target_x], u - p[0][..., layout.target_u]

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        return self.fn(*self._about_target(x, u, p), v, t + self.clock)


class _TerminalCost(nn.Module):
    """``phi(x - dx, clock + span)``: the task's terminal cost at the end of a horizon of ``span``
    seconds, about the member's target."""

    def __init__(self, fn: Callable, clock: Tensor, span: float, layout: _Layout | None):
        super().__init__()
        self.fn, self.clock, self.span, self.layout = fn, clock, span, layout
        own = supplied(fn, "expansion")
        if own is not None:
            self.expansion = lambda x, *p: own(self._about_target(x, p), self.clock + self.span)

    def _about_target(self, x: Tensor, p: tuple) -> Tensor:
        layout = self.layout
        if layout is None or layout.target_x.stop == layout.target_x.start:
            return x
        return x - p[0][..., layout.target_x]

    def forward(self, x: Tensor, *p: Tensor) -> Tensor:
        return self.fn(self._about_target(x, p), self.clock + self.span)


@dataclass(frozen=True, eq=False)
class Horizon:
    """A fixed-size horizon problem over [clock, clock + steps dt], updated in place as it slides.

    The Problem is built once: every step moves its start (``x0``), its time offset
    (``clock``) and, with a disturbance estimate, the estimate and the target it implies
    (the Problem's ``params``), so that the same shapes and functions are solved at every step.

    Attributes:
        problem: the horizon Problem (B members, ``steps`` knots, t_f = steps dt).
        clock: 0-d tensor, the absolute time of the horizon's first knot.
        layout: where the params keep the estimate and the target (None without an estimate).
    """

    problem: Problem
    clock: Tensor
    layout: _Layout | None

    def move_to(self, t0: float, x0: Tensor, disturbance: Tensor | None = None,
                target: tuple[Tensor, Tensor] | None = None) -> None:
        """Slide the horizon to start at ``t0`` from states ``x0`` (B, n), with the disturbance
        estimate (B, n_d) and the target's deviation (dx (B, n), du (B, m_u)) where it has them."""
        self.clock.fill_(t0)
        self.problem.x0.copy_(x0)
        if disturbance is not None:
            self.problem.params[:, self.layout.disturbance] = disturbance
        if target is not None:
            self.problem.params[:, self.layout.target_x] = target[0]
            self.problem.params[:, self.layout.target_u] = target[1]

    @property
    def times(self) -> Tensor:
        """The absolute knot times (N+1,)."""
        return self.problem.times + self.clock


def horizon_problem(task: Task, steps: int, x0: Tensor, *, disturbance: str | None = None) -> Horizon:
    """The horizon of ``steps`` knots of ``task`` for the B starts ``x0`` (B, n), at clock 0.

    With ``disturbance`` the dynamics carry a known disturbance d per member (the Problem's
    params (B, n_d), zero at first): "rates", the input ``E d`` on ``task.disturbance_rows``;
    "wind", the wind input of ``task.wind`` (d the wind [m/s]). None: no disturbance.
    The first guess of the controls is the reference's u_ref (zeros without a reference).
    """
    require_int("steps", steps, 1)
    x0 = torch.as_tensor(x0)
    if x0.ndim == 1:
        x0 = x0.unsqueeze(0)
    factory = dict(dtype=x0.dtype, device=x0.device)
    clock = torch.zeros((), **factory)
    if disturbance is not None:
        require_choice("disturbance", disturbance, ENTRIES)
    layout = _Layout.of(task, disturbance)
    params = None if layout is None else torch.zeros(x0.shape[0], layout.size, **factory)
    u_init = None
    if task.reference is not None:
        _, u_ref = task.reference(task.dt * torch.arange(steps, **factory))
        u_init = u_ref.to(**factory).expand(x0.shape[0], steps, task.m_u).clone()
    problem = Problem(
        dynamics=_Dynamics(task.dynamics, clock, layout,
                           None if disturbance is None else task.disturbed_dynamics(disturbance)),
        running_cost=_RunningCost(task.running_cost, clock, layout),
        terminal_cost=_TerminalCost(task.terminal_cost, clock, steps * task.dt, layout),
        n=task.n, m_u=task.m_u, m_v=task.m_v, t_f=steps * task.dt, dt=task.dt, x0=x0.clone(),
        u_init=u_init, params=params, batched=task.batched, u_bounds=task.u_bounds, v_bounds=task.v_bounds,
    )
    return Horizon(problem, clock, layout)
