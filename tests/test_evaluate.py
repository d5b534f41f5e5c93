"""Evaluation of analytic against learned models (training/evaluate.py) and the train/evaluate CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json

import pytest
import torch

from torch_gtddp.cli import evaluate as evaluate_cli
from torch_gtddp.cli import train as train_cli
from torch_gtddp.models.quadrotor import QuadrotorDynamics, rotation_matrix
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.quaternions import quaternion_from_euler_zxy
from torch_gtddp.training.checkpoint import save_model
from torch_gtddp.training.evaluate import evaluate_models, format_table
from torch_gtddp.training.logs import FlightLog, save_log
from torch_gtddp.training.model import LearnedModelConfig, LearnedQuadrotorDynamics, freeze
from torch_gtddp.training.rollout import rollout_held_inputs

VEHICLE = "rotorpy-hummingbird"
BODY_ACCEL = torch.tensor([0.4, -0.3, 0.5], dtype=torch.float64)  # the "drag" the analytic model lacks


@pytest.fixture(scope="module")
def synthetic_logs() -> list[FlightLog]:
    """Two flights of `make_synthetic_logs`, made once for the module (the fine rk4 is slow)."""
    return make_synthetic_logs((0, 1))


def make_synthetic_logs(seeds, duration: float = 1.5, dt: float = 0.01) -> list[FlightLog]:
    """Flights of the analytic model plus a constant body-frame acceleration BODY_ACCEL,
    integrated finely (rk4, 5 substeps) under small held sinusoidal inputs, one per seed,
    all in one batched rollout."""
    dynamics = QuadrotorDynamics(vehicle_params(VEHICLE))
    steps = round(duration / dt)
    t = torch.arange(steps + 1, dtype=torch.float64) * dt
    amplitude = torch.tensor([0.5, 2e-3, 2e-3, 2e-4], dtype=torch.float64)
    phases = [torch.rand(4, generator=torch.Generator().manual_seed(s), dtype=torch.float64) * 6.0 for s in seeds]
    u = torch.stack([amplitude * torch.sin(3.0 * t[:, None] + phase) for phase in phases])  # (F, steps+1, 4)

    def truth(x, u_k, wind):
        dx = dynamics(x, u_k, torch.zeros_like(u_k))
        extra = (rotation_matrix(x[..., 3:6]) * BODY_ACCEL).sum(-1)  # R c, batched
        return torch.cat((dx[..., :6], dx[..., 6:9] + extra, dx[..., 9:]), -1)

    x0 = dynamics.hover_state().expand(len(seeds), 16)
    still_air = torch.zeros(len(seeds), steps, 3, dtype=torch.float64)
    x = rollout_held_inputs(truth, x0, u[:, :-1], still_air, dt, substeps=5)
    return [
        FlightLog(
            t=t, pos=x[f, :, 0:3], vel=x[f, :, 6:9], quat=quaternion_from_euler_zxy(x[f, :, 3:6]),
            body_rates=x[f, :, 9:12], rotor_speeds=x[f, :, 12:16],
            rotor_speeds_cmd=dynamics.motor_command_for_input(u[f]),
            wind=torch.zeros(steps + 1, 3, dtype=torch.float64), source=f"synthetic_{seed}",
        )
        for f, seed in enumerate(seeds)
    ]


def corrected_model() -> LearnedQuadrotorDynamics:
    """A residual model whose (zero) network outputs exactly BODY_ACCEL: the truth above."""
    model = LearnedQuadrotorDynamics(LearnedModelConfig(vehicle=VEHICLE))
    model.set_normalization(
        torch.zeros(17, dtype=torch.float64), torch.ones(17, dtype=torch.float64),
        torch.cat((BODY_ACCEL, torch.zeros(3, dtype=torch.float64))), torch.ones(6, dtype=torch.float64),
    )
    return freeze(model)


def test_evaluation_scores_a_known_correction_against_closed_forms(synthetic_logs):
    logs = synthetic_logs
    results = evaluate_models(logs, corrected_model())
    analytic, learned, cut = results["analytic"], results["learned"], results["cut_percent"]
    for key in ("accel_rmse", "angular_accel_rmse", "position_error_0.5s", "position_error_1.0s",
                "position_error_0.5s_p90", "position_error_1.0s_p90"):
        assert key in analytic and key in learned and key in cut
    # The analytic model misses exactly |BODY_ACCEL| of acceleration at every sample...
    assert analytic["accel_rmse"] == pytest.approx(float(BODY_ACCEL.norm()), rel=0.02)
    # ...and open loop drifts by |c| t^2 / 2 (attitude stays near level): 0.354 m at 1 s.
    assert analytic["position_error_1.0s"] == pytest.approx(0.5 * float(BODY_ACCEL.norm()), rel=0.1)
    # The corrected model is the truth: what is left is central-difference and rk4 error.
    assert learned["accel_rmse"] < 0.02 * analytic["accel_rmse"]
    assert learned["position_error_1.0s"] < 1e-3
    assert cut["accel_rmse"] > 98 and cut["position_error_1.0s"] > 98
    # Starts every 0.25 s (25 samples) whose 1.0 s (100-step) window fits in the 151 samples.
    assert logs[0].num_samples == 151 and results["num_starts"] == 2 * len((0, 25, 50))
    assert "cut %" in format_table(results)


def test_evaluation_rejects_a_wind_model_on_logs_without_wind(synthetic_logs):
    log = synthetic_logs[0]
    no_wind = dataclasses.replace(log, wind=None)
    model = freeze(LearnedQuadrotorDynamics(LearnedModelConfig(vehicle=VEHICLE, wind_input=True)))
    with pytest.raises(ValueError, match="wind"):
        evaluate_models([no_wind], model)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command", required=True)
    train_cli.register(commands)
    evaluate_cli.register(commands)
    return parser


def test_evaluate_command_writes_json_and_figures_and_refuses_to_overwrite(synthetic_logs, tmp_path, capsys):
    logs_dir = tmp_path / "logs"
    logs_dir.mkdir()
    for seed, log in enumerate(synthetic_logs):
        save_log(log, logs_dir / f"flight_{seed}.npz")
    model_path = save_model(corrected_model(), tmp_path / "model.pt")
    argv = ["evaluate", "--logs", str(logs_dir), "--model", str(model_path)]
    argv += ["--json", str(tmp_path / "r.json"), "--out", str(tmp_path / "figs")]
    args = _parser().parse_args(argv)
    assert args.run(args) == 0
    results = json.loads((tmp_path / "r.json").read_text())
    assert set(results) >= {"analytic", "learned", "cut_percent"}
    assert all((tmp_path / "figs" / name).is_file() for name in ("accelerations.png", "error_histograms.png"))
    assert "analytic" in capsys.readouterr().out
    args = _parser().parse_args(argv)
    assert args.run(args) == 2 and "--overwrite" in capsys.readouterr().err
    args = _parser().parse_args(["evaluate", "--logs", str(logs_dir), "--model", str(tmp_path / "missing.pt")])
    assert args.run(args) == 2 and "error:" in capsys.readouterr().err


def test_train_command_rejects_bad_input_and_existing_output(tmp_path, capsys):
    (tmp_path / "model.pt").write_bytes(b"x")
    train = ["train", "--logs", str(tmp_path), "--out"]
    args = _parser().parse_args(train + [str(tmp_path / "model.pt"), "--vehicle", VEHICLE])
    assert args.run(args) == 2 and "--overwrite" in capsys.readouterr().err
    args = _parser().parse_args(train + [str(tmp_path / "new.pt"), "--vehicle", "nope"])
    assert args.run(args) == 2 and "vehicle" in capsys.readouterr().err
