"""Rotor speeds estimated from per-motor commands (training/rotor_estimate.py) and the 16-state model
trained on them from ULogs: against our simulator's own logged rotor speeds."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from ulog_writer import FlightSignals, write_flight_ulog

from torch_gtddp.cli import evaluate as evaluate_cli
from torch_gtddp.cli import train as train_cli
from torch_gtddp.cli.train import log_options
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.training.checkpoint import load_checkpoint
from torch_gtddp.training.model import LearnedQuadrotorDynamics
from torch_gtddp.training.rotor_estimate import estimated_rotor_log
from torch_gtddp.training.thrust_map import ThrustMap

VEHICLE = "rotorpy-hummingbird"
P = vehicle_params(VEHICLE)
W_MAX = P.rotor_speed_max
# An ESC whose command x sets the rotor speed x w_max: each motor's specific thrust k_F (x w_max)^2 / m.
TRUE_MAP = ThrustMap("motors", "quadratic", (P.thrust_coefficient * W_MAX**2 / P.mass, 0.0, 0.0))


@pytest.fixture(scope="module")
def flights():
    from torch_gtddp.training.simulate import simulate_flights

    return [log for log, _ in simulate_flights(4, seed=31, wind="constant", duration=2.0, progress=False)]


def as_motor_log(log):
    """The log as a real vehicle records it: the commands normalised, no rotor speeds."""
    return dataclasses.replace(log, rotor_speeds=None, rotor_speeds_cmd=None, motor_cmd=log.rotor_speeds_cmd / W_MAX)


def test_estimated_rotor_speeds_are_the_simulators_through_the_true_thrust_map(flights):
    log = flights[0]
    estimated = estimated_rotor_log(as_motor_log(log), TRUE_MAP, P)
    torch.testing.assert_close(estimated.rotor_speeds_cmd, log.rotor_speeds_cmd, rtol=1e-12, atol=1e-9)
    # rotorpy integrates the motors with RK45 at rtol 1e-3; the estimate is their exact solution. The
    # first sample starts at the command rather than at the logged speed, a difference that decays by
    # exp(-k_m dt) = exp(-2) a step: five steps on, below the integrator's own error.
    torch.testing.assert_close(estimated.rotor_speeds[5:], log.rotor_speeds[5:], rtol=3e-3, atol=0.5)
    # A log whose motors are numbered otherwise: motor_order maps them back.
    order = (3, 1, 4, 2)  # the log's motor for each rotor
    shuffled = torch.empty_like(log.rotor_speeds_cmd)
    for rotor, motor in enumerate(order):
        shuffled[:, motor - 1] = log.rotor_speeds_cmd[:, rotor]
    renumbered = dataclasses.replace(as_motor_log(log), motor_cmd=shuffled / W_MAX)
    again = estimated_rotor_log(renumbered, TRUE_MAP, P, motor_order=order)
    torch.testing.assert_close(again.rotor_speeds_cmd, log.rotor_speeds_cmd, rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="motor_order"):
        estimated_rotor_log(renumbered, TRUE_MAP, P, motor_order=(1, 1, 2, 3))


def test_train_on_ulogs_with_per_motor_commands_and_a_preset_trains_the_16_state_model(flights, tmp_path, capsys):
    for i, log in enumerate(flights):
        x = (log.rotor_speeds_cmd / W_MAX).numpy()
        signals = FlightSignals(log.t.numpy(), log.pos.numpy(), log.vel.numpy(), log.quat.numpy(),
                                log.body_rates.numpy(), {"motor_cmd": x, "wind": log.wind.numpy()})  # fmt: skip
        write_flight_ulog(tmp_path / f"flight_{i}.ulg", signals)
    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command", required=True)
    train_cli.register(commands)
    evaluate_cli.register(commands)
    args = parser.parse_args(["train", "--logs", str(tmp_path), "--out", str(tmp_path / "model.pt"), "--rate", "100",
                              "--vehicle", VEHICLE, "--command", "motors", "--wind-input", "--quiet",
                              "--budget", "1"])  # fmt: skip
    assert args.run(args) == 0
    out = capsys.readouterr().out
    assert "16-state model on estimated rotor speeds" in out and "rotor speeds estimated from the motors" in out
    model, metadata = load_checkpoint(tmp_path / "model.pt")
    assert isinstance(model, LearnedQuadrotorDynamics)
    # The identified map is rotorpy's to a few percent at the hover command.
    hover = torch.full((1, 4), math.sqrt(P.mass * 9.81 / (4 * P.thrust_coefficient)) / W_MAX, dtype=torch.float64)
    fitted = ThrustMap.from_dict(metadata["training"]["rotor_estimate"]["thrust_map"])
    assert float(fitted.specific_thrust(hover)) == pytest.approx(9.81, rel=0.03)
    args = parser.parse_args(["evaluate", "--logs", str(tmp_path / "flight_3.ulg"), "--model",
                              str(tmp_path / "model.pt"), "--json", str(tmp_path / "scores.json")])  # fmt: skip
    assert args.run(args) == 0
    table = capsys.readouterr().out
    scores = json.loads((tmp_path / "scores.json").read_text())
    reading = log_options(args, metadata["training"]["log_options"])
    held_out = estimated_rotor_log(reading.load(reading.paths(args.logs))[0], fitted, P)
    expected = one_step_rmse(held_out, model)
    for name in ("analytic", "learned"):
        for key in ("accel_rmse", "angular_accel_rmse"):
            assert scores[name][key] == pytest.approx(expected[name][key], rel=1e-9), (name, key)
    row = next(line for line in table.splitlines() if line.startswith("accel_rmse"))
    assert [float(word) for word in row.split()[2:4]] == pytest.approx(
        [expected["analytic"]["accel_rmse"], expected["learned"]["accel_rmse"]], rel=1e-3)  # fmt: skip


def one_step_rmse(log, model: LearnedQuadrotorDynamics) -> dict[str, dict[str, float]]:
    """{"analytic", "learned"}: {"accel_rmse", "angular_accel_rmse"}, sqrt(mean |model - log|^2) over
    the interior samples against central differences of the logged velocity and body rates."""
    t = log.t.numpy()[:, None]
    logged = {key: (values[2:] - values[:-2]) / (t[2:] - t[:-2])
              for key, values in (("accel_rmse", log.vel.numpy()), ("angular_accel_rmse", log.body_rates.numpy()))}
    analytic = QuadrotorDynamics(P)
    x, u = log.states(), analytic.input_from_motor_command(log.rotor_speeds_cmd)
    with torch.no_grad():
        rows = {"analytic": analytic(x, u, torch.zeros_like(u)).numpy(),
                "learned": model.state_derivative(x, u, log.wind).numpy()}  # fmt: skip
    # The analytic translational row written out: thrust k_F sum w^2 along the body z axis, gravity.
    x_q, y_q, z_q, w_q = log.quat.numpy().T
    body_z = np.stack((2 * (x_q * z_q + w_q * y_q), 2 * (y_q * z_q - w_q * x_q), 1 - 2 * (x_q**2 + y_q**2)), -1)
    thrust = P.thrust_coefficient * (log.rotor_speeds.numpy() ** 2).sum(-1, keepdims=True) / P.mass
    np.testing.assert_allclose(rows["analytic"][:, 6:9], body_z * thrust - [0.0, 0.0, 9.81], atol=1e-6)
    predicted = {name: {"accel_rmse": r[1:-1, 6:9], "angular_accel_rmse": r[1:-1, 9:12]} for name, r in rows.items()}
    return {name: {key: float(np.sqrt(((a - logged[key]) ** 2).sum(-1).mean())) for key, a in figures.items()}
            for name, figures in predicted.items()}  # fmt: skip
