"""What the learned quadrotor model sees: body-frame features of state, input and wind.

Every feature is expressed in the body frame, so the features do not change when the
vehicle is yawed or moved: the aerodynamic forces of a multirotor (parasitic drag, rotor
drag, induced inflow, translational lift) depend on the airspeed seen by the body, its
rates and its rotor speeds, not on where it is or which way it points. The network's
outputs are body-frame too (see `training.model`), so the learned map is yaw-equivariant by
construction and a flight along x teaches the model about flights along y.

    features (..., 17) = [airspeed_body (3), gravity_body (3), body_rates (3),
                          rotor_speeds (4), input (4)]

* ``airspeed_body = R^T (vel - wind)``; without a wind input the wind is zero and this is
  the body-frame velocity.
* ``gravity_body = R^T e3``, the world's up direction seen from the body (the bottom row
  of R): attitude without yaw.
* ``input`` is the wrench deviation u (+ v in the control channel), because the command
  held over the step moves the rotors within it (5 ms motors against a 10 ms log step).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torch_gtddp.models.quadrotor import BODY_RATES, EULER, MOTOR_SPEEDS, STATE_DIM, VELOCITY, rotation_matrix

FEATURE_NAMES = (
    "airspeed_body_x",
    "airspeed_body_y",
    "airspeed_body_z",
    "gravity_body_x",
    "gravity_body_y",
    "gravity_body_z",
    "body_rate_p",
    "body_rate_q",
    "body_rate_r",
    "rotor_speed_1",
    "rotor_speed_2",
    "rotor_speed_3",
    "rotor_speed_4",
    "input_thrust",
    "input_moment_x",
    "input_moment_y",
    "input_moment_z",
)
FEATURE_DIM = len(FEATURE_NAMES)
INPUT_DIM = 4
WIND_DIM = 3
# Named groups of features, in the order of FEATURE_NAMES: a model may read a subset.
FEATURE_GROUPS = {
    "airspeed_body": slice(0, 3),
    "gravity_body": slice(3, 6),
    "body_rates": slice(6, 9),
    "rotor_speeds": slice(9, 13),
    "input": slice(13, 17),
}
ALL_FEATURE_GROUPS = tuple(FEATURE_GROUPS)


def feature_columns(groups: tuple[str, ...]) -> tuple[int, ...]:
    """Indices into `FEATURE_NAMES` of these groups, in `FEATURE_NAMES` order.

    Raises:
        ValueError: an unknown group, or none.
    """
    unknown = [g for g in groups if g not in FEATURE_GROUPS]
    if unknown or not groups:
        raise ValueError(f"features: expected a non-empty subset of {ALL_FEATURE_GROUPS}, got {groups!r}")
    return tuple(i for name in ALL_FEATURE_GROUPS if name in groups for i in range(FEATURE_DIM)[FEATURE_GROUPS[name]])


def feature_names(groups: tuple[str, ...]) -> tuple[str, ...]:
    """The names of `feature_columns`."""
    return tuple(FEATURE_NAMES[i] for i in feature_columns(groups))


def body_frame_features(x: Tensor, u: Tensor, wind: Tensor) -> Tensor:
    """The learned model's input features, all in the body frame.

    Args:
        x: (..., 16) state [pos, euler ZXY, vel, body_rates, rotor_speeds].
        u: (..., 4) wrench deviation from hover entering the vehicle (u, or u + v).
        wind: (..., 3) wind velocity [m/s], world frame (zeros for still air).

    Returns:
        (..., 17) features in the order of `FEATURE_NAMES`; leading dims broadcast.
    """
    _check_last_dim("x", x, STATE_DIM)
    _check_last_dim("u", u, INPUT_DIM)
    _check_last_dim("wind", wind, WIND_DIM)
    rotation = rotation_matrix(x[..., EULER])  # (..., 3, 3) body to world
    airspeed_world = x[..., VELOCITY] - wind
    # R^T a as a broadcast product: a matmul would not broadcast a (3,) wind against (B, 3, 3).
    airspeed_body = (rotation * airspeed_world.unsqueeze(-1)).sum(-2)
    gravity_body = rotation[..., 2, :]
    parts = (airspeed_body, gravity_body, x[..., BODY_RATES], x[..., MOTOR_SPEEDS], u)
    batch_shape = torch.broadcast_shapes(*(p.shape[:-1] for p in parts))
    return torch.cat([p.expand(*batch_shape, p.shape[-1]) for p in parts], dim=-1)


def _check_last_dim(name: str, tensor: Tensor, size: int) -> None:
    if not isinstance(tensor, Tensor) or tensor.shape[-1:] != (size,):
        got = tuple(tensor.shape) if isinstance(tensor, Tensor) else type(tensor).__name__
        raise ValueError(f"{name}: expected shape (..., {size}), got {got}")
