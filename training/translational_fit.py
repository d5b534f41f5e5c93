"""Training data and training of the translational model (`training.translational`) on flight logs.

Per flight (`translational_flight`):

* x_k = [pos_k, vel_k]; the input at each sample u_k = [s_k - g, euler_k, rates_k] (7,),
  s_k the identified thrust map at the logged command, the Euler angles unwrapped;
* targets: central differences of the logged velocity at the interior samples, as for the
  16-state model (`training.dataset`);
* rollout inputs per step [t_k, t_k+1): the midpoint of u_k and u_k+1. The attitude is a
  logged signal here, not a state the model integrates, and holding the step's first
  attitude would tilt every rollout's thrust by half a step's rotation.

Training is `training.fit.optimise` with the one-step and multi-step losses on this state:
the network's body-frame correction against the residual of the analytic translational
model, each component over its spread; windows rolled out from the logged state under the
logged inputs, position and velocity errors over the analytic model's RMS.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.models.quadrotor import rotation_matrix
from torch_gtddp.training.dataset import central_differences, split_flights
from torch_gtddp.training.fit import (
    LossTerms,
    PreparedData,
    TrainingOptions,
    check_training_inputs,
    fit_linear_head,
    optimise,
    penalty,
    training_report,
    training_threads,
)
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.rollout import rollout_held_inputs
from torch_gtddp.training.thrust_map import ThrustMap
from torch_gtddp.training.translational import (
    CONTROL_DIM,
    LearnedTranslationalDynamics,
    TranslationalConfig,
    analytic_rollout_derivative,
    analytic_translational_derivative,
)

ROLLOUT_GROUPS = (("position", slice(0, 3)), ("velocity", slice(3, 6)))
# What the ``train`` command builds for logs without rotor speeds: as the 16-state model's default
# (`training.fit.DEFAULT_MODEL_CONFIG`), the aero products with a linear head fitted in closed form
# and no network. On simulator logs converted to PX4 topics at 50 Hz it cut the translational
# error by 83 % (docs/results_flight_logs.md).
DEFAULT_CONFIG = TranslationalConfig(aero_products=True, linear_head=True, hidden_sizes=())  # frozen: shareable
DEFAULT_OPTIONS = TrainingOptions()


@dataclass(frozen=True)
class TranslationalFlight:
    """One flight as the translational model sees it (float64, CPU).

    Attributes:
        x: (T, 6) [pos, vel]. u: (T, 7) [s - g, euler (3), body rates (3)] at the samples.
        u_step: (T-1, 7) the inputs over each step (midpoints of u).
        wind: (T, 3) world wind, zeros where not logged. accel: (T-2, 3) central differences.
        dt: step [s]. source: the log's source.
    """

    x: Tensor
    u: Tensor
    u_step: Tensor
    wind: Tensor
    accel: Tensor
    dt: float
    source: str


@dataclass(frozen=True)
class TranslationalSamples:
    """Interior samples stacked: x (S, 6), u (S, 7), wind (S, 3), accel (S, 3)."""

    x: Tensor
    u: Tensor
    wind: Tensor
    accel: Tensor

    def __len__(self) -> int:
        return self.x.shape[0]


@dataclass(frozen=True)
class TranslationalWindows:
    """Rollout windows: x (W, K+1, 6), u (W, K, 7), wind (W, K, 3); dt the step."""

    x: Tensor
    u: Tensor
    wind: Tensor
    dt: float

    def __len__(self) -> int:
        return self.x.shape[0]


def translational_flight(log: FlightLog, thrust_map: ThrustMap, gravity: float) -> TranslationalFlight:
    """The translational model's view of a log; see the module docstring."""
    if log.num_samples < 3:
        raise ValueError(f"log: {log.source} has {log.num_samples} samples, need at least 3 for central differences")
    thrust = thrust_map.log_specific_thrust(log)
    u = torch.cat(((thrust - gravity).unsqueeze(-1), log.euler(), log.body_rates), dim=-1)
    wind = log.wind if log.wind is not None else torch.zeros_like(log.vel)
    return TranslationalFlight(
        x=log.translational_states(),
        u=u,
        u_step=0.5 * (u[1:] + u[:-1]),
        wind=wind,
        accel=central_differences(log.t, log.vel),
        dt=log.dt,
        source=log.source,
    )


def translational_samples(flights: list[TranslationalFlight]) -> TranslationalSamples:
    """The interior samples (1..T-2) of the flights, stacked."""
    return TranslationalSamples(
        x=torch.cat([f.x[1:-1] for f in flights]),
        u=torch.cat([f.u[1:-1] for f in flights]),
        wind=torch.cat([f.wind[1:-1] for f in flights]),
        accel=torch.cat([f.accel for f in flights]),
    )


def translational_windows(flights: list[TranslationalFlight], duration: float, stride: float) -> TranslationalWindows:
    """Windows of ``duration`` s every ``stride`` s inside each flight (one common dt)."""
    dt = flights[0].dt
    if any(not math.isclose(f.dt, dt, rel_tol=1e-6) for f in flights):
        raise ValueError(f"flights: expected one common dt, got {sorted({f.dt for f in flights})}: "
                         "resample them onto one clock (train --rate HZ, LogOptions(rate=HZ))")
    steps, hop = round(duration / dt), round(stride / dt)
    if steps < 1 or hop < 1:
        raise ValueError(f"duration, stride: expected at least one log step ({dt} s), got {duration} and {stride}")
    xs, us, winds = [], [], []
    for f in flights:
        for s in range(0, f.x.shape[0] - steps, hop):
            xs.append(f.x[s : s + steps + 1])
            us.append(f.u_step[s : s + steps])
            winds.append(f.wind[s : s + steps])
    if not xs:
        raise ValueError(f"duration: {duration} s is longer than every flight")
    return TranslationalWindows(x=torch.stack(xs), u=torch.stack(us), wind=torch.stack(winds), dt=dt)


def translational_targets(model: LearnedTranslationalDynamics, samples: TranslationalSamples) -> Tensor:
    """(S, 3) the body-frame residual of the analytic model: R^T (a_log - a_analytic)."""
    base = analytic_translational_derivative(samples.x, samples.u[:, :CONTROL_DIM], model.config.gravity)
    rotation = rotation_matrix(samples.u[:, 1:4])
    return (rotation * (samples.accel - base[:, 3:]).unsqueeze(-1)).sum(-2)


def fit_translational_normalization(model, samples: TranslationalSamples, targets: Tensor) -> None:
    """Feature and output buffers from the training samples (a constant feature gets scale 1)."""
    features = model.features(samples.x, samples.u[:, :CONTROL_DIM], samples.u[:, CONTROL_DIM:], samples.wind)
    scale = features.std(dim=0)
    varies = scale > 1e-8 * (1 + features.abs().amax(0))
    scale = torch.where(varies, scale, torch.ones_like(scale))
    model.set_normalization(features.mean(0), scale, targets.mean(0), targets.std(dim=0).clamp_min(1e-6))


def translational_one_step_loss(
    model, samples: TranslationalSamples, targets: Tensor, kind: str = "mse", delta: float = 1.0
) -> Tensor:
    """`training.fit.penalty` of (network - target) / output_scale."""
    predicted = model.learned_accelerations(samples.x, samples.u[:, :CONTROL_DIM], samples.u[:, CONTROL_DIM:],
                                            samples.wind)  # fmt: skip
    return penalty((predicted - targets) / model.output_scale, kind, delta)


def translational_rollout_loss(model, windows: TranslationalWindows, scales: dict, substeps: int) -> Tensor:
    """Sum over position and velocity of MSE / scale^2, windows rolled out from their logged start."""
    predicted = rollout_held_inputs(model.rollout_derivative, windows.x[:, 0], windows.u, windows.wind, windows.dt,
                                    substeps)  # fmt: skip
    return sum(((predicted[..., s] - windows.x[..., s]) ** 2).mean() / scales[name] ** 2
               for name, s in ROLLOUT_GROUPS) / len(ROLLOUT_GROUPS)  # fmt: skip


def analytic_translational_scales(windows: TranslationalWindows, gravity: float, substeps: int) -> dict:
    """The analytic model's RMS rollout error per group on these windows (floored)."""
    with torch.no_grad():
        predicted = rollout_held_inputs(analytic_rollout_derivative(gravity), windows.x[:, 0], windows.u,
                                        windows.wind, windows.dt, substeps)  # fmt: skip
    floors = {"position": 1e-4, "velocity": 1e-3}
    return {name: max(float(((predicted[..., s] - windows.x[..., s]) ** 2).mean().sqrt()), floors[name])
            for name, s in ROLLOUT_GROUPS}  # fmt: skip


def train_translational(
    logs: list[FlightLog],
    thrust_map: ThrustMap,
    config: TranslationalConfig = DEFAULT_CONFIG,
    options: TrainingOptions = DEFAULT_OPTIONS,
):
    """Train the translational model on these flights (split by flight, as `training.fit.train_model`).

    Args:
        logs: flights with the thrust map's command, one common sampling step, at least 3.
        thrust_map: the identified map (`training.thrust_map.identify_thrust_map`).
        config: the model to build.
        options: how to train (the same `TrainingOptions` as the 16-state model).

    Returns:
        (model, `training.fit.TrainingReport`); the model float64, CPU, eval mode, frozen,
        carrying ``thrust_map``.
    """
    check_training_inputs(logs, config, TranslationalConfig, options)
    with training_threads(options):
        start = time.perf_counter()
        torch.manual_seed(options.seed)
        split = split_flights(len(logs), validation=options.validation_fraction, test=options.test_fraction,
                              seed=options.seed)  # fmt: skip
        model = LearnedTranslationalDynamics(config, thrust_map)
        flights = [translational_flight(log, thrust_map, config.gravity) for log in logs]
        train_flights = [flights[i] for i in split.train]
        val_flights = [flights[i] for i in split.validation] or train_flights
        train_samples, val_samples = translational_samples(train_flights), translational_samples(val_flights)
        train_targets = translational_targets(model, train_samples)
        val_targets = translational_targets(model, val_samples)
        fit_translational_normalization(model, train_samples, train_targets)
        if options.linear_fit == "huber" and model.linear_head is not None:
            features = model.features(train_samples.x, train_samples.u[:, :CONTROL_DIM],
                                      train_samples.u[:, CONTROL_DIM:], train_samples.wind)  # fmt: skip
            fit_linear_head(model, features, train_targets, options.linear_ridge)
        train_windows = val_windows = None
        scales: dict = {}
        if options.rollout_weight > 0:
            train_windows = translational_windows(train_flights, options.window_duration, options.window_stride)
            val_windows = translational_windows(val_flights, options.window_duration, options.window_stride)
            scales = analytic_translational_scales(train_windows, config.gravity, options.rollout_substeps)
        data = PreparedData(train_samples, val_samples, train_targets, val_targets, train_windows, val_windows,
                            scales)  # fmt: skip
        one_step = functools.partial(translational_one_step_loss, kind=options.one_step_loss,
                                     delta=options.huber_delta)  # fmt: skip
        terms = LossTerms(one_step, translational_rollout_loss)
        history, best, stopped = optimise(model, data, terms, options)
        return model, training_report(history, best, stopped, start, split, logs, scales, options)
