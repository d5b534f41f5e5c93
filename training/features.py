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

A model may add ``aero_products`` (30), the products in which a multirotor's aerodynamic
forces and moments are linear (rotorpy's ``compute_body_wrench``): each rotor's speed times
the airspeed, ``w_i v_a`` (12; rotor drag and induced inflow, force and moment), ``|v_a| v_a``
(3; frame drag, the norm smoothed below 0.05 m/s), ``v_ax^2, v_ay^2, v_ax v_ay`` (3;
translational lift) and ``w_i omega`` (12; the rotor drag of the hubs' own motion,
``omega x r_i``). A network fed them needs no
product of its own to represent drag, and a linear head on them extrapolates drag to
airspeeds beyond those of the training flights.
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
AERO_PRODUCT_NAMES = (
    tuple(f"rotor_{i + 1}_x_airspeed_{a}" for i in range(4) for a in "xyz")
    + tuple(f"airspeed_norm_x_airspeed_{a}" for a in "xyz")
    + ("airspeed_x_squared", "airspeed_y_squared", "airspeed_x_times_y")
    + tuple(f"rotor_{i + 1}_x_body_rate_{a}" for i in range(4) for a in "pqr")
)
ALL_FEATURE_NAMES = FEATURE_NAMES + AERO_PRODUCT_NAMES
# Named groups of features, in the order of ALL_FEATURE_NAMES: a model reads a subset.
FEATURE_GROUPS = {
    "airspeed_body": slice(0, 3),
    "gravity_body": slice(3, 6),
    "body_rates": slice(6, 9),
    "rotor_speeds": slice(9, 13),
    "input": slice(13, 17),
    "aero_products": slice(17, 17 + len(AERO_PRODUCT_NAMES)),
}
ALL_FEATURE_GROUPS = tuple(FEATURE_GROUPS)
# What models read unless told otherwise (and every checkpoint written before the groups existed).
BASIC_FEATURE_GROUPS = ("airspeed_body", "gravity_body", "body_rates", "rotor_speeds", "input")


def feature_columns(groups: tuple[str, ...]) -> tuple[int, ...]:
    """Indices into `FEATURE_NAMES` of these groups, in `FEATURE_NAMES` order.

    Raises:
        ValueError: an unknown group, or none.
    """
    unknown = [g for g in groups if g not in FEATURE_GROUPS]
    if unknown or not groups:
        raise ValueError(f"features: expected a non-empty subset of {ALL_FEATURE_GROUPS}, got {groups!r}")
    everything = range(len(ALL_FEATURE_NAMES))
    return tuple(i for name in ALL_FEATURE_GROUPS if name in groups for i in everything[FEATURE_GROUPS[name]])


def feature_names(groups: tuple[str, ...]) -> tuple[str, ...]:
    """The names of `feature_columns`."""
    return tuple(ALL_FEATURE_NAMES[i] for i in feature_columns(groups))


SMOOTH_SPEED = 0.05  # m/s: |v| as sqrt(|v|^2 + 0.05^2), smooth at zero airspeed for the solver's Hessians


def smooth_norm(v: Tensor) -> Tensor:
    """(..., 1) sqrt(|v|^2 + `SMOOTH_SPEED`^2): the norm, twice differentiable at v = 0 (the
    plain norm's second derivative jumps there, where a hover in still air sits)."""
    return torch.sqrt((v * v).sum(-1, keepdim=True) + SMOOTH_SPEED**2)


def aero_products(features: Tensor) -> Tensor:
    """The 30 ``aero_products`` (see the module docstring) from the 17 basic features (..., 17)."""
    airspeed = features[..., 0:3]
    rates = features[..., 6:9]
    rotors = features[..., 9:13]
    per_rotor_air = (rotors.unsqueeze(-1) * airspeed.unsqueeze(-2)).flatten(-2)
    frame = smooth_norm(airspeed) * airspeed
    lift = torch.stack((airspeed[..., 0] ** 2, airspeed[..., 1] ** 2, airspeed[..., 0] * airspeed[..., 1]), dim=-1)
    per_rotor_rates = (rotors.unsqueeze(-1) * rates.unsqueeze(-2)).flatten(-2)
    return torch.cat((per_rotor_air, frame, lift, per_rotor_rates), dim=-1)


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
