"""16-state quadrotor with first-order motors, in the control-affine form of paper eq. (44).

The model is the one the paper (Sec. V.A.2) takes from ref. [33], Michael, Mellinger,
Lindsey and Kumar, "The GRASP Multiple Micro-UAV Testbed", IEEE Robotics & Automation
Magazine 17(3), 2010, for the AscTec Hummingbird:

    state  x = [r (3), Phi = (phi, theta, psi) (3), r_dot (3), omega = (p, q, r) (3),
                Omega = (w1, w2, w3, w4) (4)]                          (16,), SI units
    r_ddot    = -g e3 + R(Phi) e3 sum_i F_i / m,           F_i = k_F w_i^2
    omega_dot = I^-1 (M - omega x I omega),                M_i = k_M w_i^2
    M         = sum_i [y_i F_i, -x_i F_i, d_i M_i]    (rotor i at (x_i, y_i), spin sign d_i)
              = [L (F2 - F4), L (F3 - F1), M1 - M2 + M3 - M4]          (GRASP "+" layout)
    Phi_dot   = W(phi, theta)^-1 omega
    w_i_dot   = k_m (w_des_i - w_i)

Conventions (z up, x_B forward, y_B left, z_B along the rotor axes, as in the paper's Fig. 3):

* Euler angles are Z-X-Y: ``R = Rz(psi) Rx(phi) Ry(theta)`` maps body to world. Roll is
  the middle rotation, so the only singularity is roll = +-90 deg; the paper's 2 pi pitch
  flip (``x_f[4] = 2 pi``) passes through no singularity.
* Body rates from Euler rates: ``omega = W Phi_dot`` with
  ``W = [[c_theta, 0, -c_phi s_theta], [0, 1, s_phi], [s_theta, 0, c_phi c_theta]]``,
  ``det W = cos(phi)``.
* Rotor i sits at (x_i, y_i) in the body frame and its reaction moment about z_B is
  ``d_i k_M w_i^2`` with ``d_i = +-1`` (``QuadrotorParams.rotor_directions``), so the mixer
  rows are ``[k_F; k_F y_i; -k_F x_i; d_i k_M]`` (``r_i x F_i`` for a thrust along z_B).
  GRASP's "+" layout has rotors 1..4 at +x, +y, -x, -y with d = (1, -1, 1, -1); rotorpy's
  hummingbird (models/vehicles.py) is an "x" layout with the same convention.
* Motor speeds are rad/s inside the model; ``k_F`` and ``k_M`` are stored per (rad/s)^2.
  ``rpm_to_rad_s`` / ``rad_s_to_rpm`` convert. Hover is ``w_h = sqrt(m g / (4 k_F))``
  = 469.13 rad/s = 4479.9 rpm.

Control-affine form, eq. (44), ``dx/dt = f(x) + G (u + v)``. The inputs are the paper's
(thrust along z_B, roll, pitch and yaw moment), taken as the DEVIATION from hover:
``u = (F - m g, M_1, M_2, M_3)`` in (N, N m, N m, N m), so ``u = v = 0`` is hover and
the ``u^T R_u u`` term of the cost (45) penalises the departure from the hover wrench.
The exact mixer relation is ``w_des^2 = A^-1 (m g e1 + u)`` with ``A`` the 4x4 map from
squared speeds to (thrust, moments) (``mixer_matrix``). Linearising the square root at hover gives

    w_des ~= w_h + A^-1 u / (2 w_h),  hence
    f(x)  = [..., k_m (w_h - Omega)],   G = [0 (12, 4); k_m A^-1 / (2 w_h)]  (16, 4),

a constant G acting only on the motor rows, through which the maximiser v enters too.

Size of the approximation. At steady state the linear map commands squared speeds
``s_h + ds + ds^2 / (4 s_h)`` instead of ``s_h + ds`` (``s_h = w_h^2``, ``ds = A^-1 u``),
so the realised wrench exceeds the commanded one by ``A (ds * ds) / (4 s_h)``. For a
pure thrust deviation ``u_1 = delta m g`` the extra thrust is ``m g delta^2 / 4``: the
total thrust is 4.2% high at delta = +50% (1.5625 vs 1.5 m g) and 12.5% high at
delta = -50% (0.5625 vs 0.5 m g); 0.23% / 0.28% at +-10%. A pure roll (or pitch)
moment is itself realised exactly (the ``ds^2`` terms of opposite rotors cancel in their
difference) but brings extra thrust and a parasitic yaw moment: for M_1 = 0.215 N m,
which moves the squared speeds of rotors 2 and 4 by +-50% of hover (p_dot = 92 rad/s^2),
the thrust is 3.1% above the weight and the yaw moment is -3.8e-3 N m (r_dot = -0.94
rad/s^2). A pure yaw moment is exact and adds thrust only. The model itself is exact in
``w``: the approximation only concerns reading ``u`` as a wrench. Use
``motor_speeds_for_wrench`` to get the exact speeds for a wrench. The linear map also
ignores that rotors cannot reverse: ``u_1 < -m g`` or large moments drive some
``w_des`` through zero, where the ``k_F w^2`` law no longer means anything.

Step rule. Explicit Euler on the motor rows multiplies the speed error by ``1 - k_m dt``
per step, so it decays only for ``k_m dt < 2`` (and without ringing for ``k_m dt <= 1``);
classical RK4 is stable up to ``k_m dt = 2.785``. GRASP (k_m = 20/s) is fine with Euler at
dt = 0.01, rotorpy's hummingbird (k_m = 200/s) is not: ``QuadrotorParams.stable_integrator``
names the rule to use for a dt.

Sources checked for the GRASP numbers (values and conventions agree with one another; none
disagree):

* Z-X-Y convention and z-up frames: MEAM 620 "Modeling and Control of a Quad Rotor"
  handout (UPenn, 2018; mirrored in the repository mithi/robotics-coursework,
  quadrotor-upenn-modelling-control.pdf), which describes the Z-X-Y sequence of the GRASP
  paper: yaw psi about a3, then roll phi about the rotated a1, then pitch theta about the
  twice-rotated a2.
* The Hummingbird numbers m = 0.5 kg, L = 0.175 m, I = diag(2.32e-3, 2.32e-3, 4.00e-3)
  kg m^2, k_F = 6.11e-8 N/rpm^2, k_M = 1.5e-9 N m/rpm^2, k_m = 20 1/s, and the moment
  matrix ``[[0, L, 0, -L], [-L, 0, L, 0], [gamma, -gamma, gamma, -gamma]]`` (gamma =
  k_M / k_F) acting on the rotor forces: public MATLAB and Python simulators labelled
  "Hummingbird Parameters" and "Hummingbird values (Unmanned Aerial Vehicles pg:311)".
  (That MATLAB file's own rotation matrix is not Z-X-Y; only its constants and W are used
  here.)
* R, W, the "+" moments ``[L(F2-F4), L(F3-F1), M1-M2+M3-M4]`` and ``w_dot = k_m (w_des
  - w)`` with k_F = 6.11e-8, k_M = 1.5e-9: a public Julia 16-state drone environment
  that cites the GRASP paper; the same W in a C++ simulator citing it. The R written
  out below was re-derived by hand from ``Rz Rx Ry`` and is checked in the tests against
  scipy's intrinsic "ZXY" rotation.
* Hover 4480 rpm follows from these values (4479.9 rpm); gravity is 9.81 m/s^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_positive
from torch_gtddp.models.quadrotor_jacobians import quadrotor_jacobians

STATE_DIM = 16
CONTROL_DIM = 4

# Slices of the state vector, in the paper's order x = [r, Phi, r_dot, omega, Omega].
POSITION = slice(0, 3)
EULER = slice(3, 6)
VELOCITY = slice(6, 9)
BODY_RATES = slice(9, 12)
MOTOR_SPEEDS = slice(12, 16)

_RAD_S_PER_RPM = 2.0 * math.pi / 60.0


def rpm_to_rad_s(speed):
    """Convert a rotor speed from rpm to rad/s (float or Tensor, any shape)."""
    return speed * _RAD_S_PER_RPM


def rad_s_to_rpm(speed):
    """Convert a rotor speed from rad/s to rpm (float or Tensor, any shape)."""
    return speed / _RAD_S_PER_RPM


def _per_rpm2_to_per_rad_s2(coefficient: float) -> float:
    """A coefficient of w^2 given per rpm^2, re-expressed per (rad/s)^2."""
    return coefficient / _RAD_S_PER_RPM**2


# Largest k_m dt for each explicit step rule on the motor rows w_dot = -k_m (w - w_cmd).
# Euler's factor 1 - k_m dt is in [0, 1) up to 1 (no ringing); RK4's factor
# 1 - z + z^2/2 - z^3/6 + z^4/24 stays in (0, 1) up to about 2.5 (it reaches 1 at z = 2.785).
EULER_MAX_MOTOR_STEP = 1.0
RK4_MAX_MOTOR_STEP = 2.5

LAYOUTS = ("+", "x")
# Coordinates of the inputs u and v: the paper's wrench deviation, or per-rotor speed commands.
INPUTS = ("wrench", "rotor_speeds")


def layout_rotor_positions(layout: str, arm_length: float) -> tuple[tuple[float, float], ...]:
    """Rotor positions (x_i, y_i) [m] in the body frame for a layout, rotors numbered counter-clockwise
    seen from above for "+" (1 at +x, 2 at +y, 3 at -x, 4 at -y) and as rotorpy numbers its "x"
    layout (1 front-left, 2 front-right, 3 rear-right, 4 rear-left).
    """
    if layout == "+":
        return ((arm_length, 0.0), (0.0, arm_length), (-arm_length, 0.0), (0.0, -arm_length))
    if layout == "x":
        a = arm_length / math.sqrt(2.0)
        return ((a, a), (a, -a), (-a, -a), (-a, a))
    raise ValueError(f"QuadrotorParams.layout must be one of {LAYOUTS}, got {layout!r}")


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical constants of a quadrotor, SI units; the defaults are the AscTec Hummingbird
    of the GRASP testbed (named presets: models/vehicles.py).

    Attributes:
        mass: vehicle mass m [kg].
        arm_length: distance L from the centre of mass to each rotor axis [m].
        inertia_xx, inertia_yy, inertia_zz: principal moments of inertia about the body
            axes [kg m^2] (the inertia tensor is diagonal).
        thrust_coefficient: k_F in F_i = k_F w_i^2 [N / (rad/s)^2]
            (6.11e-8 N/rpm^2 in the source).
        moment_coefficient: k_M in M_i = k_M w_i^2 [N m / (rad/s)^2]
            (1.5e-9 N m/rpm^2 in the source).
        motor_gain: k_m of the first-order motor model w_dot = k_m (w_des - w) [1/s]
            (one over the motor time constant).
        gravity: gravitational acceleration g [m/s^2].
        layout: "+" (rotors on the body axes) or "x" (rotors on the diagonals).
        rotor_positions: 4 pairs (x_i, y_i) [m] of rotor hubs in the body frame (x forward,
            y left); None places them from ``layout`` and ``arm_length``
            (`layout_rotor_positions`). Each must lie at ``arm_length`` from the centre.
        rotor_directions: 4 signs d_i = +-1 of each rotor's yaw reaction moment d_i k_M w_i^2.
        rotor_speed_min, rotor_speed_max: rotor speed limits [rad/s] of the real vehicle.
            The analytic model does not clip (that would break its derivatives); simulators
            and evaluations use them. GRASP: 0 and inf (the project has no source for them).
        parasitic_drag: (c_Dx, c_Dy, c_Dz) [N / (m/s)^2], frame drag -|v_a| diag(c_D) v_a on
            the body-frame airspeed v_a.
        rotor_drag_coefficient: k_d [kg / rad], in-plane rotor drag -w_i k_d v_a,i.
        induced_inflow_coefficient: k_z [kg / rad], axial rotor drag -w_i k_z v_a,i.
        translational_lift_coefficient: k_h [kg / m], extra thrust k_h |v_a,i,xy|^2.
        flapping_coefficient: k_flap [kg m / rad], blade-flapping moment.

    The aerodynamic coefficients are plain data describing rotorpy's model (rotorpy/vehicles/
    multirotor.py, ``compute_body_wrench``); the analytic model here ignores them (zero for
    GRASP): correcting for aerodynamics is the learned model's job.
    """

    mass: float = 0.5
    arm_length: float = 0.175
    inertia_xx: float = 2.32e-3
    inertia_yy: float = 2.32e-3
    inertia_zz: float = 4.00e-3
    thrust_coefficient: float = _per_rpm2_to_per_rad_s2(6.11e-8)
    moment_coefficient: float = _per_rpm2_to_per_rad_s2(1.5e-9)
    motor_gain: float = 20.0
    gravity: float = 9.81
    layout: str = "+"
    rotor_positions: tuple[tuple[float, float], ...] | None = None
    rotor_directions: tuple[int, ...] = (1, -1, 1, -1)
    rotor_speed_min: float = 0.0
    rotor_speed_max: float = math.inf
    parasitic_drag: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotor_drag_coefficient: float = 0.0
    induced_inflow_coefficient: float = 0.0
    translational_lift_coefficient: float = 0.0
    flapping_coefficient: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "mass",
            "arm_length",
            "inertia_xx",
            "inertia_yy",
            "inertia_zz",
            "thrust_coefficient",
            "moment_coefficient",
            "motor_gain",
            "gravity",
        ):
            require_positive(f"QuadrotorParams.{name}", getattr(self, name))
        for name in (
            "rotor_drag_coefficient",
            "induced_inflow_coefficient",
            "translational_lift_coefficient",
            "flapping_coefficient",
            "rotor_speed_min",
        ):
            require_positive(f"QuadrotorParams.{name}", getattr(self, name), allow_zero=True)
        drag = tuple(self.parasitic_drag)
        if len(drag) != 3:
            raise ValueError(f"QuadrotorParams.parasitic_drag: expected 3 numbers, got {self.parasitic_drag!r}")
        drag = tuple(require_positive(f"QuadrotorParams.parasitic_drag[{i}]", c, allow_zero=True)
                     for i, c in enumerate(drag))
        object.__setattr__(self, "parasitic_drag", drag)

        low, high = self.rotor_speed_min, self.rotor_speed_max
        if not (_is_real(high) and not math.isnan(high) and high > max(low, self.hover_motor_speed)):
            raise ValueError(
                f"QuadrotorParams.rotor_speed_max must exceed rotor_speed_min and the hover speed "
                f"{self.hover_motor_speed:.1f} rad/s, got {high!r}"
            )

        if self.layout not in LAYOUTS:
            raise ValueError(f"QuadrotorParams.layout must be one of {LAYOUTS}, got {self.layout!r}")
        positions = self.rotor_positions
        if positions is None:
            positions = layout_rotor_positions(self.layout, self.arm_length)
        positions = tuple(tuple(pair) for pair in positions)
        if len(positions) != 4 or not all(
            len(pair) == 2 and all(_is_real(c) and math.isfinite(c) for c in pair) for pair in positions
        ):
            raise ValueError(
                f"QuadrotorParams.rotor_positions must be 4 finite (x, y) pairs, got {self.rotor_positions!r}"
            )
        positions = tuple((float(x), float(y)) for x, y in positions)
        expected = layout_rotor_positions(self.layout, 1.0)
        for i, ((x, y), (ex, ey)) in enumerate(zip(positions, expected)):
            distance = math.hypot(x, y)
            if abs(distance - self.arm_length) > 1e-6 * self.arm_length:
                raise ValueError(
                    f"QuadrotorParams.rotor_positions[{i}] = {(x, y)} lies {distance!r} m from the centre, "
                    f"not arm_length = {self.arm_length!r} m"
                )
            if abs(x / distance - ex) > 1e-6 or abs(y / distance - ey) > 1e-6:
                raise ValueError(
                    f"QuadrotorParams.rotor_positions[{i}] = {(x, y)} is not where the {self.layout!r} layout "
                    f"puts rotor {i + 1} (direction {(ex, ey)})"
                )
        object.__setattr__(self, "rotor_positions", positions)

        directions = tuple(self.rotor_directions)
        if len(directions) != 4 or not all(d in (1, -1) and not isinstance(d, bool) for d in directions):
            raise ValueError(
                f"QuadrotorParams.rotor_directions must be 4 values of +1 or -1, got {self.rotor_directions!r}"
            )
        if sum(directions) != 0:
            # Otherwise hover needs unequal rotor speeds and the mixer has no yaw authority to spare.
            raise ValueError(
                f"QuadrotorParams.rotor_directions must hold two +1 and two -1, got {self.rotor_directions!r}"
            )
        object.__setattr__(self, "rotor_directions", tuple(int(d) for d in directions))

    @property
    def hover_motor_speed(self) -> float:
        """Rotor speed w_h [rad/s] at which the four rotors carry the weight."""
        return math.sqrt(self.mass * self.gravity / (4.0 * self.thrust_coefficient))

    def mixer_rows(self) -> tuple[tuple[float, ...], ...]:
        """A (4, 4) as nested tuples: squared speeds to (thrust, roll, pitch, yaw moment).

        Rows ``[k_F; k_F y_i; -k_F x_i; d_i k_M]``: the moment of a thrust k_F w_i^2 along z_B
        at (x_i, y_i) is ``(y_i, -x_i, 0) k_F w_i^2``; the yaw row is the rotors' drag torque.
        """
        kf, km = self.thrust_coefficient, self.moment_coefficient
        # "+ 0.0" turns -0.0 into 0.0, so the "+" layout's zero entries are plain zeros.
        return (
            tuple(kf for _ in self.rotor_positions),
            tuple(kf * y + 0.0 for _, y in self.rotor_positions),
            tuple(-kf * x + 0.0 for x, _ in self.rotor_positions),
            tuple(d * km for d in self.rotor_directions),
        )

    def stable_integrator(self, dt: float) -> str:
        """The explicit step rule to use for this vehicle at knot spacing dt: "euler" or "rk4".

        Euler while ``motor_gain * dt <= EULER_MAX_MOTOR_STEP`` (its motor-row factor
        1 - k_m dt in [0, 1)), else RK4 up to ``RK4_MAX_MOTOR_STEP``. GRASP at dt = 0.01:
        "euler" (k_m dt = 0.2); the rotorpy hummingbird at dt = 0.01: "rk4" (k_m dt = 2, where
        Euler's factor is -1 and the motor error never decays).

        Raises:
            ValueError: dt not positive, or too large for either rule (take a smaller dt).
        """
        require_positive("dt", dt)
        step = self.motor_gain * dt
        if step <= EULER_MAX_MOTOR_STEP:
            return "euler"
        if step <= RK4_MAX_MOTOR_STEP:
            return "rk4"
        raise ValueError(
            f"dt: {dt!r} s is too large for the motor time constant 1/k_m = {1.0 / self.motor_gain!r} s "
            f"(k_m dt = {step:.3g} > {RK4_MAX_MOTOR_STEP} for rk4); "
            f"take dt <= {RK4_MAX_MOTOR_STEP / self.motor_gain:.3g} s"
        )


def _is_real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def rotation_matrix(euler: Tensor) -> Tensor:
    """Body-to-world rotation for Z-X-Y Euler angles, ``R = Rz(psi) Rx(phi) Ry(theta)``.

    Args:
        euler: (..., 3) angles (phi, theta, psi) = (roll, pitch, yaw) [rad].

    Returns:
        (..., 3, 3) rotation matrices; column j is body axis j in world coordinates.
    """
    phi, theta, psi = euler.unbind(-1)
    c_phi, s_phi = torch.cos(phi), torch.sin(phi)
    c_theta, s_theta = torch.cos(theta), torch.sin(theta)
    c_psi, s_psi = torch.cos(psi), torch.sin(psi)
    rows = (
        (c_psi * c_theta - s_phi * s_psi * s_theta, -c_phi * s_psi, c_psi * s_theta + c_theta * s_phi * s_psi),
        (c_theta * s_psi + c_psi * s_phi * s_theta, c_phi * c_psi, s_psi * s_theta - c_psi * c_theta * s_phi),
        (-c_phi * s_theta, s_phi, c_phi * c_theta),
    )
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)


def body_z_axis(euler: Tensor) -> Tensor:
    """The body z axis in world coordinates, ``rotation_matrix(euler)[..., :, 2]``, alone.

    Args:
        euler: (..., 3) angles (phi, theta, psi) [rad].

    Returns:
        (..., 3) unit vectors.
    """
    phi, theta, psi = euler.unbind(-1)
    c_phi, s_phi = torch.cos(phi), torch.sin(phi)
    c_theta, s_theta = torch.cos(theta), torch.sin(theta)
    c_psi, s_psi = torch.cos(psi), torch.sin(psi)
    return torch.stack((c_psi * s_theta + c_theta * s_phi * s_psi, s_psi * s_theta - c_psi * c_theta * s_phi,
                        c_phi * c_theta), dim=-1)


def euler_rates(euler: Tensor, body_rates: Tensor) -> Tensor:
    """Z-X-Y Euler-angle rates from body rates, ``Phi_dot = W(phi, theta)^-1 omega``.

    W^-1 is written out (det W = cos(phi)), so it is smooth away from roll = +-90 deg
    and cheap to differentiate twice.

    Args:
        euler: (..., 3) angles (phi, theta, psi) [rad].
        body_rates: (..., 3) body angular velocity (p, q, r) [rad/s].

    Returns:
        (..., 3) rates (phi_dot, theta_dot, psi_dot) [rad/s].
    """
    phi, theta = euler[..., 0], euler[..., 1]
    p, q, r = body_rates.unbind(-1)
    c_phi, s_phi = torch.cos(phi), torch.sin(phi)
    c_theta, s_theta = torch.cos(theta), torch.sin(theta)
    # Rotation about the body y axis of (p, r) by theta; psi_dot is its z part over cos(phi).
    roll_rate = c_theta * p + s_theta * r
    yaw_part = (c_theta * r - s_theta * p) / c_phi
    pitch_rate = q - s_phi * yaw_part
    return torch.stack((roll_rate, pitch_rate, yaw_part), dim=-1)


def wrapped_difference(x: Tensor, x_bar: Tensor) -> Tensor:
    """x - x_bar (..., 16) with the Euler entries wrapped to [-pi, pi): a measured attitude is
    known only modulo 2 pi (the flip's nominal pitch runs to 2 pi)."""
    dx = x - x_bar
    return torch.cat((dx[..., :3], torch.remainder(dx[..., EULER] + math.pi, 2.0 * math.pi) - math.pi, dx[..., 6:]),
                     dim=-1)


class QuadrotorDynamics(torch.nn.Module):
    """Continuous-time quadrotor ``dx/dt = f(x) + G (u + v)`` (paper eq. 44).

    ``u`` (minimiser) and ``v`` (maximiser) are deviations of (thrust [N], roll, pitch,
    yaw moment [N m]) from hover, mapped to motor-speed commands by the mixer
    linearised at hover (see the module docstring for the error this makes). Every
    method broadcasts over leading dims, so the same object serves one sample (as the
    solver's vmap calls it) or a batch; constants are Python floats or tensors made in
    ``x``'s dtype and on its device, so the output takes both and works under
    ``torch.func`` transforms.

    With ``input="rotor_speeds"`` both inputs are instead rotor-speed command deviations
    ``w_des - w_h`` per rotor [rad/s], ``G = [0; k_m I]``: the same dynamics read in other
    coordinates (``u_wrench = 2 w_h A u_rotor``), in which the vehicle's speed limits
    [rotor_speed_min, rotor_speed_max] are a box, ``rotor_speed_box``.

    Args:
        params: physical constants; the GRASP Hummingbird by default (presets by name:
            ``torch_gtddp.models.vehicles.vehicle_params``).
        input: "wrench" (the paper's, default) or "rotor_speeds".
    """

    state_dim = STATE_DIM
    control_dim = CONTROL_DIM
    # Closed-form F_x, F_u, F_v, used by the solver instead of torch.func (tested against it).
    jacobians = quadrotor_jacobians
    # t is ignored: a batch of knots may be evaluated in one call, each at its own time.
    time_invariant = True

    def __init__(self, params: QuadrotorParams = QuadrotorParams(), input: str = "wrench") -> None:
        super().__init__()
        if not isinstance(params, QuadrotorParams):
            raise TypeError(f"params must be a QuadrotorParams, got {type(params).__name__}")
        if input not in INPUTS:
            raise ValueError(f"input: expected one of {INPUTS}, got {input!r}")
        self.params = params
        self.input = input
        self._mixer = params.mixer_rows()
        self._mixer_inverse = _inverse_rows(self._mixer)
        if input == "wrench":
            gain = params.motor_gain / (2.0 * params.hover_motor_speed)
            self._motor_input_gain = tuple(tuple(gain * a for a in row) for row in self._mixer_inverse)
        else:
            self._motor_input_gain = tuple(tuple(params.motor_gain * float(i == j) for j in range(4))
                                           for i in range(4))
        # The constants the dynamics read, as nested Python floats; `_constant` keeps one tensor
        # per (dtype, device) instead of rebuilding it (a host-to-device copy on GPU) at every call.
        self._constant_values = {
            "input_matrix": tuple((0.0,) * CONTROL_DIM for _ in range(12)) + self._motor_input_gain,
            # G' stored as its own (contiguous) tensor: x @ G.mT on a transposed view takes
            # another BLAS path for one row than for several, and a run would then round
            # differently alone than in a batch.
            "input_matrix_transposed": tuple(zip(*(tuple((0.0,) * CONTROL_DIM for _ in range(12))
                                                   + self._motor_input_gain))),
            "mixer_transposed": tuple(zip(*self._mixer)),
            "inertia": (params.inertia_xx, params.inertia_yy, params.inertia_zz),
            "gravity": (0.0, 0.0, params.gravity),
        }
        self._constant_cache: dict[tuple[str, torch.dtype, torch.device], Tensor] = {}

    # ----------------------------------------------------------------- constants
    @property
    def hover_motor_speed(self) -> float:
        """Hover rotor speed w_h [rad/s] (4479.9 rpm for the default parameters)."""
        return self.params.hover_motor_speed

    def hover_state(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> Tensor:
        """Hover at the origin: zero pose, velocity and rates, motors at w_h. Shape (16,)."""
        rest = torch.zeros(12, dtype=dtype, device=device)
        motors = torch.full((4,), self.hover_motor_speed, dtype=dtype, device=device)
        return torch.cat((rest, motors))

    def rotor_speed_box(self, rotor_speed_max: float | None = None) -> tuple[float, float]:
        """The box (lo, hi) [rad/s] of a rotor-speed input that keeps w_des in the vehicle's
        [rotor_speed_min, rotor_speed_max] (or ``rotor_speed_max`` given here):
        ``(w_min - w_h, w_max - w_h)``, hi = inf for an unbounded vehicle."""
        w_h = self.hover_motor_speed
        high = self.params.rotor_speed_max if rotor_speed_max is None else rotor_speed_max
        return self.params.rotor_speed_min - w_h, high - w_h

    def wrench_input_map(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """M (4, 4) with u_wrench = M u_rotor, ``2 w_h A``: the linearised mixer between the
        two input coordinates (exactly the map under which both give the same dynamics)."""
        return 2.0 * self.hover_motor_speed * self.mixer_matrix(dtype, device)

    def hover_control(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> Tensor:
        """The input that holds hover, zero by construction of u. Shape (4,)."""
        return torch.zeros(CONTROL_DIM, dtype=dtype, device=device)

    def mixer_matrix(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> Tensor:
        """A (4, 4): squared motor speeds [(rad/s)^2] to (thrust [N], moments [N m])."""
        return torch.tensor(self._mixer, dtype=dtype, device=device)

    def input_matrix(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> Tensor:
        """G (16, 4) of eq. (44): zero except rows 12:16 = k_m A^-1 / (2 w_h).

        The returned tensor is cached and shared; do not modify it in place.
        """
        return self._constant("input_matrix", dtype, device)

    def _constant(self, name: str, dtype: torch.dtype, device: torch.device | str | None) -> Tensor:
        """The cached tensor of ``_constant_values[name]`` in ``dtype`` on ``device``."""
        device = torch.device("cpu") if device is None else torch.device(device)
        key = (name, dtype, device)
        if key not in self._constant_cache:
            # A normal tensor even if first asked for under inference_mode, so that later
            # autograd / torch.func calls may save it for backward.
            with torch.inference_mode(False):
                constant = torch.tensor(self._constant_values[name], dtype=dtype, device=device)
            # Made inside a torch.func transform (grad, jacrev, hessian) it is that level's
            # wrapper, dead once the transform returns: used there, never kept.
            if torch._C._functorch.is_functorch_wrapped_tensor(constant):
                return constant
            self._constant_cache[key] = constant
        return self._constant_cache[key]

    def input_from_motor_command(self, motor_command: Tensor) -> Tensor:
        """The input u whose motor-speed command is ``motor_command``: ``u = 2 w_h A (w_cmd - w_h)``.

        Inverts the model's own linearised input map ``w_des = w_h + A^-1 u / (2 w_h)``, so
        that ``f(x) + G u`` has motor rows ``k_m (w_cmd - w)`` exactly. This is how a logged
        rotor-speed command becomes the model's input. With ``input="rotor_speeds"``:
        ``u = w_cmd - w_h``.

        Args:
            motor_command: (..., 4) commanded rotor speeds w_cmd [rad/s].

        Returns:
            (..., 4) u, deviation of (thrust [N], roll, pitch, yaw moment [N m]) from hover.
        """
        _check_last_dim("motor_command", motor_command, CONTROL_DIM)
        w_h = self.hover_motor_speed
        if self.input == "rotor_speeds":
            return motor_command - w_h
        offset = (2.0 * w_h) * (motor_command - w_h)
        return torch.stack([_dot(row, offset) for row in self._mixer], dim=-1)

    def motor_command_for_input(self, u: Tensor) -> Tensor:
        """The rotor-speed command the model gives an input: ``w_des = w_h + A^-1 u / (2 w_h)``
        (``w_h + u`` with ``input="rotor_speeds"``).

        Args:
            u: (..., 4) input, deviation of (thrust, moments) from hover.

        Returns:
            (..., 4) commanded rotor speeds [rad/s]; `input_from_motor_command` inverts it.
        """
        _check_last_dim("u", u, CONTROL_DIM)
        w_h = self.hover_motor_speed
        if self.input == "rotor_speeds":
            return w_h + u
        speeds = torch.stack([_dot(row, u) for row in self._mixer_inverse], dim=-1)
        return w_h + speeds / (2.0 * w_h)

    # ------------------------------------------------------------------ dynamics
    def wrench_from_motor_speeds(self, motor_speeds: Tensor) -> Tensor:
        """Thrust along z_B and body moments of the rotors, ``A w^2``.

        Args:
            motor_speeds: (..., 4) rotor speeds [rad/s].

        Returns:
            (..., 4) (thrust [N], roll, pitch, yaw moment [N m]).
        """
        mixer_transposed = self._constant("mixer_transposed", motor_speeds.dtype, motor_speeds.device)
        return (motor_speeds * motor_speeds) @ mixer_transposed

    def motor_speeds_for_wrench(self, wrench: Tensor) -> Tensor:
        """Exact steady-state rotor speeds for an absolute wrench, ``sqrt(A^-1 wrench)``.

        Args:
            wrench: (..., 4) (thrust [N], roll, pitch, yaw moment [N m]); it must be
                reachable, i.e. every entry of ``A^-1 wrench`` non-negative.

        Returns:
            (..., 4) rotor speeds [rad/s] (NaN where the wrench needs a reversed rotor).
        """
        squared = torch.stack([_dot(row, wrench) for row in self._mixer_inverse], dim=-1)
        return torch.sqrt(squared)

    def drift(self, x: Tensor) -> Tensor:
        """The drift f(x) of eq. (44): rigid body driven by the rotors, motors relaxing to w_h.

        Args:
            x: (..., 16) state [r, Phi, r_dot, omega, Omega].

        Returns:
            (..., 16) dx/dt at u = v = 0.
        """
        _check_last_dim("x", x, STATE_DIM)
        p = self.params
        euler, velocity = x[..., EULER], x[..., VELOCITY]
        body_rates, motor_speeds = x[..., BODY_RATES], x[..., MOTOR_SPEEDS]

        wrench = self.wrench_from_motor_speeds(motor_speeds)
        thrust, moments = wrench[..., :1], wrench[..., 1:]
        acceleration = body_z_axis(euler) * (thrust / p.mass) - self._constant("gravity", x.dtype, x.device)

        inertia = self._constant("inertia", x.dtype, x.device)
        torque = moments - torch.linalg.cross(body_rates, body_rates * inertia, dim=-1)
        angular_acceleration = torque / inertia

        motor_rates = p.motor_gain * (p.hover_motor_speed - motor_speeds)

        return torch.cat(
            (velocity, euler_rates(euler, body_rates), acceleration, angular_acceleration, motor_rates), dim=-1
        )

    def linearized_step(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | None = None, **step) -> tuple | None:
        """The step map ``step["integrator"]`` of length ``step["dt"]`` and its Jacobians at the knots
        x (M, 16), in one numba kernel, or None where the torch path must run
        (`torch_gtddp.models.quadrotor_step.linearized_step`, imported at the first call: numba's
        own import takes about half a second, which a user who never linearises need not pay)."""
        from torch_gtddp.models.quadrotor_step import linearized_step

        return linearized_step(self, x, u, v, t, **step)

    def rate_kernel(self) -> tuple | None:
        """The rate as compiled code and its constants, for the discrete method's rollout kernel
        (`torch_gtddp.discrete.rollout_kernel`, `models/quadrotor_rate.py`); None for a subclass that
        may change the dynamics."""
        if type(self).drift is not QuadrotorDynamics.drift or type(self).forward is not QuadrotorDynamics.forward:
            return None
        import numpy as np

        from torch_gtddp.models.quadrotor_rate import quadrotor_rate
        from torch_gtddp.models.quadrotor_step import kernel_constants

        return quadrotor_rate, np.concatenate([a.ravel() for a in kernel_constants(self)])

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | float | None = None) -> Tensor:
        """dx/dt = f(x) + G (u + v), eq. (44); time-invariant, ``t`` is ignored.

        Args:
            x: (..., 16) state.
            u: (..., 4) minimiser input, deviation of (thrust, moments) from hover.
            v: (..., 4) maximiser input, same channels and units as ``u``.
            t: time (unused).

        Returns:
            (..., 16) state derivative; leading dims broadcast.
        """
        _check_last_dim("u", u, CONTROL_DIM)
        _check_last_dim("v", v, CONTROL_DIM)
        return self.drift(x) + (u + v) @ self._constant("input_matrix_transposed", x.dtype, x.device)


def _inverse_rows(rows: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    """Inverse of a small matrix given as nested tuples, computed once in float64.

    The rows are scaled to unit size first (thrust rows are ~1e-5, yaw rows ~1e-7), so the
    inverse is as accurate as the layout's geometry allows.
    """
    matrix = torch.tensor(rows, dtype=torch.float64)
    scale = matrix.abs().amax(dim=1, keepdim=True)
    inverse = torch.linalg.inv(matrix / scale) / scale.transpose(0, 1)
    # Entries that are zero up to rounding (the "+" layout has exact zeros) become exact zeros.
    inverse = torch.where(inverse.abs() < 1e-12 * inverse.abs().max(), 0.0, inverse)
    return tuple(tuple(float(c) for c in row) for row in inverse.tolist())


def _dot(row: tuple[float, ...], values: Tensor) -> Tensor:
    """sum_j row[j] * values[..., j], skipping zero coefficients. Shape (...)."""
    return sum(c * values[..., j] for j, c in enumerate(row) if c != 0.0)


def _check_last_dim(name: str, tensor: Tensor, size: int) -> None:
    if tensor.shape[-1:] != (size,):
        raise ValueError(f"{name} must have shape (..., {size}), got {tuple(tensor.shape)}")
