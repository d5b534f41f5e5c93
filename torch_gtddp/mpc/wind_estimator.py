"""The wind estimated through the model: an extended Kalman filter on a wind-input model's prediction error.

A model that takes the wind as an input (a learned model trained with it, `Task.wind`) can
tell the wind from the motion: after each control interval of length h, its prediction of
the measured velocity from the last sample's state, under the applied input and the current
estimate w, misses the measurement by r; the Jacobian H = d(prediction)/dw (through the
model's drag, about h dF/dw; from the model's step kernel where it has one (a learned model:
its ``wind_step``, the chain rule through RK4's stages), else by central differences of the
prediction, all runs and the seven winds in one batched call: forward-mode autodiff through
the model measured 10x slower) turns r into a wind correction. The filter takes the wind as a
random walk,

    w_k+1 = w_k + q sqrt(h) n_k,      y_k = prediction(x_k, u_k, w_k) + sigma_a sqrt(h) e_k,

(n, e unit white noise; sigma_a the density of an acceleration noise, so that its integral
over h has variance sigma_a^2 h): predict P <- P + q^2 h I; update
K = P H' (H P H' + sigma_a^2 h I)^-1, w <- w + K r with each component's step bounded,
P <- (I - K H) P (I - K H)' + K R K'. For a scalar channel of sensitivity j = dF/dw [1/s] the
filter settles to a first-order low-pass of the wind with corner q j / sigma_a [rad/s],
whatever the control rate: on the hummingbird's learned models j is about 0.46 per second
horizontally and 0.9 vertically, so the defaults (q = 1 m/s per sqrt(s), sigma_a = 0.05
m/s^2 per sqrt(Hz)) follow the wind with a time constant of about 0.11 s horizontally and
0.06 s vertically. Whatever the model misses besides the wind (its own error, a heavier
vehicle) is read as wind too: the estimate is the wind that makes the model right, which is
what makes the tracking offset-free. `KnownWind` feeds the true wind instead (a study's
reference: what a perfect estimate would give).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_positive
from torch_gtddp.discrete.discretization import rk4_step
from torch_gtddp.mpc.task import Task

FD_STEP = 1e-3  # m/s: the wind step of the Jacobian's central differences (the drag is smooth in it)


@dataclass(frozen=True)
class WindEstimatorOptions:
    """The wind estimate of a receding-horizon controller on a wind-input model.

    Attributes:
        process_noise: q [m/s per sqrt(s)], how fast the wind is expected to change (a random
            walk's intensity); larger follows gusts faster and passes more noise.
        measurement_noise: sigma_a [m/s^2 per sqrt(Hz)], the density of the acceleration
            error of the measured velocity's change against the model's prediction (the
            model's own error included).
        prior: the standard deviation [m/s] of the wind before the first measurement (the
            estimate starts at 0).
        max_step: the largest change of a component in one update [m/s] (a bounded step:
            a measurement glitch or a crash cannot throw the estimate).
        limit: the largest |w| per component [m/s].
    """

    process_noise: float = 1.0
    measurement_noise: float = 0.05
    prior: float = 3.0
    max_step: float = 0.5
    limit: float = 15.0

    def __post_init__(self) -> None:
        for name in ("process_noise", "measurement_noise", "prior", "max_step", "limit"):
            require_positive(name, getattr(self, name))


class WindEstimator:
    """The wind estimate w (R, 3) of R runs and its covariance P (R, 3, 3), updated after each
    control interval of ``interval`` seconds (``task.wind`` gives the model with its wind input)."""

    enters = "wind"

    def __init__(self, task: Task, options: WindEstimatorOptions, runs: int, interval: float, *,
                 dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"):
        if task.wind is None:
            raise ValueError("task: a wind estimate needs a model that takes the wind (Task.wind), got None")
        if not isinstance(options, WindEstimatorOptions):
            raise ValueError(f"options: expected WindEstimatorOptions, got {type(options).__name__}")
        require_positive("interval", interval)
        self.task, self.options, self.interval = task, options, float(interval)
        self.rows = list(task.wind.rows)
        size = task.wind.size
        factory = dict(dtype=dtype, device=device)
        self.estimate = torch.zeros(runs, size, **factory)
        self.covariance = torch.zeros(runs, size, size, **factory)
        self._eye = torch.eye(size, **factory)
        self._noise = options.measurement_noise ** 2 * self.interval * torch.eye(len(self.rows), **factory)
        self.reset()

    def reset(self, t0: float = 0.0) -> None:
        self.estimate.zero_()
        self.covariance.copy_(self.options.prior ** 2 * self._eye)

    def predict(self, x: Tensor, u: Tensor, t: float, w: Tensor) -> Tensor:
        """The model's measured rows (..., n_y) one interval after x (..., n) under u (..., m_u),
        v = 0 and the wind w (..., 3) (RK4, the wind and the input held)."""
        v = torch.zeros(*x.shape[:-1], self.task.m_v, dtype=x.dtype, device=x.device)
        step = rk4_step(self.task.wind.dynamics, self.interval)
        return step(x, u, v, torch.as_tensor(t, dtype=x.dtype, device=x.device), w)[..., self.rows]

    def _prediction_and_jacobian(self, x: Tensor, u: Tensor, t: float, w: Tensor) -> tuple[Tensor, Tensor]:
        """The prediction (R, n_y) at w (R, 3) and its Jacobian in w (R, n_y, 3): from the model's
        ``wind_step`` where it gives one, else by central differences of step FD_STEP, the
        1 + 2 * 3 winds of every run in one call."""
        wind_step = getattr(self.task.wind.dynamics, "wind_step", None)
        done = None if wind_step is None else wind_step(x, u, w, dt=self.interval)
        if done is not None:
            return done[0][:, self.rows], done[1][:, self.rows]
        size = w.shape[-1]
        offsets = torch.cat([torch.zeros(1, size, dtype=w.dtype, device=w.device),
                             FD_STEP * self._eye, -FD_STEP * self._eye])  # (7, 3)
        winds = w[:, None] + offsets  # (R, 7, 3)
        count = offsets.shape[0]
        y = self.predict(x[:, None].expand(-1, count, -1), u[:, None].expand(-1, count, -1), t, winds)  # (R, 7, n_y)
        H = (y[:, 1:1 + size] - y[:, 1 + size:]).mT / (2 * FD_STEP)
        return y[:, 0], H

    def update(self, x_before: Tensor, u: Tensor, x_after: Tensor, t_before: float) -> Tensor:
        """One filter step from the measured change of one interval; returns the estimate (R, 3)."""
        w, P = self.estimate, self.covariance + self.options.process_noise ** 2 * self.interval * self._eye

        predicted, H = self._prediction_and_jacobian(x_before, u, t_before, w)
        residual = x_after[:, self.rows] - predicted
        S = H @ P @ H.mT + self._noise
        K = torch.linalg.solve_ex(S, H @ P, check_errors=False).result.mT  # P H' S^-1 (S, P symmetric)
        step = (K @ residual.unsqueeze(-1)).squeeze(-1).clamp(-self.options.max_step, self.options.max_step)
        I_KH = self._eye - K @ H
        P_new = I_KH @ P @ I_KH.mT + K @ self._noise @ K.mT
        sane = (torch.isfinite(step).all(-1) & torch.isfinite(P_new).flatten(1).all(-1))  # a crashed run stays put
        self.estimate = torch.where(sane[:, None], (w + step).clamp(-self.options.limit, self.options.limit), w)
        self.covariance = torch.where(sane[:, None, None], 0.5 * (P_new + P_new.mT), P)
        return self.estimate


class KnownWind:
    """The true wind as the estimate: ``winds`` (R, T, 3) [m/s] at the control times t_k = t0 + k dt,
    the wind held over [t_k, t_k+1) (as the flight runner holds its exogenous input)."""

    enters = "wind"

    def __init__(self, winds: Tensor, interval: float, *, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu"):
        winds = torch.as_tensor(winds, dtype=dtype, device=device)
        if winds.ndim != 3 or winds.shape[-1] != 3 or winds.shape[1] < 1:
            raise ValueError(f"winds: expected shape (R, T, 3), got {tuple(winds.shape)}")
        require_positive("interval", interval)
        self.winds, self.interval = winds, float(interval)
        self._t0 = 0.0
        self.estimate = winds[:, 0].clone()

    def reset(self, t0: float = 0.0) -> None:
        self._t0 = float(t0)
        self.estimate = self.winds[:, 0].clone()

    def update(self, x_before: Tensor, u: Tensor, x_after: Tensor, t_before: float) -> Tensor:
        k = int(round((t_before - self._t0) / self.interval)) + 1
        self.estimate = self.winds[:, min(k, self.winds.shape[1] - 1)].clone()
        return self.estimate
