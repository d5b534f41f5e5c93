"""A minimal PX4 ULog writer for the tests, from the documented format (docs.px4.io, "ULog File Format").

Written from the format's description, not from pyulog, so that a test which reads its
files with pyulog checks our reader against the format rather than against one library:

* file header, 16 bytes: the magic ``55 4c 6f 67 01 12 35``, the version (1, uint8) and the
  log's start time (uint64, microseconds);
* then messages, each ``uint16 msg_size`` (payload bytes), ``uint8 msg_type``, payload:
  - ``B`` flag bits (first, if present): compat[8], incompat[8], appended offsets uint64[3];
  - ``F`` format: ``"name:type field;type field;..."``, types ``uint64_t``, ``float``,
    ``uint8_t``, ``int32_t``, ..., arrays ``float[4] q``, or another format's name (nested);
  - ``I`` info and ``P`` parameter: ``uint8 key_len``, key ``"type name"``, the value's bytes;
  - ``A`` add logged message: ``uint8 multi_id``, ``uint16 msg_id``, the format's name;
  - ``D`` data: ``uint16 msg_id`` then the fields packed little-endian in format order, the
    first being ``uint64_t timestamp``;
  - ``L`` logged string: ``uint8 log_level``, ``uint64 timestamp``, the text.

Also `px4_topics`: a flight log in our frames as the PX4 topics a flight controller would log
(NED world, FRD body, w-first quaternions), with a disarmed span on the ground before and
after; it converts with scipy rotation matrices, independently of the reader's quaternion
algebra.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

MAGIC = b"\x55\x4c\x6f\x67\x01\x12\x35"
TYPES = {
    "uint64_t": "<u8", "int64_t": "<i8", "uint32_t": "<u4", "int32_t": "<i4", "uint16_t": "<u2",
    "int16_t": "<i2", "uint8_t": "u1", "int8_t": "i1", "float": "<f4", "double": "<f8", "bool": "u1",
}  # fmt: skip
STRUCT = {"uint64_t": "Q", "int32_t": "i", "float": "f", "uint8_t": "B"}


@dataclass
class Topic:
    """One logged message: its fields in order as (type, name) and the rows' values.

    ``values[name]`` is (N,) for a scalar field, (N, k) for ``type[k]``, and for a nested
    type ``sub[k]`` a dict of the sub-format's fields, each (N, k) (or (N,) without [k]).
    The first field must be ``("uint64_t", "timestamp")``.
    """

    name: str
    fields: list[tuple[str, str]]
    values: dict
    multi_id: int = 0


@dataclass
class ULogFile:
    """What to write: topics, nested formats, info and parameters."""

    topics: list[Topic]
    nested: dict[str, list[tuple[str, str]]] = field(default_factory=dict)
    info: dict[str, str] = field(default_factory=lambda: {"sys_name": "PX4", "ver_hw": "TEST_WRITER"})
    parameters: dict[str, float | int] = field(default_factory=dict)
    strings: list[tuple[int, str]] = field(default_factory=list)  # (timestamp us, text)
    start_us: int = 0


def _message(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _base(type_name: str) -> tuple[str, int]:
    if "[" in type_name:
        base, count = type_name[:-1].split("[")
        return base, int(count)
    return type_name, 0


def _dtype(fields: list[tuple[str, str]], nested: dict) -> np.dtype:
    parts = []
    for type_name, name in fields:
        base, count = _base(type_name)
        element = TYPES[base] if base in TYPES else _dtype(nested[base], nested)
        parts.append((name, element, (count,)) if count else (name, element))
    return np.dtype(parts)  # packed: numpy adds no padding without align=True


def _fill(row_array: np.ndarray, fields, values: dict, nested: dict) -> None:
    for type_name, name in fields:
        base, _ = _base(type_name)
        if base in TYPES:
            row_array[name] = np.asarray(values[name])
        else:
            _fill(row_array[name], nested[base], values[name], nested)


def _key_value(type_name: str, key: str, value) -> bytes:
    if type_name == "char":
        text = str(value).encode()
        key_text = f"char[{len(text)}] {key}".encode()
        return struct.pack("<B", len(key_text)) + key_text + text
    key_text = f"{type_name} {key}".encode()
    return struct.pack("<B", len(key_text)) + key_text + struct.pack("<" + STRUCT[type_name], value)


def write_ulog(path: str | Path, ulog: ULogFile) -> Path:
    """Write ``ulog`` as a ULog file; data messages interleaved in timestamp order, as a logger writes them."""
    path = Path(path)
    out = bytearray(MAGIC + struct.pack("<B", 1) + struct.pack("<Q", ulog.start_us))
    out += _message("B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
    for key, value in ulog.info.items():
        out += _message("I", _key_value("char", key, value))
    for name, sub_fields in ulog.nested.items():
        out += _message("F", (name + ":" + "".join(f"{t} {n};" for t, n in sub_fields)).encode())
    for topic in ulog.topics:
        assert topic.fields[0] == ("uint64_t", "timestamp"), topic.name
        out += _message("F", (topic.name + ":" + "".join(f"{t} {n};" for t, n in topic.fields)).encode())
    for key, value in ulog.parameters.items():
        out += _message("P", _key_value("int32_t" if isinstance(value, int) else "float", key, value))
    events = []
    for msg_id, topic in enumerate(ulog.topics):
        out += _message("A", struct.pack("<BH", topic.multi_id, msg_id) + topic.name.encode())
        dtype = _dtype(topic.fields, ulog.nested)
        rows = np.zeros(len(topic.values["timestamp"]), dtype=dtype)
        _fill(rows, topic.fields, topic.values, ulog.nested)
        item = dtype.itemsize
        payload = rows.tobytes()
        # Interleave by time, but keep each topic's rows in their given order (a logger writes
        # them as published, even if a timestamp goes backwards).
        keys = np.maximum.accumulate(np.asarray(topic.values["timestamp"], dtype=np.uint64))
        for i, stamp in enumerate(keys):
            events.append((int(stamp), msg_id, payload[i * item : (i + 1) * item]))
    for stamp, text in ulog.strings:
        events.append((int(stamp), -1, struct.pack("<BQ", ord("6"), int(stamp)) + text.encode()))
    events.sort(key=lambda e: (e[0], e[1]))  # stable: equal keys keep their topic order
    for _, msg_id, data in events:
        out += _message("L", data) if msg_id < 0 else _message("D", struct.pack("<H", msg_id) + data)
    path.write_bytes(bytes(out))
    return path


# ------------------------------------------------------------------ a flight as PX4 topics
P = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # ENU <-> NED (its own inverse)
D = np.diag([1.0, -1.0, -1.0])  # FLU <-> FRD


@dataclass
class FlightSignals:
    """A flight in our frames (ENU world, FLU body, scalar-last quaternions), numpy, SI.

    ``commands`` holds any of motor_cmd (N, 4), thrust_cmd (N,), torque_cmd (N, 3),
    hover_thrust (N,), rotor_speeds (N, 4) [rad/s], wind (N, 3).
    """

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray
    body_rates: np.ndarray
    commands: dict


def px4_topics(
    flight: FlightSignals,
    *,
    ground_before: float = 2.0,
    armed_before: float = 1.0,
    ground_after: float = 1.5,
    disarm_after: float = 0.5,
    ground_height: float = 0.0,
    t0_us: int = 5_000_000,
    firmware: str = "1.14",
    land_detector: bool = False,
    gyro_bias: float = 0.0,
) -> list[Topic]:
    """The PX4 topics of a flight with ground phases around it, every topic at the flight's samples.

    Timeline: on the ground (disarmed) for ``ground_before`` s, armed on the ground for the last
    ``armed_before`` of them, the flight's own samples, then on the ground armed for
    ``disarm_after`` s and disarmed after, ``ground_after`` s in all. On the ground the vehicle
    sits at ``ground_height`` [m, up], level, at rest, motors NaN while disarmed.

    ``firmware`` picks the topics as that PX4 version writes them (`FIRMWARE_LAYOUTS`); with
    ``land_detector``, vehicle_land_detected says landed outside the flight's own samples;
    ``gyro_bias`` [rad/s] is added to every axis of sensor_combined's gyro (a raw gyro, not
    corrected by the estimator's bias).
    """
    if firmware not in FIRMWARE_LAYOUTS:
        raise ValueError(f"firmware: expected one of {FIRMWARE_LAYOUTS}, got {firmware!r}")
    dt = float(np.median(np.diff(flight.t)))
    before = np.arange(round(ground_before / dt)) * dt
    after = np.arange(1, round(ground_after / dt) + 1) * dt
    flown = flight.t - flight.t[0]
    t = np.concatenate((before, ground_before + flown, ground_before + flown[-1] + after))
    n_b, n_f, n_a = before.size, flight.t.size, after.size
    stamps = (t0_us + np.round(t * 1e6)).astype(np.uint64)

    def ground_pad(values: np.ndarray, fill) -> np.ndarray:
        shape = values.shape[1:]
        return np.concatenate((np.full((n_b, *shape), fill, dtype=float), values,
                               np.full((n_a, *shape), fill, dtype=float)))

    ground_pos = np.zeros(3)
    ground_pos[2] = ground_height
    pos_enu = np.concatenate((np.tile(flight.pos[0] * [1, 1, 0] + ground_pos, (n_b, 1)), flight.pos,
                              np.tile(flight.pos[-1] * [1, 1, 0] + ground_pos, (n_a, 1))))
    vel_enu = ground_pad(flight.vel, 0.0)
    level = np.tile([0.0, 0.0, 0.0, 1.0], (1, 1))
    quat = np.concatenate((np.repeat(level, n_b, 0), flight.quat, np.repeat(level, n_a, 0)))
    rates = ground_pad(flight.body_rates, 0.0)

    # R_NED<-FRD = P R_ENU<-FLU D, with scipy's matrices (scalar-last quaternions in and out).
    matrices = Rotation.from_quat(quat).as_matrix()
    q_ned = Rotation.from_matrix(P @ matrices @ D).as_quat()  # x, y, z, w
    q_wxyz = np.column_stack((q_ned[:, 3], q_ned[:, :3]))

    armed_start = n_b - round(armed_before / dt)
    armed_stop = n_b + n_f + round(disarm_after / dt)
    armed = np.zeros(t.size, dtype=bool)
    armed[armed_start:armed_stop] = True

    f32 = np.float32
    topics = [
        Topic("vehicle_local_position",
              [("uint64_t", "timestamp"), ("float", "x"), ("float", "y"), ("float", "z"),
               ("float", "vx"), ("float", "vy"), ("float", "vz"), ("bool", "xy_valid")],
              {"timestamp": stamps, **{k: (pos_enu @ P.T)[:, i].astype(f32) for i, k in enumerate("xyz")},
               **{k: (vel_enu @ P.T)[:, i].astype(f32) for i, k in enumerate(("vx", "vy", "vz"))},
               "xy_valid": np.ones(t.size, np.uint8)}),
        Topic("vehicle_attitude", [("uint64_t", "timestamp"), ("float[4]", "q"), ("uint8_t", "quat_reset_counter")],
              {"timestamp": stamps, "q": q_wxyz.astype(f32), "quat_reset_counter": np.zeros(t.size, np.uint8)}),
        Topic("vehicle_angular_velocity", [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                                           ("float[3]", "xyz")],
              {"timestamp": stamps, "timestamp_sample": stamps, "xyz": (rates @ D.T).astype(f32)}),
    ]
    # vehicle_status at the samples where the armed state changes and at 2 Hz otherwise.
    status_rows = np.unique(np.concatenate((np.arange(0, t.size, max(1, round(0.5 / dt))),
                                            [armed_start, armed_stop])))
    status_rows = status_rows[status_rows < t.size]
    topics.append(Topic("vehicle_status", [("uint64_t", "timestamp"), ("uint8_t", "arming_state"),
                                           ("uint8_t", "nav_state")],
                        {"timestamp": stamps[status_rows],
                         "arming_state": np.where(armed[status_rows], 2, 1).astype(np.uint8),
                         "nav_state": np.zeros(status_rows.size, np.uint8)}))
    commands = flight.commands
    if "motor_cmd" in commands:
        control = np.full((t.size, 12), np.nan)
        control[:, :4] = ground_pad(commands["motor_cmd"], 0.0)
        control[~armed, :4] = np.nan  # PX4 writes NaN while disarmed
        topics.append(Topic("actuator_motors", [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                                                ("uint16_t", "reversible_flags"), ("float[12]", "control")],
                            {"timestamp": stamps, "timestamp_sample": stamps,
                             "reversible_flags": np.zeros(t.size, np.uint16), "control": control.astype(f32)}))
    if "thrust_cmd" in commands:
        xyz = np.zeros((t.size, 3))
        xyz[:, 2] = -ground_pad(commands["thrust_cmd"], 0.0)
        topics.append(Topic("vehicle_thrust_setpoint", [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                                                        ("float[3]", "xyz")],
                            {"timestamp": stamps, "timestamp_sample": stamps, "xyz": xyz.astype(f32)}))
    if "torque_cmd" in commands:
        torque = ground_pad(commands["torque_cmd"], 0.0) @ D.T
        topics.append(Topic("vehicle_torque_setpoint", [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                                                        ("float[3]", "xyz")],
                            {"timestamp": stamps, "timestamp_sample": stamps, "xyz": torque.astype(f32)}))
    if "hover_thrust" in commands:
        hover = ground_pad(commands["hover_thrust"], float(commands["hover_thrust"][0]))
        topics.append(Topic("hover_thrust_estimate", [("uint64_t", "timestamp"), ("float", "hover_thrust"),
                                                      ("bool", "valid")],
                            {"timestamp": stamps, "hover_thrust": hover.astype(f32),
                             "valid": np.ones(t.size, np.uint8)}))
    if "rotor_speeds" in commands:
        rpm = ground_pad(commands["rotor_speeds"], 0.0) * 60.0 / (2.0 * np.pi)
        topics.append(Topic("esc_status", [("uint64_t", "timestamp"), ("uint8_t", "esc_count"),
                                           ("esc_report[4]", "esc")],
                            {"timestamp": stamps, "esc_count": np.full(t.size, 4, np.uint8),
                             "esc": {"esc_rpm": np.round(rpm).astype(np.int32),
                                     "esc_voltage": np.full((t.size, 4), 16.0, f32)}}))
    if "wind" in commands:
        wind = ground_pad(commands["wind"], 0.0)
        topics.append(Topic("wind", [("uint64_t", "timestamp"), ("float", "windspeed_north"),
                                     ("float", "windspeed_east")],
                            {"timestamp": stamps, "windspeed_north": wind[:, 1].astype(f32),
                             "windspeed_east": wind[:, 0].astype(f32)}))
    if land_detector:
        flying = np.zeros(t.size, dtype=bool)
        flying[n_b:n_b + n_f] = True
        rows = np.unique(np.concatenate((status_rows, [n_b, n_b + n_f])))
        rows = rows[rows < t.size]
        topics.append(Topic("vehicle_land_detected", [("uint64_t", "timestamp"), ("bool", "landed"),
                                                      ("bool", "maybe_landed")],
                            {"timestamp": stamps[rows], "landed": (~flying[rows]).astype(np.uint8),
                             "maybe_landed": (~flying[rows]).astype(np.uint8)}))
    if firmware != "1.14":
        topics = older_layout(topics, firmware, status_rows, armed, gyro_bias)
    return topics


# ------------------------------------------------------------------ older firmware
FIRMWARE_LAYOUTS = ("1.14", "1.11", "1.9")
PWM_MIN, PWM_MAX, PWM_DISARMED = 1000.0, 2000.0, 900.0  # us, PX4's defaults (PWM_MAIN_MIN, _MAX, _DISARM)


def older_layout(topics: list[Topic], firmware: str, status_rows: np.ndarray, armed: np.ndarray,
                 gyro_bias: float = 0.0) -> list[Topic]:
    """The 1.14 topics of `px4_topics` as PX4 1.11 (or 1.9) writes the same flight.

    Before 1.14 there is no actuator_motors, vehicle_thrust_setpoint or vehicle_torque_setpoint:
    the mixer's outputs are PWM pulses in actuator_outputs (``PWM_MIN + (PWM_MAX - PWM_MIN) c``
    while armed, ``PWM_DISARMED`` otherwise), and the normalised torques and thrust are
    actuator_controls_0's control[0..2] (FRD) and control[3] (>= 0). The wind estimate is
    wind_estimate. 1.11 logs body rates in sensor_combined's gyro_rad (no vehicle_angular_velocity
    in this layout), 1.9 in vehicle_attitude (rollspeed, pitchspeed, yawspeed) as well; both
    log actuator_armed beside vehicle_status.
    """
    by_name = {topic.name: topic for topic in topics}
    f32 = np.float32
    out = [topic for topic in topics if topic.name not in (
        "actuator_motors", "vehicle_thrust_setpoint", "vehicle_torque_setpoint", "vehicle_angular_velocity",
        "vehicle_attitude", "wind")]
    stamps = by_name["vehicle_attitude"].values["timestamp"]
    n = stamps.size
    rates = by_name["vehicle_angular_velocity"].values["xyz"].astype(float)  # FRD

    attitude_fields = [("uint64_t", "timestamp"), ("float[4]", "q"), ("float[4]", "delta_q_reset"),
                       ("uint8_t", "quat_reset_counter")]
    attitude = {"timestamp": stamps, "q": by_name["vehicle_attitude"].values["q"],
                "delta_q_reset": np.tile(np.array([1.0, 0.0, 0.0, 0.0], f32), (n, 1)),
                "quat_reset_counter": np.zeros(n, np.uint8)}
    if firmware == "1.9":
        attitude_fields[1:1] = [("float", "rollspeed"), ("float", "pitchspeed"), ("float", "yawspeed")]
        attitude.update(rollspeed=rates[:, 0].astype(f32), pitchspeed=rates[:, 1].astype(f32),
                        yawspeed=rates[:, 2].astype(f32))
    out.append(Topic("vehicle_attitude", attitude_fields, attitude))
    accel = np.tile(np.array([0.0, 0.0, -9.81], f32), (n, 1))
    out.append(Topic("sensor_combined",
                     [("uint64_t", "timestamp"), ("float[3]", "gyro_rad"), ("uint32_t", "gyro_integral_dt"),
                      ("int32_t", "accelerometer_timestamp_relative"), ("float[3]", "accelerometer_m_s2"),
                      ("uint32_t", "accelerometer_integral_dt"), ("uint8_t", "accelerometer_clipping")],
                     {"timestamp": stamps, "gyro_rad": (rates + gyro_bias).astype(f32),
                      "gyro_integral_dt": np.full(n, 4000, np.uint32),
                      "accelerometer_timestamp_relative": np.zeros(n, np.int32), "accelerometer_m_s2": accel,
                      "accelerometer_integral_dt": np.full(n, 4000, np.uint32),
                      "accelerometer_clipping": np.zeros(n, np.uint8)}))
    if "actuator_motors" in by_name:
        control = by_name["actuator_motors"].values["control"][:, :4].astype(float)
        output = np.zeros((n, 16))
        output[:, :8] = PWM_DISARMED
        output[:, :4] = np.where(np.isfinite(control), PWM_MIN + (PWM_MAX - PWM_MIN) * control, PWM_DISARMED)
        out.append(Topic("actuator_outputs", [("uint64_t", "timestamp"), ("uint32_t", "noutputs"),
                                              ("float[16]", "output")],
                         {"timestamp": stamps, "noutputs": np.full(n, 8, np.uint32), "output": output.astype(f32)}))
    if "vehicle_thrust_setpoint" in by_name or "vehicle_torque_setpoint" in by_name:
        control = np.zeros((n, 8))
        if "vehicle_thrust_setpoint" in by_name:
            control[:, 3] = -by_name["vehicle_thrust_setpoint"].values["xyz"][:, 2]
        if "vehicle_torque_setpoint" in by_name:
            control[:, :3] = by_name["vehicle_torque_setpoint"].values["xyz"]
        out.append(Topic("actuator_controls_0", [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
                                                 ("float[8]", "control")],
                         {"timestamp": stamps, "timestamp_sample": stamps, "control": control.astype(f32)}))
    if "wind" in by_name:
        wind = by_name["wind"].values
        zeros = np.zeros(n, f32)
        out.append(Topic("wind_estimate", [("uint64_t", "timestamp"), ("float", "windspeed_north"),
                                           ("float", "windspeed_east"), ("float", "variance_north"),
                                           ("float", "variance_east")],
                         {"timestamp": stamps, "windspeed_north": wind["windspeed_north"],
                          "windspeed_east": wind["windspeed_east"], "variance_north": zeros, "variance_east": zeros}))
    out.append(Topic("actuator_armed", [("uint64_t", "timestamp"), ("uint64_t", "armed_time_ms"), ("bool", "armed"),
                                        ("bool", "prearmed"), ("bool", "ready_to_arm"), ("bool", "lockdown")],
                     {"timestamp": stamps[status_rows], "armed_time_ms": np.zeros(status_rows.size, np.uint64),
                      "armed": armed[status_rows].astype(np.uint8), "prearmed": np.zeros(status_rows.size, np.uint8),
                      "ready_to_arm": np.ones(status_rows.size, np.uint8),
                      "lockdown": np.zeros(status_rows.size, np.uint8)}))
    return out


ESC_REPORT = [("int32_t", "esc_rpm"), ("float", "esc_voltage")]


def write_flight_ulog(path: str | Path, flight: FlightSignals, **timeline) -> Path:
    """`px4_topics` of a flight written as a ULog (with the nested esc_report format)."""
    return write_ulog(path, ULogFile(topics=px4_topics(flight, **timeline), nested={"esc_report": ESC_REPORT},
                                     parameters={"MPC_THR_HOVER": 0.5, "SYS_AUTOSTART": 4001},
                                     strings=[(5_000_000, "[logger] started")]))
