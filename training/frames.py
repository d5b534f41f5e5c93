"""Frames of other logs to ours: NED/ENU world, FRD/FLU body, quaternion component order.

Ours: world ENU (x east, y north, z up), body FLU (x forward, y left, z up), quaternions
body to world, scalar last (x, y, z, w). PX4 and most autopilots log NED world, FRD body and
the scalar first (w, x, y, z).

Both changes of frame are proper rotations, so vectors and attitudes convert exactly:

* world NED -> ENU: ``v_ENU = P v_NED``, ``P = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]``, the
  half turn about (1, 1, 0) / sqrt 2;
* body FRD -> FLU: ``v_FLU = D v_FRD``, ``D = diag(1, -1, -1)``, the half turn about x;
* attitude: ``R_ENU<-FLU = P R_NED<-FRD D^T``, as quaternions ``q = q_P q q_D^-1``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torch_gtddp.quaternions import quaternion_product

WORLD_FRAMES = ("ENU", "NED")
BODY_FRAMES = ("FLU", "FRD")
QUATERNION_ORDERS = ("xyzw", "wxyz")

_HALF = math.sqrt(0.5)


def world_to_enu(vectors: Tensor, frame: str) -> Tensor:
    """World-frame vectors (..., 3) in ``frame`` ("ENU" or "NED") as ENU vectors (..., 3)."""
    _check(frame, WORLD_FRAMES, "world frame")
    if frame == "ENU":
        return vectors
    return torch.stack((vectors[..., 1], vectors[..., 0], -vectors[..., 2]), dim=-1)


def body_to_flu(vectors: Tensor, frame: str) -> Tensor:
    """Body-frame vectors (..., 3) in ``frame`` ("FLU" or "FRD") as FLU vectors (..., 3)."""
    _check(frame, BODY_FRAMES, "body frame")
    if frame == "FLU":
        return vectors
    return torch.stack((vectors[..., 0], -vectors[..., 1], -vectors[..., 2]), dim=-1)


def quaternion_to_xyzw(quat: Tensor, order: str) -> Tensor:
    """Quaternions (..., 4) with components in ``order`` ("xyzw" or "wxyz") as (x, y, z, w)."""
    _check(order, QUATERNION_ORDERS, "quaternion order")
    if order == "xyzw":
        return quat
    return torch.cat((quat[..., 1:], quat[..., :1]), dim=-1)


def attitude_to_enu_flu(quat: Tensor, world: str, body: str) -> Tensor:
    """Body-to-world quaternions (..., 4), scalar last, between ``world`` and ``body`` frames,
    as the ENU <- FLU attitude (..., 4), scalar last (see the module docstring)."""
    _check(world, WORLD_FRAMES, "world frame")
    _check(body, BODY_FRAMES, "body frame")
    result = quat
    if world == "NED":
        q_p = torch.tensor((_HALF, _HALF, 0.0, 0.0), dtype=quat.dtype, device=quat.device)
        result = quaternion_product(q_p.expand_as(result), result)
    if body == "FRD":
        # D^T = D, the half turn about x (its own inverse up to the sign of q).
        q_d = torch.tensor((1.0, 0.0, 0.0, 0.0), dtype=quat.dtype, device=quat.device)
        result = quaternion_product(result, q_d.expand_as(result))
    return result


def _check(value: str, choices: tuple[str, ...], what: str) -> None:
    if value not in choices:
        raise ValueError(f"{what}: expected one of {', '.join(choices)}, got {value!r}")
