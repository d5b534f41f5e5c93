"""Scalar-last quaternions (rotorpy's and the logs' convention) against our Z-X-Y Euler angles."""

from __future__ import annotations

import torch
from torch import Tensor


def _check_last_dim(name: str, tensor: Tensor, size: int) -> None:
    if tensor.shape[-1:] != (size,):
        raise ValueError(f"{name}: expected shape (..., {size}), got {tuple(tensor.shape)}")


def euler_zxy_from_quaternion(quat: Tensor) -> Tensor:
    """Z-X-Y Euler angles of a body-to-world quaternion.

    Matches `torch_gtddp.models.quadrotor.rotation_matrix`: ``R = Rz(psi) Rx(phi) Ry(theta)``,
    whose entries give ``R[2,1] = sin(phi)``, ``R[2,0] = -cos(phi) sin(theta)``,
    ``R[2,2] = cos(phi) cos(theta)``, ``R[0,1] = -cos(phi) sin(psi)``, ``R[1,1] = cos(phi) cos(psi)``.

    Args:
        quat: (..., 4) quaternion (x, y, z, w), any sign; normalised here.

    Returns:
        (..., 3) angles (phi, theta, psi) [rad]: phi in [-pi/2, pi/2], theta and psi in (-pi, pi].
    """
    _check_last_dim("quat", quat, 4)
    q = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    r21 = 2.0 * (y * z + w * x)
    r20 = 2.0 * (x * z - w * y)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    r01 = 2.0 * (x * y - w * z)
    r11 = 1.0 - 2.0 * (x * x + z * z)
    # atan2 rather than asin for phi: accurate near +-90 deg, where asin loses digits.
    phi = torch.atan2(r21, torch.sqrt(r20 * r20 + r22 * r22))
    theta = torch.atan2(-r20, r22)
    psi = torch.atan2(-r01, r11)
    return torch.stack((phi, theta, psi), dim=-1)


def quaternion_from_euler_zxy(euler: Tensor) -> Tensor:
    """Body-to-world quaternion (x, y, z, w) of Z-X-Y Euler angles, ``q = q_z(psi) q_x(phi) q_y(theta)``.

    Args:
        euler: (..., 3) angles (phi, theta, psi) [rad].

    Returns:
        (..., 4) unit quaternion, scalar last; the sign is the product's (w may be negative).
    """
    _check_last_dim("euler", euler, 3)
    half = 0.5 * euler
    c, s = torch.cos(half), torch.sin(half)
    zero = torch.zeros_like(half[..., 0])
    q_x = torch.stack((s[..., 0], zero, zero, c[..., 0]), dim=-1)
    q_y = torch.stack((zero, s[..., 1], zero, c[..., 1]), dim=-1)
    q_z = torch.stack((zero, zero, s[..., 2], c[..., 2]), dim=-1)
    return quaternion_product(quaternion_product(q_z, q_x), q_y)


def quaternion_product(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a b`` of scalar-last quaternions (rotation b first, then a). (..., 4)."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    vector = aw * bv + bw * av + torch.linalg.cross(av, bv, dim=-1)
    scalar = aw * bw - (av * bv).sum(-1, keepdim=True)
    return torch.cat((vector, scalar), dim=-1)
