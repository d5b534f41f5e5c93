"""Score the analytic and a learned model side by side on held-out flights.

Two measures, each for both models on the same samples:

* one-step: the model's translational (world) and angular (body) accelerations at each
  interior sample, against central differences of the logged velocity and body rates.
  ``accel_rmse = sqrt(mean_k |a_model,k - a_log,k|^2)`` (the RMS of the error vector's
  norm, m/s^2), ``angular_accel_rmse`` likewise (rad/s^2).
* open loop: from logged states every `start_stride` seconds, roll the model out under the
  logged inputs (and wind) held over each step (rk4, `substeps` per log step, as in
  training) and measure ``|pos_model - pos_log|`` after each horizon; median and 90th
  percentile over the start points, all start points of all flights in one batch.

``cut_percent = 100 (1 - learned / analytic)`` for every figure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from matplotlib.figure import Figure
from torch import Tensor

from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.training.dataset import FlightTensors, flight_tensors
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.model import LearnedQuadrotorDynamics
from torch_gtddp.training.rollout import analytic_derivative, rollout_held_inputs

MODELS = ("analytic", "learned")


@dataclass(frozen=True)
class EvaluationOptions:
    """How to evaluate.

    Attributes:
        horizons: open-loop horizons [s]; each a whole number of log steps.
        start_stride: spacing of open-loop start points [s].
        substeps: rk4 steps per log step in the rollouts.
    """

    horizons: tuple[float, ...] = (0.5, 1.0)
    start_stride: float = 0.25
    substeps: int = 2

    def __post_init__(self) -> None:
        horizons = tuple(self.horizons)
        if not horizons or not all(isinstance(h, (int, float)) and math.isfinite(h) and h > 0 for h in horizons):
            raise ValueError(f"horizons: expected positive numbers, got {self.horizons!r}")
        object.__setattr__(self, "horizons", tuple(float(h) for h in horizons))
        if not (isinstance(self.start_stride, (int, float)) and self.start_stride > 0):
            raise ValueError(f"start_stride: expected a positive number, got {self.start_stride!r}")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps: expected a positive int, got {self.substeps!r}")


def one_step_errors(derivative, flight: FlightTensors) -> tuple[Tensor, Tensor]:
    """Model minus central-difference accelerations at the interior samples.

    Args:
        derivative: ``(x (S, 16), u (S, 4), wind (S, 3)) -> (S, 16)``.
        flight: the flight.

    Returns:
        ((S, 3) translational error [m/s^2, world], (S, 3) angular error [rad/s^2, body]),
        S = T - 2.
    """
    with torch.no_grad():
        dx = derivative(flight.x[1:-1], flight.u[1:-1], flight.wind[1:-1])
    return dx[:, 6:9] - flight.accel, dx[:, 9:12] - flight.angular_accel


def open_loop_position_errors(
    derivative, flights: list[FlightTensors], horizons, stride: float, substeps: int
) -> dict[float, Tensor]:
    """Position error after each horizon of open-loop rollout from logged states.

    Returns:
        {horizon: (W,) |pos_model - pos_log| [m]} over every start point that fits.
    """
    dt = flights[0].dt
    steps = {h: round(h / dt) for h in horizons}
    for h, k in steps.items():
        if k < 1 or abs(k * dt - h) > 1e-6 * max(1.0, h):
            raise ValueError(f"horizons: {h} s is not a whole number of log steps ({dt} s)")
    longest = max(steps.values())
    hop = max(1, round(stride / dt))
    x0, u, wind, logged = [], [], [], []
    for f in flights:
        for s in range(0, f.x.shape[0] - longest, hop):
            x0.append(f.x[s])
            u.append(f.u[s : s + longest])
            wind.append(f.wind[s : s + longest])
            logged.append(f.x[s : s + longest + 1, 0:3])
    if not x0:
        raise ValueError(f"horizons: {max(horizons)} s is longer than every flight")
    with torch.no_grad():
        predicted = rollout_held_inputs(derivative, torch.stack(x0), torch.stack(u), torch.stack(wind), dt, substeps)
    logged = torch.stack(logged)
    return {h: torch.linalg.vector_norm(predicted[:, k, 0:3] - logged[:, k], dim=-1) for h, k in steps.items()}


def evaluate_models(
    logs: list[FlightLog], model: LearnedQuadrotorDynamics, options: EvaluationOptions = EvaluationOptions()
) -> dict:
    """Analytic against learned on these flights; see the module docstring.

    Args:
        logs: held-out flights, one common dt.
        model: the learned model (its vehicle gives the analytic model).
        options: horizons, start spacing, substeps.

    Returns:
        {"analytic": {...}, "learned": {...}, "cut_percent": {...}, "num_samples", "num_starts",
        "flights"}: per model ``accel_rmse``, ``angular_accel_rmse``, ``position_error_<h>s``
        (median) and ``position_error_<h>s_p90`` for each horizon h.
    """
    if not isinstance(model, LearnedQuadrotorDynamics):
        raise ValueError(f"model: expected a LearnedQuadrotorDynamics, got {type(model).__name__}")
    if not logs or not all(isinstance(log, FlightLog) for log in logs):
        raise ValueError("logs: expected a non-empty list of FlightLog")
    if model.config.wind_input and any(log.wind is None for log in logs):
        raise ValueError("logs: the model takes the wind as input, but some logs have no wind")
    model = model.to(torch.float64).eval()
    analytic = QuadrotorDynamics(vehicle_params(model.config.vehicle))
    flights = [flight_tensors(log, analytic) for log in logs]
    derivatives = {"analytic": analytic_derivative(analytic), "learned": model.state_derivative}
    results: dict = {}
    for name, derivative in derivatives.items():
        errors = [one_step_errors(derivative, f) for f in flights]
        translational = torch.cat([e[0] for e in errors])
        angular = torch.cat([e[1] for e in errors])
        figures = {
            "accel_rmse": _rms_norm(translational),
            "angular_accel_rmse": _rms_norm(angular),
        }
        positions = open_loop_position_errors(
            derivative, flights, options.horizons, options.start_stride, options.substeps
        )
        for h, error in positions.items():
            figures[f"position_error_{h}s"] = float(error.median())
            figures[f"position_error_{h}s_p90"] = float(torch.quantile(error, 0.9))
        results[name] = figures
    results["cut_percent"] = {
        key: 100.0 * (1.0 - results["learned"][key] / results["analytic"][key]) if results["analytic"][key] > 0 else 0.0
        for key in results["analytic"]
    }
    results["num_samples"] = sum(f.accel.shape[0] for f in flights)
    results["num_starts"] = int(positions[options.horizons[0]].numel())
    results["flights"] = [log.source for log in logs]
    results["model"] = model.config.to_dict()
    return results


def format_table(results: dict) -> str:
    """A plain-text table: one row per figure, columns analytic, learned, cut."""
    rows = [f"{'':28s} {'analytic':>10s} {'learned':>10s} {'cut %':>8s}"]
    units = {"accel_rmse": "m/s^2", "angular_accel_rmse": "rad/s^2"}
    for key in results["analytic"]:
        unit = units.get(key, "m")
        rows.append(
            f"{key + ' [' + unit + ']':28s} {results['analytic'][key]:10.4g} {results['learned'][key]:10.4g} "
            f"{results['cut_percent'][key]:8.1f}"
        )
    rows.append(
        f"({results['num_samples']} samples, {results['num_starts']} start points, {len(results['flights'])} flights)"
    )
    return "\n".join(rows)


# ------------------------------------------------------------------------- figures
def acceleration_figure(log: FlightLog, model: LearnedQuadrotorDynamics) -> Figure:
    """Logged (central differences), analytic and learned accelerations over one flight."""
    model = model.to(torch.float64).eval()
    analytic = QuadrotorDynamics(vehicle_params(model.config.vehicle))
    flight = flight_tensors(log, analytic)
    t = log.t[1:-1]
    with torch.no_grad():
        predicted = {
            "analytic": analytic_derivative(analytic)(flight.x[1:-1], flight.u[1:-1], flight.wind[1:-1]),
            "learned": model.state_derivative(flight.x[1:-1], flight.u[1:-1], flight.wind[1:-1]),
        }
    logged = torch.cat((flight.accel, flight.angular_accel), dim=-1)
    figure = Figure(figsize=(10, 7), layout="constrained")
    axes = figure.subplots(3, 2, sharex=True)
    labels = ("a_x [m/s^2]", "a_y [m/s^2]", "a_z [m/s^2]", "p_dot [rad/s^2]", "q_dot [rad/s^2]", "r_dot [rad/s^2]")
    for j in range(6):
        ax = axes[j % 3, j // 3]
        ax.plot(t, logged[:, j], color="k", linewidth=1.0, label="logged (central diff.)")
        ax.plot(t, predicted["analytic"][:, 6 + j], linewidth=0.8, label="analytic")
        ax.plot(t, predicted["learned"][:, 6 + j], linewidth=0.8, label="learned")
        ax.set_ylabel(labels[j])
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    figure.suptitle(f"accelerations, {Path(log.source).name}")
    return figure


def error_histogram_figure(
    logs: list[FlightLog], model: LearnedQuadrotorDynamics, options: EvaluationOptions = EvaluationOptions()
) -> Figure:
    """Histograms of one-step error norms and of the longest-horizon position error, both models."""
    model = model.to(torch.float64).eval()
    analytic = QuadrotorDynamics(vehicle_params(model.config.vehicle))
    flights = [flight_tensors(log, analytic) for log in logs]
    derivatives = {"analytic": analytic_derivative(analytic), "learned": model.state_derivative}
    horizon = max(options.horizons)
    figure = Figure(figsize=(12, 3.8), layout="constrained")
    axes = figure.subplots(1, 3)
    for name, derivative in derivatives.items():
        errors = [one_step_errors(derivative, f) for f in flights]
        translational = torch.linalg.vector_norm(torch.cat([e[0] for e in errors]), dim=-1)
        angular = torch.linalg.vector_norm(torch.cat([e[1] for e in errors]), dim=-1)
        position = open_loop_position_errors(
            derivative, flights, (horizon,), options.start_stride, options.substeps
        )[horizon]
        for ax, values in zip(axes, (translational, angular, position)):
            ax.hist(values.numpy(), bins=50, alpha=0.6, label=name)
    axes[0].set_xlabel("|translational accel error| [m/s^2]")
    axes[1].set_xlabel("|angular accel error| [rad/s^2]")
    axes[2].set_xlabel(f"position error after {horizon} s [m]")
    for ax in axes:
        ax.set_ylabel("count")
        ax.legend()
    return figure


def _rms_norm(errors: Tensor) -> float:
    """sqrt(mean over rows of |row|^2) for (S, 3) errors."""
    return float(errors.pow(2).sum(-1).mean().sqrt())
