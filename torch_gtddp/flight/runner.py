"""`fly`: one closed-loop runner for every controller and truth, R runs at once.

At t_k = k / rate, for all runs together: measure (`Truth.observe`); a run whose state is not
sane (non-finite, or past rotorpy's safety limits for a quadrotor) has crashed and is frozen,
its later samples NaN; the controller's command (`Controller.control`); one step of the truth
with the command and the exogenous input (the wind) held over [t_k, t_k+1).

Determinism: the exogenous inputs are drawn before the flight, per run from its own seed
(`torch_gtddp.simulator.wind.wind_series`), and every truth and controller treats the
runs independently, so a run depends on its seed and start only: the runs of one call equal
the same runs in any chunks.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from torch_gtddp.flight.controllers import Controller
from torch_gtddp.flight.truths import Truth


@dataclass(frozen=True)
class Flight:
    """R closed-loop runs.

    Attributes:
        t: (T,) sample times [s], t_k = k / rate.
        x: (R, T, n) measured states (NaN after a crash).
        command: (R, T-1, m) the commands, held over [t_k, t_k+1).
        exogenous: (R, T, k) the exogenous input (the wind [m/s, world]) at each sample.
        crashed: (R,) bool.
        rmse: (R,) RMSE of the tracked rows against the reference over the samples (NaN for
            a crashed run, or without a reference).
        truth, controller: their names.
        wall_time_s: time of the call.
        stats: the controller's figures where it keeps them (``latency_ms``: each solve
            step's wall time; ``feedback_ms``; ``failures`` and ``fallbacks`` (solves that
            flew the DDP step where the horizon game had no saddle point) per run;
            ``fallback_steps`` (R, T-1) bool, which control steps started such a solution;
            ``estimates`` and ``planned_v``, (R, T-1, k) per run and control step; the deadline's
            ``step_ms`` and ``deadline_missed`` per control step, ``deadline_ms`` and
            ``deadline_enforced``, summed up by `deadline_summary`; ``threads``, the step's) and
            the settings.
    """

    t: Tensor
    x: Tensor
    command: Tensor
    exogenous: Tensor
    crashed: Tensor
    rmse: Tensor
    truth: str
    controller: str
    wall_time_s: float
    stats: dict = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return self.x.shape[0]


def concatenate(flights: Sequence[Flight]) -> Flight:
    """The runs of several calls (same sample times) as one `Flight`."""
    if not flights:
        raise ValueError("flights: expected at least one Flight")
    first = flights[0]
    if any(f.t.shape != first.t.shape or not torch.equal(f.t, first.t) for f in flights):
        raise ValueError("flights: the calls have different sample times")
    cat = {name: torch.cat([getattr(f, name) for f in flights]) for name in ("x", "command", "exogenous", "crashed",
                                                                             "rmse")}
    stats = dict(first.stats)
    for name in ("latency_ms", "step_ms", "deadline_missed"):  # per step of each call, the calls' steps joined
        if all(name in f.stats for f in flights):
            stats[name] = [v for f in flights for v in f.stats[name]]
    for name in ("failures", "fallbacks", "fallback_steps", "estimates", "planned_v"):
        if name in stats:
            parts = [f.stats.get(name) for f in flights]
            if any(part is None for part in parts):
                del stats[name]
            else:
                stats[name] = torch.cat(parts) if isinstance(parts[0], Tensor) else [v for part in parts for v in part]
    return Flight(t=first.t, truth=first.truth, controller=first.controller,
                  wall_time_s=sum(f.wall_time_s for f in flights), stats=stats, **cat)


def deadline_summary(stats: dict) -> dict | None:
    """A flight's deadline figures from its ``stats``: the deadline [ms], whether it was enforced,
    the control steps, how many missed it, the slowest step [ms] and the worst miss (the most a
    step overran the deadline by [ms], 0 where none did); None for a controller that keeps no
    step times."""
    steps, missed = stats.get("step_ms"), stats.get("deadline_missed")
    if not steps or missed is None or "deadline_ms" not in stats:
        return None
    deadline = float(stats["deadline_ms"])
    slowest = max(steps)
    return {"deadline_ms": deadline, "enforced": bool(stats.get("deadline_enforced", False)), "steps": len(steps),
            "missed": int(sum(bool(m) for m in missed)), "slowest_step_ms": float(slowest),
            "worst_miss_ms": float(max(0.0, max((s - deadline for s, m in zip(steps, missed) if m), default=0.0)))}


def tracking_rmse(x: Tensor, target: Tensor, rows: slice = slice(0, 3)) -> Tensor:
    """(R,) RMSE of ``x[..., rows]`` (R, T, n) against ``target`` (T, len(rows)), run by run (a
    run's figure does not depend on how many share the call); NaN where a run has NaN."""
    error = ((x[..., rows] - target.to(x)) ** 2).sum(-1)
    return torch.stack([e.mean().sqrt() for e in error])


def fly(
    controller: Controller,
    truth: Truth,
    x0: Tensor,
    *,
    duration: float,
    rate: float,
    exogenous: Tensor | None = None,
    reference: Callable[[Tensor], Tensor] | None = None,
    tracked: slice = slice(0, 3),
    t0: float = 0.0,
    progress: bool = False,
) -> Flight:
    """Fly R runs from the measured states x0 (R, n); see the module docstring.

    Args:
        controller: a `Controller`; truth: a `Truth`.
        duration: flight time [s]; rate: control (and sample) rate [Hz].
        exogenous: (R, T, k) the input each run's truth takes at each sample (the wind), T =
            round(duration rate) + 1; None: none (k = 0).
        reference: times (T,) -> the target of the ``tracked`` rows (T, len), for ``rmse``.
        t0: the first sample's time.
        progress: a progress bar over the samples.
    """
    started = time.perf_counter()
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate: expected a positive number of steps per second, got {rate!r}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration * rate >= 1):
        raise ValueError(f"duration: expected a positive number of seconds of at least one step, got {duration!r}")
    x0 = torch.as_tensor(x0, dtype=torch.float64)
    if x0.ndim != 2 or x0.shape[0] < 1:
        raise ValueError(f"x0: expected (R, n) with R >= 1, got {tuple(x0.shape)}")
    R, dt = x0.shape[0], 1.0 / rate
    count = int(round(duration * rate)) + 1
    times = t0 + dt * torch.arange(count, dtype=torch.float64)
    if exogenous is None:
        exogenous = torch.zeros(R, count, 0, dtype=torch.float64)
    if exogenous.ndim != 3 or exogenous.shape[:2] != (R, count):
        raise ValueError(f"exogenous: expected shape (R={R}, T={count}, k), got {tuple(exogenous.shape)}")

    state = truth.start(x0)
    controller.reset(float(times[0]), truth.observe(state))
    xs, commands = [], []
    crashed = torch.zeros(R, dtype=torch.bool)
    for k in tqdm(range(count), desc=f"fly {getattr(controller, 'name', '')}", unit="step", disable=not progress):
        x = truth.observe(state).to(torch.float64)
        crashed |= ~truth.sane(x)
        x = torch.where(crashed[:, None], torch.full_like(x, math.nan), x)
        xs.append(x)
        if k + 1 == count:
            break
        command = controller.control(float(times[k]), x).to(torch.float64)
        command = torch.where(crashed[:, None], torch.full_like(command, math.nan), command)
        commands.append(command)
        state = truth.step(state, command, exogenous[:, k], float(times[k]), dt)
    x = torch.stack(xs, dim=1)
    command = torch.stack(commands, dim=1) if commands else torch.zeros(R, 0, 0, dtype=torch.float64)
    if reference is None:
        rmse = torch.full((R,), math.nan, dtype=torch.float64)
    else:
        target = torch.as_tensor(np.asarray(reference(times)), dtype=torch.float64)
        rmse = tracking_rmse(x, target, tracked)
    stats = {"rate": rate, "duration": duration}
    for name in ("latency_ms", "feedback_ms", "step_ms", "deadline_missed"):
        if hasattr(controller, name):
            stats[name] = list(getattr(controller, name))
    for name in ("deadline_ms", "deadline_enforced", "threads"):
        if hasattr(controller, name):
            stats[name] = getattr(controller, name)
    for name in ("failures", "fallbacks"):
        if hasattr(controller, name):
            stats[name] = getattr(controller, name).tolist()
    if getattr(controller, "fallback_steps", None):  # per run and control step: (R, T-1)
        stats["fallback_steps"] = torch.stack(controller.fallback_steps, dim=1)
    for name in ("estimates", "planned_v"):  # per run and control step: (R, T-1, k)
        history = getattr(controller, name, None)
        if history:
            stats[name] = torch.stack(history, dim=1).to(torch.float64)
    return Flight(t=times, x=x, command=command, exogenous=exogenous, crashed=crashed, rmse=rmse, truth=truth.name,
                  controller=getattr(controller, "name", type(controller).__name__),
                  wall_time_s=time.perf_counter() - started, stats=stats)
