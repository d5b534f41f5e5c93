"""PX4 ULog flight logs as `FlightLog`s (the optional extra ``torch-gtddp[px4]``, pyulog).

Each quantity has an ordered list of sources, newest firmware first (`SOURCES`); the first
whose topic is logged (instance 0) with all its fields is read. Fields as PX4 names them:

    quantity      topic (firmware that writes it)           fields                       becomes
    position      vehicle_local_position (all)              x, y, z (NED)                pos (ENU)
    velocity      vehicle_local_position (all)              vx, vy, vz (NED)             vel (ENU)
    attitude      vehicle_attitude (all)                    q[0..3] (w first, FRD->NED)  quat (ENU <- FLU, x y z w)
    body rates    vehicle_angular_velocity (1.10 on)        xyz[0..2] (FRD)              body_rates (FLU)
                  vehicle_attitude (1.9 and before)         rollspeed, pitchspeed, yawspeed (FRD)
                  sensor_combined (all)                     gyro_rad[0..2] (FRD)
    motors        actuator_motors (1.14 on; 1.13 with CA)   control[0..3] (NaN disarmed) motor_cmd, normalised
                  actuator_outputs (all)                    output[0..3] (PWM)           motor_pwm [us]
    thrust        vehicle_thrust_setpoint (1.14 on; 1.13 CA) xyz[2] (FRD, <= 0)          thrust_cmd = -xyz[2]
                  actuator_controls_0 (before 1.14)         control[3] (>= 0)            thrust_cmd = control[3]
    torque        vehicle_torque_setpoint (1.14 on; 1.13 CA) xyz[0..2] (FRD)             torque_cmd (FLU)
                  actuator_controls_0 (before 1.14)         control[0..2] (FRD)          torque_cmd (FLU)
    hover thrust  hover_thrust_estimate (1.11 on)           hover_thrust                 hover_thrust
    rotor speeds  esc_status (all)                          esc[0..3].esc_rpm            rotor_speeds [rad/s]
    wind          wind (1.13 on)                            windspeed_north, _east       wind (ENU, no vertical)
                  wind_estimate (before 1.13)               windspeed_north, _east       wind (ENU, no vertical)

"CA": PX4 1.13 with control allocation enabled (``SYS_CTRL_ALLOC = 1``); 1.14 removed
actuator_controls. actuator_outputs is read as PWM pulses [us], as PX4 writes it for PWM
outputs (a DShot output's values are not pulses: such a log needs actuator_motors). ESCs
without RPM telemetry report 0 rpm: no rotor speeds then.

The armed state comes from vehicle_status.arming_state (2 = armed) or actuator_armed.armed.
Position, velocity, attitude and body rates are required, and one of the motors and the
thrust (the commands). Torque, hover thrust, rotor speeds and wind are optional: each is
used where its samples cover the flight kept, and otherwise left out with a note in
``FlightLog.provenance`` (a topic that starts after the flight does, ends before it, or has
a gap longer than ``max_gap`` inside it), never refused. ULog timestamps are microseconds
since boot; the log's times stay seconds since boot.

What matters most is refused first: a file that is not a ULog; no armed state logged; a log
never armed; a log with no airborne span; then a missing topic or field. A bench log that
was never armed is refused as such whatever else it lacks.

The cut. PX4 logs from boot or from arming, with the vehicle on the ground at both ends. The
reader keeps, of each armed span, the samples where the height above the ground (the
height at arming, from vehicle_local_position) exceeds ``height_threshold``: take-off and
landing are cut with the disarmed spans. The longest such airborne span is the flight; none
of ``min_duration`` is "no airborne span". A log without vehicle_local_position but with
vehicle_land_detected whose ``landed`` never clears while armed is refused for no airborne
span too, before its missing topics. What was cut is reported in ``FlightLog.provenance``
(and by `read_ulog` as a `ULogCut`).

Every topic is then resampled onto one even clock at ``rate`` (`training.resample`: states
interpolated, commands averaged over each sample interval), and a NaN span or a gap longer
than ``max_gap`` inside the flight in a required topic or a command is refused, naming the
file, the topic and field, the row and the time. A non-monotonic timestamp and a quaternion
that is not unit are refused by name too.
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


@dataclass(frozen=True)
class Source:
    """One place a quantity is logged.

    Attributes:
        topic: the ULog message name (instance 0).
        fields: its fields, in the order of the vector's entries.
        key: the `FlightLog` key the values become.
        firmware: which PX4 firmware writes it (for the docs and messages).
        scale: the factor into the key's sign convention (thrust along -z of FRD is negative).
    """

    topic: str
    fields: tuple[str, ...]
    key: str
    firmware: str
    scale: float = 1.0

    @property
    def label(self) -> str:
        return f"{self.topic}.{'/'.join(self.fields)}"


def _indexed(name: str, count: int) -> tuple[str, ...]:
    return tuple(f"{name}[{i}]" for i in range(count))


# Per quantity, newest firmware first: the first logged with all its fields is read.
SOURCES: dict[str, tuple[Source, ...]] = {
    "pos": (Source("vehicle_local_position", ("x", "y", "z"), "pos", "all"),),
    "vel": (Source("vehicle_local_position", ("vx", "vy", "vz"), "vel", "all"),),
    "quat": (Source("vehicle_attitude", _indexed("q", 4), "quat", "all"),),
    "body_rates": (
        Source("vehicle_angular_velocity", _indexed("xyz", 3), "body_rates", "1.10 and later"),
        Source("vehicle_attitude", ("rollspeed", "pitchspeed", "yawspeed"), "body_rates", "1.9 and before"),
        Source("sensor_combined", _indexed("gyro_rad", 3), "body_rates", "all"),
    ),
    "motors": (
        Source("actuator_motors", _indexed("control", 4), "motor_cmd", "1.14 and later (1.13 with control allocation)"),
        Source("actuator_outputs", _indexed("output", 4), "motor_pwm", "all; PWM in us"),
    ),
    "thrust": (
        Source("vehicle_thrust_setpoint", ("xyz[2]",), "thrust_cmd", "1.14 and later (1.13 with control allocation)",
               scale=-1.0),
        Source("actuator_controls_0", ("control[3]",), "thrust_cmd", "before 1.14"),
    ),
    "torque": (
        Source("vehicle_torque_setpoint", _indexed("xyz", 3), "torque_cmd",
               "1.14 and later (1.13 with control allocation)"),
        Source("actuator_controls_0", _indexed("control", 3), "torque_cmd", "before 1.14"),
    ),
    "hover_thrust": (Source("hover_thrust_estimate", ("hover_thrust",), "hover_thrust", "1.11 and later"),),
    "rotor_speeds": (Source("esc_status", tuple(f"esc[{i}].esc_rpm" for i in range(4)), "rotor_speeds", "all"),),
    "wind": (
        Source("wind", ("windspeed_north", "windspeed_east"), "wind", "1.13 and later"),
        Source("wind_estimate", ("windspeed_north", "windspeed_east"), "wind", "before 1.13"),
    ),
}
REQUIRED = ("pos", "vel", "quat", "body_rates")
COMMANDS = ("motors", "thrust")
OPTIONAL = ("torque", "hover_thrust", "rotor_speeds", "wind")
ARMED_TOPICS = (("vehicle_status", "arming_state"), ("actuator_armed", "armed"))
LAND_DETECTOR = ("vehicle_land_detected", "landed")
HELD = ("motor_cmd", "motor_pwm", "thrust_cmd", "torque_cmd", "hover_thrust")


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
    names = {source.topic for sources in SOURCES.values() for source in sources}
    names |= {topic for topic, _ in ARMED_TOPICS} | {LAND_DETECTOR[0]}
    try:
        # pyulog prints its corruption warnings; they become our message below instead.
        with contextlib.redirect_stdout(io.StringIO()):
            ulog = ULog(str(path), message_name_filter_list=sorted(names))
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


def choose_source(topics: dict, quantity: str) -> Source | None:
    """The first of the quantity's `SOURCES` logged with all its fields, or None."""
    for source in SOURCES[quantity]:
        data = topics.get(source.topic)
        if data is not None and all(f in data for f in source.fields):
            return source
    return None


def _why_none(topics: dict, quantity: str) -> str:
    """Why no source of a quantity was taken: each topic not logged, or logged without its fields."""
    parts = []
    for source in SOURCES[quantity]:
        data = topics.get(source.topic)
        if data is None:
            parts.append(f"{source.topic} ({source.firmware}): not logged")
        else:
            missing = [f for f in source.fields if f not in data]
            parts.append(f"{source.topic} ({source.firmware}): lacks field(s) {missing} (has {sorted(data)[:12]})")
    return "; ".join(parts)


def _source_array(topics: dict, source: Source, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t (N,), values (N, d)) of a source, in the key's sign convention."""
    data = topics[source.topic]
    t = data["timestamp"]
    check_increasing(t, str(path), f"topic {source.topic}")
    return t, source.scale * np.column_stack([data[f].astype(np.float64) for f in source.fields])


def log_end(topics: dict) -> float:
    """The last sample time [s] of the position topic, else of any topic read."""
    position = topics.get(SOURCES["pos"][0].topic)
    if position is not None and position["timestamp"].size:
        return float(position["timestamp"][-1])
    return max(float(data["timestamp"][-1]) for data in topics.values() if data["timestamp"].size)


def _spans_of(t: np.ndarray, on: np.ndarray, end: float) -> list[tuple[float, float]]:
    """(start, end) spans where a state held between messages at ``t`` is on; the last ends at ``end``."""
    spans, start = [], None
    for time, value in zip(t, on):
        if value and start is None:
            start = float(time)
        elif not value and start is not None:
            spans.append((start, float(time)))
            start = None
    if start is not None:
        spans.append((start, max(end, start)))
    return spans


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
            return _spans_of(t, armed, log_end(topics))
    raise ValueError(
        f"{path}: missing topic vehicle_status (or actuator_armed): the armed state is needed to cut "
        "disarmed spans"
    )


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
    if best is None or best[1] - best[0] < options.min_duration:
        longest = 0.0 if best is None else best[1] - best[0]
        raise ValueError(
            f"{path}: no airborne span (no flight): while armed the vehicle stays above {options.height_threshold:g} m "
            f"over its height at arming (vehicle_local_position) for at most {longest:.2f} s, less than "
            f"min_duration = {options.min_duration:g} s (--height-threshold sets the height)"
        )
    return best, ground_of_best


def check_lands_detected_airborne(topics: dict, spans: list[tuple[float, float]], path: Path) -> None:
    """Without a position topic, refuse a log whose land detector says landed throughout every armed span."""
    topic, field = LAND_DETECTOR
    data = topics.get(topic)
    if data is None or field not in data or data["timestamp"].size == 0:
        return
    t, landed = data["timestamp"], data[field].astype(np.int64) != 0
    flying = _spans_of(t, ~landed, log_end(topics))
    if not any(a < end and b > start for a, b in flying for start, end in spans):
        raise ValueError(f"{path}: no airborne span (no flight): {topic}.{field} stays true while armed")


def _check_quaternion_norms(t: np.ndarray, q: np.ndarray, start: float, stop: float, max_gap: float, path) -> None:
    """Norms of the logged rows the flight uses, before nlerp renormalises them."""
    used = np.flatnonzero((t >= start - max_gap) & (t <= stop + max_gap))
    norms = np.linalg.norm(q[used], axis=1)
    bad = np.abs(norms - 1.0) > QUATERNION_NORM_TOLERANCE
    if bad.any():
        row = int(used[np.flatnonzero(bad)[0]])
        raise ValueError(
            f"{path}: topic vehicle_attitude: row {row}: quaternion q = {q[row]} has norm "
            f"{float(np.linalg.norm(q[row]))!r}, not 1 within {QUATERNION_NORM_TOLERANCE}"
        )


def _resample(key: str, t: np.ndarray, values: np.ndarray, clock: np.ndarray, **common) -> np.ndarray:
    if key == "quat":
        return interpolate_quaternion(t, values, clock, **common)
    if key in HELD:
        return average_held(t, values, clock, **common)
    return interpolate_linear(t, values, clock, **common)


def _to_our_frames(key: str, values: np.ndarray) -> np.ndarray:
    """A key's resampled values (M, d) from PX4's frames and units into ours (`FlightLog`'s)."""
    tensor = torch.from_numpy(np.ascontiguousarray(values))
    if key in ("pos", "vel"):
        return world_to_enu(tensor, "NED").numpy()
    if key == "quat":
        return attitude_to_enu_flu(quaternion_to_xyzw(tensor, "wxyz"), "NED", "FRD").numpy()
    if key in ("body_rates", "torque_cmd"):
        return body_to_flu(tensor, "FRD").numpy()
    if key in ("thrust_cmd", "hover_thrust"):
        return values[:, 0]
    if key == "rotor_speeds":
        return np.abs(values) * RPM
    if key == "wind":
        north, east = values[:, 0], values[:, 1]
        return np.column_stack((east, north, np.zeros_like(east)))
    return values


def _required_sources(topics: dict, path: Path) -> dict[str, Source]:
    """The source of every required quantity and of each command logged.

    Raises:
        ValueError: a required quantity or every command without a source, naming what was looked for.
    """
    chosen, missing, reasons = {}, [], []
    for quantity in REQUIRED:
        source = choose_source(topics, quantity)
        if source is not None:
            chosen[quantity] = source
            continue
        sources = SOURCES[quantity]
        if len(sources) == 1 and sources[0].topic in topics:
            data = topics[sources[0].topic]
            lacking = [f for f in sources[0].fields if f not in data]
            raise ValueError(f"{path}: topic {sources[0].topic} lacks field(s) {lacking} (has {sorted(data)[:12]})")
        missing.append(sources[0].topic)
        if len(sources) > 1:
            reasons.append(f"{quantity.replace('_', ' ')}: one of {_why_none(topics, quantity)}")
    if missing:
        needed = sorted({SOURCES[k][0].topic for k in REQUIRED})
        detail = f" ({'; '.join(reasons)})" if reasons else ""
        raise ValueError(f"{path}: missing topic(s) {sorted(set(missing))}; a flight needs {needed}{detail}")
    for quantity in COMMANDS:
        source = choose_source(topics, quantity)
        if source is not None:
            chosen[quantity] = source
    if not any(quantity in chosen for quantity in COMMANDS):
        names = [source.topic for quantity in COMMANDS for source in SOURCES[quantity]]
        detail = "; ".join(_why_none(topics, quantity) for quantity in COMMANDS)
        raise ValueError(f"{path}: missing topic: a command is needed, one of {names} ({detail})")
    return chosen


def read_ulog(path: str | Path, options: ULogOptions = ULogOptions()) -> tuple[dict, dict, ULogCut, tuple[str, ...]]:
    """The flight of a ULog as log arrays on one clock, before the log checks.

    Returns:
        (arrays: key -> array as `FlightLog` holds them, labels: key -> "topic.fields" for
        messages, the `ULogCut`, notes: which quantities came from an older firmware's topics
        and one per optional quantity logged but left out, and why).

    Raises:
        ValueError: see the module docstring.
    """
    path = Path(path)
    topics = read_topics(path)
    # What matters most first: never armed, then never airborne, then what is missing.
    spans = armed_spans(topics, path)
    if not spans:
        raise ValueError(f"{path}: never armed (vehicle_status.arming_state is never {ARMING_STATE_ARMED}, or "
                         "actuator_armed.armed never set)")
    position = choose_source(topics, "pos")
    if position is None:
        check_lands_detected_airborne(topics, spans, path)
    else:
        t_pos, ned = _source_array(topics, position, path)
        (start, stop), ground = airborne_span(t_pos, -ned[:, 2], spans, options, path)
    chosen = _required_sources(topics, path)

    cut = ULogCut(
        log_span=(float(t_pos[0]), float(t_pos[-1])),
        armed_spans=tuple(spans),
        ground_height=ground,
        height_threshold=float(options.height_threshold),
        kept=(start, stop),
    )
    clock = even_clock(start, stop, options.rate)
    notes = []
    for quantity in OPTIONAL:
        source = choose_source(topics, quantity)
        if source is None or (quantity == "wind" and not options.read_wind):
            continue
        t, values = _source_array(topics, source, path)
        if quantity == "rotor_speeds":
            # ESCs without telemetry report 0 rpm: no rotor speeds then, rather than stopped rotors.
            during = (t >= start) & (t <= stop)
            if not np.any(np.abs(values[during]) > 0):
                continue
        what = f"topic {source.topic} ({', '.join(source.fields)})"
        try:
            _resample(source.key, t, values, clock, max_gap=options.max_gap, source=str(path), what=what)
        except ValueError as error:
            notes.append(f"{error}: {source.topic} is optional, left out of this flight")
            continue
        chosen[quantity] = source

    raw = {source.key: _source_array(topics, source, path) for source in chosen.values()}
    _check_quaternion_norms(*raw["quat"], start, stop, options.max_gap, path)
    out = {"t": clock}
    for source in chosen.values():
        t, values = raw[source.key]
        what = f"topic {source.topic} ({', '.join(source.fields)})"
        moved = _resample(source.key, t, values, clock, max_gap=options.max_gap, source=str(path), what=what)
        out[source.key] = _to_our_frames(source.key, moved)
    labels = {source.key: source.label for source in chosen.values()}
    older = [f"{quantity.replace('_', ' ')} from {source.label} ({source.firmware})"
             for quantity, source in chosen.items() if source != SOURCES[quantity][0]]
    if older:
        notes.insert(0, f"read from older firmware's topics: {'; '.join(older)}")
    return out, labels, cut, tuple(notes)


def load_ulog(
    path: str | Path,
    options: ULogOptions = ULogOptions(),
    *,
    dt_tolerance: float = DT_TOLERANCE,
    quat_tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> FlightLog:
    """Read, cut, resample and check a ULog; see the module docstring.

    Returns:
        the flight, ``source = str(path)``, with the cut, the clock, the older firmware's
        topics read and any optional topic left out in ``provenance``.
    """
    if not isinstance(options, ULogOptions):
        raise ValueError(f"options: expected a ULogOptions, got {type(options).__name__}")
    path = Path(path)
    arrays, labels, cut, notes = read_ulog(path, options)
    lines = cut.lines(path.name) + (
        f"resampled at {options.rate:g} Hz: {arrays['t'].shape[0]} samples; logged: {', '.join(sorted(labels))}",
    ) + notes
    labels = {key: f"{label} (resampled at {options.rate:g} Hz)" for key, label in labels.items()}
    return log_from_arrays(
        arrays, str(path), provenance=lines, labels=labels, dt_tolerance=dt_tolerance, quat_tolerance=quat_tolerance
    )
