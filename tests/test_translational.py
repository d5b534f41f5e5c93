"""The translational model (logs without rotor speeds): evaluation against closed forms, training,
checkpoints, `solve` on it and refusals by name, and `train` / `evaluate` on ULogs end to end."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch
from torchdiffeq import odeint
from ulog_writer import FlightSignals, write_flight_ulog

from torch_gtddp.cli import evaluate as evaluate_cli
from torch_gtddp.cli import main
from torch_gtddp.cli import solve as solve_cli
from torch_gtddp.cli import train as train_cli
from torch_gtddp.cli.train import log_options
from torch_gtddp.models.figure8 import figure8_problem
from torch_gtddp.models.quadrotor import rotation_matrix
from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem
from torch_gtddp.models.registry import PROBLEMS
from torch_gtddp.models.translational import TranslationalDynamics, describe_interface
from torch_gtddp.models.translational_tracking import translational_tracking_problem
from torch_gtddp.quaternions import quaternion_from_euler_zxy
from torch_gtddp.solver.solve import solve
from torch_gtddp.training.checkpoint import load_checkpoint, save_model
from torch_gtddp.training.evaluate import evaluate_models
from torch_gtddp.training.fit import TrainingOptions
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.model import LearnedModelConfig, LearnedQuadrotorDynamics, freeze
from torch_gtddp.training.thrust_map import ThrustMap
from torch_gtddp.training.translational import LearnedTranslationalDynamics, TranslationalConfig
from torch_gtddp.training.translational_fit import DEFAULT_CONFIG, train_translational

G = 9.81
C2 = 25.0  # m/s^2 per motor per unit command squared: s = sum_i 25 x_i^2
THRUST_MAP = ThrustMap("motors", "quadratic", (C2, 0.0, 0.0))
BODY_ACCEL = torch.tensor([0.4, -0.3, 0.5], dtype=torch.float64)  # what the analytic model lacks


def attitude_and_thrust(t: torch.Tensor, phase: float):
    """Smooth Euler angles (..., 3) and specific thrust (...) [m/s^2]."""
    euler = torch.stack((0.15 * torch.sin(1.3 * t + phase), 0.12 * torch.cos(0.9 * t + 2 * phase), 0.5 * t), -1)
    thrust = G + 1.5 * torch.sin(1.7 * t + 3 * phase)
    return euler, thrust


def translational_logs(seeds, *, duration=2.0, dt=0.01, drag=0.0, constant=None) -> list[FlightLog]:
    """Flights of x'' = R e3 s - g e3 + extra, extra = R BODY_ACCEL (constant) or -drag v,
    integrated by dopri5 at 1e-10 with the attitude and thrust continuous in t."""
    logs = []
    t = torch.arange(round(duration / dt) + 1, dtype=torch.float64) * dt
    up = torch.tensor((0.0, 0.0, G), dtype=torch.float64)
    for seed in seeds:
        phase = 0.7 * seed

        def rhs(time, y, phase=phase):
            euler, thrust = attitude_and_thrust(time, phase)
            rotation = rotation_matrix(euler)
            accel = rotation[:, 2] * thrust - up - drag * y[3:]
            if constant is not None:
                accel = accel + rotation @ constant
            return torch.cat((y[3:], accel))

        y0 = torch.tensor((0.1 * seed, 0.0, 2.0, 0.5, -0.3 * seed, 0.2), dtype=torch.float64)
        y = odeint(rhs, y0, t, method="dopri5", rtol=1e-10, atol=1e-10)
        euler, thrust = attitude_and_thrust(t, phase)
        command = (thrust / (4 * C2)).sqrt().unsqueeze(-1).expand(-1, 4).contiguous()
        logs.append(FlightLog(t=t, pos=y[:, :3], vel=y[:, 3:], quat=quaternion_from_euler_zxy(euler),
                              body_rates=torch.zeros(t.shape[0], 3, dtype=torch.float64), rotor_speeds=None,
                              rotor_speeds_cmd=None, wind=None, source=f"synthetic_{seed}",
                              motor_cmd=command))  # fmt: skip
    return logs


def corrected_model() -> LearnedTranslationalDynamics:
    """A model whose (zero) network outputs exactly BODY_ACCEL."""
    model = LearnedTranslationalDynamics(TranslationalConfig(hidden_sizes=(8,)), THRUST_MAP)
    model.set_normalization(torch.zeros(10, dtype=torch.float64), torch.ones(10, dtype=torch.float64), BODY_ACCEL,
                            torch.ones(3, dtype=torch.float64))  # fmt: skip
    return freeze(model)


def test_evaluation_of_a_known_correction_against_closed_forms():
    logs = translational_logs((0, 1), constant=BODY_ACCEL)
    results = evaluate_models(logs, corrected_model())
    analytic, learned = results["analytic"], results["learned"]
    assert "angular_accel_rmse" not in analytic  # nothing rotational to check on such logs
    assert analytic["accel_rmse"] == pytest.approx(float(BODY_ACCEL.norm()), rel=1e-3)
    assert learned["accel_rmse"] < 1e-3 * analytic["accel_rmse"]
    # Open loop the missing acceleration drifts the analytic model by about |c| t^2 / 2 (small tilts).
    assert analytic["position_error_1.0s"] == pytest.approx(0.5 * float(BODY_ACCEL.norm()), rel=0.05)
    assert learned["position_error_1.0s"] < 1e-3
    assert results["kind"] == "translational"


def test_learned_model_is_the_analytic_one_plus_its_rotated_correction():
    model = corrected_model()
    x = torch.randn(5, 6, dtype=torch.float64)
    u = torch.cat((torch.randn(5, 1), 0.3 * torch.randn(5, 3)), -1).double()
    plain = TranslationalDynamics()(x, u, torch.zeros_like(u))
    difference = model(x, u, torch.zeros_like(u)) - plain
    torch.testing.assert_close(difference[:, 3:], rotation_matrix(u[:, 1:4]) @ BODY_ACCEL)
    assert difference[:, :3].abs().max() == 0
    # Hover: zero input, level, at rest.
    hover = TranslationalDynamics()(torch.zeros(6), torch.zeros(4), torch.zeros(4))
    assert hover.abs().max() == 0


def test_short_training_learns_a_drag_the_analytic_model_lacks():
    drag = 0.6  # 1/s: the flights' extra acceleration is -drag v
    logs = translational_logs(range(5), drag=drag)
    options = TrainingOptions(epochs=8, steps_per_epoch=20, rollout_batch_size=8, window_duration=0.1,
                              validation_fraction=0.2, test_fraction=0.2, progress=False)  # fmt: skip
    model, report = train_translational(logs, THRUST_MAP, DEFAULT_CONFIG, options)
    held_out = [logs[i] for i in report.split["test"]]
    results = evaluate_models(held_out, model)
    assert results["learned"]["accel_rmse"] < 0.5 * results["analytic"]["accel_rmse"]
    # What the model adds to the analytic acceleration R e3 s - g e3 on the held-out flights must be
    # the truth's -drag v. The head reads sqrt(s) v_body, not v_body, and s moves by 15 % over a
    # flight, so even a perfect fit of three 2 s flights leaves some error: measured 0.66 for the
    # coefficient and 15 % for the term; 20 % and 30 % leave room for a path-dependent fit.
    for log in held_out:
        euler, thrust = log.euler(), THRUST_MAP.log_specific_thrust(log)
        u = torch.cat(((thrust - G).unsqueeze(-1), euler), -1)
        with torch.no_grad():
            accel = model.state_derivative(log.translational_states(), u, log.body_rates, torch.zeros_like(log.vel))
        analytic = rotation_matrix(euler)[..., :, 2] * thrust.unsqueeze(-1) - torch.tensor([0.0, 0.0, G])
        learned_term, true_term = accel[:, 3:] - analytic, -drag * log.vel
        coefficient = -float((learned_term * log.vel).sum() / (log.vel * log.vel).sum())
        assert coefficient == pytest.approx(drag, rel=0.2)
        assert float((learned_term - true_term).norm() / true_term.norm()) < 0.3


def test_checkpoint_round_trip_keeps_kind_config_and_thrust_map(tmp_path):
    model = corrected_model()
    path = save_model(model, tmp_path / "t.pt", {"training": {"kind": "translational"}})
    loaded, metadata = load_checkpoint(path)
    assert isinstance(loaded, LearnedTranslationalDynamics) and metadata["model"]["kind"] == "translational"
    assert loaded.thrust_map == THRUST_MAP and loaded.config == model.config
    x, u = torch.randn(3, 6, dtype=torch.float64), 0.1 * torch.randn(3, 4, dtype=torch.float64)
    assert torch.equal(loaded(x, u, torch.zeros_like(u)), model(x, u, torch.zeros_like(u)))
    interface = describe_interface(loaded)
    assert interface["state_dim"] == 6 and interface["control_dim"] == 4 and interface["kind"] == "translational"
    assert interface["thrust_map"]["coefficients"] == [C2, 0.0, 0.0]


def test_tasks_that_need_the_16_state_model_refuse_a_translational_one_by_name():
    model = corrected_model()
    with pytest.raises(ValueError, match=r"figure8_problem\(path='figure8', model=...\) needs the 16-state"):
        figure8_problem(model=model, t_f=0.1)
    with pytest.raises(ValueError, match=r"quadrotor_flip_problem\(model=...\) needs the 16-state.*translational"):
        quadrotor_flip_problem(model=model)
    sixteen = freeze(LearnedQuadrotorDynamics(LearnedModelConfig(hidden_sizes=(4,))))
    with pytest.raises(ValueError, match="needs a translational model.*state_dim 16"):
        translational_tracking_problem(model=sixteen)


@pytest.mark.outcome
def test_tracking_game_on_the_translational_model_converges_and_tracks():
    spec = PROBLEMS["figure8_translational"]
    settings = {"dt": 0.02, "t_f": 1.0}
    # The cost settles within a few iterations, then creeps: converged at a 1e-3 control step
    # (rad, m/s^2) and 1e-8 relative cost, which 16 iterations reach; 60 leave room.
    options = spec.solver_options("discrete", settings, max_iter=60, tol_cost=1e-8, tol_control=1e-3)
    analytic = solve(translational_tracking_problem(t_f=1.0, start_errors=torch.tensor([[0.0, 0.1, 0.0]])),
                     options=options)
    assert analytic.status[0].value == "converged"
    # The target is flown exactly on the analytic model; from 10 cm off the policy closes the gap.
    problem = translational_tracking_problem(t_f=1.0)
    x_ref, _ = problem.running_cost.reference(torch.tensor(1.0, dtype=torch.float64))
    assert float((analytic.x[0, -1, :3] - x_ref[:3]).norm()) < 0.5 * 0.1
    # A learned model with a zero correction is the analytic model: the same solution.
    zero = LearnedTranslationalDynamics(TranslationalConfig(hidden_sizes=(4,)), THRUST_MAP)
    learned = solve(translational_tracking_problem(t_f=1.0, start_errors=torch.tensor([[0.0, 0.1, 0.0]]),
                                                   model=freeze(zero)), options=options)  # fmt: skip
    torch.testing.assert_close(learned.x, analytic.x, rtol=1e-9, atol=1e-9)


# ------------------------------------------------------------------- the command line
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command", required=True)
    for module in (train_cli, evaluate_cli, solve_cli):
        module.register(commands)
    return parser


def ulog_flight(seed: int, duration: float = 4.0) -> FlightSignals:
    """A translational flight (`translational_logs`) with a drag, as PX4 would log it at 100 Hz."""
    log = translational_logs((seed,), duration=duration, drag=0.6)[0]
    commands = {"motor_cmd": log.motor_cmd.numpy(), "thrust_cmd": (log.motor_cmd.numpy() ** 2).mean(-1)}
    return FlightSignals(log.t.numpy(), log.pos.numpy(), log.vel.numpy(), log.quat.numpy(),
                         log.body_rates.numpy(), commands)  # fmt: skip


def reading_logs(args: argparse.Namespace, metadata: dict) -> list[FlightLog]:
    """The logs ``evaluate`` was given, read with the options the model was trained with."""
    reading = log_options(args, metadata["training"]["log_options"])
    return reading.load(reading.paths(args.logs))


def one_step_rmse(log: FlightLog, model: LearnedTranslationalDynamics) -> dict[str, float]:
    """{"analytic", "learned"}: sqrt(mean |a_model - a_log|^2) over the interior samples, a_log the
    central differences of the logged velocity, the thrust the model's identified map at the command."""
    t, vel = log.t.numpy(), log.vel.numpy()
    logged = (vel[2:] - vel[:-2]) / (t[2:] - t[:-2])[:, None]
    euler, thrust = log.euler(), model.thrust_map.log_specific_thrust(log)
    body_z = quaternion_body_z(log.quat.numpy())
    analytic = body_z * thrust.numpy()[:, None] - np.array([0.0, 0.0, model.config.gravity])
    u = torch.cat(((thrust - model.config.gravity).unsqueeze(-1), euler), -1)
    with torch.no_grad():
        learned = model.state_derivative(log.translational_states(), u, log.body_rates, torch.zeros_like(log.vel))
    predicted = {"analytic": analytic, "learned": learned[:, 3:].numpy()}
    return {name: float(np.sqrt(((a[1:-1] - logged) ** 2).sum(-1).mean())) for name, a in predicted.items()}


def quaternion_body_z(quat: np.ndarray) -> np.ndarray:
    """(T, 3) the body z axis in the world, R e3, of unit quaternions (T, 4) [x, y, z, w] (body to world)."""
    x, y, z, w = quat.T
    return np.stack((2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)), -1)


def test_train_and_evaluate_on_ulogs_then_solve_refuses_the_model_where_it_needs_16_states(tmp_path, capsys):
    for seed in range(4):
        write_flight_ulog(tmp_path / f"flight_{seed}.ulg", ulog_flight(seed))
    argv = ["train", "--logs", str(tmp_path), "--out", str(tmp_path / "model.pt"), "--rate", "50",
            "--command", "motors", "--epochs", "2", "--quiet"]  # fmt: skip
    args = _parser().parse_args(argv)
    assert args.run(args) == 0
    out = capsys.readouterr().out
    assert "ULog flight_0.ulg" in out and "cut" in out and "thrust map (motors command, quadratic" in out
    assert "translational model" in out and "angular" not in out
    model, metadata = load_checkpoint(tmp_path / "model.pt")
    assert isinstance(model, LearnedTranslationalDynamics)
    # The identified map is the truth's to the precision of a 50 Hz log of a smooth flight.
    x = torch.full((1, 4), math.sqrt(G / (4 * C2)), dtype=torch.float64)
    assert float(model.thrust_map.specific_thrust(x)) == pytest.approx(G, rel=0.01)
    assert metadata["training"]["log_options"]["rate"] == 50.0
    args = _parser().parse_args(["evaluate", "--logs", str(tmp_path / "flight_3.ulg"), "--model",
                                 str(tmp_path / "model.pt"), "--json", str(tmp_path / "scores.json")])  # fmt: skip
    assert args.run(args) == 0
    table = capsys.readouterr().out
    scores = json.loads((tmp_path / "scores.json").read_text())
    expected = one_step_rmse(reading_logs(args, metadata)[0], model)
    for name in ("analytic", "learned"):
        assert scores[name]["accel_rmse"] == pytest.approx(expected[name], rel=1e-9)
    row = next(line for line in table.splitlines() if line.startswith("accel_rmse"))
    assert [float(word) for word in row.split()[2:4]] == pytest.approx(
        [expected["analytic"], expected["learned"]], rel=1e-3)  # fmt: skip
    args = _parser().parse_args(["solve", "figure8", "--model", str(tmp_path / "model.pt"), "--tf", "0.1"])
    assert args.run(args) == 2
    assert "needs the 16-state quadrotor model" in capsys.readouterr().err
    # fly refuses it by name when the case is built, before any solve or flight.
    assert main(["fly", "figure8", "--controller", "policy", "--model", str(tmp_path / "model.pt"),
                 "--duration", "0.1", "--quiet"]) == 2
    assert "flying figure8 on a model needs the 16-state quadrotor model" in capsys.readouterr().err
    # Our own 16-state logs need rotor speeds: a ULog without them with --command rotor_speeds is refused.
    args = _parser().parse_args(["train", "--logs", str(tmp_path), "--out", str(tmp_path / "m2.pt"),
                                 "--command", "rotor_speeds", "--vehicle", "rotorpy-hummingbird"])  # fmt: skip
    assert args.run(args) == 2 and "rotor_speeds" in capsys.readouterr().err


def test_one_long_log_is_split_by_segment(tmp_path, capsys):
    write_flight_ulog(tmp_path / "long.ulg", ulog_flight(0, duration=12.0))
    argv = ["train", "--logs", str(tmp_path / "long.ulg"), "--out", str(tmp_path / "model.pt"), "--epochs", "1",
            "--segment", "3", "--quiet"]  # fmt: skip
    args = _parser().parse_args(argv)
    assert args.run(args) == 0
    out = capsys.readouterr().out
    assert "cut 1 log(s) into 4 segments of 3 s" in out
    assert np.isfinite(load_checkpoint(tmp_path / "model.pt")[1]["training"]["final_validation_loss"])
