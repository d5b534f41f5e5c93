"""Offset-free tracking: a disturbance estimate from the model's one-step prediction error, first-order filtered.

A model that misses a constant force leaves a steady offset under receding horizon just as
under a fixed policy: re-planning from the measured state alone does not remove it. The
standard remedy (Muske and Badgwell 2002; Pannocchia and Rawlings 2003) is a disturbance
model: a constant d on chosen rate rows of the dynamics, dx/dt = F(x, u, v, t) + E d,
estimated from the measurements and fed to the prediction model as a known input.

The estimate here works with any model. After each control interval of length h under the
applied input u, the model's RK4 prediction of the measured state, with the current d
included, misses it by r; on the rows of E, r / h is the part of the rate the estimate does
not yet explain (for a disturbance constant over the interval, exactly: the rows are rates
whose integral over h the prediction carries). The estimate moves by a fraction of it,

    d <- d + alpha r_E / h,   alpha = 1 - exp(-h * bandwidth),

a first-order low-pass filter of the true disturbance with corner ``bandwidth`` [rad/s]
(time constant 1 / bandwidth): a constant disturbance is tracked with no steady error,
a step in it is followed within a few time constants, and measurement noise is passed to
d only up to the corner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_positive
from torch_gtddp.core.derivatives import over_members, supplied
from torch_gtddp.discrete.discretization import rk4_step
from torch_gtddp.mpc.task import Task


@dataclass(frozen=True)
class EstimatorOptions:
    """The disturbance estimate of a receding-horizon controller.

    Attributes:
        bandwidth: the filter's corner [rad/s]; its time constant is 1 / bandwidth (the
            default 4 rad/s: 0.25 s, ten control steps at 100 Hz, fast against the
            figure-eight's 1.26 rad/s and slow against the 10 ms measurement interval).
        limit: the largest |d| per row (a bounded step: an estimate driven by a crash or a
            measurement glitch stays physical); inf for none.
    """

    bandwidth: float = 4.0
    limit: float = math.inf

    def __post_init__(self) -> None:
        require_positive("bandwidth", self.bandwidth)
        if not (isinstance(self.limit, (int, float)) and self.limit > 0):
            raise ValueError(f"limit: expected a number > 0 (inf: none), got {self.limit!r}")


class DisturbanceEstimator:
    """The estimate d (R, n_d) of R runs on ``task.disturbance_rows``, updated after each
    control interval of ``interval`` seconds."""

    enters = "rates"

    def __init__(self, task: Task, options: EstimatorOptions, runs: int, interval: float, *,
                 dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"):
        if not task.disturbance_rows:
            raise ValueError("estimator: the task names no disturbance_rows to estimate on")
        require_positive("interval", interval)
        self.task, self.options, self.interval = task, options, float(interval)
        self.rows = torch.tensor(task.disturbance_rows, device=device)
        self.alpha = 1.0 - math.exp(-self.interval * options.bandwidth)
        self.estimate = torch.zeros(runs, len(task.disturbance_rows), dtype=dtype, device=device)
        self._disturbed = task.disturbed_dynamics("rates")
        self._whole_step = supplied(self._disturbed, "linearized_step")

    def reset(self, t0: float = 0.0) -> None:
        self.estimate.zero_()

    def predict(self, x: Tensor, u: Tensor, t: float) -> Tensor:
        """The model's state (R, n) one interval after x (R, n) under u (R, m_u), v = 0 and the estimate."""
        v = torch.zeros(x.shape[0], self.task.m_v, dtype=x.dtype, device=x.device)
        if self._whole_step is not None:  # the model's own kernel, where it applies
            t_knots = torch.full((x.shape[0],), float(t), dtype=x.dtype, device=x.device)
            done = self._whole_step(x, u, v, t_knots, self.estimate, integrator="rk4", dt=self.interval)
            if done is not None:
                return done[0]
        step = over_members(rk4_step(self._disturbed, self.interval), self.estimate, self.task.batched)
        return step(x, u, v, torch.as_tensor(t, dtype=x.dtype, device=x.device))

    def update(self, x_before: Tensor, u: Tensor, x_after: Tensor, t_before: float) -> Tensor:
        """Move the estimate by the prediction error of one interval; returns it (R, n_d)."""
        residual = self.task.difference(x_after, self.predict(x_before, u, t_before))[:, self.rows]
        step = self.alpha * residual / self.interval
        finite = torch.isfinite(step).all(dim=-1, keepdim=True)  # a crashed run's estimate stays put
        self.estimate = torch.where(finite, self.estimate + step, self.estimate).clamp(
            -self.options.limit, self.options.limit)
        return self.estimate
