"""Users' own logs: PX4 ULogs written by the tests, mapped CSVs, refusals by name, the thrust map.

The references are independent of the readers: the ULogs come from `ulog_writer` (the
documented format, converted with scipy rotation matrices), the CSVs are written by hand in
NED/FRD with w-first quaternions and other units, and the thrust map's data follow a known
map exactly.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from ulog_writer import ESC_REPORT, D, FlightSignals, P, Topic, ULogFile, px4_topics, write_flight_ulog, write_ulog

from torch_gtddp.training.csv_logs import load_mapped_csv
from torch_gtddp.training.logs import load_log, split_into_segments
from torch_gtddp.training.thrust_map import identify_thrust_map
from torch_gtddp.training.ulog import ULogOptions
from torch_gtddp.training.units import unit_factor
from torch_gtddp.training.vehicle_description import VehicleDescription, read_vehicle_description

W_MAX = 1500.0  # rad/s, the hummingbird's top rotor speed: motor command = w_cmd / W_MAX


def smooth_flight(duration: float = 3.0, dt: float = 0.01, seed: int = 0) -> FlightSignals:
    """A known motion in our frames: sinusoidal position (velocity its derivative), attitude
    through several yaw turns, smooth body rates, per-motor and collective commands, rotor
    speeds and wind."""
    rng = np.random.default_rng(seed)
    t = np.arange(round(duration / dt) + 1) * dt
    w = rng.uniform(0.5, 1.5, 3)
    pos = np.column_stack((np.sin(w[0] * t), np.cos(w[1] * t), 1.5 + 0.3 * np.sin(w[2] * t)))
    vel = np.column_stack((w[0] * np.cos(w[0] * t), -w[1] * np.sin(w[1] * t), 0.3 * w[2] * np.cos(w[2] * t)))
    euler_zxy = np.column_stack((3.0 * t, 0.2 * np.sin(2 * t), 0.15 * np.cos(3 * t)))  # yaw, roll, pitch
    quat = Rotation.from_euler("ZXY", euler_zxy).as_quat()
    rates = np.column_stack((0.5 * np.sin(t), np.cos(2 * t), 3.0 + 0.1 * t))
    motor = 0.32 + 0.05 * np.sin(np.outer(t, [1.0, 1.3, 1.7, 2.1]))
    commands = {
        "motor_cmd": motor,
        "thrust_cmd": (motor**2).mean(-1),
        "rotor_speeds": W_MAX * motor,
        "wind": np.column_stack((2.0 + 0.1 * t, -1.0 + 0.0 * t, 0.0 * t)),  # PX4 estimates no vertical wind
    }
    return FlightSignals(t, pos, vel, quat, rates, commands)


def assert_same_attitude(quat_a: np.ndarray, quat_b: np.ndarray, atol: float) -> None:
    """q and -q are one attitude: compare |q_a . q_b| with 1."""
    assert np.abs(np.abs(np.einsum("ij,ij->i", quat_a, quat_b)) - 1.0).max() < atol


# ----------------------------------------------------------------------- ULog
def test_ulog_loads_to_the_flights_own_states_and_cuts_disarmed_take_off_and_landing(tmp_path):
    flight = smooth_flight()
    path = write_flight_ulog(tmp_path / "flight.ulg", flight, ground_height=0.4)
    log = load_log(path, rate=100.0)
    # The clock starts at the first airborne sample: 5 s of boot time plus 2 s on the ground.
    assert log.t[0].item() == pytest.approx(7.0, abs=1e-9) and log.num_samples == flight.t.size
    assert log.duration == pytest.approx(flight.t[-1], abs=1e-9)
    # Frames, units and quaternion order: the same states as the flight's own (float32 in the file).
    for name, ours in (("pos", flight.pos), ("vel", flight.vel), ("body_rates", flight.body_rates)):
        np.testing.assert_allclose(getattr(log, name).numpy(), ours, atol=5e-6, err_msg=name)
    assert_same_attitude(log.quat.numpy(), flight.quat, atol=1e-6)
    np.testing.assert_allclose(log.wind.numpy(), flight.commands["wind"], atol=5e-6)
    np.testing.assert_allclose(log.rotor_speeds.numpy(), flight.commands["rotor_speeds"], atol=0.06)  # whole rpm
    # Commands are held between messages and averaged over each sample interval:
    # (c_k-1 + c_k) / 2 inside the flight.
    held = 0.5 * (flight.commands["motor_cmd"][1:] + flight.commands["motor_cmd"][:-1])
    np.testing.assert_allclose(log.motor_cmd.numpy()[1:], held, atol=1e-6)
    held = 0.5 * (flight.commands["thrust_cmd"][1:] + flight.commands["thrust_cmd"][:-1])
    np.testing.assert_allclose(log.thrust_cmd.numpy()[1:], held, atol=1e-6)
    text = "\n".join(log.provenance)
    assert "armed 6.00-10.51 s" in text and "kept 7.00-10.00 s" in text and "take-off 1.00 s" in text


def test_ulog_resampled_at_a_lower_rate_keeps_the_states_of_its_samples(tmp_path):
    flight = smooth_flight()
    log = load_log(write_flight_ulog(tmp_path / "flight.ulg", flight), rate=50.0)
    assert log.dt == pytest.approx(0.02, rel=1e-9) and log.num_samples == 151
    np.testing.assert_allclose(log.pos.numpy(), flight.pos[::2], atol=5e-6)
    assert_same_attitude(log.quat.numpy(), flight.quat[::2], atol=1e-6)
    # The 100 Hz command averaged over each 20 ms interval [t_k - 10 ms, t_k + 10 ms).
    c = flight.commands["motor_cmd"]
    np.testing.assert_allclose(log.motor_cmd.numpy()[1:-1], 0.5 * (c[1:-2:2] + c[2:-1:2]), atol=1e-6)


def _topics_with(change, flight=None):
    topics = px4_topics(flight or smooth_flight())
    by_name = {t.name: t for t in topics}
    change(by_name)
    return [t for t in topics if t.name in by_name]


def _drop(name):
    return lambda topics: topics.pop(name)


def _swap_timestamps(name, row):
    def change(topics):
        stamps = topics[name].values["timestamp"].copy()
        stamps[row], stamps[row + 1] = stamps[row + 1], stamps[row]
        topics[name].values["timestamp"] = stamps
    return change


def _nan_span(rows):
    def change(topics):
        control = topics["actuator_motors"].values["control"].copy()
        control[rows, :4] = np.nan
        topics["actuator_motors"].values["control"] = control
    return change


def _scale_quaternion(row, factor):
    def change(topics):
        q = topics["vehicle_attitude"].values["q"].copy()
        q[row] *= factor
        topics["vehicle_attitude"].values["q"] = q
    return change


# Rows of the topics: 200 on the ground, then the flight's 301 samples (at 100 Hz).
@pytest.mark.parametrize(
    "change, expected",
    [
        (_drop("vehicle_attitude"), "missing topic(s) ['vehicle_attitude']"),
        (_drop("vehicle_status"), "missing topic vehicle_status"),
        (_swap_timestamps("vehicle_angular_velocity", 310), "topic vehicle_angular_velocity: row 311: time does not"),
        (_nan_span(slice(300, 350)), "topic actuator_motors (control[0], control[1], control[2], control[3]): row 300: "
                                     "not finite from t = 8.0 s for 0.51 s"),
        (_scale_quaternion(320, 1.05), "topic vehicle_attitude: row 320: quaternion"),
    ],
)
def test_bad_ulogs_are_refused_naming_file_topic_and_row(tmp_path, change, expected):
    path = write_ulog(tmp_path / "bad.ulg", ULogFile(topics=_topics_with(change), nested={"esc_report": ESC_REPORT}))
    with pytest.raises(ValueError) as error:
        load_log(path, rate=100.0)
    assert str(path) in str(error.value) and expected in str(error.value)


def test_a_ulog_that_never_flies_or_is_not_a_ulog_is_refused(tmp_path):
    flight = smooth_flight()
    flight.pos[:, 2] = 0.1  # never higher than 0.1 m above the ground: no flight above 0.3 m
    with pytest.raises(ValueError, match="no flight.*0.3 m"):
        load_log(write_flight_ulog(tmp_path / "ground.ulg", flight))
    (tmp_path / "text.ulg").write_text("not a log")
    with pytest.raises(ValueError, match=r"text\.ulg: not a readable ULog"):
        load_log(tmp_path / "text.ulg")
    with pytest.raises(ValueError, match="height_threshold"):
        ULogOptions(height_threshold=-1.0)


def test_the_writer_writes_the_documented_header_and_message_layout(tmp_path):
    # Independent of any reader: the bytes the format documents.
    topic = Topic("t", [("uint64_t", "timestamp"), ("float", "x")], {"timestamp": np.array([7], np.uint64),
                                                                     "x": np.array([1.5], np.float32)})
    data = write_ulog(tmp_path / "a.ulg", ULogFile(topics=[topic], info={}, start_us=42)).read_bytes()
    assert data[:7] == b"ULog\x01\x12\x35" and data[7] == 1 and int.from_bytes(data[8:16], "little") == 42
    assert data[16:19] == (40).to_bytes(2, "little") + b"B"  # flag bits: 8 + 8 + 3 * 8 bytes
    tail = data[-(3 + 2 + 12) :]  # the data message: header, msg_id, timestamp, x
    assert tail[:3] == (14).to_bytes(2, "little") + b"D" and tail[3:5] == b"\x00\x00"
    assert int.from_bytes(tail[5:13], "little") == 7 and np.frombuffer(tail[13:], "<f4")[0] == 1.5


# ------------------------------------------------------------------ mapped CSV
MAPPING_TOML = """
time = { column = "time_us", unit = "us" }
frames = { world = "NED", body = "FRD", quaternion = "wxyz" }

[fields]
pos = { columns = ["north_cm", "east_cm", "down_cm"], unit = "cm" }
vel = { columns = ["vn", "ve", "vd"], unit = "km/h" }
quat = { columns = ["qw", "qx", "qy", "qz"] }
body_rates = { columns = ["roll_rate", "pitch_rate", "yaw_rate"], unit = "deg/s" }
motor_pwm = { column = "pwm" }
thrust_cmd = { column = "throttle_percent", unit = "percent" }
"""


def write_ned_csv(path, flight: FlightSignals, *, rows=None, break_cell=None) -> None:
    """The flight as a NED/FRD CSV with w-first quaternions, cm, km/h, deg/s, us and percent, by hand."""
    matrices = Rotation.from_quat(flight.quat).as_matrix()
    q = Rotation.from_matrix(P @ matrices @ D).as_quat()  # NED <- FRD, x y z w
    pos, vel, rates = flight.pos @ P.T, flight.vel @ P.T, flight.body_rates @ D.T
    pwm = 1000.0 + 1000.0 * flight.commands["motor_cmd"]
    throttle = 100.0 * flight.commands["thrust_cmd"]
    header = ["time_us", "north_cm", "east_cm", "down_cm", "vn", "ve", "vd", "qw", "qx", "qy", "qz",
              "roll_rate", "pitch_rate", "yaw_rate", "pwm", "throttle_percent", "battery_v"]  # fmt: skip
    lines = [",".join(header)]
    for k in range(flight.t.size) if rows is None else rows:
        number = lambda v: repr(float(v))  # noqa: E731 (shortest round-trip text of a double)
        cells = [f"{round(flight.t[k] * 1e6)}", *[number(100 * v) for v in pos[k]], *[number(3.6 * v) for v in vel[k]],
                 number(q[k, 3]), *[number(v) for v in q[k, :3]], *[number(math.degrees(v)) for v in rates[k]],
                 '"[' + ", ".join(number(v) for v in pwm[k]) + ']"', number(throttle[k]), "16.1"]  # fmt: skip
        if break_cell is not None and break_cell[0] == k:
            cells[header.index(break_cell[1])] = break_cell[2]
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n")


def test_mapped_ned_frd_csv_loads_to_the_enu_flu_original(tmp_path):
    flight = smooth_flight()
    write_ned_csv(tmp_path / "flight.csv", flight)
    (tmp_path / "map.toml").write_text(MAPPING_TOML)
    log = load_log(tmp_path / "flight.csv", mapping=tmp_path / "map.toml")
    np.testing.assert_allclose(log.t.numpy(), flight.t, atol=1e-12)
    for name, ours in (("pos", flight.pos), ("vel", flight.vel), ("body_rates", flight.body_rates)):
        np.testing.assert_allclose(getattr(log, name).numpy(), ours, atol=1e-12, err_msg=name)
    assert_same_attitude(log.quat.numpy(), flight.quat, atol=1e-12)
    np.testing.assert_allclose(log.motor_pwm.numpy(), 1000.0 + 1000.0 * flight.commands["motor_cmd"], atol=1e-9)
    np.testing.assert_allclose(log.thrust_cmd.numpy(), flight.commands["thrust_cmd"], atol=1e-12)
    assert log.rotor_speeds is None and log.wind is None
    # The same mapping as JSON reads the same log.
    document = {"time": {"column": "time_us", "unit": "us"},
                "frames": {"world": "NED", "body": "FRD", "quaternion": "wxyz"},
                "fields": read_mapping_document()}  # fmt: skip
    (tmp_path / "map.json").write_text(json.dumps(document))
    again = load_mapped_csv(tmp_path / "flight.csv", tmp_path / "map.json")
    assert torch.equal(again.pos, log.pos) and torch.equal(again.quat, log.quat)


def read_mapping_document() -> dict:
    import tomllib

    return tomllib.loads(MAPPING_TOML)["fields"]


def test_mapped_csv_with_uneven_rows_is_resampled_onto_the_clock(tmp_path):
    flight = smooth_flight()
    keep = [k for k in range(flight.t.size) if k % 7 != 3]  # rows dropped: the spacing varies
    write_ned_csv(tmp_path / "uneven.csv", flight, rows=keep)
    (tmp_path / "map.toml").write_text(MAPPING_TOML)
    log = load_log(tmp_path / "uneven.csv", mapping=tmp_path / "map.toml", rate=50.0)
    # Linear interpolation across one missing 10 ms row: the error is about h^2 x'' / 8.
    np.testing.assert_allclose(log.pos.numpy(), flight.pos[::2], atol=2e-4)
    # Without a rate, dropped rows of one clock are bridged at the rows' own (mean) rate, and counted.
    own = load_log(tmp_path / "uneven.csv", mapping=tmp_path / "map.toml")
    np.testing.assert_allclose(own.t.numpy(), flight.t, atol=1e-9)
    np.testing.assert_allclose(own.pos.numpy(), flight.pos, atol=2e-4)
    assert f"{flight.t.size - len(keep)} dropped sample(s) bridged" in " ".join(own.provenance)


def test_a_clock_that_is_not_one_rate_is_refused_naming_the_flag_that_resamples_it(tmp_path):
    flight = smooth_flight()
    # Mostly 20 ms steps with a 10 ms pair in every eight rows: half a median step is no dropped row.
    write_ned_csv(tmp_path / "uneven.csv", flight, rows=[k for k in range(flight.t.size) if k % 2 == 0 or k % 8 == 1])
    (tmp_path / "map.toml").write_text(MAPPING_TOML)
    with pytest.raises(ValueError, match=r"irregular sampling.*`rate = HZ` in the mapping file or --rate HZ"):
        load_log(tmp_path / "uneven.csv", mapping=tmp_path / "map.toml")


@pytest.mark.parametrize(
    "mapping_change, break_cell, rate, expected",
    [
        (lambda m: m.replace('"vn"', '"v_north"'), None, None, "missing column 'v_north' of field 'vel'"),
        (None, (40, "time_us", "1"), None, "column 'time_us': row 40: time does not increase"),
        (None, (12, "ve", "fast"), None, "column 've': row 12 (line 14): not a number"),
        (None, (12, "pwm", '"[1500, 1500]"'), None, "column 'pwm': row 12 (line 14): expected 4 number(s)"),
        (lambda m: m.replace('unit = "deg/s"', 'unit = "degrees per second"'), None, None,
         "unit 'degrees per second' of 'body_rates' is not a unit of angular rate"),
        (None, (20, "qw", "1.5"), None, "row 20: quaternion (columns 'qw', 'qx', 'qy', 'qz')"),
        (lambda m: m.replace('unit = "km/h"', 'unit = "mm/s"').replace('"cm"', '"km"'), None, None,
         "|pos| (columns 'north_cm', 'east_cm', 'down_cm') ="),
        (lambda m: m.replace("[fields]", "rat = 50\n[fields]"), None, None, "unknown key(s) ['rat']"),
    ],
)
def test_bad_csvs_are_refused_naming_file_column_and_row(tmp_path, mapping_change, break_cell, rate, expected):
    write_ned_csv(tmp_path / "bad.csv", smooth_flight(), break_cell=break_cell)
    (tmp_path / "map.toml").write_text(mapping_change(MAPPING_TOML) if mapping_change else MAPPING_TOML)
    with pytest.raises(ValueError) as error:
        load_log(tmp_path / "bad.csv", mapping=tmp_path / "map.toml", rate=rate)
    text = str(error.value)
    assert ("bad.csv" in text or "map.toml" in text) and expected in text


def test_an_empty_span_longer_than_the_resampling_bridges_is_refused(tmp_path):
    flight = smooth_flight()
    write_ned_csv(tmp_path / "gap.csv", flight)
    lines = (tmp_path / "gap.csv").read_text().splitlines()
    for k in range(100, 131):  # empty velocity cells for 0.31 s
        cells = lines[k + 1].split(",")
        cells[4:7] = ["", "", ""]
        lines[k + 1] = ",".join(cells)
    (tmp_path / "gap.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "map.toml").write_text(MAPPING_TOML)
    with pytest.raises(ValueError, match=r"gap\.csv: columns 'vn', 've', 'vd': row 100: not finite from t = 1\.0 s"):
        load_log(tmp_path / "gap.csv", mapping=tmp_path / "map.toml", rate=100.0)
    # Without resampling the same empty cells are refused by the checks of our own logs, by column.
    with pytest.raises(ValueError, match=r"row 100: columns 'vn', 've', 'vd' is not finite"):
        load_log(tmp_path / "gap.csv", mapping=tmp_path / "map.toml")
    # A max_gap longer than the span bridges it, linearly from row 99 to row 131: off the true
    # velocity by at most h^2 max|v''| / 8 = 0.043 m/s (h = 0.32 s, |v''| <= w^3, w <= 1.5 rad/s).
    (tmp_path / "map.toml").write_text(MAPPING_TOML.replace("[fields]", "max_gap = 0.4\n[fields]"))
    bridged = load_log(tmp_path / "gap.csv", mapping=tmp_path / "map.toml", rate=100.0)
    np.testing.assert_allclose(bridged.vel.numpy(), flight.vel, rtol=0, atol=0.32**2 * 1.5**3 / 8)


def test_units_parse_or_are_refused_by_name():
    assert unit_factor("body_rates", "deg/s", "m") == pytest.approx(math.pi / 180)
    assert unit_factor("vel", "km/h", "m") == pytest.approx(1 / 3.6)
    assert unit_factor("rotor_speeds", "RPM", "m") == pytest.approx(2 * math.pi / 60)
    with pytest.raises(ValueError, match="unit 'm/s' of 'pos' is not a unit of length"):
        unit_factor("pos", "m/s", "map.toml")


# --------------------------------------------------------------- the thrust map
def climb_and_hover_log(map_coefficients, *, dt=0.01, seed=0, excite=True, climb=0.0):
    """Vertical flight of a level vehicle whose specific thrust is exactly sum_i c2 x_i^2 + c1 x_i + c0:
    hover at the hover command, climbs and descents by sinusoidal commands, hover again."""
    from torch_gtddp.training.logs import FlightLog

    c2, c1, c0 = map_coefficients
    hover = (-c1 + math.sqrt(c1 * c1 - 4 * c2 * (c0 - 9.81 / 4))) / (2 * c2)
    fine = 0.001
    t_fine = np.arange(0.0, 12.0 + fine / 2, fine)
    rng = np.random.default_rng(seed)
    amplitude = 0.04 if excite else 0.0
    bumps = np.where((t_fine > 2.0) & (t_fine < 9.5), np.sin(2 * math.pi * 0.4 * (t_fine - 2.0)), 0.0)
    offsets = rng.uniform(-0.01, 0.01, 4)
    x = hover + amplitude * bumps[:, None] * (1 + offsets) + 0.003 * np.sin(np.outer(t_fine, [3.0, 4.0, 5.0, 6.0]))
    accel = (c2 * x * x + c1 * x + c0).sum(-1) - 9.81
    vz = climb + np.concatenate(([0.0], np.cumsum(0.5 * (accel[1:] + accel[:-1]) * fine)))
    z = 2.0 + np.concatenate(([0.0], np.cumsum(0.5 * (vz[1:] + vz[:-1]) * fine)))
    step = round(dt / fine)
    t, x, vz, z = t_fine[::step], x[::step], vz[::step], z[::step]
    n = t.size
    zeros = np.zeros(n)
    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    return FlightLog(
        t=as_t(t), pos=as_t(np.column_stack((zeros, zeros, z))), vel=as_t(np.column_stack((zeros, zeros, vz))),
        quat=as_t(np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))), body_rates=as_t(np.zeros((n, 3))), rotor_speeds=None,
        rotor_speeds_cmd=None, wind=as_t(np.zeros((n, 3))), source="climb", motor_cmd=as_t(x),
    ), hover  # fmt: skip


def test_thrust_map_recovers_a_known_quadratic_map_from_hover_and_climb_segments():
    truth = (20.0, 1.5, 0.2)  # m/s^2 per motor: s = sum_i (20 x_i^2 + 1.5 x_i + 0.2)
    log, hover = climb_and_hover_log(truth)
    fit = identify_thrust_map([log], VehicleDescription(command="motors", thrust_map="quadratic"))
    assert fit.method == "least squares"
    grid = torch.linspace(*fit.command_range, 20, dtype=torch.float64).unsqueeze(-1).expand(20, 4)
    true = (truth[0] * grid**2 + truth[1] * grid + truth[2]).sum(-1)
    # Stated tolerance: 0.2 % of the thrust over the commands flown (central differences of a
    # 100 Hz log of a smooth climb, against the exact map).
    assert (fit.map.specific_thrust(grid) / true - 1).abs().max() < 2e-3
    assert fit.hover_command == pytest.approx(hover, rel=2e-3)
    assert fit.map_hover_command == pytest.approx(hover, rel=2e-3)
    assert abs(fit.aero["d_z"]) < 0.05 and fit.rmse < 0.02  # no drag in this flight


@pytest.mark.outcome
def test_thrust_map_falls_back_to_the_hover_command_without_excitation():
    log, hover = climb_and_hover_log((20.0, 1.5, 0.2), excite=False)
    fit = identify_thrust_map([log], VehicleDescription(command="motors", thrust_map="quadratic"))
    assert fit.method == "hover" and "vary too little" in fit.reason
    # The map through the origin with s(x_h) = g: 9.81 (x / x_h)^2 for four equal motors.
    x = torch.full((1, 4), 0.9 * hover, dtype=torch.float64)
    assert float(fit.map.specific_thrust(x)) == pytest.approx(9.81 * 0.81 * (fit.hover_command / hover) ** -2,
                                                              rel=1e-9)
    assert fit.hover_command == pytest.approx(hover, rel=2e-3)


def test_thrust_map_without_excitation_or_hover_is_fitted_through_the_origin():
    # A steady 0.5 m/s climb: never a hover segment, commands varying by 0.003 only.
    log, hover = climb_and_hover_log((25.0, 0.0, 0.0), excite=False, climb=0.5)
    fit = identify_thrust_map([log], VehicleDescription(command="motors", thrust_map="quadratic"))
    assert fit.hover_command is None and fit.method == "least squares through the origin"
    assert fit.map.coefficients[0] == pytest.approx(25.0, rel=2e-3) and fit.map.coefficients[1:] == (0.0, 0.0)


def test_vehicle_description_file_and_refusals(tmp_path):
    (tmp_path / "quad.toml").write_text('mass = 1.2\ncommand = "pwm"\npwm_range = [1100, 1900]\n')
    description = read_vehicle_description(tmp_path / "quad.toml")
    assert description.mass == 1.2 and description.pwm_range == (1100.0, 1900.0) and description.command == "pwm"
    (tmp_path / "typo.toml").write_text('mas = 1.2\n')
    with pytest.raises(ValueError, match=r"typo\.toml: unknown key\(s\) \['mas'\]"):
        read_vehicle_description(tmp_path / "typo.toml")
    with pytest.raises(ValueError, match="command"):
        VehicleDescription(command="throttle")


def test_a_long_log_is_cut_into_segments_that_cover_it():
    log, _ = climb_and_hover_log((20.0, 1.5, 0.2))
    pieces = split_into_segments(log, 5.0)
    assert [p.num_samples for p in pieces] == [501, 701]  # 5 s, then the remaining 7 s
    assert torch.equal(pieces[1].t[0], log.t[500]) and torch.equal(pieces[1].pos[-1], log.pos[-1])
    assert pieces[0].source == "climb [0.00-5.00 s]"
