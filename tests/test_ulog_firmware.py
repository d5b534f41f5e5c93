"""PX4 ULogs as each firmware writes them: the topics of 1.14 and later, of 1.11 and of 1.9
read by one reader with no flag, optional topics that do not cover the flight, and the
refusals that matter most (never armed, no airborne span) said first.

The reference is the flight itself, in our frames (`FlightSignals`), written by
`ulog_writer` into each firmware's topics (PWM through PX4's default 1000-2000 us range).
"""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from ulog_writer import (
    ESC_REPORT,
    PWM_MAX,
    PWM_MIN,
    FlightSignals,
    ULogFile,
    px4_topics,
    write_ulog,
)

from torch_gtddp.training.logs import load_log

DT = 0.02  # s: the flight is logged at the reader's default 50 Hz clock
T0 = 7.0  # s since boot at the flight's first sample: 5 s of boot plus 2 s on the ground


def flight(duration: float = 4.0, seed: int = 3) -> FlightSignals:
    """A known motion in our frames with every command a PX4 log may hold (no rotor speeds:
    ESCs without telemetry)."""
    rng = np.random.default_rng(seed)
    t = np.arange(round(duration / DT) + 1) * DT
    w = rng.uniform(0.5, 1.5, 3)
    pos = np.column_stack((np.sin(w[0] * t), np.cos(w[1] * t), 1.2 + 0.3 * np.sin(w[2] * t)))
    vel = np.column_stack((w[0] * np.cos(w[0] * t), -w[1] * np.sin(w[1] * t), 0.3 * w[2] * np.cos(w[2] * t)))
    quat = Rotation.from_euler("ZXY", np.column_stack((2.0 * t, 0.2 * np.sin(2 * t), 0.15 * np.cos(3 * t)))).as_quat()
    rates = np.column_stack((0.5 * np.sin(t), np.cos(2 * t), 2.0 + 0.1 * t))
    motor = 0.35 + 0.05 * np.sin(np.outer(t, [1.0, 1.3, 1.7, 2.1]))
    commands = {
        "motor_cmd": motor,
        "thrust_cmd": motor.mean(-1),
        "torque_cmd": 0.1 * np.column_stack((np.sin(3 * t), np.cos(2 * t), -0.5 + 0.1 * t)),
        "hover_thrust": 0.33 + 0.01 * t,
        "wind": np.column_stack((1.5 + 0.1 * t, -0.5 + 0.0 * t, 0.0 * t)),
    }
    return FlightSignals(t, pos, vel, quat, rates, commands)


def held(values: np.ndarray) -> np.ndarray:
    """A command held between its samples, averaged over each clock interval [t_k - dt/2, t_k + dt/2)
    on the flight's own clock: (c_k-1 + c_k) / 2, from the second sample on."""
    return 0.5 * (values[1:] + values[:-1])


def write(path, topics) -> str:
    write_ulog(path, ULogFile(topics=topics, nested={"esc_report": ESC_REPORT}))
    return path


def load_quietly(path):
    with contextlib.redirect_stdout(io.StringIO()):
        return load_log(path)


def same_attitude(a: np.ndarray, b: np.ndarray) -> float:
    """The largest | |q_a . q_b| - 1 | (q and -q are one attitude)."""
    return float(np.abs(np.abs(np.einsum("ij,ij->i", a, b)) - 1.0).max())


# ------------------------------------------------------------------ one reader, every layout
@pytest.mark.parametrize("firmware", ["1.14", "1.11", "1.9"])
def test_each_firmwares_topics_load_to_the_flights_own_states_and_commands(tmp_path, firmware):
    truth = flight()
    log = load_quietly(write(tmp_path / f"px4_{firmware}.ulg", px4_topics(truth, firmware=firmware)))
    assert log.t[0].item() == pytest.approx(T0, abs=1e-9) and log.num_samples == truth.t.size
    for name in ("pos", "vel", "body_rates"):
        np.testing.assert_allclose(getattr(log, name).numpy(), getattr(truth, name), atol=5e-6, err_msg=name)
    assert same_attitude(log.quat.numpy(), truth.quat) < 1e-6
    c = truth.commands
    for name in ("thrust_cmd", "torque_cmd", "hover_thrust"):
        np.testing.assert_allclose(getattr(log, name).numpy()[1:], held(c[name]), atol=2e-6, err_msg=name)
    np.testing.assert_allclose(log.wind.numpy(), c["wind"], atol=5e-6)
    if firmware == "1.14":
        np.testing.assert_allclose(log.motor_cmd.numpy()[1:], held(c["motor_cmd"]), atol=1e-6)
        assert log.motor_pwm is None
    else:
        # Pulses [us] in their own unit, not rescaled: PX4 1.11's mixer output.
        pwm = PWM_MIN + (PWM_MAX - PWM_MIN) * held(c["motor_cmd"])
        np.testing.assert_allclose(log.motor_pwm.numpy()[1:], pwm, atol=2e-3)
        assert log.motor_cmd is None
    assert log.rotor_speeds is None


def test_1_11_and_1_14_logs_of_one_flight_load_to_the_same_arrays(tmp_path):
    truth = flight()
    new = load_quietly(write(tmp_path / "new.ulg", px4_topics(truth)))
    old = load_quietly(write(tmp_path / "old.ulg", px4_topics(truth, firmware="1.11")))
    for name in ("t", "pos", "vel", "quat", "body_rates", "thrust_cmd", "torque_cmd", "hover_thrust", "wind"):
        np.testing.assert_allclose(getattr(old, name).numpy(), getattr(new, name).numpy(), atol=2e-6, err_msg=name)
    np.testing.assert_allclose((old.motor_pwm.numpy() - PWM_MIN) / (PWM_MAX - PWM_MIN), new.motor_cmd.numpy(),
                               atol=2e-6)
    older = [line for line in old.provenance if line.startswith("read from older firmware's topics")]
    assert len(older) == 1
    for label in ("actuator_outputs.output[0]", "actuator_controls_0.control[3]", "sensor_combined.gyro_rad[0]",
                  "wind_estimate.windspeed_north"):
        assert label in older[0]
    assert not any("older firmware" in line for line in new.provenance)


def _with_biased_gyro(truth):
    """1.14's topics plus a raw gyro (sensor_combined) off by a bias: 1.14 logs both."""
    biased = [t for t in px4_topics(truth, firmware="1.11", gyro_bias=0.05) if t.name == "sensor_combined"]
    return px4_topics(truth) + biased


@pytest.mark.parametrize(
    "topics, expected",
    [
        (lambda truth: px4_topics(truth, firmware="1.9", gyro_bias=0.05), "vehicle_attitude.rollspeed"),
        (_with_biased_gyro, None),
    ],
)
def test_the_newest_source_of_the_body_rates_is_taken_over_the_raw_gyro(tmp_path, topics, expected):
    truth = flight()
    log = load_quietly(write(tmp_path / "rates.ulg", topics(truth)))
    # The raw gyro is 0.05 rad/s off: only the estimator's rates give the flight's own.
    np.testing.assert_allclose(log.body_rates.numpy(), truth.body_rates, atol=5e-6)
    text = "\n".join(log.provenance)
    assert "sensor_combined" not in text and (expected is None or f"body rates from {expected}" in text)


# ------------------------------------------------------------------ optional topics
def _keep_rows(topics, name, keep):
    for topic in topics:
        if topic.name == name:
            stamps = topic.values["timestamp"] * 1e-6
            mask = keep(stamps)
            topic.values = {k: (v[mask] if not isinstance(v, dict) else v) for k, v in topic.values.items()}
    return topics


def test_an_optional_topic_that_does_not_cover_the_flight_is_left_out_and_reported(tmp_path):
    truth = flight()
    topics = px4_topics(truth)
    _keep_rows(topics, "hover_thrust_estimate", lambda t: t >= T0 + 1.0)  # starts a second into the flight
    _keep_rows(topics, "wind", lambda t: t <= T0 + 3.0)  # ends a second before it does
    path = write(tmp_path / "late.ulg", topics)
    log = load_quietly(path)
    assert log.hover_thrust is None and log.wind is None
    # The rest is read as if those topics had never been logged.
    assert log.num_samples == truth.t.size
    np.testing.assert_allclose(log.torque_cmd.numpy()[1:], held(truth.commands["torque_cmd"]), atol=2e-6)
    notes = [line for line in log.provenance if "optional" in line]
    assert len(notes) == 2
    assert "topic hover_thrust_estimate (hover_thrust): finite samples cover [8.0, 12.5] s" in notes[0]
    assert "topic wind (windspeed_north, windspeed_east): finite samples cover [5.0, 10.0] s" in notes[1]
    assert str(path) in notes[0] and "the clock needs [7.0, 11.0] s" in notes[1]


def test_an_optional_topic_that_covers_the_flight_is_used_though_it_starts_after_the_log(tmp_path):
    truth = flight()
    topics = px4_topics(truth)
    _keep_rows(topics, "hover_thrust_estimate", lambda t: t >= T0 - 0.5)  # starts after boot and arming
    log = load_quietly(write(tmp_path / "covers.ulg", topics))
    np.testing.assert_allclose(log.hover_thrust.numpy()[1:], held(truth.commands["hover_thrust"]), atol=2e-6)
    assert not any("optional" in line for line in log.provenance)


# ------------------------------------------------------------------ what matters most, first
def _never_armed(topics):
    for topic in topics:
        if topic.name == "vehicle_status":
            topic.values["arming_state"] = np.ones_like(topic.values["arming_state"])
        if topic.name == "actuator_armed":
            topic.values["armed"] = np.zeros_like(topic.values["armed"])
    return topics


def _without(topics, *names):
    return [topic for topic in topics if topic.name not in names]


@pytest.mark.parametrize(
    "make",
    [
        # A bench log: never armed, no position, no commands.
        lambda truth: _without(_never_armed(px4_topics(truth)), "vehicle_local_position", "actuator_motors",
                               "vehicle_thrust_setpoint"),
        # Every topic there, never armed.
        lambda truth: _never_armed(px4_topics(truth)),
        # 1.11 with the armed state only in actuator_armed.
        lambda truth: _without(_never_armed(px4_topics(truth, firmware="1.11")), "vehicle_status", "sensor_combined"),
    ],
)
def test_a_log_never_armed_is_refused_for_that_before_any_missing_topic(tmp_path, make):
    path = write(tmp_path / "bench.ulg", make(flight()))
    with pytest.raises(ValueError, match="never armed") as error:
        load_log(path)
    assert str(path) in str(error.value) and "missing" not in str(error.value)


def test_a_log_with_no_airborne_span_is_refused_for_that_before_any_missing_topic(tmp_path):
    truth = flight()
    truth.pos[:, 2] = 0.1  # never higher than 0.1 m over the ground at arming
    topics = _without(px4_topics(truth, firmware="1.11"), "sensor_combined", "actuator_outputs")
    with pytest.raises(ValueError, match="no airborne span.*0.3 m") as error:
        load_log(write(tmp_path / "ground.ulg", topics))
    assert "missing" not in str(error.value)


def test_without_position_the_land_detector_says_whether_it_flew(tmp_path):
    truth = flight()
    topics = _without(px4_topics(truth, land_detector=True), "vehicle_local_position")
    # It flew: the position it lacks is what is refused.
    with pytest.raises(ValueError, match=r"missing topic\(s\) \['vehicle_local_position'\]"):
        load_log(write(tmp_path / "flew.ulg", topics))
    for topic in topics:
        if topic.name == "vehicle_land_detected":
            topic.values["landed"] = np.ones_like(topic.values["landed"])
    with pytest.raises(ValueError, match="no airborne span.*vehicle_land_detected.landed") as error:
        load_log(write(tmp_path / "landed.ulg", topics))
    assert "missing" not in str(error.value)


def test_without_any_source_of_the_body_rates_each_one_looked_for_is_named(tmp_path):
    topics = _without(px4_topics(flight(), firmware="1.11"), "sensor_combined")
    with pytest.raises(ValueError) as error:
        load_log(write(tmp_path / "no_rates.ulg", topics))
    message = str(error.value)
    assert "missing topic(s) ['vehicle_angular_velocity']" in message
    assert "vehicle_attitude (1.9 and before): lacks field(s) ['rollspeed'" in message
    assert "sensor_combined (all): not logged" in message


# ------------------------------------------------------------------ train and evaluate
SPECIFIC_THRUST = 9.81 / 0.35  # m/s^2 per unit of collective command: hover at 0.35


def hover_flight(duration: float) -> FlightSignals:
    """A flight that obeys a known thrust map: acceleration = R e3 k x - g e3, with x every
    motor's command (so the per-motor map is k x / 4 each), integrated by the trapezoid rule."""
    t = np.arange(round(duration / DT) + 1) * DT
    euler = np.column_stack((0.3 * np.sin(0.2 * t), 0.08 * np.sin(1.1 * t), 0.06 * np.cos(0.9 * t)))
    rotation = Rotation.from_euler("ZXY", euler)
    z_axis = rotation.as_matrix()[:, :, 2]
    command = (9.81 + 0.5 * np.sin(0.7 * t)) / (SPECIFIC_THRUST * z_axis[:, 2])
    acc = z_axis * (SPECIFIC_THRUST * command)[:, None] - [0.0, 0.0, 9.81]
    vel = np.vstack((np.zeros(3), np.cumsum(0.5 * (acc[1:] + acc[:-1]) * DT, axis=0)))
    pos = [0.0, 0.0, 1.0] + np.vstack((np.zeros(3), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * DT, axis=0)))
    rates = np.gradient(euler, DT, axis=0)
    commands = {"motor_cmd": np.repeat(command[:, None], 4, axis=1), "thrust_cmd": command}
    return FlightSignals(t, pos, vel, rotation.as_quat(), rates, commands)


def test_train_and_evaluate_read_a_1_11_log_with_no_reading_flag(tmp_path, capsys):
    # 1.14's topics train and evaluate in test_translational; 1.11's are the ones added here.
    import torch

    from torch_gtddp.cli import main
    from torch_gtddp.training.checkpoint import load_checkpoint

    # 60 s: the three 20 s segments a single log is split into (train, validation, test).
    flown = write(tmp_path / "flown.ulg", px4_topics(hover_flight(60.0), firmware="1.11"))
    later = write(tmp_path / "later.ulg", px4_topics(hover_flight(6.0), firmware="1.11"))
    out = tmp_path / "model.pt"
    # --hidden-sizes 0: the closed-form linear head, to keep the test to seconds.
    assert main(["train", "--logs", str(flown), "--out", str(out), "--hidden-sizes", "0", "--quiet"]) == 0
    printed = capsys.readouterr().out
    label = "motors from actuator_outputs.output[0]"
    assert label in printed and "(pwm command" in printed and "held-out flights:" in printed
    model, metadata = load_checkpoint(out)
    # The pulses lie inside PX4's default 1000-2000 us, so x is the flight's own motor command:
    # the map identified from them is the flight's k x.
    x = torch.linspace(0.33, 0.37, 5, dtype=torch.float64).unsqueeze(-1).expand(5, 4)
    torch.testing.assert_close(model.thrust_map.specific_thrust(x), SPECIFIC_THRUST * x[:, 0], rtol=2e-3, atol=0.0)
    assert metadata["training"]["clock_rate_hz"] == pytest.approx(50.0, rel=1e-12)
    assert main(["evaluate", "--logs", str(later), "--model", str(out)]) == 0
    printed = capsys.readouterr().out
    assert label in printed and "accel_rmse" in printed
