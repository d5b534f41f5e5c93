"""rotorpy's state dict against our 16-state vector."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from torch_gtddp.quaternions import euler_zxy_from_quaternion, quaternion_from_euler_zxy


def rotorpy_state(x: Tensor) -> dict[str, Tensor]:
    """rotorpy's state (``x``, ``v``, ``q``, ``w``, ``wind``, ``rotor_speeds``) of our states x (..., 16)."""
    return {"x": x[..., 0:3], "q": quaternion_from_euler_zxy(x[..., 3:6]), "v": x[..., 6:9], "w": x[..., 9:12],
            "wind": torch.zeros_like(x[..., 0:3]), "rotor_speeds": x[..., 12:16]}


def our_state(state: dict) -> Tensor:
    """Our 16-state form (..., 16) of a rotorpy state (numpy arrays or tensors)."""
    parts = {key: torch.as_tensor(np.asarray(state[key]) if not isinstance(state[key], Tensor) else state[key],
                                  dtype=torch.float64) for key in ("x", "q", "v", "w", "rotor_speeds")}
    return torch.cat((parts["x"], euler_zxy_from_quaternion(parts["q"]), parts["v"], parts["w"],
                      parts["rotor_speeds"]), dim=-1)
