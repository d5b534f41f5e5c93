"""Closed-form Jacobians of `QuadrotorDynamics` (eq. 44), for the solver to use instead of torch.func.

``dx/dt = f(x) + G (u + v)`` gives F_u = F_v = G, a constant, and F_x = df/dx, written out
here block by block for the state [r, Phi, r_dot, omega, Omega] (models/quadrotor.py):

    d r/dt         = r_dot                          -> I on the velocity columns
    d Phi/dt       = W(phi, theta)^-1 omega         -> Euler-angle and body-rate columns
    d r_dot/dt     = R(Phi) e3 T / m - g e3         -> Euler-angle and motor columns
    d omega/dt     = I^-1 (M - omega x I omega)     -> body-rate and motor columns
    d Omega/dt     = k_m (w_h - Omega)              -> -k_m I

with T and M = A w^2 the mixer's thrust and moments (dT/dw_j = 2 A_0j w_j).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:  # models/quadrotor.py imports this module to expose `quadrotor_jacobians` as a method
    from torch_gtddp.models.quadrotor import QuadrotorDynamics

# The state layout of models/quadrotor.py (its POSITION, EULER, ... ; tests/test_known_derivatives.py
# checks that they agree), repeated here so that quadrotor.py can import this module.
STATE_DIM = 16
POSITION, EULER, VELOCITY, BODY_RATES, MOTOR_SPEEDS = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 16)


def quadrotor_jacobians(
    model: QuadrotorDynamics, x: Tensor, u: Tensor, v: Tensor, t: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """F_x (..., 16, 16), F_u (..., 16, 4), F_v (..., 16, m_v) of ``model`` at x (..., 16).

    ``u`` and ``v`` only give the sizes (the dynamics are affine in them); ``t`` is unused
    (time-invariant). F_v has m_v = ``v.shape[-1]`` columns, all of G's when m_v = 4.
    With ``jacobians = quadrotor_jacobians`` in the class body this is
    ``QuadrotorDynamics.jacobians``, which the solver then uses instead of torch.func.
    """
    p = model.params
    lead = x.shape[:-1]
    phi, theta, psi = x[..., EULER].unbind(-1)
    rate_p, rate_q, rate_r = x[..., BODY_RATES].unbind(-1)
    w = x[..., MOTOR_SPEEDS]
    c_phi, s_phi = torch.cos(phi), torch.sin(phi)
    c_theta, s_theta = torch.cos(theta), torch.sin(theta)
    c_psi, s_psi = torch.cos(psi), torch.sin(psi)
    mixer = model._constant("mixer_transposed", x.dtype, x.device).mT  # (4, 4): w^2 -> (T, M)
    d_wrench = mixer * (2.0 * w).unsqueeze(-2)  # (..., 4, 4): d(T, M)/dw
    thrust = (mixer[0] * w * w).sum(-1)

    # Phi_dot = (roll, pitch, yaw) rates of `euler_rates`: roll = c_th p + s_th r,
    # yaw = (c_th r - s_th p) / c_phi, pitch = q - s_phi yaw.
    yaw = (c_theta * rate_r - s_theta * rate_p) / c_phi
    yaw_phi, yaw_theta = yaw * s_phi / c_phi, (-s_theta * rate_r - c_theta * rate_p) / c_phi
    yaw_p, yaw_r = -s_theta / c_phi, c_theta / c_phi
    euler_rows = torch.stack([  # (..., 3, 4): d(roll, pitch, yaw rate)/d(phi, theta, p, r); d pitch/dq = 1
        torch.stack([torch.zeros_like(phi), -s_theta * rate_p + c_theta * rate_r, c_theta, s_theta], -1),
        torch.stack([-c_phi * yaw - s_phi * yaw_phi, -s_phi * yaw_theta, -s_phi * yaw_p, -s_phi * yaw_r], -1),
        torch.stack([yaw_phi, yaw_theta, yaw_p, yaw_r], -1),
    ], -2)

    # r_ddot = z_B(Phi) T / m with z_B the third column of R = Rz(psi) Rx(phi) Ry(theta).
    body_z = torch.stack([c_psi * s_theta + c_theta * s_phi * s_psi, s_psi * s_theta - c_psi * c_theta * s_phi,
                          c_phi * c_theta], -1)
    d_body_z = torch.stack([  # (..., 3, 3): columns d/dphi, d/dtheta, d/dpsi
        torch.stack([c_theta * c_phi * s_psi, c_psi * c_theta - s_theta * s_phi * s_psi,
                     -s_psi * s_theta + c_theta * s_phi * c_psi], -1),
        torch.stack([-c_psi * c_theta * c_phi, s_psi * c_theta + c_psi * s_theta * s_phi,
                     c_psi * s_theta + s_psi * c_theta * s_phi], -1),
        torch.stack([-s_phi * c_theta, -c_phi * s_theta, torch.zeros_like(phi)], -1),
    ], -2)

    # omega_dot_i = (M_i - (omega x I omega)_i) / I_i, (omega x I omega) = ((I_z - I_y) q r,
    # (I_x - I_z) r p, (I_y - I_x) p q).
    I_x, I_y, I_z = p.inertia_xx, p.inertia_yy, p.inertia_zz
    inertia = model._constant("inertia", x.dtype, x.device)
    zero = torch.zeros_like(rate_p)
    d_gyro = torch.stack([  # (..., 3, 3): d(omega x I omega)/d(p, q, r)
        torch.stack([zero, (I_z - I_y) * rate_r, (I_z - I_y) * rate_q], -1),
        torch.stack([(I_x - I_z) * rate_r, zero, (I_x - I_z) * rate_p], -1),
        torch.stack([(I_y - I_x) * rate_q, (I_y - I_x) * rate_p, zero], -1),
    ], -2)

    # F_x is these blocks in a constant frame: one scatter, where block assignments took one
    # kernel each (this runs at every step of a continuous solve).
    blocks = (euler_rows, d_body_z * (thrust / p.mass)[..., None, None],
              body_z.unsqueeze(-1) * d_wrench[..., 0:1, :] / p.mass, -d_gyro / inertia[:, None],
              d_wrench[..., 1:, :] / inertia[:, None])
    values = torch.cat([block.flatten(-2) for block in blocks], dim=-1)
    frame = (_UNIT_FRAME - p.motor_gain * _MOTOR_FRAME).to(x.device, x.dtype)
    F_x = frame.expand(*lead, STATE_DIM * STATE_DIM).clone()
    F_x[..., _BLOCK_INDICES.to(x.device)] = values
    F_x = F_x.unflatten(-1, (STATE_DIM, STATE_DIM))

    G = model.input_matrix(x.dtype, x.device)
    F_u = G.expand(*lead, *G.shape)
    return F_x, F_u, G[:, : v.shape[-1]].expand(*lead, STATE_DIM, v.shape[-1])


def _flat(rows: range, columns) -> list[int]:
    return [r * STATE_DIM + c for r in rows for c in columns]


# The flat (16 * 16) positions of `quadrotor_jacobians`' blocks, in its order.
_BLOCK_INDICES = torch.tensor(
    _flat(range(EULER.start, EULER.stop), (EULER.start, EULER.start + 1, BODY_RATES.start, BODY_RATES.start + 2))
    + _flat(range(VELOCITY.start, VELOCITY.stop), range(EULER.start, EULER.stop))
    + _flat(range(VELOCITY.start, VELOCITY.stop), range(MOTOR_SPEEDS.start, MOTOR_SPEEDS.stop))
    + _flat(range(BODY_RATES.start, BODY_RATES.stop), range(BODY_RATES.start, BODY_RATES.stop))
    + _flat(range(BODY_RATES.start, BODY_RATES.stop), range(MOTOR_SPEEDS.start, MOTOR_SPEEDS.stop))
)
# F_x's constant entries, flat: d r/d r_dot = I and d pitch rate/dq = 1; and where -k_m goes.
_UNIT_FRAME = torch.zeros(STATE_DIM * STATE_DIM, dtype=torch.float64)
_UNIT_FRAME[[r * STATE_DIM + VELOCITY.start + r for r in range(3)]] = 1.0
_UNIT_FRAME[(EULER.start + 1) * STATE_DIM + BODY_RATES.start + 1] = 1.0
_MOTOR_FRAME = torch.zeros(STATE_DIM * STATE_DIM, dtype=torch.float64)
_MOTOR_FRAME[[(MOTOR_SPEEDS.start + i) * (STATE_DIM + 1) for i in range(4)]] = 1.0
