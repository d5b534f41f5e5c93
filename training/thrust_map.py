"""The map from a log's command to the vehicle's thrust, identified from the log itself.

A real log rarely holds rotor speeds; it holds what the flight controller commanded:
per-motor normalised commands or PWM, or a normalised collective thrust. What the
translational model needs is the thrust, as a specific force s [m/s^2] along the body z axis
(thrust over mass; the mass is often not known, and is not needed for it).

What the log measures: the specific force along body z at each interior sample,

    s_k = b3_k . (a_k + g e3),    a_k = (v_k+1 - v_k-1) / (2 dt),  b3 = R e3,

which is the thrust over mass plus whatever aerodynamic force acts along b3.

Two ways to a map (`identify_thrust_map`):

* least squares over the flight, on ``s = c2 x^2 + c1 x + c0`` ("quadratic") or
  ``s = c1 x + c0`` ("affine"), with x the normalised command; per-motor commands add their
  motors' terms, ``s = sum_i (c2 x_i^2 + c1 x_i + c0)`` (a rotor's thrust grows with the
  square of its speed, and an ESC's command with the speed). Two aerodynamic terms are
  fitted beside the map and then left out of it: the rotors' induced-inflow drag along b3,
  ``d_z w v_z`` (v_z the airspeed along b3, w a rotor-speed proxy: sum_i x_i for a quadratic
  map, sum_i sqrt(x_i) for an affine one), and translational lift ``d_h |v_xy|^2`` (the
  airspeed across the rotor disc). Without them the map soaks up the drag of climbs and
  the lift of fast flight, which correlate with the command: on rotorpy's hummingbird the
  map came out 3 % low at the top of the commands flown, and within 1 % with them. The
  airspeed is the velocity less the logged wind, or the ground velocity without a wind log
  (then the terms are biased by the wind, and the map with them);
* where the quadratic fit is not convex (a rotor's thrust grows with the square of its
  speed, so a thrust that bends down with the command is the fit's noise, as over the narrow
  commands of a gentle flight logged at 50 Hz), the one-parameter map ``s = c2 x^2`` (through
  the origin: no thrust at zero command) is fitted by least squares instead;
* hover segments (level, slow, unaccelerated for at least a second) give the hover command
  x_h, as PX4's hover-thrust estimator does: there s = g. Where the flight does not vary the
  command enough for least squares (or its map is not increasing over the commands flown),
  the map through the origin with s(x_h) = g is taken instead: ``s = g (x / x_h)^2``
  (quadratic) or ``g x / x_h`` (affine); without a hover segment, the map through the origin
  fitted by least squares (one coefficient, determined by any positive commands).

The fit is reported (`ThrustMapFit`): coefficients, RMS residual and R^2 over the samples,
the range of commands flown, the hover command from hover segments and the one the map
implies, and which way was taken. Aerodynamic forces along b3 the map cannot explain stay in
the residual the learned model corrects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.training.dataset import central_differences
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.vehicle_description import COMMAND_KEYS, THRUST_MAP_FORMS, VehicleDescription

GRAVITY = 9.81
PER_MOTOR = ("rotor_speeds", "motors", "pwm")
# Hover segments: what "level, slow and unaccelerated" means, and for how long.
HOVER_SPEED = 0.25  # m/s
HOVER_ACCELERATION = 0.3  # m/s^2
HOVER_TILT = math.radians(5.0)
HOVER_RATES = 0.2  # rad/s
HOVER_DURATION = 1.0  # s
# Least squares needs the commands to vary: at least this standard deviation of x (normalised).
MIN_COMMAND_SPREAD = 0.01


@dataclass(frozen=True)
class ThrustMap:
    """Command -> specific thrust [m/s^2] along body z.

    Attributes:
        command: "rotor_speeds", "motors", "pwm" or "collective".
        form: "quadratic" (coefficients c2, c1, c0) or "affine" (c1, c0).
        coefficients: per motor for per-motor commands (their terms add), in m/s^2 per unit x.
        pwm_range: (zero, full) pulse widths [us] that normalise PWM.
        mass: [kg] or None; only for reporting thrust in newtons.
        gravity: g [m/s^2].
    """

    command: str
    form: str
    coefficients: tuple[float, ...]
    pwm_range: tuple[float, float] = (1000.0, 2000.0)
    mass: float | None = None
    gravity: float = GRAVITY

    def __post_init__(self) -> None:
        if self.command not in COMMAND_KEYS:
            raise ValueError(f"command: expected one of {tuple(COMMAND_KEYS)}, got {self.command!r}")
        if self.form not in THRUST_MAP_FORMS:
            raise ValueError(f"form: expected one of {THRUST_MAP_FORMS}, got {self.form!r}")
        count = 3 if self.form == "quadratic" else 2
        coefficients = tuple(float(c) for c in self.coefficients)
        if len(coefficients) != count or not all(math.isfinite(c) for c in coefficients):
            raise ValueError(f"coefficients: expected {count} finite numbers for a {self.form} map, "
                             f"got {self.coefficients!r}")
        object.__setattr__(self, "coefficients", coefficients)
        object.__setattr__(self, "pwm_range", tuple(float(v) for v in self.pwm_range))

    @property
    def per_motor(self) -> bool:
        return self.command in PER_MOTOR

    def normalised_command(self, log: FlightLog) -> Tensor:
        """The log's command as x: (T, 4) per motor or (T, 1) collective; PWM scaled by ``pwm_range``."""
        key = COMMAND_KEYS[self.command]
        value = getattr(log, key)
        if value is None:
            raise ValueError(f"{log.source}: the thrust map reads '{key}', which this log does not hold "
                             f"(it holds {list(log.commands)})")
        if self.command == "pwm":
            zero, full = self.pwm_range
            return (value - zero) / (full - zero)
        return value if value.ndim == 2 else value.unsqueeze(-1)

    def specific_thrust(self, x: Tensor) -> Tensor:
        """s(x) [m/s^2]: x (..., k) normalised commands -> (...)."""
        c = self.coefficients
        terms = c[0] * x * x + c[1] * x + c[2] if self.form == "quadratic" else c[0] * x + c[1]
        return terms.sum(-1)

    def log_specific_thrust(self, log: FlightLog) -> Tensor:
        """(T,) s at every sample of a log."""
        return self.specific_thrust(self.normalised_command(log))

    def hover_command(self) -> float:
        """The command x (every motor alike) at which s = g; NaN if the map never reaches g."""
        motors = 4 if self.per_motor else 1
        target = self.gravity / motors
        c = self.coefficients
        if self.form == "affine":
            return (target - c[1]) / c[0] if c[0] != 0 else math.nan
        a, b, k = c[0], c[1], c[2] - target
        if abs(a) < 1e-12 * max(abs(b), 1.0):
            return -k / b if b != 0 else math.nan
        disc = b * b - 4 * a * k
        if disc < 0:
            return math.nan
        roots = [(-b + sign * math.sqrt(disc)) / (2 * a) for sign in (1.0, -1.0)]
        # The root on the map's increasing branch.
        increasing = [r for r in roots if 2 * a * r + b > 0]
        return min(increasing, key=abs) if increasing else math.nan

    def to_dict(self) -> dict:
        return {"command": self.command, "form": self.form, "coefficients": list(self.coefficients),
                "pwm_range": list(self.pwm_range), "mass": self.mass, "gravity": self.gravity}  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> "ThrustMap":
        return cls(**{**d, "coefficients": tuple(d["coefficients"]), "pwm_range": tuple(d["pwm_range"])})

    def describe(self) -> str:
        """The map as a formula, in m/s^2 (and newtons with a mass)."""
        x = "x_i" if self.per_motor else "x"
        c = self.coefficients
        terms = f"{c[0]:.5g} {x}^2 + {c[1]:.5g} {x} + {c[2]:.5g}" if self.form == "quadratic" else \
            f"{c[0]:.5g} {x} + {c[1]:.5g}"
        text = f"s = {'sum_i ' if self.per_motor else ''}({terms}) m/s^2"
        if self.mass is not None:
            text += f"; thrust = {self.mass:g} kg * s"
        return text


@dataclass(frozen=True)
class ThrustMapFit:
    """How a thrust map was identified.

    Attributes:
        map: the `ThrustMap` taken.
        method: "least squares", "least squares through the origin" or "hover".
        reason: why the hover map was taken (empty for least squares).
        rmse: RMS of measured minus mapped specific thrust [m/s^2] over the samples.
        r2: the share of the measured specific thrust's variance the map explains.
        num_samples: samples used.
        command_range: (1st, 99th percentile) of the collective-equivalent command flown.
        hover_command: the median hover command of the hover segments (None without any).
        hover_samples: samples in hover segments.
        map_hover_command: the command the map gives s = g at.
        aero: the aerodynamic terms fitted beside the map, {"d_z": ..., "d_h": ...}
            (m/s^2 per (unit proxy m/s), per (m/s)^2), empty for the hover map.
        airspeed: where the airspeed came from ("velocity - logged wind" or "ground velocity").
        logged_hover_thrust: the median of the flight controller's own hover-thrust estimate
            (PX4 ``hover_thrust_estimate``, in its normalised collective thrust), or None.
    """

    map: ThrustMap
    method: str
    reason: str
    rmse: float
    r2: float
    num_samples: int
    command_range: tuple[float, float]
    hover_command: float | None
    hover_samples: int
    map_hover_command: float
    aero: dict
    airspeed: str
    logged_hover_thrust: float | None = None

    def lines(self) -> tuple[str, ...]:
        """The report `train` prints and saves."""
        hover = "no hover segment" if self.hover_command is None else \
            f"hover segments ({self.hover_samples} samples) give x_h = {self.hover_command:.4f}"
        aero = ", ".join(f"{k} = {v:.4g}" for k, v in self.aero.items()) or "none"
        lines = (
            f"thrust map ({self.map.command} command, {self.map.form}, by {self.method}): {self.map.describe()}",
            f"  fit over {self.num_samples} samples: RMS residual {self.rmse:.3f} m/s^2, R^2 {self.r2:.4f}; "
            f"commands flown {self.command_range[0]:.4f}-{self.command_range[1]:.4f}",
            f"  aerodynamic terms fitted beside it ({self.airspeed}): {aero}",
            f"  {hover}; the map's hover command {self.map_hover_command:.4f}",
        )
        if self.logged_hover_thrust is not None:
            lines += (f"  the flight controller's hover-thrust estimate (normalised collective thrust): "
                      f"{self.logged_hover_thrust:.4f}",)  # fmt: skip
        return lines + ((f"  {self.reason}",) if self.reason else ())

    def to_dict(self) -> dict:
        return {"map": self.map.to_dict(), "method": self.method, "reason": self.reason, "rmse": self.rmse,
                "r2": self.r2, "num_samples": self.num_samples, "command_range": list(self.command_range),
                "hover_command": self.hover_command, "hover_samples": self.hover_samples,
                "map_hover_command": self.map_hover_command if math.isfinite(self.map_hover_command) else None,
                "aero": dict(self.aero), "airspeed": self.airspeed,
                "logged_hover_thrust": self.logged_hover_thrust}  # fmt: skip


def _body_axes(quat: Tensor) -> Tensor:
    """(..., 3, 3) body-to-world rotation matrices of scalar-last quaternions (any norm)."""
    q = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)


def measured_specific_thrust(log: FlightLog, gravity: float = GRAVITY) -> Tensor:
    """(T-2,) s_k = b3_k . (a_k + g e3) at the interior samples (see the module docstring)."""
    accel = central_differences(log.t, log.vel)
    accel = accel + torch.tensor((0.0, 0.0, gravity), dtype=accel.dtype)
    b3 = _body_axes(log.quat[1:-1])[..., :, 2]
    return (b3 * accel).sum(-1)


def body_airspeed(log: FlightLog) -> Tensor:
    """(T-2, 3) the airspeed in the body frame at the interior samples (ground velocity without wind)."""
    air = log.vel[1:-1] - (log.wind[1:-1] if log.wind is not None else 0.0)
    return (_body_axes(log.quat[1:-1]) * air.unsqueeze(-1)).sum(-2)  # R^T v


def hover_mask(log: FlightLog, gravity: float = GRAVITY) -> Tensor:
    """(T-2,) bool: interior samples inside hover segments (level, slow, unaccelerated for >= 1 s)."""
    accel = central_differences(log.t, log.vel)
    q = log.quat[1:-1]
    tilt_cos = 1 - 2 * (q[:, 0] ** 2 + q[:, 1] ** 2) / (q * q).sum(-1)
    calm = (
        (torch.linalg.vector_norm(log.vel[1:-1], dim=-1) < HOVER_SPEED)
        & (torch.linalg.vector_norm(accel, dim=-1) < HOVER_ACCELERATION)
        & (tilt_cos > math.cos(HOVER_TILT))
        & (torch.linalg.vector_norm(log.body_rates[1:-1], dim=-1) < HOVER_RATES)
    )
    needed = max(1, round(HOVER_DURATION / log.dt))
    keep = torch.zeros_like(calm)
    start = None
    for k, value in enumerate(calm.tolist() + [False]):
        if value and start is None:
            start = k
        elif not value and start is not None:
            if k - start >= needed:
                keep[start:k] = True
            start = None
    return keep


def _regressors(x: Tensor, form: str) -> Tensor:
    """(S, 3) or (S, 2): sums over motors of x^2, x, 1 (or x, 1)."""
    ones = torch.ones_like(x).sum(-1)
    if form == "quadratic":
        return torch.stack(((x * x).sum(-1), x.sum(-1), ones), dim=-1)
    return torch.stack((x.sum(-1), ones), dim=-1)


def identify_thrust_map(logs: list[FlightLog], description: VehicleDescription) -> ThrustMapFit:
    """Identify the command -> specific thrust map from these flights; see the module docstring.

    Args:
        logs: the training flights.
        description: which command to read, the map's form, the PWM range and the mass.

    Returns:
        the `ThrustMapFit`.

    Raises:
        ValueError: the logs lack the command.
    """
    if not logs:
        raise ValueError("logs: expected at least one flight")
    available = tuple(sorted(set.intersection(*(set(log.commands) for log in logs))))
    command = description.command_for(available)
    form = description.thrust_map
    probe = ThrustMap(command, form, (1.0, 0.0, 0.0) if form == "quadratic" else (1.0, 0.0),
                      pwm_range=description.pwm_range, mass=description.mass)  # fmt: skip
    xs, ss, hovers, airs = [], [], [], []
    for log in logs:
        if log.num_samples < 3:
            raise ValueError(f"{log.source}: {log.num_samples} samples; the thrust map needs at least 3")
        xs.append(probe.normalised_command(log)[1:-1])
        ss.append(measured_specific_thrust(log))
        hovers.append(hover_mask(log))
        airs.append(body_airspeed(log))
    x, s, hover, air = torch.cat(xs), torch.cat(ss), torch.cat(hovers), torch.cat(airs)
    airspeed = "velocity - logged wind" if all(log.wind is not None for log in logs) else "ground velocity"
    motors = x.shape[-1]
    # The collective-equivalent command: the RMS over motors, which a quadratic map turns into thrust.
    equivalent = (x * x).mean(-1).sqrt() if form == "quadratic" else x.mean(-1)
    low, high = (float(v) for v in torch.quantile(equivalent, torch.tensor([0.01, 0.99], dtype=x.dtype)))
    hover_command = float(equivalent[hover].median()) if hover.any() else None

    reason, least_squares = "", "least squares"
    proxy = x.sum(-1) if form == "quadratic" else x.clamp_min(0.0).sqrt().sum(-1)
    aero_columns = torch.stack((air[:, 2] * proxy, (air[:, :2] ** 2).sum(-1)), dim=-1)
    regressors = torch.cat((_regressors(x, form), aero_columns), dim=-1)
    solution = torch.linalg.lstsq(regressors, s.unsqueeze(-1)).solution.squeeze(-1)
    count = 3 if form == "quadratic" else 2
    coefficients = solution[:count].tolist()
    aero = {"d_z": float(solution[count]), "d_h": float(solution[count + 1])}
    if form == "quadratic" and coefficients[0] <= 0:
        # Concave: fit s = c2 x^2 (the squares' sum) with the aerodynamic terms, through the origin.
        through_origin = torch.cat((_regressors(x, form)[:, :1], aero_columns), dim=-1)
        solution = torch.linalg.lstsq(through_origin, s.unsqueeze(-1)).solution.squeeze(-1)
        coefficients = [float(solution[0]), 0.0, 0.0]
        aero = {"d_z": float(solution[1]), "d_h": float(solution[2])}
        regressors, solution = through_origin, solution
        reason = "the three-term quadratic fit was not convex; the map through the origin, s = c2 x^2, is taken"
        least_squares = "least squares through the origin"
    fitted = ThrustMap(command, form, tuple(coefficients), pwm_range=description.pwm_range, mass=description.mass)
    fallback = ""
    if float(equivalent.std()) < MIN_COMMAND_SPREAD:
        fallback = f"the commands flown vary too little for least squares (std {float(equivalent.std()):.4g})"
    else:
        grid = torch.linspace(low, high, 50, dtype=x.dtype).unsqueeze(-1).expand(50, motors)
        if not bool((fitted.specific_thrust(grid).diff() > 0).all()):
            fallback = "the least-squares map does not increase over the commands flown"
    if fallback and hover_command is not None:
        per = GRAVITY / motors
        coefficients = (per / hover_command**2, 0.0, 0.0) if form == "quadratic" else (per / hover_command, 0.0)
        chosen = ThrustMap(command, form, coefficients, pwm_range=description.pwm_range, mass=description.mass)
        method, reason = "hover", fallback + "; the hover map through the origin is taken"
        residual = s - chosen.specific_thrust(x)
        aero = {}
    elif fallback:
        # No hover to anchor a map: the one-parameter map through the origin is determined by any
        # positive commands, however little they vary.
        column = _regressors(x, form)[:, :1]
        regressors = torch.cat((column, aero_columns), dim=-1)
        solution = torch.linalg.lstsq(regressors, s.unsqueeze(-1)).solution.squeeze(-1)
        coefficients = (float(solution[0]), 0.0, 0.0) if form == "quadratic" else (float(solution[0]), 0.0)
        chosen = ThrustMap(command, form, coefficients, pwm_range=description.pwm_range, mass=description.mass)
        aero = {"d_z": float(solution[1]), "d_h": float(solution[2])}
        method = "least squares through the origin"
        reason = fallback + " and no hover segment anchors a map: the map through the origin is fitted"
        residual = s - regressors @ solution
    else:
        chosen, method = fitted, least_squares
        residual = s - regressors @ solution
    variance = float(((s - s.mean()) ** 2).mean())
    return ThrustMapFit(
        map=chosen,
        method=method,
        reason=reason,
        rmse=float(residual.pow(2).mean().sqrt()),
        r2=1.0 - float(residual.pow(2).mean()) / variance if variance > 0 else 0.0,
        num_samples=int(s.numel()),
        command_range=(low, high),
        hover_command=hover_command,
        hover_samples=int(hover.sum()),
        map_hover_command=chosen.hover_command(),
        aero=aero,
        airspeed=airspeed,
        logged_hover_thrust=_logged_hover_thrust(logs),
    )


def _logged_hover_thrust(logs: list[FlightLog]) -> float | None:
    values = [log.hover_thrust for log in logs if log.hover_thrust is not None]
    return float(torch.cat(values).median()) if values else None
