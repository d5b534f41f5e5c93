"""Closed-form Jacobians of the learned quadrotor model, for the solver to use instead of torch.func.

``dx/dt = f_analytic(x, u_in) + S [R(Phi) a(n), alpha(n)]`` (training/model.py), n the
normalised features of (x, u_in, wind): the analytic part's Jacobians are
`models.quadrotor_jacobians`'; the learned part's come from the chain rule through

    features f = [R' (v - w), R' e3, omega, Omega, u_in]      (training/features.py)
    aero products of f                                        (bilinear, |a| a)
    n = (f_sel - mu) / sigma,  out = (net(n) + head(n)) s + m  (an MLP: W_L D_L-1 ... W_1)

with the derivatives of R = Rz(psi) Rx(phi) Ry(theta) in each angle written out. Measured on
the MPC's linearisation (100 knots, 4 RK4 stages) it replaces a vmapped reverse-mode pass
over the whole model.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from torch_gtddp.models.quadrotor import BODY_RATES, EULER, MOTOR_SPEEDS, VELOCITY, rotation_matrix
from torch_gtddp.training.features import SMOOTH_SPEED, aero_products, body_frame_features

if TYPE_CHECKING:
    from torch_gtddp.training.model import LearnedQuadrotorDynamics

FEATURES = 17  # the basic features, before the aero products
INPUTS = 16 + 4 + 3  # the learned part's arguments: x, u_in, wind


def rotation_derivatives(euler: Tensor) -> Tensor:
    """dR/dphi, dR/dtheta, dR/dpsi of `rotation_matrix`, stacked: (..., 3, 3, 3), the angle last
    (the entries of R = Rz(psi) Rx(phi) Ry(theta) differentiated one by one, in one stack)."""
    phi, theta, psi = euler.unbind(-1)
    cf, sf, ct, st, cp, sp = torch.cos(phi), torch.sin(phi), torch.cos(theta), torch.sin(theta), torch.cos(psi), \
        torch.sin(psi)
    zero = torch.zeros_like(phi)
    entries = (  # row-major over R's entries, each (d/dphi, d/dtheta, d/dpsi)
        -cf * sp * st, -cp * st - sf * sp * ct, -sp * ct - sf * cp * st,
        sf * sp, zero, -cf * cp,
        ct * cf * sp, cp * ct - st * sf * sp, -sp * st + ct * sf * cp,
        cp * cf * st, -st * sp + cp * sf * ct, ct * cp - sp * sf * st,
        -sf * cp, zero, -cf * sp,
        -cp * ct * cf, sp * ct + cp * st * sf, cp * st + sp * ct * sf,
        sf * st, -cf * ct, zero,
        cf, zero, zero,
        -sf * ct, -cf * st, zero,
    )
    return torch.stack(entries, dim=-1).unflatten(-1, (3, 3, 3))


def _feature_jacobian(x: Tensor, wind: Tensor, R: Tensor, dR: Tensor) -> Tensor:
    """d(basic features)/d(x, u_in, wind): (..., 17, 23)."""
    lead = x.shape[:-1]
    J = x.new_zeros(*lead, FEATURES, INPUTS)
    air = x[..., VELOCITY] - wind  # world airspeed
    # a_b = R' air: d/dPhi_k = dR_k' air; d/dv = R'; d/dw = -R'.
    J[..., 0:3, EULER] = torch.einsum("...ijk,...i->...jk", dR, air)
    J[..., 0:3, VELOCITY] = R.mT
    J[..., 0:3, 20:23] = -R.mT
    J[..., 3:6, EULER] = dR[..., 2, :, :]  # g_b = R[2, :]
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    J[..., 6:9, BODY_RATES] = eye
    J[..., 9:13, MOTOR_SPEEDS] = torch.eye(4, dtype=x.dtype, device=x.device)
    J[..., 13:17, 16:20] = torch.eye(4, dtype=x.dtype, device=x.device)
    return J


def _aero_jacobian(f: Tensor) -> Tensor:
    """d(aero products)/d(basic features): (..., 30, 17), in `training.features.aero_products`' order."""
    lead = f.shape[:-1]
    a, rates, rotors = f[..., 0:3], f[..., 6:9], f[..., 9:13]
    J = f.new_zeros(*lead, 30, FEATURES)
    eye3 = torch.eye(3, dtype=f.dtype, device=f.device)
    for i in range(4):  # w_i a_j (12), then w_i omega_j (12)
        J[..., 3 * i:3 * i + 3, 0:3] = rotors[..., i, None, None] * eye3
        J[..., 3 * i:3 * i + 3, 9 + i] = a
        J[..., 18 + 3 * i:21 + 3 * i, 6:9] = rotors[..., i, None, None] * eye3
        J[..., 18 + 3 * i:21 + 3 * i, 9 + i] = rates
    norm = torch.sqrt((a * a).sum(-1, keepdim=True) + SMOOTH_SPEED ** 2)  # |a|_smooth a
    J[..., 12:15, 0:3] = norm[..., None] * eye3 + a[..., :, None] * a[..., None, :] / norm[..., None]
    ax, ay = a[..., 0], a[..., 1]
    J[..., 15, 0], J[..., 16, 1] = 2 * ax, 2 * ay
    J[..., 17, 0], J[..., 17, 1] = ay, ax
    return J


_DERIVATIVES = {
    nn.SiLU: lambda h: torch.sigmoid(h) * (1 + h * (1 - torch.sigmoid(h))),
    nn.Tanh: lambda h: 1 - torch.tanh(h) ** 2,
    nn.Softplus: lambda h: torch.sigmoid(h),
}


def _network_jacobian(network: nn.Module, n: Tensor, outputs: int) -> Tensor:
    """d net(n) / dn (..., outputs, F) of an MLP of Linear and smooth activation layers (zeros for
    no network)."""
    if not isinstance(network, nn.Sequential):
        return n.new_zeros(*n.shape[:-1], outputs, n.shape[-1])
    J, h = None, n
    for layer in network:
        if isinstance(layer, nn.Linear):
            J = layer.weight.expand(*n.shape[:-1], *layer.weight.shape) if J is None else layer.weight @ J
            h = layer(h)
        else:
            J = _DERIVATIVES[type(layer)](h).unsqueeze(-1) * J
            h = layer(h)
    return J


def input_jacobians(model: LearnedQuadrotorDynamics, x: Tensor, u_in: Tensor,
                    wind: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """d(state_derivative(x, u_in, wind)) by x (..., 16, 16), by u_in (..., 16, 4) and by the
    wind (..., 16, 3) (zero without wind input)."""
    F_x, F_u, _ = model.analytic.jacobians(x, u_in, torch.zeros_like(u_in))
    F_x, F_u = F_x.clone(), F_u.expand(*x.shape[:-1], 16, 4).clone()
    if model.config.form == "full":
        F_x[..., 6:12, :] = 0.0
        F_u[..., 6:12, :] = 0.0
    if not model.config.wind_input:
        wind = torch.zeros_like(wind)
    wind = wind.expand(*x.shape[:-1], 3)
    R = rotation_matrix(x[..., EULER])
    dR = rotation_derivatives(x[..., EULER])
    f = body_frame_features(x, u_in, wind)
    J_f = _feature_jacobian(x, wind, R, dR)
    features = f
    if "aero_products" in model.config.features:
        features = torch.cat((f, aero_products(f)), dim=-1)
        J_f = torch.cat((J_f, _aero_jacobian(f) @ J_f), dim=-2)
    index = model.feature_index
    features, J_f = features.index_select(-1, index), J_f.index_select(-2, index)
    n = (features - model.feature_mean) / model.feature_scale
    J_n = J_f / model.feature_scale[:, None]
    raw, J_raw = model.network(n), _network_jacobian(model.network, n, 6)
    if model.linear_head is not None:
        raw = raw + model.linear_head(n[..., model.linear_columns])
        head = torch.zeros(6, n.shape[-1], dtype=n.dtype, device=n.device)
        head[:, model.linear_columns] = model.linear_head.weight
        J_raw = J_raw + head
    out = raw * model.output_scale + model.output_mean  # `learned_accelerations`, from the features at hand
    J_out = model.output_scale[:, None] * (J_raw @ J_n)  # (..., 6, 23)
    # accel_world = R a_b: d/dz = R dA + (dR/dPhi a_b) on the angle columns.
    accel = R @ J_out[..., :3, :]
    accel[..., EULER] += torch.einsum("...ijk,...j->...ik", dR, out[..., :3])
    F_x[..., 6:9, :] += accel[..., :16]
    F_x[..., 9:12, :] += J_out[..., 3:, :16]
    F_u[..., 6:9, :] += accel[..., 16:20]
    F_u[..., 9:12, :] += J_out[..., 3:, 16:20]
    F_w = torch.zeros(*x.shape[:-1], 16, 3, dtype=x.dtype, device=x.device)
    if model.config.wind_input:
        F_w[..., 6:9, :] = accel[..., 20:23]
        F_w[..., 9:12, :] = J_out[..., 3:, 20:23]
    return F_x, F_u, F_w


def learned_jacobians(model: LearnedQuadrotorDynamics, x: Tensor, u: Tensor, v: Tensor,
                      t: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """F_x (..., 16, 16), F_u (..., 16, 4), F_v (..., 16, m_v) of ``model(x, u, v, t)``: v adds to u
    ("control") or is the wind ("wind")."""
    if model.config.adversary == "control":
        F_x, F_u, _ = input_jacobians(model, x, u + v, model.wind.to(x.dtype))
        return F_x, F_u, F_u.clone()
    return input_jacobians(model, x, u, v)
