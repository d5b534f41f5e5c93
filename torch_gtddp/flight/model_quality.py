"""How good a learned model is on the flights it controlled: one-step and open-loop errors per run.

A learned model is scored on its training logs (`torch_gtddp.training.evaluate`); in closed
loop it is asked about the states, inputs and winds the controller actually flies, which may
lie outside what it was trained on. Each run of a `Flight` becomes a `FlightLog` (its measured
states, the rotor-speed commands as the vehicle took them, the true wind), scored the same way:
the translational one-step acceleration error and the position error of a 1 s rollout under
the logged inputs, so that the two sets of figures compare directly.
"""

from __future__ import annotations

import math

import numpy as np

from torch_gtddp.flight.runner import Flight
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.quaternions import quaternion_from_euler_zxy
from torch_gtddp.training.evaluate import EvaluationOptions, evaluate_models
from torch_gtddp.training.logs import FlightLog, log_from_arrays

HORIZON = 1.0  # s, the rollout horizon scored


def flight_logs(flight: Flight, vehicle: str = "rotorpy-hummingbird") -> list[FlightLog | None]:
    """Each run of a quadrotor flight as a `FlightLog` (None for a run that crashed): its states,
    the commands clipped to the vehicle's rotor limits (as the truth applied them) and the wind."""
    params = vehicle_params(vehicle)
    t = flight.t.numpy()
    logs: list[FlightLog | None] = []
    for r in range(flight.runs):
        if bool(flight.crashed[r]):
            logs.append(None)
            continue
        x = flight.x[r]
        command = flight.command[r].clamp(params.rotor_speed_min, params.rotor_speed_max).numpy()
        arrays = {"t": t, "pos": x[:, 0:3].numpy(), "vel": x[:, 6:9].numpy(),
                  "quat": quaternion_from_euler_zxy(x[:, 3:6]).numpy(), "body_rates": x[:, 9:12].numpy(),
                  "rotor_speeds": x[:, 12:16].numpy(), "rotor_speeds_cmd": np.vstack([command, command[-1:]]),
                  "wind": flight.exogenous[r].numpy()}
        logs.append(log_from_arrays(arrays, f"{flight.controller}, run {r}"))
    return logs


def model_errors(flight: Flight, model, vehicle: str = "rotorpy-hummingbird") -> dict[str, np.ndarray]:
    """Per run (R,): the model's translational one-step RMSE [m/s^2] and median position error after
    a 1 s rollout [m] on that run (NaN for a crashed run or one shorter than the horizon)."""
    accel = np.full(flight.runs, math.nan)
    position = np.full(flight.runs, math.nan)
    options = EvaluationOptions(horizons=(HORIZON,))
    for r, log in enumerate(flight_logs(flight, vehicle)):
        if log is None or float(log.t[-1] - log.t[0]) <= HORIZON:
            continue
        scores = evaluate_models([log], model, options)["learned"]
        accel[r], position[r] = scores["accel_rmse"], scores[f"position_error_{HORIZON}s"]
    return {"model_accel_rmse": accel, "model_position_error_1s": position}


def training_errors(logs: list[FlightLog], model) -> dict[str, float]:
    """The same two figures on logs the model was trained on (pooled)."""
    scores = evaluate_models(logs, model, EvaluationOptions(horizons=(HORIZON,)))["learned"]
    return {"model_accel_rmse": scores["accel_rmse"], "model_position_error_1s": scores[f"position_error_{HORIZON}s"]}
