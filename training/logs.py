"""Flight logs: one flight per file, checked on the way in.

A log holds, per sample k = 0..T-1, SI units, world frame z up (ENU), body frame x forward,
y left, z up (FLU):

    key                shape   meaning
    t                  (T,)    time [s], strictly increasing, evenly sampled
    pos, vel           (T, 3)  position [m], velocity [m/s], world frame
    quat               (T, 4)  attitude body to world, scalar last (x, y, z, w)
    body_rates         (T, 3)  angular velocity [rad/s], body frame
    rotor_speeds       (T, 4)  optional: rotor speeds [rad/s] (the state)
    rotor_speeds_cmd   (T, 4)  optional: rotor-speed command [rad/s] held over [t_k, t_k+1)
    motor_cmd          (T, 4)  optional: per-motor normalised command in [0, 1] (PX4 actuator_motors)
    motor_pwm          (T, 4)  optional: per-motor PWM pulse width [us]
    thrust_cmd         (T,)    optional: normalised collective thrust command in [0, 1]
    torque_cmd         (T, 3)  optional: normalised body torque command in [-1, 1], body frame
    hover_thrust       (T,)    optional: the flight controller's hover-thrust estimate, normalised
    wind               (T, 3)  optional: wind velocity [m/s], world frame

A log needs t, pos, vel, quat, body_rates and at least one command (`COMMAND_KEYS`). Logs
of our own simulator hold the rotor speeds and their commands (`SIMULATOR_KEYS`); logs of
real vehicles usually hold only normalised commands or PWM, which `training.thrust_map`
turns into a thrust.

NPZ files hold these keys as arrays. CSV files have one header row and the columns
``t, pos_0, pos_1, pos_2, vel_0, ..., quat_0..3, body_rates_0..2, rotor_speeds_0..3,
rotor_speeds_cmd_0..3`` (one column per entry, the bare key for the one-dimensional ones) and
optionally the other keys' columns. Extra keys or columns are ignored and named once in a
warning. Other tables (other column names, units, frames, quaternion orders, vectors in one
cell) load through a mapping file (`training.csv_logs`), PX4 ULog files through
`training.ulog`.

Every `FlightLog` is checked when it is built, so a broken file never silently enters
training: a `ValueError` names the file and the row (the 0-based sample index) of the first
problem found, and the column or topic where the reader knows it. Sanity ranges
(`SANITY_LIMITS`) are generous bounds on what a small multirotor can do; a value beyond them
is a unit mistake or a blow-up, not a flight.

Attitude becomes the model's Z-X-Y Euler angles (``R = Rz(psi) Rx(phi) Ry(theta)``, as
`torch_gtddp.models.quadrotor.rotation_matrix`), unwrapped over time. Quaternion sign flips
between samples are harmless: q and -q give the same angles.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from torch_gtddp.quaternions import euler_zxy_from_quaternion

REQUIRED_KEYS = ("t", "pos", "vel", "quat", "body_rates")
# The keys of a log written by our own simulator (`training.simulate`).
LOG_KEYS = REQUIRED_KEYS + ("rotor_speeds", "rotor_speeds_cmd")
SIMULATOR_KEYS = LOG_KEYS
# What a log may hold as the vehicle's command; at least one is needed.
COMMAND_KEYS = ("rotor_speeds_cmd", "motor_cmd", "motor_pwm", "thrust_cmd")
OPTIONAL_KEYS = ("wind",)
EXTRA_KEYS = ("rotor_speeds", "rotor_speeds_cmd", "motor_cmd", "motor_pwm", "thrust_cmd", "torque_cmd", "hover_thrust")
ALL_KEYS = REQUIRED_KEYS + EXTRA_KEYS + OPTIONAL_KEYS

# Columns per key; 0 for the one-dimensional keys.
KEY_WIDTHS = {
    "t": 0,
    "pos": 3,
    "vel": 3,
    "quat": 4,
    "body_rates": 3,
    "rotor_speeds": 4,
    "rotor_speeds_cmd": 4,
    "motor_cmd": 4,
    "motor_pwm": 4,
    "thrust_cmd": 0,
    "torque_cmd": 3,
    "hover_thrust": 0,
    "wind": 3,
}

LOG_SUFFIXES = (".npz", ".csv", ".ulg")

# Largest plausible values for a small multirotor, per sample. Norms for vectors, bounds
# per entry for rotor speeds (which must also be >= 0). The hummingbird's rotors top out
# at 1500 rad/s and a 2 pi flip stays far below 100 rad/s of body rate.
SANITY_LIMITS = {
    "pos": 1e3,  # |pos| [m]
    "vel": 100.0,  # |vel| [m/s]
    "body_rates": 100.0,  # |omega| [rad/s]
    "rotor_speeds": 1e4,  # each rotor, in [0, 1e4] rad/s
    "rotor_speeds_cmd": 1e4,
    "wind": 50.0,  # |wind| [m/s]
}
# Per-entry ranges [low, high] of the command keys, in their own units.
RANGES = {
    "rotor_speeds": (0.0, 1e4, "rad/s"),
    "rotor_speeds_cmd": (0.0, 1e4, "rad/s"),
    "motor_cmd": (0.0, 1.0, "(normalised)"),
    "motor_pwm": (100.0, 5000.0, "us"),  # any ESC protocol's pulses; ms or ns read as us fall outside
    "thrust_cmd": (0.0, 1.0, "(normalised)"),
    "torque_cmd": (-1.0, 1.0, "(normalised)"),
    "hover_thrust": (0.0, 1.0, "(normalised)"),
}

# Normalised commands a little outside their range are saturation (a setpoint beyond what the
# mixer can give, a torque at its limit), which the vehicle flew as the limit itself: they are
# clipped to the range and counted. Farther out is a unit mistake (percent read as normalised).
NORMALISED_KEYS = ("motor_cmd", "thrust_cmd", "torque_cmd", "hover_thrust")
SATURATION_MARGIN = 0.5  # normalised units beyond the range that still count as saturation

QUATERNION_NORM_TOLERANCE = 1e-3  # | |q| - 1 | allowed per sample
DT_TOLERANCE = 1e-3  # relative spread of the sampling step allowed


@dataclass(frozen=True, eq=False)
class FlightLog:
    """One flight, SI units, world frame z up; float64 tensors on the CPU.

    Construction checks dtypes and shapes only; `load_log` (and the simulator, through
    `log_from_arrays`) also run the content checks of `check_log_arrays`.

    Attributes:
        t: (T,) time [s], strictly increasing, evenly sampled, T >= 2.
        pos: (T, 3) position [m], world.
        vel: (T, 3) velocity [m/s], world.
        quat: (T, 4) attitude body to world, scalar last (x, y, z, w), unit norm.
        body_rates: (T, 3) body angular velocity [rad/s].
        rotor_speeds: (T, 4) rotor speeds [rad/s], or None where not logged.
        rotor_speeds_cmd: (T, 4) command [rad/s] applied over [t_k, t_k+1); the last row
            is the command that would follow the last sample. None where not logged.
        wind: (T, 3) wind velocity [m/s], world, or None.
        source: the file path, or a label for a log made in memory.
        motor_cmd: (T, 4) per-motor normalised command in [0, 1], or None.
        motor_pwm: (T, 4) per-motor PWM [us], or None.
        thrust_cmd: (T,) normalised collective thrust command, or None.
        torque_cmd: (T, 3) normalised body torque command, or None.
        hover_thrust: (T,) the flight controller's hover-thrust estimate, or None.
        provenance: lines saying how the log was made (what a reader cut, the clock it
            resampled onto), for reports.
    """

    t: Tensor
    pos: Tensor
    vel: Tensor
    quat: Tensor
    body_rates: Tensor
    rotor_speeds: Tensor | None
    rotor_speeds_cmd: Tensor | None
    wind: Tensor | None
    source: str
    motor_cmd: Tensor | None = None
    motor_pwm: Tensor | None = None
    thrust_cmd: Tensor | None = None
    torque_cmd: Tensor | None = None
    hover_thrust: Tensor | None = None
    provenance: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        arrays = {key: getattr(self, key) for key in ALL_KEYS if getattr(self, key) is not None}
        for key, value in arrays.items():
            if not isinstance(value, Tensor) or value.dtype != torch.float64 or value.device.type != "cpu":
                got = f"{value.dtype} on {value.device}" if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"{self.source}: FlightLog.{key} must be a float64 CPU tensor, got {got}")
        _check_keys_and_shapes({k: v.numpy() for k, v in arrays.items()}, self.source)
        object.__setattr__(self, "provenance", tuple(str(line) for line in self.provenance))

    @property
    def num_samples(self) -> int:
        """T, the number of samples."""
        return self.t.shape[0]

    @property
    def dt(self) -> float:
        """The sampling step [s], (t_last - t_0) / (T - 1)."""
        return float((self.t[-1] - self.t[0]) / (self.num_samples - 1))

    @property
    def duration(self) -> float:
        """t_last - t_0 [s]."""
        return float(self.t[-1] - self.t[0])

    @property
    def commands(self) -> tuple[str, ...]:
        """The command keys this log holds, in `COMMAND_KEYS` order."""
        return tuple(key for key in COMMAND_KEYS if getattr(self, key) is not None)

    @property
    def has_rotor_speeds(self) -> bool:
        """Whether the log holds rotor speeds and their commands (what the 16-state model needs)."""
        return self.rotor_speeds is not None and self.rotor_speeds_cmd is not None

    def euler(self) -> Tensor:
        """(T, 3) Z-X-Y Euler angles (phi, theta, psi) [rad], unwrapped over time."""
        return unwrap_angles(euler_zxy_from_quaternion(self.quat), dim=0)

    def states(self) -> Tensor:
        """(T, 16) the quadrotor model's state [pos, euler ZXY, vel, body_rates, rotor_speeds].

        The Euler angles are unwrapped over time, so a flip reads as a 2 pi pitch change.

        Raises:
            ValueError: the log holds no rotor speeds (the translational state is `translational_states`).
        """
        if self.rotor_speeds is None:
            raise ValueError(
                f"{self.source}: no rotor speeds logged; the 16-state model needs them "
                "(a log without them trains the translational model, see training.translational)"
            )
        return torch.cat((self.pos, self.euler(), self.vel, self.body_rates, self.rotor_speeds), dim=-1)

    def translational_states(self) -> Tensor:
        """(T, 6) the translational model's state [pos, vel], world frame."""
        return torch.cat((self.pos, self.vel), dim=-1)

    def arrays(self) -> dict[str, np.ndarray]:
        """key -> numpy array of every logged key (views of the tensors)."""
        return {key: getattr(self, key).numpy() for key in ALL_KEYS if getattr(self, key) is not None}

    def window(self, start: int, stop: int, label: str | None = None) -> "FlightLog":
        """Samples start..stop-1 as a log of their own, ``source`` labelled with the time span.

        Args:
            start, stop: sample indices, 0 <= start < stop - 1 < T.
            label: the new source; default ``"<source> [t0-t1 s]"``.
        """
        if not (0 <= start < stop - 1 < self.num_samples):
            raise ValueError(f"start, stop: expected 0 <= start < stop - 1 < {self.num_samples}, got {start}, {stop}")
        fields = {key: getattr(self, key)[start:stop].clone() for key in ALL_KEYS if getattr(self, key) is not None}
        t0, t1 = float(self.t[start]), float(self.t[stop - 1])
        source = label if label is not None else f"{self.source} [{t0:.2f}-{t1:.2f} s]"
        fields.update({key: None for key in ALL_KEYS if key not in fields})
        return dataclasses.replace(self, **fields, source=source)


# ---------------------------------------------------------------------------- attitude
def unwrap_angles(angles: Tensor, dim: int = 0) -> Tensor:
    """Remove 2 pi jumps between neighbours along ``dim`` (as numpy.unwrap).

    Each step is replaced by its equivalent in [-pi, pi); the first entry is kept.

    Args:
        angles: (...) angles [rad], any shape.
        dim: the time dimension.

    Returns:
        a tensor of the same shape, continuous along ``dim``.
    """
    if angles.shape[dim] < 2:
        return angles.clone()
    steps = torch.diff(angles, dim=dim)
    wrapped = torch.remainder(steps + math.pi, 2.0 * math.pi) - math.pi
    correction = torch.cumsum(wrapped - steps, dim=dim)
    first = angles.narrow(dim, 0, 1)
    return torch.cat((first, angles.narrow(dim, 1, angles.shape[dim] - 1) + correction), dim=dim)


# ---------------------------------------------------------------------------- checks
def check_log_arrays(
    arrays: dict[str, np.ndarray],
    source: str,
    *,
    dt_tolerance: float = DT_TOLERANCE,
    quat_tolerance: float = QUATERNION_NORM_TOLERANCE,
    labels: dict[str, str] | None = None,
) -> None:
    """Raise ValueError, naming ``source`` and the first bad row, unless ``arrays`` is a sane flight.

    Args:
        arrays: key -> float array, the keys of `REQUIRED_KEYS`, at least one of
            `COMMAND_KEYS`, and any of the others.
        source: file path or label, quoted in every message.
        dt_tolerance: largest allowed |t_k+1 - t_k - dt| / dt, dt the median step.
        quat_tolerance: largest allowed | |q_k| - 1 |.
        labels: key -> how a message names it (a CSV's columns, a ULog's topic and
            fields); default ``'key'``.
    """
    _check_keys_and_shapes(arrays, source)

    def name(key: str) -> str:
        return labels[key] if labels and key in labels else f"'{key}'"

    t = arrays["t"]
    count = t.shape[0]
    for key, value in arrays.items():
        bad = ~np.isfinite(value.reshape(count, -1)).all(axis=1)
        if bad.any():
            raise ValueError(f"{source}: row {_first(bad)}: {name(key)} is not finite ({value[_first(bad)]})")

    steps = np.diff(t)
    if (steps <= 0).any():
        row = _first(steps <= 0) + 1
        raise ValueError(
            f"{source}: row {row}: time does not increase (t = {float(t[row - 1])!r} then {float(t[row])!r})"
        )
    # Against the median step, so one gap is blamed on its own row rather than on every row.
    dt = float(np.median(steps))
    irregular = np.abs(steps - dt) > dt_tolerance * dt
    if irregular.any():
        row = _first(irregular) + 1
        raise ValueError(
            f"{source}: row {row}: irregular sampling, step {float(steps[row - 1])!r} s against the median "
            f"{dt!r} s (relative tolerance {dt_tolerance}); resample it onto an even clock: `rate = HZ` in the "
            f"mapping file or --rate HZ (its mean rate is {(count - 1) / float(t[-1] - t[0]):.6g} Hz)"
        )

    norm_error = np.abs(np.linalg.norm(arrays["quat"], axis=1) - 1.0)
    if (norm_error > quat_tolerance).any():
        row = _first(norm_error > quat_tolerance)
        raise ValueError(
            f"{source}: row {row}: quaternion {name('quat')} {arrays['quat'][row]} has norm "
            f"{float(np.linalg.norm(arrays['quat'][row]))!r}, not 1 within {quat_tolerance}"
        )

    for key in ("pos", "vel", "body_rates", "wind"):
        if key in arrays:
            size = np.linalg.norm(arrays[key], axis=1)
            if (size > SANITY_LIMITS[key]).any():
                row = _first(size > SANITY_LIMITS[key])
                label = f"|{key}|" if name(key) == f"'{key}'" else f"|{key}| ({name(key)})"
                raise ValueError(
                    f"{source}: row {row}: {label} = {float(size[row])!r} exceeds the sanity limit {SANITY_LIMITS[key]}"
                    " (a unit mistake?)"
                )
    for key, (low, high, unit) in RANGES.items():
        if key not in arrays:
            continue
        value = arrays[key].reshape(count, -1)
        bad = ((value < low) | (value > high)).any(axis=1)
        if bad.any():
            row = _first(bad)
            shown = arrays[key][row]
            hint = ""
            if key in NORMALISED_KEYS:
                hint = (f", more than the saturation margin {SATURATION_MARGIN:g} beyond it (a unit mistake? "
                        "a mapping's unit = \"percent\" reads percent)")
            elif key == "motor_pwm":
                hint = " (a unit mistake? a mapping's unit = \"ms\" reads milliseconds)"
            raise ValueError(f"{source}: row {row}: {name(key)} = {shown} outside [{low:g}, {high:g}] {unit}{hint}")


def clip_saturated(
    arrays: dict[str, np.ndarray], source: str, labels: dict[str, str] | None = None
) -> tuple[dict[str, np.ndarray], tuple[str, ...]]:
    """Normalised commands within `SATURATION_MARGIN` outside their range, clipped to it.

    Args:
        arrays: key -> float array, as `check_log_arrays` takes them.
        source: quoted in the notes.
        labels: key -> how a note names it.

    Returns:
        (the arrays with those entries clipped, one note per key that had any: how many samples
        were clipped and the extreme values). Values farther out are left for `check_log_arrays`
        to refuse.
    """
    clipped, notes = dict(arrays), []
    for key in NORMALISED_KEYS:
        if key not in arrays:
            continue
        low, high, _ = RANGES[key]
        value = arrays[key]
        with np.errstate(invalid="ignore"):
            # Rounding of an average of values at the limit is not saturation: clipped, not counted.
            rounding = np.isfinite(value) & (value >= low - 1e-9) & (value <= high + 1e-9)
            value = np.where(rounding, np.clip(value, low, high), value)
            clipped[key] = value
            outside = np.isfinite(value) & ((value < low) | (value > high))
            saturated = outside & (value >= low - SATURATION_MARGIN) & (value <= high + SATURATION_MARGIN)
        if not saturated.any():
            continue
        rows = int(saturated.reshape(value.shape[0], -1).any(axis=1).sum())
        clipped[key] = np.where(saturated, np.clip(value, low, high), value)
        label = labels[key] if labels and key in labels else f"'{key}'"
        notes.append(f"{source}: {label}: {rows} sample(s) outside [{low:g}, {high:g}] (saturation, "
                     f"{float(value[saturated].min()):.4g} to {float(value[saturated].max()):.4g}) clipped to it")
    return clipped, tuple(notes)


def _check_keys_and_shapes(arrays: dict[str, np.ndarray], source: str) -> None:
    missing = [key for key in REQUIRED_KEYS if key not in arrays]
    if missing:
        raise ValueError(f"{source}: missing key(s) {missing}; a log needs {list(REQUIRED_KEYS)} and a command")
    if not any(key in arrays for key in COMMAND_KEYS):
        raise ValueError(f"{source}: no command; a log needs one of {list(COMMAND_KEYS)}")
    t = arrays["t"]
    if t.ndim != 1 or t.shape[0] < 2:
        raise ValueError(f"{source}: 't' must have shape (T,) with T >= 2, got {t.shape}")
    count = t.shape[0]
    for key, value in arrays.items():
        if key not in KEY_WIDTHS:
            raise ValueError(f"{source}: unknown key '{key}'; a log holds {list(KEY_WIDTHS)}")
        expected = (count,) if KEY_WIDTHS[key] == 0 else (count, KEY_WIDTHS[key])
        if value.shape != expected:
            raise ValueError(f"{source}: '{key}' must have shape {expected} (T = {count} from 't'), got {value.shape}")


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


# ---------------------------------------------------------------------------- files
def load_log(
    path: str | Path,
    *,
    mapping=None,
    rate: float | None = None,
    ulog=None,
    dt_tolerance: float = DT_TOLERANCE,
    quat_tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> FlightLog:
    """Read and check one flight log, by suffix: ``.npz``, ``.csv`` or PX4 ``.ulg``.

    Args:
        path: the file.
        mapping: for a ``.csv`` in another layout: a mapping file (TOML or JSON) or a
            `training.csv_logs.CsvMapping` naming its columns, units and frames; None reads
            our own column layout.
        rate: resample onto an even clock at this many samples per second (a mapped CSV or a
            ULog; a mapping's own ``rate`` and `ULogOptions.rate` otherwise).
        ulog: `training.ulog.ULogOptions` for a ``.ulg`` (the cut's height threshold, ...).
        dt_tolerance: relative spread of the sampling step allowed (see `check_log_arrays`).
        quat_tolerance: | |q| - 1 | allowed per sample.

    Returns:
        the `FlightLog`, float64 CPU tensors, ``source = str(path)``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown suffix, or a log that fails a check (naming the file, the row
            and, for mapped CSVs and ULogs, the column or topic).
    """
    path = Path(path)
    _check_suffix(path)
    if not path.is_file():
        raise FileNotFoundError(f"no flight log at {path}")
    checks = dict(dt_tolerance=dt_tolerance, quat_tolerance=quat_tolerance)
    suffix = path.suffix.lower()
    if suffix == ".ulg":
        from torch_gtddp.training.ulog import ULogOptions, load_ulog

        options = ulog if ulog is not None else ULogOptions()
        if rate is not None:
            options = dataclasses.replace(options, rate=rate)
        return load_ulog(path, options, **checks)
    if mapping is not None:
        if suffix != ".csv":
            raise ValueError(f"mapping: a mapping file applies to .csv logs, got {str(path)!r}")
        from torch_gtddp.training.csv_logs import load_mapped_csv

        return load_mapped_csv(path, mapping, rate=rate, **checks)
    if rate is not None:
        raise ValueError(f"rate: our own .npz/.csv logs are evenly sampled already; got rate={rate!r} for {path}")
    arrays = _read_npz(path) if suffix == ".npz" else _read_csv(path)
    return log_from_arrays(arrays, str(path), **checks)


def log_paths(folder_or_paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """The files `load_logs` reads: a folder's logs (``*.npz``, ``*.csv``, ``*.ulg``, sorted by
    name), one file, or a list of files in the order given."""
    if isinstance(folder_or_paths, (str, Path)):
        place = Path(folder_or_paths)
        if place.is_dir():
            paths = sorted(p for p in place.iterdir() if p.is_file() and p.suffix.lower() in LOG_SUFFIXES)
            if not paths:
                raise ValueError(f"folder_or_paths: no *.npz, *.csv or *.ulg flight log in {place}")
            return paths
        return [place]
    paths = [Path(p) for p in folder_or_paths]
    if not paths:
        raise ValueError("folder_or_paths: expected a folder or at least one file, got an empty list")
    return paths


def load_logs(folder_or_paths: str | Path | Iterable[str | Path], **options) -> list[FlightLog]:
    """Load every log of a folder (all ``*.npz``, ``*.csv`` and ``*.ulg``, sorted by name) or of a list of files.

    Args:
        folder_or_paths: a folder, one file, or an iterable of files (loaded in the order given).
        **options: passed to `load_log` (``mapping``, ``rate``, ``ulog``, tolerances).

    Returns:
        the logs, in order.

    Raises:
        ValueError: a folder with no log file, or an empty list.
    """
    return [load_log(p, **options) for p in log_paths(folder_or_paths)]


def split_into_segments(log: FlightLog, seconds: float) -> list[FlightLog]:
    """Cut a long flight into consecutive segments of about ``seconds`` each (the last one takes
    the remainder), so that one long log can still be split by flight into train,
    validation and test.

    Neighbouring segments share their boundary sample, as consecutive flights would not;
    that is one sample of correlation per boundary.

    Args:
        log: the flight.
        seconds: segment length [s], at least 10 samples.

    Returns:
        the segments in time order (one, the log itself, if it is shorter than two segments).
    """
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds >= 10 * log.dt):
        raise ValueError(f"seconds: expected a segment of at least 10 samples ({10 * log.dt:g} s), got {seconds!r}")
    size = round(seconds / log.dt)
    count = (log.num_samples - 1) // size
    if count < 2:
        return [log]
    edges = [k * size for k in range(count)] + [log.num_samples - 1]
    return [log.window(a, b + 1) for a, b in zip(edges[:-1], edges[1:])]


def save_log(log: FlightLog, path: str | Path, *, overwrite: bool = False) -> Path:
    """Write a log as ``.npz`` or ``.csv`` (by suffix), full float64 precision.

    Args:
        log: the flight.
        path: the file to write; its folder is created if needed.
        overwrite: replace an existing file; otherwise refuse.

    Returns:
        the path written.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is False.
        ValueError: an unknown suffix, or ``log`` not a FlightLog.
    """
    if not isinstance(log, FlightLog):
        raise ValueError(f"log: expected a FlightLog, got {type(log).__name__}")
    path = Path(path)
    _check_suffix(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".ulg":
        raise ValueError(f"path: logs are written as .npz or .csv, got {str(path)!r}")
    arrays = log.arrays()
    if path.suffix.lower() == ".npz":
        with open(path, "wb") as handle:  # a handle, so numpy does not append its own suffix
            np.savez(handle, **arrays)
    else:
        _write_csv(path, arrays)
    return path


def _check_suffix(path: Path) -> None:
    if path.suffix.lower() not in LOG_SUFFIXES:
        raise ValueError(f"path: expected a file ending in .npz, .csv or .ulg, got {str(path)!r}")


def log_from_arrays(
    arrays: dict[str, np.ndarray], source: str, *, provenance: Iterable[str] = (), **check_options
) -> FlightLog:
    """Check ``arrays`` with `check_log_arrays` and build the `FlightLog` (float64 CPU tensors).

    Keys that are not log keys are ignored and named once in a warning.

    Args:
        arrays: key -> array (anything numpy converts to float64), shapes as in the module docstring.
        source: file path or label, quoted in messages and kept as ``log.source``.
        provenance: lines for ``log.provenance``.
        **check_options: ``dt_tolerance``, ``quat_tolerance``, ``labels`` of `check_log_arrays`.
    """
    extra = sorted(key for key in arrays if key not in ALL_KEYS)
    if extra:
        warnings.warn(f"{source}: ignoring keys that are not flight-log keys: {extra}", stacklevel=3)
    arrays = {key: np.asarray(value, dtype=np.float64) for key, value in arrays.items() if key in ALL_KEYS}
    _check_keys_and_shapes(arrays, source)
    arrays, notes = clip_saturated(arrays, source, check_options.get("labels"))
    provenance = tuple(provenance) + notes
    check_log_arrays(arrays, source, **check_options)
    tensors = {key: torch.from_numpy(np.ascontiguousarray(arrays[key])) for key in arrays}
    return FlightLog(**{key: tensors.get(key) for key in ALL_KEYS}, source=source, provenance=tuple(provenance))


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except (OSError, ValueError) as error:  # truncated zip, pickled object arrays, ...
        raise ValueError(f"{path}: not a readable .npz flight log ({error})") from error


def _csv_columns(key: str) -> list[str]:
    return [key] if KEY_WIDTHS[key] == 0 else [f"{key}_{j}" for j in range(KEY_WIDTHS[key])]


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        header = [name.strip() for name in next(reader, [])]
        rows = []
        for index, row in enumerate(reader):
            if not row:
                continue
            if len(row) != len(header):
                raise ValueError(f"{path}: row {index}: {len(row)} values for {len(header)} header columns")
            try:
                rows.append([float(value) for value in row])
            except ValueError as error:
                raise ValueError(f"{path}: row {index}: {error}") from error
    if not header:
        raise ValueError(f"{path}: empty CSV file; expected a header row")
    table = np.array(rows, dtype=np.float64).reshape(len(rows), len(header))
    position = {name: j for j, name in enumerate(header)}
    arrays, used = {}, set()
    for key in ALL_KEYS:
        columns = _csv_columns(key)
        present = [c for c in columns if c in position]
        if not present and key not in REQUIRED_KEYS:
            continue
        if len(present) != len(columns):
            missing = [c for c in columns if c not in position]
            raise ValueError(f"{path}: missing column(s) {missing} of key '{key}'")
        values = table[:, [position[c] for c in columns]]
        arrays[key] = values[:, 0] if KEY_WIDTHS[key] == 0 else values
        used.update(columns)
    # Extra columns travel as extra keys, so that log_from_arrays warns about them once.
    for name in header:
        if name not in used:
            arrays[name] = table[:, position[name]]
    return arrays


def _write_csv(path: Path, arrays: dict[str, np.ndarray]) -> None:
    header = [column for key in arrays for column in _csv_columns(key)]
    table = np.column_stack([arrays[key].reshape(arrays["t"].shape[0], -1) for key in arrays])
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        # repr of a Python float is the shortest string that reads back to the same double.
        writer.writerows([[repr(float(value)) for value in row] for row in table])
