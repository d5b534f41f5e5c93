"""PX4 ULog flight logs as `FlightLog`s (the optional extra ``torch-gtddp[px4]``, pyulog).

Topics read (instance 0; fields as PX4 names them):

    topic                       fields                      becomes
    vehicle_local_position      x, y, z, vx, vy, vz          pos, vel (NED -> ENU)
    vehicle_attitude            q[0..3] (w first, FRD->NED)  quat (ENU <- FLU, x y z w)
    vehicle_angular_velocity    xyz[0..2] (FRD)              body_rates (FLU)
    vehicle_status              arming_state (2 = armed)     the armed spans (or actuator_armed.armed)
    actuator_motors             control[0..3] (NaN disarmed) motor_cmd, normalised
    vehicle_thrust_setpoint     xyz[2] (FRD, <= 0)           thrust_cmd = -xyz[2]
    vehicle_torque_setpoint     xyz[0..2] (FRD)              torque_cmd (FLU)
    hover_thrust_estimate       hover_thrust                 hover_thrust
    esc_status                  esc[0..3].esc_rpm            rotor_speeds [rad/s], where ESCs report RPM
    wind                        windspeed_north, _east       wind (ENU, no vertical part)

The first four are required, and at least one of actuator_motors and
vehicle_thrust_setpoint; the rest are read when logged. ULog timestamps are microseconds
since boot; the log's times stay seconds since boot.

The cut. PX4 logs from boot or from arming, with the vehicle on the ground at both ends. The
reader keeps, of each armed span, the samples where the height above the ground (the
height at arming) exceeds ``height_threshold``: take-off and landing are cut with the
disarmed spans. The longest such airborne span is the flight; what was cut is reported in
``FlightLog.provenance`` (and by `read_ulog` as a `ULogCut`).

Every topic is then resampled onto one even clock at ``rate`` (`training.resample`: states
interpolated, commands averaged over each sample interval), and a NaN span or a gap in a
topic longer than ``max_gap`` inside the flight is refused, naming the file, the topic and
field, the row and the time. A non-monotonic timestamp, a missing topic or field and a
quaternion that is not unit are refused by name too.
"""

from __future__ import annotations

import contextlib
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torch_gtddp.training.frames import attitude_to_enu_flu, body_to_flu, quaternion_to_xyzw, world_to_enu
from torch_gtddp.training.logs import (
    DT_TOLERANCE,
    QUATERNION_NORM_TOLERANCE,
    FlightLog,
    log_from_arrays,
)
from torch_gtddp.training.resample import (
    average_held,
    check_increasing,
    even_clock,
    interpolate_linear,
    interpolate_quaternion,
)

ARMING_STATE_ARMED = 2  # PX4 vehicle_status.arming_state
RPM = 2.0 * math.pi / 60.0

# (topic, fields) per log key; the order of fields is the order of the vector's entries.
TOPICS = {
    "pos": ("vehicle_local_position", ("x", "y", "z")),
    "vel": ("vehicle_local_position", ("vx", "vy", "vz")),
    "quat": ("vehicle_attitude", ("q[0]", "q[1]", "q[2]", "q[3]")),
    "body_rates": ("vehicle_angular_velocity", ("xyz[0]", "xyz[1]", "xyz[2]")),
    "motor_cmd": ("actuator_motors", ("control[0]", "control[1]", "control[2]", "control[3]")),
    "thrust_cmd": ("vehicle_thrust_setpoint", ("xyz[2]",)),
    "torque_cmd": ("vehicle_torque_setpoint", ("xyz[0]", "xyz[1]", "xyz[2]")),
    "hover_thrust": ("hover_thrust_estimate", ("hover_thrust",)),
    "rotor_speeds": ("esc_status", tuple(f"esc[{i}].esc_rpm" for i in range(4))),
    "wind": ("wind", ("windspeed_north", "windspeed_east")),
}
REQUIRED = ("pos", "vel", "quat", "body_rates")
COMMANDS = ("motor_cmd", "thrust_cmd")
ARMED_TOPICS = (("vehicle_status", "arming_state"), ("actuator_armed", "armed"))
HELD = ("motor_cmd", "thrust_cmd", "torque_cmd", "hover_thrust")


@dataclass(frozen=True)
class ULogOptions:
    """How a ULog becomes a flight log.

    Attributes:
        rate: the clock [Hz] every topic is resampled onto.
        height_threshold: a sample is airborne when the vehicle is this much [m] above its
            height at arming; below it, take-off and landing are cut.
        max_gap: the longest gap or NaN span [s] inside the flight that resampling bridges.
        min_duration: the shortest airborne span [s] that counts as a flight.
        read_wind: read PX4's wind estimate (topic ``wind``) as the log's wind when logged.
    """

    rate: float = 50.0
    height_threshold: float = 0.3
    max_gap: float = 0.2
    min_duration: float = 2.0
    read_wind: bool = True

    def __post_init__(self) -> None:
        for name in ("rate", "max_gap", "min_duration"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        if not (isinstance(self.height_threshold, (int, float)) and self.height_threshold >= 0):
            raise ValueError(f"height_threshold: expected a height >= 0 m, got {self.height_threshold!r}")


@dataclass(frozen=True)
class ULogCut:
    """What the reader kept of a ULog, times in seconds since boot.

    Attributes:
        log_span: (first, last) sample time of the position topic.
        armed_spans: the armed (start, end) spans, in order.
        ground_height: height [m, up] at arming of the span kept.
        height_threshold: [m] above it counts as airborne.
        kept: (start, end) of the flight kept.
    """

    log_span: tuple[float, float]
    armed_spans: tuple[tuple[float, float], ...]
    ground_height: float
    height_threshold: float
    kept: tuple[float, float]

    @property
    def cut_percent(self) -> float:
        """The share of the log's duration cut away."""
        total = self.log_span[1] - self.log_span[0]
        return 100.0 * (1.0 - (self.kept[1] - self.kept[0]) / total) if total > 0 else 0.0

    def lines(self, name: str) -> tuple[str, ...]:
        """Human-readable lines for ``FlightLog.provenance``."""
        armed = ", ".join(f"{a:.2f}-{b:.2f} s" for a, b in self.armed_spans)
        span = next((s for s in self.armed_spans if s[0] <= self.kept[0] <= s[1]), self.kept)
        return (
            f"ULog {name}: log {self.log_span[0]:.2f}-{self.log_span[1]:.2f} s, armed {armed}",
            f"airborne (more than {self.height_threshold:g} m above the height at arming, "
            f"{self.ground_height:.2f} m): kept {self.kept[0]:.2f}-{self.kept[1]:.2f} s; take-off "
            f"{self.kept[0] - span[0]:.2f} s and landing {span[1] - self.kept[1]:.2f} s cut",
            f"cut {self.cut_percent:.1f} % of the log's duration (disarmed, take-off, landing)",
        )


def _pyulog():
    try:
        from pyulog import ULog
        from pyulog.exceptions import ULogException
    except ImportError as error:
        raise ImportError(
            f"reading PX4 ULog files needs pyulog: pip install 'torch-gtddp[px4]' (or pip install pyulog) ({error})"
        ) from error
    return ULog, ULogException


def read_topics(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """The topics this reader uses (instance 0) as {topic: {field: array}}, times in seconds.

    Raises:
        ValueError: a file pyulog cannot parse, naming it.
    """
    ULog, ULogException = _pyulog()
    names = sorted({topic for topic, _ in TOPICS.values()} | {topic for topic, _ in ARMED_TOPICS})
    try:
        # pyulog prints its corruption warnings; they become our message below instead.
        with contextlib.redirect_stdout(io.StringIO()):
            ulog = ULog(str(path), message_name_filter_list=names)
    except (ULogException, OSError, ValueError, KeyError, IndexError) as error:
        raise ValueError(f"{path}: not a readable ULog file ({error})") from error
    topics = {}
    for data in ulog.data_list:
        if data.multi_id == 0 and data.name not in topics:
            fields = {name: np.asarray(values) for name, values in data.data.items()}
            if "timestamp" not in fields:
                raise ValueError(f"{path}: topic {data.name} has no timestamp field")
            fields["timestamp"] = fields["timestamp"].astype(np.float64) * 1e-6
            topics[data.name] = fields
    return topics


def _field_array(topics: dict, key: str, path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(t (N,), values (N, d)) of a key's topic and fields, None where the topic is not logged."""
    topic, fields = TOPICS[key]
    if topic not in topics:
        return None
    data = topics[topic]
    missing = [f for f in fields if f not in data]
    if missing:
        raise ValueError(f"{path}: topic {topic} lacks field(s) {missing} (has {sorted(data)[:12]})")
    t = data["timestamp"]
    check_increasing(t, str(path), f"topic {topic}")
    return t, np.column_stack([data[f].astype(np.float64) for f in fields])


def armed_spans(topics: dict, path: Path) -> list[tuple[float, float]]:
    """The armed (start, end) spans [s] from vehicle_status (or actuator_armed), held between messages.

    A span still armed at the last message ends at the log's last position sample.
    """
    for topic, field in ARMED_TOPICS:
        if topic in topics:
            data = topics[topic]
            if field not in data:
                raise ValueError(f"{path}: topic {topic} lacks field {field!r}")
            t = data["timestamp"]
            check_increasing(t, str(path), f"topic {topic}")
            value = data[field].astype(np.int64)
            armed = value == ARMING_STATE_ARMED if field == "arming_state" else value != 0
            break
    else:
        raise ValueError(
            f"{path}: missing topic vehicle_status (or actuator_armed): the armed state is needed to cut "
            "disarmed spans"
        )
    end = float(topics[TOPICS["pos"][0]]["timestamp"][-1])
    spans, start = [], None
    for time, on in zip(t, armed):
        if on and start is None:
            start = float(time)
        elif not on and start is not None:
            spans.append((start, float(time)))
            start = None
    if start is not None:
        spans.append((start, max(end, start)))
    return spans


def airborne_span(
    t: np.ndarray, height: np.ndarray, spans: list[tuple[float, float]], options: ULogOptions, path: Path
) -> tuple[tuple[float, float], float]:
    """The longest run of position samples inside an armed span above its ground height plus the threshold.

    Args:
        t: (N,) position sample times [s]; height: (N,) height [m, up] (NaN where invalid).
        spans: armed spans.

    Returns:
        ((start, end) of the run [s], the ground height [m] of its span).
    """
    best, ground_of_best = None, 0.0
    for start, end in spans:
        inside = np.flatnonzero((t >= start) & (t <= end) & np.isfinite(height))
        if inside.size == 0:
            continue
        ground = float(height[inside[0]])
        airborne = height[inside] - ground > options.height_threshold
        # Runs of consecutive airborne samples.
        edges = np.flatnonzero(np.diff(np.concatenate(([0], airborne.astype(np.int8), [0]))))
        for a, b in zip(edges[::2], edges[1::2]):
            run = (float(t[inside[a]]), float(t[inside[b - 1]]))
            if best is None or run[1] - run[0] > best[1] - best[0]:
                best, ground_of_best = run, ground
    if not spans:
        raise ValueError(f"{path}: never armed (vehicle_status.arming_state is never {ARMING_STATE_ARMED})")
    if best is None or best[1] - best[0] < options.min_duration:
        longest = 0.0 if best is None else best[1] - best[0]
        raise ValueError(
            f"{path}: no flight: while armed the vehicle stays above {options.height_threshold:g} m over its height at "
            f"arming for at most {longest:.2f} s, less than min_duration = {options.min_duration:g} s"
        )
    return best, ground_of_best


def read_ulog(path: str | Path, options: ULogOptions = ULogOptions()) -> tuple[dict, dict, ULogCut]:
    """The flight of a ULog as log arrays on one clock, before the log checks.

    Returns:
        (arrays: key -> array as `FlightLog` holds them, labels: key -> "topic.fields" for
        messages, the `ULogCut`).

    Raises:
        ValueError: see the module docstring.
    """
    path = Path(path)
    topics = read_topics(path)
    missing = [TOPICS[key][0] for key in REQUIRED if TOPICS[key][0] not in topics]
    if missing:
        needed = sorted({TOPICS[k][0] for k in REQUIRED})
        raise ValueError(f"{path}: missing topic(s) {sorted(set(missing))}; a flight needs {needed}")
    if not any(TOPICS[key][0] in topics for key in COMMANDS):
        raise ValueError(f"{path}: missing topic: a command is needed, one of {[TOPICS[k][0] for k in COMMANDS]}")
    raw = {}
    for key in TOPICS:
        if key == "wind" and not options.read_wind:
            continue
        found = _field_array(topics, key, path)
        if found is not None:
            raw[key] = found

    t_pos, ned = raw["pos"]
    spans = armed_spans(topics, path)
    (start, stop), ground = airborne_span(t_pos, -ned[:, 2], spans, options, path)
    cut = ULogCut(
        log_span=(float(t_pos[0]), float(t_pos[-1])),
        armed_spans=tuple(spans),
        ground_height=ground,
        height_threshold=float(options.height_threshold),
        kept=(start, stop),
    )
    clock = even_clock(start, stop, options.rate)
    if "rotor_speeds" in raw:
        # ESCs without telemetry report 0 rpm: no rotor speeds then, rather than stopped rotors.
        t_esc, rpm = raw["rotor_speeds"]
        during = (t_esc >= start) & (t_esc <= stop)
        if not np.any(np.abs(rpm[during]) > 0):
            del raw["rotor_speeds"]
    labels = {key: f"{TOPICS[key][0]}.{'/'.join(TOPICS[key][1])}" for key in raw}

    # Quaternion norms on the logged rows the flight uses, before nlerp renormalises them.
    t_q, q = raw["quat"]
    used = np.flatnonzero((t_q >= start - options.max_gap) & (t_q <= stop + options.max_gap))
    norms = np.linalg.norm(q[used], axis=1)
    bad = np.abs(norms - 1.0) > QUATERNION_NORM_TOLERANCE
    if bad.any():
        row = int(used[np.flatnonzero(bad)[0]])
        raise ValueError(
            f"{path}: topic vehicle_attitude: row {row}: quaternion q = {q[row]} has norm "
            f"{float(np.linalg.norm(q[row]))!r}, not 1 within {QUATERNION_NORM_TOLERANCE}"
        )

    arrays = {"t": clock}
    for key, (t, values) in raw.items():
        what = f"topic {TOPICS[key][0]} ({', '.join(TOPICS[key][1])})"
        common = dict(max_gap=options.max_gap, source=str(path), what=what)
        if key == "quat":
            arrays[key] = interpolate_quaternion(t, values, clock, **common)
        elif key in HELD:
            arrays[key] = average_held(t, values, clock, **common)
        else:
            arrays[key] = interpolate_linear(t, values, clock, **common)

    tensor = {key: torch.from_numpy(np.ascontiguousarray(value)) for key, value in arrays.items()}
    out = {"t": arrays["t"]}
    out["pos"] = world_to_enu(tensor["pos"], "NED").numpy()
    out["vel"] = world_to_enu(tensor["vel"], "NED").numpy()
    out["quat"] = attitude_to_enu_flu(quaternion_to_xyzw(tensor["quat"], "wxyz"), "NED", "FRD").numpy()
    out["body_rates"] = body_to_flu(tensor["body_rates"], "FRD").numpy()
    if "motor_cmd" in tensor:
        out["motor_cmd"] = arrays["motor_cmd"]
    if "thrust_cmd" in tensor:
        out["thrust_cmd"] = -arrays["thrust_cmd"][:, 0]  # thrust along -z of FRD
    if "torque_cmd" in tensor:
        out["torque_cmd"] = body_to_flu(tensor["torque_cmd"], "FRD").numpy()
    if "hover_thrust" in tensor:
        out["hover_thrust"] = arrays["hover_thrust"][:, 0]
    if "rotor_speeds" in tensor:
        out["rotor_speeds"] = np.abs(arrays["rotor_speeds"]) * RPM
    if "wind" in tensor:
        north, east = arrays["wind"][:, 0], arrays["wind"][:, 1]
        out["wind"] = np.column_stack((east, north, np.zeros_like(east)))
    return out, labels, cut


def load_ulog(
    path: str | Path,
    options: ULogOptions = ULogOptions(),
    *,
    dt_tolerance: float = DT_TOLERANCE,
    quat_tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> FlightLog:
    """Read, cut, resample and check a ULog; see the module docstring.

    Returns:
        the flight, ``source = str(path)``, with the cut and the clock in ``provenance``.
    """
    if not isinstance(options, ULogOptions):
        raise ValueError(f"options: expected a ULogOptions, got {type(options).__name__}")
    path = Path(path)
    arrays, labels, cut = read_ulog(path, options)
    lines = cut.lines(path.name) + (
        f"resampled at {options.rate:g} Hz: {arrays['t'].shape[0]} samples; logged: {', '.join(sorted(labels))}",
    )
    labels = {key: f"{label} (resampled at {options.rate:g} Hz)" for key, label in labels.items()}
    return log_from_arrays(
        arrays, str(path), provenance=lines, labels=labels, dt_tolerance=dt_tolerance, quat_tolerance=quat_tolerance
    )
