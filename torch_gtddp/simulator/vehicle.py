"""rotorpy's modules, its version and its parameter dict for one of our vehicles."""

from __future__ import annotations

import math
from importlib import metadata

import numpy as np

from torch_gtddp.models.vehicles import vehicle_params


def rotorpy_modules():
    """rotorpy's Multirotor, SE3Control and hummingbird parameters, imported lazily (an optional dependency)."""
    try:
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.vehicles.hummingbird_params import quad_params
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError as error:
        raise ImportError(
            f"flying in rotorpy needs it: pip install 'torch-gtddp[sim]' (or pip install rotorpy) ({error})"
        ) from error
    return Multirotor, SE3Control, quad_params


def rotorpy_version() -> str:
    try:
        return metadata.version("rotorpy")
    except metadata.PackageNotFoundError:
        return "unknown"


def rotorpy_quad_params(vehicle: str, mass_scale: float = 1.0) -> dict:
    """rotorpy's parameter dict for one of our vehicles (``mass_scale``: an unmodelled payload
    rigidly at the centre of mass, 1.21 for +21 %; the rotors are the vehicle's own).

    Starts from rotorpy's hummingbird dict (for the keys we do not model, such as its
    controller gains) and writes our preset's physical numbers over it; for
    ``rotorpy-hummingbird`` the result equals rotorpy's own dict (tests/test_vehicles.py).
    """
    if not (isinstance(mass_scale, (int, float)) and math.isfinite(mass_scale) and mass_scale > 0):
        raise ValueError(f"mass_scale: expected a finite number > 0, got {mass_scale!r}")
    _, _, base = rotorpy_modules()
    p = vehicle_params(vehicle)
    params = dict(base)
    params.update(
        mass=p.mass * mass_scale,
        Ixx=p.inertia_xx,
        Iyy=p.inertia_yy,
        Izz=p.inertia_zz,
        Ixy=0.0,
        Iyz=0.0,
        Ixz=0.0,
        num_rotors=4,
        rotor_pos={f"r{i + 1}": np.array([x, y, 0.0]) for i, (x, y) in enumerate(p.rotor_positions)},
        rotor_directions=np.array(p.rotor_directions),
        c_Dx=p.parasitic_drag[0],
        c_Dy=p.parasitic_drag[1],
        c_Dz=p.parasitic_drag[2],
        k_eta=p.thrust_coefficient,
        k_m=p.moment_coefficient,
        k_d=p.rotor_drag_coefficient,
        k_z=p.induced_inflow_coefficient,
        k_h=p.translational_lift_coefficient,
        k_flap=p.flapping_coefficient,
        tau_m=1.0 / p.motor_gain,
        rotor_speed_min=p.rotor_speed_min,
        rotor_speed_max=p.rotor_speed_max,
        motor_noise_std=0.0,
    )
    return params
