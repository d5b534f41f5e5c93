"""The translational model of a multirotor: position and velocity, with the attitude as an input.

    state  x = [pos (3), vel (3)]               world frame, z up                   (6,)
    input  u = [s - g, phi, theta, psi]         specific thrust deviation [m/s^2],
                                                Z-X-Y Euler angles [rad]            (4,)
    dx/dt = [vel, R(phi, theta, psi) e3 (g + u_1) - g e3]

``s`` is the thrust over the mass, along the body z axis; ``u = v = 0`` is hover. This is the
model of a vehicle whose attitude loop is fast next to its position loop, driven by
attitude and thrust (as the paper's AR.Drone of Sec. V.C, which took roll, pitch, yaw rate
and climb rate), and the base of the learned translational model
(`torch_gtddp.training.translational`) that logs without rotor speeds or a known inertia
can train. The maximiser ``v`` (4,) adds to ``u``, the control channel of eq. (44).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torch_gtddp.models.quadrotor import rotation_matrix

STATE_DIM = 6
CONTROL_DIM = 4
GRAVITY = 9.81
KIND = "translational"
STATE_NAMES = ("x [m]", "y [m]", "z [m]", "vx [m/s]", "vy [m/s]", "vz [m/s]")
INPUT_NAMES = ("specific thrust - g [m/s^2]", "roll phi [rad]", "pitch theta [rad]", "yaw psi [rad]")


def translational_derivative(x: Tensor, u_in: Tensor, gravity: float = GRAVITY) -> Tensor:
    """dx/dt = [vel, R e3 (g + u_1) - g e3] for x (..., 6), u_in (..., 4); leading dims broadcast. (..., 6)."""
    rotation = rotation_matrix(u_in[..., 1:4])
    accel = rotation[..., :, 2] * (gravity + u_in[..., :1])
    accel = accel - torch.tensor((0.0, 0.0, gravity), dtype=x.dtype, device=x.device)
    batch_shape = torch.broadcast_shapes(x.shape[:-1], accel.shape[:-1])
    return torch.cat((x[..., 3:6].expand(*batch_shape, 3), accel.expand(*batch_shape, 3)), dim=-1)


class TranslationalDynamics(nn.Module):
    """``F(x, u, v, t) = translational_derivative(x, u + v)``; see the module docstring.

    Attributes:
        state_dim: 6; control_dim: 4; m_v: 4; batched: True (leading dims broadcast).
    """

    state_dim = STATE_DIM
    control_dim = CONTROL_DIM
    m_v = CONTROL_DIM
    batched = True
    kind = KIND
    state_names = STATE_NAMES
    input_names = INPUT_NAMES

    def __init__(self, gravity: float = GRAVITY) -> None:
        super().__init__()
        if not (isinstance(gravity, (int, float)) and gravity > 0):
            raise ValueError(f"gravity: expected a positive number, got {gravity!r}")
        self.gravity = float(gravity)

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | float | None = None) -> Tensor:
        """dx/dt (..., 6) for x (..., 6), u (..., 4), v (..., 4); ``t`` is ignored."""
        for name, value, size in (("x", x, STATE_DIM), ("u", u, CONTROL_DIM), ("v", v, CONTROL_DIM)):
            if value.shape[-1:] != (size,):
                raise ValueError(f"{name}: expected shape (..., {size}), got {tuple(value.shape)}")
        return translational_derivative(x, u + v, self.gravity)


def describe_interface(model) -> dict:
    """What a controller needs to know of a dynamics model, JSON-able: ``kind`` ("quadrotor" for
    the 16-state models, "translational" here), ``state_dim``, ``control_dim``, ``m_v``, and where
    the model has them the state and input names, its exogenous inputs and its thrust map.

    A controller accepts or refuses a model by ``kind`` and ``state_dim``.
    """
    control_dim = int(model.control_dim)
    interface = {
        "kind": getattr(model, "kind", "quadrotor"),
        "state_dim": int(model.state_dim),
        "control_dim": control_dim,
        "m_v": int(getattr(model, "m_v", control_dim)),
    }
    for name in ("state_names", "input_names"):
        if hasattr(model, name):
            interface[name] = list(getattr(model, name))
    if interface["kind"] == KIND:
        # The learned model's features also read these; the analytic one ignores them.
        interface["exogenous"] = ["body_rates [rad/s, body] (buffer)", "wind [m/s, world] (buffer)"]
        thrust_map = getattr(model, "thrust_map", None)
        interface["thrust_map"] = None if thrust_map is None else thrust_map.to_dict()
    return interface
