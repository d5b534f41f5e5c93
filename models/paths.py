"""Reference paths: the position over time that a tracking game, an MPC flight and the SE3 baseline follow.

A `Path` is a position function of time and its length. The tracking target
(`torch_gtddp.models.figure8.flat_reference`) differentiates the function five times with
nested ``torch.func.jacfwd`` (the fifth derivative sets the rotor accelerations of the
feedforward), and rotorpy's SE3 controller reads its first four, so the function is torch
code, smooth to the fifth derivative or piecewise so (a minimum-snap spline's fifth
derivative jumps at its waypoints). Yaw is held at 0 throughout.

A path comes from

- a Python function of t (`function_path`): its derivatives by torch.func, or given
  explicitly as functions (a Taylor polynomial about each t carries them through jacfwd);
- a rotorpy trajectory (`rotorpy_path`): ``MinSnap``'s own polynomials, exactly; any other
  object with ``update(t)`` (``ThreeDCircularTraj``, ...) by its positions sampled every
  ``spacing`` s and interpolated by a degree-7 spline;
- timed waypoints (`waypoint_path`, or a CSV through `csv_path`): the minimum-snap spline
  through them at the given times, by rotorpy's minimum-snap QP (``rotorpy.trajectories.minsnap``),
  starting and ending at rest;
- the paper's paths, by name (`torch_gtddp.models.figure8.PATHS`).

Outside its span a spline holds its end points (at rest: a minimum-snap spline ends with zero
velocity, acceleration and jerk).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor
from torch.func import vmap

FLAT_DERIVATIVES = 5  # the derivatives of the position the flatness target needs
SPLINE_DEGREE = 7  # of the fit to a generic rotorpy trajectory: C6, so the fifth derivative is continuous
WAYPOINT_COLUMNS = ("t", "x", "y", "z")
UNREACHED_SPEED = 1e3  # m/s, a bound of the minimum-snap QP that never binds


@dataclass(frozen=True, eq=False)
class Path:
    """A position over time, yaw 0.

    Attributes:
        position_fn: per-sample time t () [s] -> position (3,) [m, world, z up], torch code
            that jacfwd can differentiate five times (it may also take batched t).
        period: the path's length [s]: one lap of a periodic path, the last waypoint's time
            of one that ends; a flight's default duration.
        name: what reports and figures call it.

    Paths compare by identity: two paths made from the same data are different paths.
    """

    position_fn: Callable[[Tensor], Tensor]
    period: float
    name: str = "custom"

    def __post_init__(self) -> None:
        if not callable(self.position_fn):
            raise ValueError(f"position_fn: expected a function of t, got {type(self.position_fn).__name__}")
        if not (isinstance(self.period, (int, float)) and not isinstance(self.period, bool)
                and math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period: expected a finite number of seconds > 0, got {self.period!r}")
        object.__setattr__(self, "period", float(self.period))
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name: expected a non-empty string, got {self.name!r}")

    def position(self, t: Tensor) -> Tensor:
        """Positions (..., 3) [m] at times t (...) [s], in t's dtype (float64 for numbers and integers)."""
        t = torch.as_tensor(t) if isinstance(t, Tensor) else torch.as_tensor(np.asarray(t, dtype=np.float64))
        if not t.is_floating_point():
            t = t.to(torch.float64)
        return vmap(self.position_fn)(t.reshape(-1)).reshape(*t.shape, 3)

    def __str__(self) -> str:
        return self.name


def function_path(position: Callable[[Tensor], Tensor], *, period: float, name: str = "custom",
                  derivatives: Sequence[Callable[[Tensor], Tensor]] | None = None) -> Path:
    """A path from a Python function of time.

    Args:
        position: per-sample t () [s] -> position (3,) [m], torch code.
        period: the path's length [s] (`Path.period`).
        name: what reports call it.
        derivatives: None: the derivatives by torch.func (``position`` then needs five smooth
            ones). Or the velocity, acceleration, jerk, snap and fifth derivative, each a
            per-sample t () -> (3,): the path is then the Taylor polynomial about each t of
            these values, whose derivatives at that t are exactly the given ones, so
            ``position`` need not be differentiable.
    """
    if not callable(position):
        raise ValueError(f"position: expected a function of t, got {type(position).__name__}")
    if derivatives is None:
        return Path(position, period, name)
    derivatives = tuple(derivatives)
    if len(derivatives) != FLAT_DERIVATIVES or not all(map(callable, derivatives)):
        raise ValueError(f"derivatives: expected {FLAT_DERIVATIVES} functions (velocity, acceleration, jerk, snap, "
                         f"its derivative), got {len(derivatives)} items")
    return Path(_TaylorPath((position,) + derivatives), period, name)


class _TaylorPath:
    """The path whose k-th derivative at each t is D_k(t) of the given functions (`taylor_expansion`)."""

    def __init__(self, functions: tuple[Callable[[Tensor], Tensor], ...]) -> None:
        self.functions = functions

    def __call__(self, t: Tensor) -> Tensor:
        t0 = t.detach()
        return taylor_expansion([torch.as_tensor(f(t0), dtype=t.dtype) for f in self.functions], t - t0)


def taylor_expansion(derivatives: Sequence[Tensor], h: Tensor) -> Tensor:
    """sum_k D_k h^k / k!, by Horner's rule, for h = t - t0 with t0 = t detached.

    h is 0 but carries t's tangents and t0 none, so through any nesting of jacfwd the k-th
    derivative at t is exactly D_k (and 0 beyond the last): derivatives known in closed form
    enter torch.func without being differentiated, and a nested jacfwd differentiates K + 1
    multiply-adds instead of the function itself.

    Args:
        derivatives: K + 1 tensors (..., 3), the value and its first K derivatives at t0.
        h: (...) the offset t - t0.
    """
    h = h.unsqueeze(-1)
    value = derivatives[-1] / math.factorial(len(derivatives) - 1)
    for k in range(len(derivatives) - 2, -1, -1):
        value = value * h + derivatives[k] / math.factorial(k)
    return value


class PiecewisePolynomial:
    """One polynomial per interval in the local time tau = t - t_s, held at its end values outside
    [t_0, t_S].

    Args:
        knots: (S + 1,) strictly increasing times [s].
        coefficients: (S, 3, D + 1) per interval and axis, highest power first (numpy.polyval's
            order, rotorpy's ``MinSnap.x_poly``).

    Called with t (...) [s], returns positions (..., 3), differentiable by jacfwd to any order
    (exactly: the interval's polynomial and its derivatives, all evaluated at the detached t and
    joined by `taylor_expansion`).
    """

    def __init__(self, knots, coefficients) -> None:
        self.knots = torch.as_tensor(np.asarray(knots, dtype=np.float64))
        coefficients = np.asarray(coefficients, dtype=np.float64)
        S = self.knots.shape[0] - 1
        if self.knots.ndim != 1 or S < 1 or not bool((self.knots.diff() > 0).all()):
            raise ValueError(f"knots: expected (S + 1,) strictly increasing times, S >= 1, got {self.knots.tolist()}")
        if coefficients.ndim != 3 or coefficients.shape[:2] != (S, 3):
            raise ValueError(f"coefficients: expected (S={S}, 3, D + 1), got {coefficients.shape}")
        degree = coefficients.shape[-1] - 1
        # (D + 1, S, 3, D + 1): the k-th derivative's coefficients, lowest power first, zero-padded.
        lowest_first = coefficients[..., ::-1]
        derivatives = np.zeros((degree + 1,) + coefficients.shape)
        for k in range(degree + 1):
            powers = np.arange(k, degree + 1)
            falling = np.array([math.perm(int(j), k) for j in powers], dtype=np.float64)
            derivatives[k, ..., : degree + 1 - k] = lowest_first[..., k:] * falling
        self.derivatives = torch.as_tensor(derivatives)

    @property
    def span(self) -> tuple[float, float]:
        return float(self.knots[0]), float(self.knots[-1])

    def __call__(self, t: Tensor) -> Tensor:
        knots, derivatives = self.knots.to(t.dtype), self.derivatives.to(t.dtype)
        t0 = t.detach()
        inside = (t0 >= knots[0]) & (t0 <= knots[-1])
        clamped = torch.clamp(t0, knots[0], knots[-1])
        # The interval's index by comparisons and a gather: searchsorted has no vmap rule.
        k = (clamped.unsqueeze(-1) >= knots[1:-1]).sum(-1)
        flat = k.reshape(-1)
        c = torch.index_select(derivatives, 1, flat).reshape(derivatives.shape[0], *k.shape, *derivatives.shape[2:])
        tau = clamped - torch.index_select(knots, 0, flat).reshape(k.shape)
        powers = tau.unsqueeze(-1) ** torch.arange(derivatives.shape[-1], dtype=t.dtype)  # (..., D + 1)
        values = (c * powers.unsqueeze(-2)).sum(-1)  # (D + 1, ..., 3)
        held = torch.where(inside.unsqueeze(-1), values[1:], torch.zeros_like(values[1:]))  # at rest outside
        return taylor_expansion([values[0], *held], t - t0)


def rotorpy_path(trajectory, *, duration: float | None = None, spacing: float = 0.02,
                 name: str | None = None) -> Path:
    """A path from a rotorpy trajectory object.

    Args:
        trajectory: rotorpy's ``MinSnap`` (its polynomials ``x_poly`` on ``t_keyframes`` are
            used as they are), or any object whose ``update(t)`` returns rotorpy's flat-output
            dict with the position ``x`` (3,) and ``yaw``: its positions sampled every
            ``spacing`` over [0, duration] and interpolated by a degree-7 spline (not-a-knot
            ends), whose first six derivatives are continuous, with an error
            O(spacing^(8 - k)) in the k-th. The object's own derivatives are not used: they
            are not always consistent (``ThreeDCircularTraj`` returns its z jerk with the wrong
            sign). Its yaw must be 0 (the target holds yaw at 0).
        duration: the path's length [s]; None: a MinSnap's last keyframe time (an object
            without keyframes needs it).
        spacing: the sampling step of a generic object [s].
        name: what reports call it; None: the trajectory's class name.
    """
    name = type(trajectory).__name__ if name is None else name
    if hasattr(trajectory, "x_poly") and hasattr(trajectory, "t_keyframes"):
        return _minsnap_path(trajectory, duration, name)
    if not callable(getattr(trajectory, "update", None)):
        raise ValueError(f"trajectory: expected a rotorpy trajectory (an object with update(t)), "
                         f"got {type(trajectory).__name__}")
    if duration is None:
        raise ValueError(f"duration: a {type(trajectory).__name__} has no keyframes to end it; pass its length [s]")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration: expected a finite number of seconds > 0, got {duration!r}")
    if not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and 0 < spacing <= duration / SPLINE_DEGREE):
        raise ValueError(f"spacing: expected a number of seconds in (0, duration / {SPLINE_DEGREE}], got {spacing!r}")
    from scipy.interpolate import PPoly, make_interp_spline

    intervals = int(math.ceil(duration / spacing - 1e-9))
    times = np.linspace(0.0, intervals * spacing, intervals + 1)
    positions = np.stack([_sampled_position(trajectory, t) for t in times])  # (K, 3)
    axes = [PPoly.from_spline(make_interp_spline(times, positions[:, d], k=SPLINE_DEGREE)) for d in range(3)]
    # PPoly repeats the end knots as zero-length pieces; keep those of positive length.
    knots = axes[0].x
    pieces = np.flatnonzero(np.diff(knots) > 0)
    coefficients = np.stack([np.moveaxis(axis.c[:, pieces], 0, -1) for axis in axes], axis=1)  # (S, 3, 8)
    return Path(PiecewisePolynomial(np.append(knots[pieces], knots[pieces[-1] + 1]), coefficients), duration, name)


def _sampled_position(trajectory, t: float) -> np.ndarray:
    """(3,): the trajectory's position at t, its yaw checked."""
    flat = trajectory.update(t)
    if not isinstance(flat, dict) or "x" not in flat:
        raise ValueError(f"trajectory: update(t) must return rotorpy's flat-output dict with the position 'x'; "
                         f"{type(trajectory).__name__}'s gave {type(flat).__name__}"
                         + (f" with keys {sorted(flat)}" if isinstance(flat, dict) else ""))
    if abs(float(flat.get("yaw", 0.0))) > 1e-12:
        raise ValueError(f"trajectory: {type(trajectory).__name__} commands yaw {float(flat['yaw']):g} rad at "
                         f"t = {t:g} s; the tracking target and the SE3 baseline hold yaw at 0")
    position = np.asarray(flat["x"], dtype=np.float64)
    if position.shape != (3,) or not np.isfinite(position).all():
        raise ValueError(f"trajectory: update({t:g})['x'] must be 3 finite numbers, got {position!r}")
    return position


def _minsnap_path(trajectory, duration: float | None, name: str) -> Path:
    if getattr(trajectory, "null", False):
        raise ValueError("trajectory: a MinSnap through a single waypoint (closer than 0.1 m apart) has no segment")
    if np.any(np.asarray(trajectory.yaw, dtype=np.float64) != 0):  # its keyframes' yaw
        raise ValueError("trajectory: this MinSnap has non-zero yaw angles; the tracking target and the SE3 "
                         "baseline hold yaw at 0 (build it with yaw_angles=None)")
    knots = np.asarray(trajectory.t_keyframes, dtype=np.float64)
    duration = float(knots[-1]) if duration is None else duration
    return Path(PiecewisePolynomial(knots, trajectory.x_poly), duration, name)


def waypoint_path(times, points, *, name: str = "waypoints") -> Path:
    """The minimum-snap path through timed waypoints, at rest at the first and the last.

    The spline is rotorpy's: its per-segment snap cost and continuity constraints
    (``rotorpy.trajectories.minsnap.H_fun``, ``get_1d_constraints``) solved by its cvxopt QP,
    with the segment times given here instead of ``MinSnap``'s allocation from an average
    speed (and without its midpoint speed limit).

    Args:
        times: (N,) strictly increasing times [s], N >= 2, the first >= 0 (the flight starts
            at t = 0; before the first time the path holds the first waypoint).
        points: (N, 3) waypoints [m].
        name: what reports call it.
    """
    times = np.asarray(times, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if times.ndim != 1 or times.shape[0] < 2:
        raise ValueError(f"times: expected (N,) with at least 2 waypoints, got shape {times.shape}")
    if points.shape != (times.shape[0], 3):
        raise ValueError(f"points: expected shape (N={times.shape[0]}, 3), got {points.shape}")
    if not (np.isfinite(times).all() and np.isfinite(points).all()):
        raise ValueError("times, points: expected finite numbers")
    steps = np.diff(times)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0))
        raise ValueError(f"times: expected strictly increasing times, got t = {times[k + 1]:g} s after {times[k]:g} s "
                         f"(waypoints {k} and {k + 1})")
    if times[0] < 0:
        raise ValueError(f"times: expected the first time >= 0 s (the flight starts at t = 0), got {times[0]:g}")
    coefficients = _minimum_snap_coefficients(steps, points)  # (S, 3, 8), local time from each waypoint
    return Path(PiecewisePolynomial(times, coefficients), float(times[-1]), name)


def _minimum_snap_coefficients(steps: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(S, 3, 8) the degree-7 minimum-snap spline per segment and axis, highest power first."""
    import cvxopt
    from rotorpy.trajectories.minsnap import H_fun, cvxopt_solve_qp, get_1d_constraints
    from scipy.linalg import block_diag

    degree, segments = 7, steps.shape[0]
    P = block_diag(*[H_fun(step, k=degree) for step in steps])
    q = np.zeros(((degree + 1) * segments, 1))
    verbose = cvxopt.solvers.options.get("show_progress", True)
    cvxopt.solvers.options["show_progress"] = False
    try:
        columns = []
        for axis in range(3):
            # rotorpy's midpoint speed limit stays in, far out of reach: without inequalities its
            # cvxopt_solve_qp would hand A, b to cvxopt in the places of G, h.
            A, b, G, h = get_1d_constraints(points[:, axis], steps, segments, k=degree, vmax=UNREACHED_SPEED)
            c = cvxopt_solve_qp(P, q, G=G, h=h, A=A, b=b)
            if c is None:
                raise ValueError(f"points: the minimum-snap fit of axis {'xyz'[axis]} found no solution")
            columns.append(c.reshape(segments, degree + 1)[:, ::-1])  # rotorpy's variables: lowest power first
    finally:
        cvxopt.solvers.options["show_progress"] = verbose
    return np.stack(columns, axis=1)


def csv_path(file, *, name: str | None = None) -> Path:
    """The minimum-snap path (`waypoint_path`) through the timed waypoints of a CSV file.

    Args:
        file: a CSV with a header row naming the columns t [s], x, y, z [m] and optionally yaw
            [rad] (which must then be 0: the target holds yaw at 0), in any order, one waypoint
            per row.
        name: what reports call it; None: the file's name.
    """
    file = FilePath(file)
    name = file.name if name is None else name
    if not file.is_file():
        raise ValueError(f"file: no such file {str(file)!r}")
    with file.open(newline="") as handle:
        rows = [row for row in csv.reader(handle) if row and any(cell.strip() for cell in row)]
    if not rows:
        raise ValueError(f"file: {file.name} is empty; expected a header t, x, y, z [, yaw] and one row per waypoint")
    header = [cell.strip().lower() for cell in rows[0]]
    missing = [column for column in WAYPOINT_COLUMNS if column not in header]
    if missing:
        raise ValueError(f"file: {file.name} has no column {', '.join(missing)} (expected columns t, x, y, z and "
                         f"optionally yaw; got {', '.join(header)})")
    columns = WAYPOINT_COLUMNS + (("yaw",) if "yaw" in header else ())
    values = np.empty((len(rows) - 1, len(columns)))
    for r, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ValueError(f"file: {file.name} row {r + 2} has {len(row)} cells, the header {len(header)}")
        for c, column in enumerate(columns):
            cell = row[header.index(column)].strip()
            try:
                values[r, c] = float(cell)
            except ValueError:
                raise ValueError(f"file: {file.name} row {r + 2}, column {column}: expected a number, "
                                 f"got {cell!r}") from None
    if values.shape[0] < 2:
        raise ValueError(f"file: {file.name} has {values.shape[0]} waypoint(s); a path needs at least 2")
    if "yaw" in columns and np.any(values[:, 4] != 0):
        raise ValueError(f"file: {file.name} column yaw is not 0; the tracking target and the SE3 baseline hold "
                         f"yaw at 0")
    try:
        return waypoint_path(values[:, 0], values[:, 1:4], name=name)
    except ValueError as error:  # name the file's column rather than waypoint_path's argument
        message = str(error).replace("times:", "column t:", 1).replace("points:", "columns x, y, z:", 1)
        raise ValueError(f"file: {file.name} {message}") from None
