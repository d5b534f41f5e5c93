"""Quadrotor presets by name: ``vehicle_params("grasp")``, ``vehicle_params("rotorpy-hummingbird")``.

* ``grasp``: the AscTec Hummingbird of the GRASP testbed, "+" layout, as the paper uses it
  (the defaults of `QuadrotorParams`; see models/quadrotor.py for the sources).
* ``rotorpy-hummingbird``: the vehicle of the rotorpy simulator, copied from
  ``rotorpy.vehicles.hummingbird_params.quad_params`` (rotorpy 3.0.0) so that rotorpy stays an
  optional dependency; tests/test_vehicles.py compares every number with rotorpy's dict when
  rotorpy is installed. rotorpy's conventions, read from rotorpy/vehicles/multirotor.py, match
  ours: body frame x forward, y left, z up along the rotor axes (its ``rotor_pos`` are body
  vectors relative to the centre of mass); rotor thrust ``k_eta w^2`` along z_B (plus
  translational lift when aero is on); moments ``r_i x F_i`` plus the yaw reaction
  ``rotor_directions[i] * k_m w^2``; motors ``w_dot = (w_cmd - w) / tau_m`` with the command
  clipped to [rotor_speed_min, rotor_speed_max]; g = 9.81. Its inertia tensor is
  diagonal (``Ixy = Iyz = Ixz = 0``), which our diagonal model represents exactly. Its
  rotors sit at ``0.17 * (+-0.70710678118, +-0.70710678118)``: an "x" layout, numbered
  front-left, front-right, rear-right, rear-left.
"""

from __future__ import annotations

from torch_gtddp.models.quadrotor import QuadrotorParams

VEHICLES = ("grasp", "rotorpy-hummingbird")

# rotorpy's arm length and its diagonal component, to the digits its file writes.
_HUMMINGBIRD_ARM = 0.17
_HUMMINGBIRD_DIAGONAL = _HUMMINGBIRD_ARM * 0.70710678118


def _rotorpy_hummingbird() -> QuadrotorParams:
    a = _HUMMINGBIRD_DIAGONAL
    return QuadrotorParams(
        mass=0.500,
        arm_length=_HUMMINGBIRD_ARM,
        inertia_xx=3.65e-3,
        inertia_yy=3.68e-3,
        inertia_zz=7.03e-3,
        thrust_coefficient=5.57e-06,  # k_eta
        moment_coefficient=1.36e-07,  # k_m (rotorpy's name for the yaw-moment coefficient)
        motor_gain=1.0 / 0.005,  # 1 / tau_m
        gravity=9.81,
        layout="x",
        rotor_positions=((a, a), (a, -a), (-a, -a), (-a, a)),
        rotor_directions=(1, -1, 1, -1),
        rotor_speed_min=0.0,
        rotor_speed_max=1500.0,
        parasitic_drag=(0.5e-2, 0.5e-2, 1e-2),  # c_Dx, c_Dy, c_Dz
        rotor_drag_coefficient=1.19e-04,  # k_d
        induced_inflow_coefficient=2.32e-04,  # k_z
        translational_lift_coefficient=3.39e-3,  # k_h
        flapping_coefficient=0.0,  # k_flap
    )


def vehicle_params(name: str) -> QuadrotorParams:
    """The `QuadrotorParams` of a named vehicle, one of `VEHICLES`.

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    if name == "grasp":
        return QuadrotorParams()
    if name == "rotorpy-hummingbird":
        return _rotorpy_hummingbird()
    raise ValueError(f"vehicle: expected one of {', '.join(VEHICLES)}, got {name!r}")
