"""The map from a log's command to the vehicle's thrust, identified from the log itself.

A real log rarely holds rotor speeds; it holds what the flight controller commanded:
per-motor normalised commands or PWM, or a normalised collective thrust. What the
translational model needs is the thrust, as a specific force s [m/s^2] along the body z axis
(thrust over mass; the mass is often not known, and is not needed for it).

What the log measures: the specific force along body z at each interior sample,

    s_k = b3_k . (a_k + g e3),    a_k = (v_k+1 - v_k-1) / (2 dt),  b3 = R e3,

which is the thrust over mass plus whatever aerodynamic force acts along b3.

The map is chosen among candidate forms fitted on the same samples (`identify_thrust_map`):

* the candidates (`CANDIDATE_FORMS`): ``s = c2 x^2 + c1 x + c0`` ("quadratic"),
  ``s = c1 x + c0`` ("affine"), and the one-parameter forms through the origin (no thrust
  at zero command) ``s = c2 x^2`` and ``s = c1 x``, with x the normalised command (PWM over
  the given range, or over the range logged where none is given and the logs leave the
  standard 1000-2000 us); per-motor commands add their motors' terms,
  ``s = sum_i (c2 x_i^2 + c1 x_i + c0)`` (a rotor's thrust grows with the square of its
  speed, and an ESC's command with the speed). Each is fitted by least squares with two
  aerodynamic terms beside it that are then left out of the map: the rotors' induced-inflow
  drag along b3, ``d_z w v_z`` (v_z the airspeed along b3, w a rotor-speed proxy: sum_i x_i
  for the quadratic forms, sum_i sqrt(x_i) for the others), and translational lift
  ``d_h |v_xy|^2`` (the airspeed across the rotor disc). Without them the map soaks up the
  drag of climbs and the lift of fast flight, which correlate with the command: on rotorpy's
  hummingbird the map came out 3 % low at the top of the commands flown, and within 1 % with
  them. The airspeed is the velocity less the logged wind, or the ground velocity without a
  wind log (then the terms are biased by the wind, and the map with them);
* with a collective command and the flight controller's hover throttle x_h in the log
  (PX4's ``hover_thrust_estimate``), each form is fitted a second time held to s(x_h) = g
  (least squares under that one linear constraint);
* a candidate is physical where its thrust increases over the commands flown (their 1st to
  99th percentile) and, for the quadratic, where it is convex (c2 > 0): a thrust that bends
  down with the command is the fit's noise, as over the narrow commands of a gentle flight
  logged at 50 Hz, or a command that is not the rotors' (a normalised setpoint the flight
  controller maps on);
* the choice, among the physical candidates: those held to the hover throttle where their
  best R^2 is within `HOVER_PRIOR_MARGIN` of the best free fit's (the throttle agrees with
  the flights), else the free fits, with a note that the throttle disagrees; of those, the
  form asked for (the description's, default quadratic) where its R^2 is within
  `PREFERENCE_MARGIN` of the best (the forms nest, so the larger never fits worse), else
  the one with the best R^2. The printout says which was taken and why;
* where no candidate is physical, or the commands vary too little for least squares (std
  below `MIN_COMMAND_SPREAD`): hover segments (level, slow, unaccelerated for at least a
  second) give the hover command x_h, as PX4's hover-thrust estimator does, and the map
  through the origin with s(x_h) = g is taken, ``s = g (x / x_h)^2`` (quadratic) or
  ``g x / x_h`` (affine); without a hover segment, the map through the origin fitted by
  least squares (one coefficient, determined by any positive commands);
* a map whose R^2 is below `R2_FLOOR`, whichever way it was found, is taken with the reason
  saying so and naming the fields (and flights) that would make it better.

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
# The candidate forms, fitted on the same samples. Through the origin: no thrust at zero command.
ORIGIN = "through the origin"
CANDIDATE_FORMS = ("quadratic", "affine", f"quadratic {ORIGIN}", f"linear {ORIGIN}")
HOVER_CONSTRAINED = " (hover throttle)"
# A map that explains less than this share of the measured thrust's variance is reported as
# such, with the fields that would make it better.
R2_FLOOR = 0.5
# The form asked for (the description's, default quadratic) is taken when physical and within
# this R^2 of the best physical candidate: forms nest, so the larger one never has a lower R^2.
PREFERENCE_MARGIN = 0.02
# The flight controller's hover throttle is a measurement of s(x_h) = g: the maps held to it are
# taken unless they cost more than this R^2 against the free fits.
HOVER_PRIOR_MARGIN = 0.05
DEFAULT_PWM_RANGE = (1000.0, 2000.0)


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
class ThrustMapCandidate:
    """One candidate form, fitted on the same samples as the others.

    Attributes:
        name: "quadratic", "affine", "quadratic through the origin" or "linear through the
            origin", with " (hover throttle)" where held to s(x_h) = g at the logged hover throttle.
        map: the fitted map.
        r2, rmse: over the samples, with the aerodynamic terms fitted beside it.
        aero: those terms.
        why_not: empty for a physical map, else why it is not ("not convex", ...).
        hover_constrained: held to the logged hover throttle.
    """

    name: str
    map: ThrustMap
    r2: float
    rmse: float
    aero: dict
    why_not: str
    hover_constrained: bool

    def to_dict(self) -> dict:
        return {"name": self.name, "map": self.map.to_dict(), "r2": self.r2, "rmse": self.rmse,
                "aero": dict(self.aero), "why_not": self.why_not, "hover_constrained": self.hover_constrained,
                "hover_command": _finite_or_none(self.map.hover_command())}  # fmt: skip


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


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
        candidates: every candidate form's fit (`ThrustMapCandidate`), on the same samples.
        notes: how the PWM range was found, and PWM samples outside a given range per flight.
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
    candidates: tuple[ThrustMapCandidate, ...] = ()
    notes: tuple[str, ...] = ()

    def candidate_lines(self) -> tuple[str, ...]:
        """The candidate table: form, R^2, RMS residual, hover command, whether physical, which was taken."""
        if not self.candidates:
            return ()
        rows = [f"  {'candidate':38s} {'R^2':>8s} {'RMS':>8s} {'x_hover':>8s}  physical"]
        for c in self.candidates:
            taken = " <- taken" if c.map == self.map and self.method.startswith("least squares") else ""
            hover = c.map.hover_command()
            rows.append(f"  {c.name:38s} {c.r2:8.4f} {c.rmse:8.3f} {hover:8.4f}  {c.why_not or 'yes'}{taken}")
        return tuple(rows)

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
        lines += tuple(f"  {note}" for note in self.notes) + self.candidate_lines()
        return lines + ((f"  {self.reason}",) if self.reason else ())

    def to_dict(self) -> dict:
        return {"map": self.map.to_dict(), "method": self.method, "reason": self.reason, "rmse": self.rmse,
                "r2": self.r2, "num_samples": self.num_samples, "command_range": list(self.command_range),
                "hover_command": self.hover_command, "hover_samples": self.hover_samples,
                "map_hover_command": self.map_hover_command if math.isfinite(self.map_hover_command) else None,
                "aero": dict(self.aero), "airspeed": self.airspeed,
                "logged_hover_thrust": self.logged_hover_thrust,
                "candidates": [c.to_dict() for c in self.candidates], "notes": list(self.notes)}  # fmt: skip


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


def _form_columns(x: Tensor, name: str) -> Tensor:
    """The map's regressors of one candidate form (sums over motors), (S, k)."""
    full = _regressors(x, "quadratic" if name.startswith("quadratic") else "affine")
    return full[:, :1] if name.endswith(ORIGIN) else full


def _candidate_map(name: str, solution: list[float], command: str, description, pwm_range) -> ThrustMap:
    form = "quadratic" if name.startswith("quadratic") else "affine"
    count = 3 if form == "quadratic" else 2
    coefficients = tuple(solution) + (0.0,) * (count - len(solution))
    return ThrustMap(command, form, coefficients, pwm_range=pwm_range, mass=description.mass)


def _least_squares(a: Tensor, b: Tensor) -> Tensor:
    """argmin |a c - b|^2, minimum-norm where a (S, k) is rank deficient: (k,).

    By the SVD driver: the regressors are rank deficient wherever a log lacks an excitation
    (no horizontal airspeed makes the drag column zero), and torch's default ``gelsy`` decides
    the rank of such a matrix differently with the memory it is given (pytorch/pytorch#187411).
    """
    return torch.linalg.lstsq(a.cpu(), b.cpu().unsqueeze(-1), driver="gelsd").solution.squeeze(-1).to(a.device)


def _constrained_lstsq(a: Tensor, b: Tensor, h: Tensor, g: float) -> Tensor:
    """argmin |a c - b|^2 subject to h . c = g, by the KKT system."""
    n = a.shape[1]
    kkt = torch.zeros(n + 1, n + 1, dtype=a.dtype)
    kkt[:n, :n] = 2.0 * a.T @ a
    kkt[:n, n], kkt[n, :n] = h, h
    rhs = torch.cat((2.0 * a.T @ b, torch.tensor([g], dtype=a.dtype)))
    return _least_squares(kkt, rhs)[:n]


def _why_not_physical(candidate_map: ThrustMap, x_grid: Tensor) -> str:
    """Empty where the map is physical over the commands flown, else why not."""
    if candidate_map.form == "quadratic" and candidate_map.coefficients[0] <= 0:
        return "not convex"
    thrust = candidate_map.specific_thrust(x_grid)
    if not bool((thrust.diff() > 0).all()):
        return "not increasing over the commands flown"
    return ""


def _fit_candidates(x, s, aero_of, command, description, pwm_range, x_grid, hover_throttle):
    """Every candidate form by least squares on the same samples, free and (with a logged hover
    throttle) constrained to s(x_h) = g."""
    variance = float(((s - s.mean()) ** 2).mean())
    candidates = []
    constraints = [None] + ([hover_throttle] if hover_throttle is not None else [])
    for name in CANDIDATE_FORMS:
        map_columns = _form_columns(x, name)
        aero_columns = aero_of("quadratic" if name.startswith("quadratic") else "affine")
        regressors = torch.cat((map_columns, aero_columns), dim=-1)
        for x_h in constraints:
            if x_h is None:
                solution = _least_squares(regressors, s)
            else:
                at_hover = _form_columns(torch.full((1, x.shape[-1]), x_h, dtype=x.dtype), name)[0]
                h = torch.cat((at_hover, torch.zeros(aero_columns.shape[-1], dtype=x.dtype)))
                solution = _constrained_lstsq(regressors, s, h, GRAVITY)
            k = map_columns.shape[-1]
            fitted = _candidate_map(name, solution[:k].tolist(), command, description, pwm_range)
            residual = s - regressors @ solution
            candidates.append(ThrustMapCandidate(
                name=name + ("" if x_h is None else HOVER_CONSTRAINED), map=fitted,
                r2=1.0 - float(residual.pow(2).mean()) / variance if variance > 0 else 0.0,
                rmse=float(residual.pow(2).mean().sqrt()),
                aero={"d_z": float(solution[k]), "d_h": float(solution[k + 1])},
                why_not=_why_not_physical(fitted, x_grid), hover_constrained=x_h is not None,
            ))  # fmt: skip
    return tuple(candidates)


def _choose(candidates, preferred: str) -> tuple["ThrustMapCandidate | None", str]:
    """The candidate taken and why; None where no candidate is physical."""
    physical = [c for c in candidates if not c.why_not]
    if not physical:
        return None, "no candidate form is physical over the commands flown (" + "; ".join(
            f"{c.name}: {c.why_not}" for c in candidates) + ")"
    pool, prior = [c for c in physical if not c.hover_constrained], ""
    constrained = [c for c in physical if c.hover_constrained]
    if constrained:
        best_free = max(c.r2 for c in pool) if pool else -math.inf
        if max(c.r2 for c in constrained) >= best_free - HOVER_PRIOR_MARGIN:
            pool, prior = constrained, "held to the flight controller's hover throttle (s(x_h) = g)"
        else:
            prior = (f"the flight controller's hover throttle costs more than {HOVER_PRIOR_MARGIN:g} of R^2: "
                     "it disagrees with the flights, and the free fit is taken")
    best = max(pool, key=lambda c: c.r2)
    own = [c for c in pool if c.name.split(" (")[0] == preferred]
    if own and own[0].r2 >= best.r2 - PREFERENCE_MARGIN:
        chosen, why = own[0], f"the {preferred} form asked for, within {PREFERENCE_MARGIN:g} of the best R^2"
    else:
        chosen = best
        unphysical = [c for c in candidates if c.name.split(" (")[0] == preferred and c.why_not]
        if unphysical:
            why = f"the {preferred} fit is {unphysical[0].why_not}; {best.name} has the best R^2 of the physical forms"
        else:
            why = f"{best.name} has the best R^2 of the physical forms"
    return chosen, why + ("; " + prior if prior else "")


def _advice(logs: list[FlightLog], command: str, spread: float) -> str:
    """The fields (and flights) that would make a thrust map fit better than these logs allow."""
    wants = []
    if command == "collective" and not all(log.motor_pwm is not None or log.motor_cmd is not None for log in logs):
        wants.append("per-motor commands (fields.motor_cmd or fields.motor_pwm)")
    if not all(log.hover_thrust is not None for log in logs):
        wants.append("the flight controller's hover thrust (fields.hover_thrust)")
    if not all(log.wind is not None for log in logs):
        wants.append("the wind (fields.wind), for the airspeed of the aerodynamic terms")
    if not all(log.has_rotor_speeds for log in logs):
        wants.append("rotor speeds and their commands (fields.rotor_speeds, rotor_speeds_cmd) with --vehicle")
    if spread < 5 * MIN_COMMAND_SPREAD:
        wants.append("flights that vary the thrust more (climbs and descents)")
    return "; ".join(wants) or "more flights over a wider range of commands"


def _pwm_range(logs: list[FlightLog], description: VehicleDescription, command: str) -> tuple[tuple, tuple[str, ...]]:
    """The PWM range the map normalises by, and notes: identified from the logs where none is
    given, else the given one with the samples outside it counted per flight."""
    given = tuple(description.pwm_range)
    if command != "pwm":
        return given, ()
    lows = [float(log.motor_pwm.min()) for log in logs]
    highs = [float(log.motor_pwm.max()) for log in logs]
    if given == DEFAULT_PWM_RANGE:
        identified = (min(lows), max(highs))
        if given[0] <= identified[0] and identified[1] <= given[1]:
            return given, ()
        return identified, (f"PWM range identified from the logs: {identified[0]:g}-{identified[1]:g} us, the PWM "
                            f"logged, which leaves the standard {given[0]:g}-{given[1]:g} us; --pwm-range ZERO FULL "
                            "sets it",)
    notes = []
    for log in logs:
        outside = ((log.motor_pwm < given[0]) | (log.motor_pwm > given[1])).any(-1)
        if outside.any():
            notes.append(f"{log.source}: {int(outside.sum())} sample(s) with PWM outside the given range "
                         f"{given[0]:g}-{given[1]:g} us, kept (the map extends beyond x in [0, 1])")
    return given, tuple(notes)


def identify_thrust_map(logs: list[FlightLog], description: VehicleDescription) -> ThrustMapFit:
    """Identify the command -> specific thrust map from these flights; see the module docstring.

    Args:
        logs: the training flights.
        description: which command to read, the preferred form, the PWM range and the mass.

    Returns:
        the `ThrustMapFit`, with every candidate form's R^2.

    Raises:
        ValueError: the logs lack the command.
    """
    if not logs:
        raise ValueError("logs: expected at least one flight")
    available = tuple(sorted(set.intersection(*(set(log.commands) for log in logs))))
    command = description.command_for(available)
    form = description.thrust_map
    pwm_range, notes = _pwm_range(logs, description, command)
    probe = ThrustMap(command, form, (1.0, 0.0, 0.0) if form == "quadratic" else (1.0, 0.0),
                      pwm_range=pwm_range, mass=description.mass)  # fmt: skip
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
    logged_hover = _logged_hover_thrust(logs)
    spread = float(equivalent.std())

    def aero_of(candidate_form: str) -> Tensor:
        proxy = x.sum(-1) if candidate_form == "quadratic" else x.clamp_min(0.0).sqrt().sum(-1)
        return torch.stack((air[:, 2] * proxy, (air[:, :2] ** 2).sum(-1)), dim=-1)

    grid = torch.linspace(low, high, 50, dtype=x.dtype).unsqueeze(-1).expand(50, motors)
    hover_throttle = logged_hover if command == "collective" else None
    candidates = _fit_candidates(x, s, aero_of, command, description, pwm_range, grid, hover_throttle)

    reason, chosen = "", None
    if spread >= MIN_COMMAND_SPREAD:
        chosen, reason = _choose(candidates, form)
        fallback = "" if chosen is not None else reason
    else:
        fallback = f"the commands flown vary too little for least squares (std {spread:.4g})"
    aero_columns = aero_of(form)
    if chosen is not None:
        taken, aero = chosen.map, dict(chosen.aero)
        method = ("least squares with the logged hover thrust" if chosen.hover_constrained else
                  "least squares through the origin" if chosen.name.endswith(ORIGIN) else "least squares")
        rmse, r2 = chosen.rmse, chosen.r2
    elif hover_command is not None:
        per = GRAVITY / motors
        coefficients = (per / hover_command**2, 0.0, 0.0) if form == "quadratic" else (per / hover_command, 0.0)
        taken = ThrustMap(command, form, coefficients, pwm_range=pwm_range, mass=description.mass)
        method, reason = "hover", fallback + "; the hover map through the origin is taken"
        residual = s - taken.specific_thrust(x)
        aero = {}
    else:
        # No hover to anchor a map: the one-parameter map through the origin is determined by any
        # positive commands, however little they vary.
        regressors = torch.cat((_regressors(x, form)[:, :1], aero_columns), dim=-1)
        solution = _least_squares(regressors, s)
        coefficients = (float(solution[0]), 0.0, 0.0) if form == "quadratic" else (float(solution[0]), 0.0)
        taken = ThrustMap(command, form, coefficients, pwm_range=pwm_range, mass=description.mass)
        aero = {"d_z": float(solution[1]), "d_h": float(solution[2])}
        method = "least squares through the origin"
        reason = fallback + " and no hover segment anchors a map: the map through the origin is fitted"
        residual = s - regressors @ solution
    if chosen is None:
        variance = float(((s - s.mean()) ** 2).mean())
        rmse = float(residual.pow(2).mean().sqrt())
        r2 = 1.0 - float(residual.pow(2).mean()) / variance if variance > 0 else 0.0
    if r2 < R2_FLOOR:
        reason += (f"; R^2 {r2:.3g} is below the floor {R2_FLOOR:g}: the map explains little of the measured "
                   f"thrust, and the learned model must correct the rest; these would make it better: "
                   f"{_advice(logs, command, spread)}")
    return ThrustMapFit(
        map=taken,
        method=method,
        reason=reason.lstrip("; "),
        rmse=rmse,
        r2=r2,
        num_samples=int(s.numel()),
        command_range=(low, high),
        hover_command=hover_command,
        hover_samples=int(hover.sum()),
        map_hover_command=taken.hover_command(),
        aero=aero,
        airspeed=airspeed,
        logged_hover_thrust=logged_hover,
        candidates=candidates,
        notes=notes,
    )


def _logged_hover_thrust(logs: list[FlightLog]) -> float | None:
    values = [log.hover_thrust for log in logs if log.hover_thrust is not None]
    return float(torch.cat(values).median()) if values else None
