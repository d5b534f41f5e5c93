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

A rollout that diverges (position error beyond `DIVERGED_ERROR`, or not finite) is counted
per flight (``diverged``) and left out of the medians and percentiles; a figure with no
start point left is None (JSON null), never NaN.

A translational model (`training.translational`, for logs without rotor speeds) is scored
on what such a log can check: the translational one-step error and the open-loop position
error, against the analytic translational model with the same identified thrust map; the
attitude, body rates and thrust come from the log as inputs (each step's midpoint). There
is no angular row: the model has no rotational dynamics to score.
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
from torch_gtddp.training.translational import LearnedTranslationalDynamics, analytic_rollout_derivative
from torch_gtddp.training.translational_fit import TranslationalFlight, translational_flight

MODELS = ("analytic", "learned")
# A rollout whose position is this far from the logged one [m] has diverged (the sanity limit of
# a logged position): it is counted per flight and left out of the medians.
DIVERGED_ERROR = 1e3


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


def one_step_errors(derivative, flight: FlightTensors | TranslationalFlight) -> tuple[Tensor, Tensor | None]:
    """Model minus central-difference accelerations at the interior samples.

    Args:
        derivative: ``(x (S, n), u (S, m), wind (S, 3)) -> (S, n)``, n = 16 or 6.
        flight: the flight (`FlightTensors`, or a `TranslationalFlight` for n = 6).

    Returns:
        ((S, 3) translational error [m/s^2, world], (S, 3) angular error [rad/s^2, body] or
        None for a translational flight), S = T - 2.
    """
    with torch.no_grad():
        dx = derivative(flight.x[1:-1], flight.u[1:-1], flight.wind[1:-1])
    if isinstance(flight, TranslationalFlight):
        return dx[:, 3:6] - flight.accel, None
    return dx[:, 6:9] - flight.accel, dx[:, 9:12] - flight.angular_accel


def open_loop_position_errors(
    derivative, flights: list[FlightTensors], horizons, stride: float, substeps: int
) -> dict[float, Tensor]:
    """Position error after each horizon of open-loop rollout from logged states.

    Returns:
        {horizon: (W,) |pos_model - pos_log| [m]} over every start point that fits; a rollout
        that diverged (`diverged_starts`) reads inf.
    """
    errors, _ = open_loop_errors_by_flight(derivative, flights, horizons, stride, substeps)
    return errors


def diverged_starts(errors: dict[float, Tensor]) -> Tensor:
    """(W,) bool: start points whose rollout diverged: a position error not finite or beyond
    `DIVERGED_ERROR` at any horizon."""
    return torch.stack([~(e <= DIVERGED_ERROR) for e in errors.values()]).any(0)


def open_loop_errors_by_flight(
    derivative, flights: list[FlightTensors], horizons, stride: float, substeps: int
) -> tuple[dict[float, Tensor], Tensor]:
    """`open_loop_position_errors` and (W,) the index of each start point's flight.

    A rollout that diverges (a non-finite state, or a position error beyond `DIVERGED_ERROR`)
    reads inf at every horizon from the first where it did, so no NaN reaches a median.
    """
    dt = flights[0].dt
    steps = {h: round(h / dt) for h in horizons}
    for h, k in steps.items():
        if k < 1 or abs(k * dt - h) > 1e-6 * max(1.0, h):
            raise ValueError(f"horizons: {h} s is not a whole number of log steps ({dt} s)")
    longest = max(steps.values())
    hop = max(1, round(stride / dt))
    x0, u, wind, logged, owner = [], [], [], [], []
    for index, f in enumerate(flights):
        for s in range(0, f.x.shape[0] - longest, hop):
            owner.append(index)
            x0.append(f.x[s])
            u.append(f.u[s : s + longest])
            wind.append(f.wind[s : s + longest])
            logged.append(f.x[s : s + longest + 1, 0:3])
    if not x0:
        raise ValueError(f"horizons: {max(horizons)} s is longer than every flight")
    with torch.no_grad():
        predicted = rollout_held_inputs(derivative, torch.stack(x0), torch.stack(u), torch.stack(wind), dt, substeps)
    logged = torch.stack(logged)
    error = torch.linalg.vector_norm(predicted[..., 0:3] - logged, dim=-1)  # (W, longest + 1)
    # Once a rollout has left the flight by more than DIVERGED_ERROR (or overflowed), later
    # samples mean nothing: every horizon from there on reads inf.
    gone = torch.cummax((~(error <= DIVERGED_ERROR)).to(torch.int8), dim=1).values.bool()
    error = torch.where(gone, torch.full_like(error, math.inf), error)
    return {h: error[:, k] for h, k in steps.items()}, torch.tensor(owner)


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
    if not isinstance(model, (LearnedQuadrotorDynamics, LearnedTranslationalDynamics)):
        raise ValueError(
            f"model: expected a LearnedQuadrotorDynamics or LearnedTranslationalDynamics, got {type(model).__name__}"
        )
    if not logs or not all(isinstance(log, FlightLog) for log in logs):
        raise ValueError("logs: expected a non-empty list of FlightLog")
    if model.config.wind_input and any(log.wind is None for log in logs):
        raise ValueError("logs: the model takes the wind as input, but some logs have no wind")
    model = model.to(torch.float64).eval()
    flights, rollout_flights, derivatives = _scored(logs, model)
    results: dict = {}
    diverged: dict = {}
    for name, derivative in derivatives.items():
        errors = [one_step_errors(derivative, f) for f in flights]
        translational = torch.cat([e[0] for e in errors])
        figures = {"accel_rmse": _rms_norm(translational)}
        if errors[0][1] is not None:
            figures["angular_accel_rmse"] = _rms_norm(torch.cat([e[1] for e in errors]))
        positions, owner = open_loop_errors_by_flight(
            derivative, rollout_flights, options.horizons, options.start_stride, options.substeps
        )
        gone = diverged_starts(positions)
        for h, error in positions.items():
            kept = error[~gone]
            figures[f"position_error_{h}s"] = float(kept.median()) if kept.numel() else None
            figures[f"position_error_{h}s_p90"] = float(torch.quantile(kept, 0.9)) if kept.numel() else None
        results[name] = figures
        counts = torch.bincount(owner[gone], minlength=len(logs)).tolist()
        diverged[name] = {"starts": int(gone.sum()),
                          "per_flight": {log.source: n for log, n in zip(logs, counts) if n}}  # fmt: skip
    analytic, learned = results["analytic"], results["learned"]
    results["cut_percent"] = {key: _cut(analytic[key], learned[key]) for key in analytic}
    results["diverged"] = diverged
    results["num_samples"] = sum(f.accel.shape[0] for f in flights)
    results["num_starts"] = int(positions[options.horizons[0]].numel())
    results["flights"] = [log.source for log in logs]
    results["model"] = model.config.to_dict()
    results["kind"] = getattr(model, "kind", "quadrotor")
    return results


def _cut(analytic: float | None, learned: float | None) -> float | None:
    """100 (1 - learned / analytic); None where either is missing, 0 where the analytic error is 0."""
    if analytic is None or learned is None:
        return None
    return 100.0 * (1.0 - learned / analytic) if analytic > 0 else 0.0


@dataclass(frozen=True)
class _RolloutView:
    """A translational flight with the per-step inputs in ``u``, as `open_loop_position_errors` slices it."""

    x: Tensor
    u: Tensor
    wind: Tensor
    dt: float


def _scored(logs: list[FlightLog], model) -> tuple[list, list, dict]:
    """(one-step flights, rollout flights, {"analytic", "learned"}: derivative) for a model of either kind."""
    if isinstance(model, LearnedTranslationalDynamics):
        if model.thrust_map is None:
            raise ValueError("model: a translational model needs its thrust map to read a log's command")
        flights = [translational_flight(log, model.thrust_map, model.config.gravity) for log in logs]
        views = [_RolloutView(f.x, f.u_step, f.wind, f.dt) for f in flights]
        derivatives = {"analytic": analytic_rollout_derivative(model.config.gravity),
                       "learned": model.rollout_derivative}  # fmt: skip
        return flights, views, derivatives
    analytic = QuadrotorDynamics(vehicle_params(model.config.vehicle))
    flights = [flight_tensors(log, analytic) for log in logs]
    return flights, flights, {"analytic": analytic_derivative(analytic), "learned": model.state_derivative}


def format_table(results: dict) -> str:
    """A plain-text table: one row per figure, columns analytic, learned, cut."""
    rows = [f"{'':28s} {'analytic':>10s} {'learned':>10s} {'cut %':>8s}"]
    units = {"accel_rmse": "m/s^2", "angular_accel_rmse": "rad/s^2"}
    for key in results["analytic"]:
        unit = units.get(key, "m")
        rows.append(f"{key + ' [' + unit + ']':28s} {_shown(results['analytic'][key], 10, '.4g')} "
                    f"{_shown(results['learned'][key], 10, '.4g')} {_shown(results['cut_percent'][key], 8, '.1f')}")
    rows.append(
        f"({results['num_samples']} samples, {results['num_starts']} start points, {len(results['flights'])} flights)"
    )
    for name, count in results.get("diverged", {}).items():
        if count["starts"]:
            where = ", ".join(f"{Path(source).name} {n}" for source, n in count["per_flight"].items())
            rows.append(f"{name}: {count['starts']} of {results['num_starts']} start points diverged (position "
                        f"error over {DIVERGED_ERROR:g} m or not finite), left out of the medians: {where}")
    return "\n".join(rows)


def _shown(value: float | None, width: int, spec: str) -> str:
    return f"{'n/a':>{width}s}" if value is None else f"{value:{width}{spec}}"


# ------------------------------------------------------------------------- figures
def acceleration_figure(log: FlightLog, model) -> Figure:
    """Logged (central differences), analytic and learned accelerations over one flight
    (translational only for a translational model)."""
    model = model.to(torch.float64).eval()
    flights, _, derivatives = _scored([log], model)
    flight = flights[0]
    t = log.t[1:-1]
    translational_only = isinstance(flight, TranslationalFlight)
    first = 3 if translational_only else 6
    with torch.no_grad():
        predicted = {name: d(flight.x[1:-1], flight.u[1:-1], flight.wind[1:-1]) for name, d in derivatives.items()}
    logged = flight.accel if translational_only else torch.cat((flight.accel, flight.angular_accel), dim=-1)
    columns = 1 if translational_only else 2
    figure = Figure(figsize=(5 * columns, 7), layout="constrained")
    axes = figure.subplots(3, columns, sharex=True, squeeze=False)
    labels = ("a_x [m/s^2]", "a_y [m/s^2]", "a_z [m/s^2]", "p_dot [rad/s^2]", "q_dot [rad/s^2]", "r_dot [rad/s^2]")
    for j in range(3 * columns):
        ax = axes[j % 3, j // 3]
        ax.plot(t, logged[:, j], color="k", linewidth=1.0, label="logged (central diff.)")
        ax.plot(t, predicted["analytic"][:, first + j], linewidth=0.8, label="analytic")
        ax.plot(t, predicted["learned"][:, first + j], linewidth=0.8, label="learned")
        ax.set_ylabel(labels[j])
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    figure.suptitle(f"accelerations, {Path(log.source).name}")
    return figure


def error_histogram_figure(logs: list[FlightLog], model, options: EvaluationOptions = EvaluationOptions()) -> Figure:
    """Histograms of one-step error norms and of the longest-horizon position error, both models."""
    model = model.to(torch.float64).eval()
    flights, rollout_flights, derivatives = _scored(logs, model)
    translational_only = isinstance(flights[0], TranslationalFlight)
    horizon = max(options.horizons)
    figure = Figure(figsize=(8 if translational_only else 12, 3.8), layout="constrained")
    axes = figure.subplots(1, 2 if translational_only else 3)
    for name, derivative in derivatives.items():
        errors = [one_step_errors(derivative, f) for f in flights]
        panels = [torch.linalg.vector_norm(torch.cat([e[0] for e in errors]), dim=-1)]
        if not translational_only:
            panels.append(torch.linalg.vector_norm(torch.cat([e[1] for e in errors]), dim=-1))
        panels.append(open_loop_position_errors(
            derivative, rollout_flights, (horizon,), options.start_stride, options.substeps
        )[horizon])  # fmt: skip
        for ax, values in zip(axes, panels):
            ax.hist(values[torch.isfinite(values)].numpy(), bins=50, alpha=0.6, label=name)
    axes[0].set_xlabel("|translational accel error| [m/s^2]")
    if not translational_only:
        axes[1].set_xlabel("|angular accel error| [rad/s^2]")
    axes[-1].set_xlabel(f"position error after {horizon} s [m]")
    for ax in axes:
        ax.set_ylabel("count")
        ax.legend()
    return figure


def _rms_norm(errors: Tensor) -> float:
    """sqrt(mean over rows of |row|^2) for (S, 3) errors."""
    return float(errors.pow(2).sum(-1).mean().sqrt())
