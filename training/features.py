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
