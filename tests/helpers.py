"""Reference tools the tests share: central finite differences and small random problems."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torch import Tensor


def central_jacobian(fn, z: Tensor, eps: float = 1e-6) -> Tensor:
    """d fn / d z by central differences, fn: (d,) -> (k,) or (); returns (k, d) or (d,)."""
    columns = []
    for i in range(z.numel()):
        e = torch.zeros_like(z)
        e[i] = eps
        columns.append((fn(z + e) - fn(z - e)) / (2 * eps))
    return torch.stack(columns, dim=-1)


def rotor_drag_model(vehicle: str = "rotorpy-hummingbird"):
    """rotorpy's rotor drag written as a learned wind-input model: a linear head with weights
    -k / m on the products w_i v_a (H = -sum_i w_i diag(k_d, k_d, k_z) v_a on the body, hub motion
    aside), normalisation the identity, no network; frozen, float64."""
    from torch_gtddp.models.vehicles import vehicle_params
    from torch_gtddp.training.features import AERO_PRODUCT_NAMES, BASIC_FEATURE_GROUPS
    from torch_gtddp.training.model import LearnedModelConfig, LearnedQuadrotorDynamics, freeze

    config = LearnedModelConfig(vehicle=vehicle, wind_input=True, hidden_sizes=(4,),
                                features=BASIC_FEATURE_GROUPS + ("aero_products",), linear_head=True)
    model = LearnedQuadrotorDynamics(config)
    dim = model.feature_mean.shape[0]
    model.set_normalization(torch.zeros(dim, dtype=torch.float64), torch.ones(dim, dtype=torch.float64),
                            torch.zeros(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64))
    p = vehicle_params(vehicle)
    k = (p.rotor_drag_coefficient, p.rotor_drag_coefficient, p.induced_inflow_coefficient)
    with torch.no_grad():
        model.linear_head.weight.zero_()
        for i in range(4):
            for axis in range(3):
                column = AERO_PRODUCT_NAMES.index(f"rotor_{i + 1}_x_airspeed_{'xyz'[axis]}")
                model.linear_head.weight[axis, column] = -k[axis] / p.mass
    return freeze(model)


def cartpole_problem(**kwargs):
    """The cart-pole swing-up of `benchmarks/cartpole_swingup.py`, so that the problem tested is
    the one its tables report."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from cartpole_swingup import cartpole_problem as problem
    finally:
        sys.path.pop(0)
    return problem(**kwargs)
