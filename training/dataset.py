"""Training data from flight logs: per-sample tensors, acceleration targets, windows, splits.

* States are the model's 16-vector (`FlightLog.states`). Inputs are the logged rotor-speed
  commands mapped to the model's u by inverting its own input map
  (`QuadrotorDynamics.input_from_motor_command`), so the analytic motor rows reproduce the
  logged command exactly.
* Acceleration targets are central differences of the logged velocity (world frame) and
  body rates (body frame) at the interior samples 1..T-2: ``a_k = (vel_{k+1} - vel_{k-1}) /
  (t_{k+1} - t_{k-1})``, second-order accurate where the motion is smooth.
* Windows for the multi-step loss are K consecutive held commands and the K+1 logged
  states they join, cut from inside one flight.
* Train / validation / test are split BY FLIGHT (seeded): samples of one flight are
  correlated, so a per-sample split would score the model on what it has seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.training.logs import FlightLog


@dataclass(frozen=True)
class FlightTensors:
    """One flight as the model sees it (float64, CPU).

    Attributes:
        x: (T, 16) states.
        u: (T, 4) inputs held over [t_k, t_k+1).
        wind: (T, 3) wind [m/s, world] held over [t_k, t_k+1); zeros where not logged.
        accel: (T-2, 3) central-difference acceleration [m/s^2, world] at samples 1..T-2.
        angular_accel: (T-2, 3) central-difference angular acceleration [rad/s^2, body].
        dt: sampling step [s].
        source: the log's source.
    """

    x: Tensor
    u: Tensor
    wind: Tensor
    accel: Tensor
    angular_accel: Tensor
    dt: float
    source: str


@dataclass(frozen=True)
class OneStepSamples:
    """Interior samples of many flights, stacked: the one-step loss's data.

    Attributes:
        x (S, 16), u (S, 4), wind (S, 3), accel (S, 3) world, angular_accel (S, 3) body.
    """

    x: Tensor
    u: Tensor
    wind: Tensor
    accel: Tensor
    angular_accel: Tensor

    def __len__(self) -> int:
        return self.x.shape[0]


@dataclass(frozen=True)
class Windows:
    """Rollout windows: W stretches of K held inputs from inside the flights.

    Attributes:
        x: (W, K+1, 16) logged states at the window's samples.
        u: (W, K, 4) inputs held over each step.
        wind: (W, K, 3) wind held over each step.
        dt: step [s], shared by all windows.
    """

    x: Tensor
    u: Tensor
    wind: Tensor
    dt: float

    def __len__(self) -> int:
        return self.x.shape[0]


@dataclass(frozen=True)
class FlightSplit:
    """Indices into a list of flights. Attributes: train, validation, test (tuples of int)."""

    train: tuple[int, ...]
    validation: tuple[int, ...]
    test: tuple[int, ...]


def central_differences(t: Tensor, values: Tensor) -> Tensor:
    """Time derivative at the interior samples by central differences.

    Args:
        t: (T,) increasing times, T >= 3.
        values: (T, d) samples.

    Returns:
        (T-2, d) ``(values[k+1] - values[k-1]) / (t[k+1] - t[k-1])`` for k = 1..T-2.
    """
    if t.ndim != 1 or t.shape[0] < 3 or values.shape[0] != t.shape[0]:
        raise ValueError(
            f"t, values: expected (T,) and (T, d) with T >= 3, got {tuple(t.shape)} and {tuple(values.shape)}"
        )
    return (values[2:] - values[:-2]) / (t[2:] - t[:-2]).unsqueeze(-1)


def flight_tensors(log: FlightLog, dynamics: QuadrotorDynamics) -> FlightTensors:
    """States, inputs, wind and acceleration targets of one flight.

    Args:
        log: the flight, T >= 3 samples.
        dynamics: the vehicle's analytic model, whose input map turns commands into u.
    """
    if not isinstance(log, FlightLog):
        raise ValueError(f"log: expected a FlightLog, got {type(log).__name__}")
    if log.num_samples < 3:
        raise ValueError(f"log: {log.source} has {log.num_samples} samples, need at least 3 for central differences")
    wind = log.wind if log.wind is not None else torch.zeros_like(log.vel)
    return FlightTensors(
        x=log.states(),
        u=dynamics.input_from_motor_command(log.rotor_speeds_cmd),
        wind=wind,
        accel=central_differences(log.t, log.vel),
        angular_accel=central_differences(log.t, log.body_rates),
        dt=log.dt,
        source=log.source,
    )


def one_step_samples(flights: list[FlightTensors]) -> OneStepSamples:
    """Stack the interior samples (1..T-2) of the flights, where the targets are defined."""
    _check_flights(flights)
    return OneStepSamples(
        x=torch.cat([f.x[1:-1] for f in flights]),
        u=torch.cat([f.u[1:-1] for f in flights]),
        wind=torch.cat([f.wind[1:-1] for f in flights]),
        accel=torch.cat([f.accel for f in flights]),
        angular_accel=torch.cat([f.angular_accel for f in flights]),
    )


def rollout_windows(flights: list[FlightTensors], duration: float, stride: float) -> Windows:
    """Cut windows of ``duration`` seconds every ``stride`` seconds from each flight.

    Args:
        flights: flights with one common dt.
        duration: window length [s]; K = round(duration / dt) steps, K >= 1.
        stride: spacing of window starts [s], >= dt.

    Returns:
        `Windows` with every window that fits inside its flight.
    """
    _check_flights(flights)
    dt = flights[0].dt
    if any(not math.isclose(f.dt, dt, rel_tol=1e-6) for f in flights):
        raise ValueError(f"flights: expected one common dt, got {sorted({f.dt for f in flights})}: "
                         "resample them onto one clock (train --rate HZ, LogOptions(rate=HZ))")
    steps = round(duration / dt)
    hop = round(stride / dt)
    if steps < 1 or hop < 1:
        raise ValueError(f"duration, stride: expected at least one log step ({dt} s), got {duration} and {stride}")
    xs, us, winds = [], [], []
    for f in flights:
        starts = range(0, f.x.shape[0] - steps, hop)
        for s in starts:
            xs.append(f.x[s : s + steps + 1])
            us.append(f.u[s : s + steps])
            winds.append(f.wind[s : s + steps])
    if not xs:
        raise ValueError(f"duration: {duration} s is longer than every flight")
    return Windows(x=torch.stack(xs), u=torch.stack(us), wind=torch.stack(winds), dt=dt)


def split_flights(num_flights: int, *, validation: float = 0.15, test: float = 0.15, seed: int = 0) -> FlightSplit:
    """Split flight indices 0..num_flights-1 into train / validation / test, seeded.

    Each non-zero fraction gets at least one flight, and train keeps at least one.

    Args:
        num_flights: how many flights.
        validation, test: fractions in [0, 1) of the flights; validation + test < 1.
        seed: the permutation's seed.
    """
    if not isinstance(num_flights, int) or num_flights < 1:
        raise ValueError(f"num_flights: expected a positive int, got {num_flights!r}")
    for name, value in (("validation", validation), ("test", test)):
        if not 0.0 <= value < 1.0:
            raise ValueError(f"{name}: expected a fraction in [0, 1), got {value!r}")
    n_val = max(1, round(validation * num_flights)) if validation > 0 else 0
    n_test = max(1, round(test * num_flights)) if test > 0 else 0
    if n_val + n_test >= num_flights:
        raise ValueError(
            f"num_flights: {num_flights} flights leave none for training with validation={validation} and test={test}"
        )
    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(num_flights, generator=generator).tolist()
    return FlightSplit(
        train=tuple(sorted(order[n_val + n_test :])),
        validation=tuple(sorted(order[:n_val])),
        test=tuple(sorted(order[n_val : n_val + n_test])),
    )


def _check_flights(flights: list[FlightTensors]) -> None:
    if not flights or not all(isinstance(f, FlightTensors) for f in flights):
        raise ValueError("flights: expected a non-empty list of FlightTensors")
