"""Rotor speeds estimated from per-motor commands, for a known vehicle's 16-state model on logs without them.

With per-motor commands (normalised or PWM), the thrust map identified from the log
(`training.thrust_map`, in m/s^2 per motor) and a vehicle preset (mass, inertia, rotor
geometry, thrust coefficient k_F, motor time constant), each motor's thrust is
``F_i = m s_i(x_i)``, its rotor-speed command ``w_cmd,i = sqrt(F_i / k_F)`` (clipped to the
preset's limits), and the rotor speeds follow the preset's first-order motors exactly under a
command held over each step:

    w_k+1 = w_cmd,k + (w_k - w_cmd,k) exp(-k_m dt),    w_0 = w_cmd,0.

The estimate is as good as the thrust map, the preset and the motor order: ``motor_order``
names, for each of the model's rotors in its own numbering (`torch_gtddp.models.vehicles`),
the log's motor (1-based). PX4's quadrotor X numbers its motors front-right, rear-left,
front-left, rear-right; rotorpy's hummingbird front-left, front-right, rear-right, rear-left,
so a PX4 log of that layout takes ``motor_order = (3, 1, 4, 2)``.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from torch_gtddp.models.quadrotor import QuadrotorParams
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.thrust_map import ThrustMap


def check_motor_order(order) -> tuple[int, ...] | None:
    """``order`` as a tuple of 1-based motor indices, a permutation of 1..4; None stays None."""
    if order is None:
        return None
    order = tuple(order)
    if sorted(order) != [1, 2, 3, 4] or not all(isinstance(i, int) and not isinstance(i, bool) for i in order):
        raise ValueError(f"motor_order: expected a permutation of 1, 2, 3, 4 (the log's motor for each rotor), "
                         f"got {order!r}")  # fmt: skip
    return order


def per_motor_specific_thrust(thrust_map: ThrustMap, x: torch.Tensor) -> torch.Tensor:
    """Each motor's share s_i(x_i) [m/s^2] of the specific thrust, (T, 4) from commands (T, 4)."""
    c = thrust_map.coefficients
    return c[0] * x * x + c[1] * x + c[2] if thrust_map.form == "quadratic" else c[0] * x + c[1]


def estimated_rotor_log(
    log: FlightLog, thrust_map: ThrustMap, params: QuadrotorParams, motor_order=None
) -> FlightLog:
    """The log with ``rotor_speeds_cmd`` and ``rotor_speeds`` estimated (see the module docstring).

    Raises:
        ValueError: the thrust map is not a per-motor one, or the log lacks its command.
    """
    if not thrust_map.per_motor or thrust_map.command == "rotor_speeds":
        raise ValueError(f"thrust_map: rotor speeds are estimated from per-motor commands (motors, pwm), "
                         f"got a {thrust_map.command!r} map")  # fmt: skip
    x = thrust_map.normalised_command(log)
    order = check_motor_order(motor_order)
    if order is not None:
        x = x[:, [i - 1 for i in order]]
    force = params.mass * per_motor_specific_thrust(thrust_map, x).clamp_min(0.0)
    command = torch.sqrt(force / params.thrust_coefficient)
    command = command.clamp(params.rotor_speed_min, params.rotor_speed_max)
    decay = math.exp(-params.motor_gain * log.dt)
    speeds = [command[0]]
    for k in range(log.num_samples - 1):
        speeds.append(command[k] + (speeds[-1] - command[k]) * decay)
    line = (f"rotor speeds estimated from the {thrust_map.command} command: w_cmd = sqrt(m s_i(x_i) / k_F), "
            f"first-order motors (1/k_m = {1e3 / params.motor_gain:.3g} ms)"
            + (f", motor order {order}" if order else ""))  # fmt: skip
    return dataclasses.replace(log, rotor_speeds=torch.stack(speeds), rotor_speeds_cmd=command,
                               provenance=log.provenance + (line,))  # fmt: skip
