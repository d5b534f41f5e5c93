"""Truth models of a quadrotor carrying a payload the policy does not know about.

Both wrap `QuadrotorDynamics` (the rotors, the rotational dynamics and the mapping from the
policy's input u to rotor commands stay the vehicle's own) and change only the
translational dynamics, so a policy solved on the bare vehicle can be flown against them
(`torch_gtddp.flight.truths.quadrotor_model_truth`). The disturbance input d enters as the model's v.

* `RigidPayload`: a point mass m_L rigidly at the centre of mass (an unmodelled +21 % mass):
  r_ddot = f R e3 / (m_Q + m_L) - g e3.
* `SlingLoad`: a point mass m_L on a taut, massless cable of length L from the centre of
  mass, as the paper's sling-load flights (21 % of the vehicle's mass on 0.57 m). The state
  is the vehicle's 16 followed by the cable's unit vector q (3, from vehicle to load) and
  its rate q_dot (3). With T the cable tension,

      m_Q r_ddot = f R e3 - m_Q g e3 + T q,    m_L r_L_ddot = -m_L g e3 - T q,  r_L = r + L q,

  and keeping |r_L - r| = L (q . q_ddot = -|q_dot|^2) gives
  T = mu (L |q_dot|^2 - (f / m_Q) q . R e3), mu = m_Q m_L / (m_Q + m_L), and
  q_ddot = (r_L_ddot - r_ddot) / L. Hanging at rest under hover thrust (m_Q + m_L) g:
  T = m_L g. The cable is attached at the centre of mass, so it exerts no moment.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_positive
from torch_gtddp.models.quadrotor import VELOCITY, QuadrotorDynamics, body_z_axis

CABLE = slice(16, 19)
CABLE_RATE = slice(19, 22)


def _thrust_acceleration(model: QuadrotorDynamics, x: Tensor) -> Tensor:
    """f R e3 / m_Q (..., 3): the rotors' acceleration of the bare vehicle."""
    thrust = model.wrench_from_motor_speeds(x[..., 12:16])[..., 0]
    return body_z_axis(x[..., 3:6]) * (thrust / model.params.mass).unsqueeze(-1)


@dataclass(frozen=True)
class RigidPayload:
    """The vehicle with ``mass_ratio`` * m_Q more mass at its centre of mass."""

    model: QuadrotorDynamics
    mass_ratio: float = 0.21

    def __post_init__(self) -> None:
        require_positive("mass_ratio", self.mass_ratio, allow_zero=True)

    def rates(self, s: Tensor, u: Tensor, d: Tensor, t: float) -> Tensor:
        rates = self.model(s, u, d)
        g = self.model.params.gravity
        acceleration = _thrust_acceleration(self.model, s) / (1.0 + self.mass_ratio)
        acceleration = acceleration - torch.tensor([0.0, 0.0, g], dtype=s.dtype, device=s.device)
        return torch.cat([rates[..., :6], acceleration, rates[..., 9:]], dim=-1)

    def observe(self, s: Tensor) -> Tensor:
        return s


@dataclass(frozen=True)
class SlingLoad:
    """The vehicle with a load of ``mass_ratio`` * m_Q on a cable of ``length`` m (22 states)."""

    model: QuadrotorDynamics
    mass_ratio: float = 0.21
    length: float = 0.57

    def __post_init__(self) -> None:
        require_positive("mass_ratio", self.mass_ratio)
        require_positive("length", self.length)

    @property
    def load_mass(self) -> float:
        return self.mass_ratio * self.model.params.mass

    def hanging(self, x: Tensor) -> Tensor:
        """Truth states (..., 22) of vehicle states x (..., 16) with the load hanging still below."""
        q = torch.zeros(*x.shape[:-1], 6, dtype=x.dtype, device=x.device)
        q[..., 2] = -1.0
        return torch.cat([x, q], dim=-1)

    def tension(self, s: Tensor) -> Tensor:
        """The cable tension T (...)."""
        m_Q, m_L = self.model.params.mass, self.load_mass
        q, q_dot = s[..., CABLE], s[..., CABLE_RATE]
        mu = m_Q * m_L / (m_Q + m_L)
        return mu * (self.length * (q_dot * q_dot).sum(-1) - (_thrust_acceleration(self.model, s) * q).sum(-1))

    def rates(self, s: Tensor, u: Tensor, d: Tensor, t: float) -> Tensor:
        x, q, q_dot = s[..., :16], s[..., CABLE], s[..., CABLE_RATE]
        rates = self.model(x, u, d)
        T = self.tension(s).unsqueeze(-1)
        gravity = torch.tensor([0.0, 0.0, self.model.params.gravity], dtype=s.dtype, device=s.device)
        vehicle = _thrust_acceleration(self.model, x) - gravity + T * q / self.model.params.mass
        load = -gravity - T * q / self.load_mass
        q_ddot = (load - vehicle) / self.length
        return torch.cat([rates[..., :6], vehicle, rates[..., 9:], q_dot, q_ddot], dim=-1)

    def observe(self, s: Tensor) -> Tensor:
        return s[..., :16]

    def load_position(self, s: Tensor) -> Tensor:
        """r_L (..., 3)."""
        return s[..., :3] + self.length * s[..., CABLE]

    def load_velocity(self, s: Tensor) -> Tensor:
        """r_L_dot (..., 3)."""
        return s[..., VELOCITY] + self.length * s[..., CABLE_RATE]
