"""The attack command end to end, and a flight case as an attack target against `fly_case`."""

import json

import pytest
import torch

from torch_gtddp.cli import main
from torch_gtddp.flight.attack import FlightCaseTarget, flight_box
from torch_gtddp.flight.cases import FlightCase, fly_case
from torch_gtddp.simulator.wind import Wind


def test_attack_pendulum_writes_its_report_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "attack"
    args = ["attack", "pendulum", "--Rv", "0.05", "--budget", "5", "--out", str(out), "--draws", "50",
            "--population", "16", "--generations", "3", "--restarts", "2"]
    assert main(args) == 0
    report = json.loads((out / "attack.json").read_text())
    for name in ("disturbance.png", "flight.png", "progress.png"):
        assert (out / name).stat().st_size > 0
    assert report["controller"] == "GT-DDP R_v=0.05"
    assert report["worst_cost"] >= report["random"]["worst_cost"] > report["nominal_cost"]
    assert max(abs(v) for piece in report["worst_z"] for v in piece) <= 1.0
    # the best response on the model, flown as a candidate, beats the random draws
    assert report["given"]["cost"] > report["random"]["worst_cost"]
    assert report["worst_cost"] == max(report[k]["cost"] for k in ("gradient", "cross_entropy", "given"))
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_a_bad_budget_is_refused_by_name(tmp_path, capsys):
    assert main(["attack", "figure8", "--controller", "se3", "--budget", "-1", "--duration", "0.1",
                 "--out", str(tmp_path)]) == 2
    assert "half_width" in capsys.readouterr().err


@pytest.mark.outcome
def test_the_box_centre_is_the_case_flown_in_its_mean_wind():
    case = FlightCase(path="hover", controller="se3", wind=Wind("constant", (1.0, -0.5, 0.0)), duration=0.3,
                      start_error=0.0)
    target = FlightCaseTarget(case, flight_box(case, 1.5, 3))
    costs = target.evaluate(torch.tensor([[[0.0] * 3] * 3, [[1.0, -1.0, 1.0]] * 3], dtype=torch.float64))
    reference = fly_case(case)
    # rotorpy's batched dopri5 takes one adaptive step for the batch: equal to its tolerance
    assert float(costs[0]) == pytest.approx(float(reference.rmse[0]), rel=1e-6)
    assert float(costs[1]) != pytest.approx(float(costs[0]), rel=1e-3)  # the wind reached the truth
    assert target.flights == 1


def test_the_wrench_attack_flies_the_offline_policy_in_the_model_it_was_solved_on():
    from torch_gtddp.flight.attack import wrench_target
    from torch_gtddp.flight.cases import policy_solve, reference_positions, sample_times

    case = FlightCase(path="figure8", controller="policy", adversary=False, duration=0.3, start_error=0.0, max_iter=5)
    target = wrench_target(case, 0.5, 0.01, 3)
    # At the box's centre the truth is the solver's own step: the flight replays the solve.
    solved = policy_solve(case).x[0]
    flown = target.flight(torch.zeros(1, 3, 4, dtype=torch.float64)).x[0]
    assert torch.allclose(flown, solved, rtol=0, atol=1e-12)
    planned = ((solved[:, :3] - reference_positions(case, sample_times(case))) ** 2).sum(-1).mean().sqrt()
    nominal = target.evaluate(torch.zeros(1, 3, 4, dtype=torch.float64))
    assert float(nominal[0]) == pytest.approx(float(planned), rel=1e-9)
    pushed = target.differentiable_cost(torch.ones(1, 3, 4, dtype=torch.float64))
    assert float(pushed[0]) > float(nominal[0])
    with pytest.raises(ValueError, match="policy"):
        wrench_target(FlightCase(path="hover", controller="se3", duration=0.3), 0.5, 0.01, 3)


def test_attack_takes_the_wind_game_in_the_attacks_own_box(tmp_path, capsys):
    out = tmp_path / "wind_game"
    args = ["attack", "hover", "--controller", "mpc", "--estimator", "wind", "--wind-budget", "0.5", "--Rv", "10",
            "--wind-vector", "1", "0", "0", "--budget", "0.5", "--duration", "0.1", "--pieces", "2",
            "--population", "2", "--generations", "1", "--draws", "2", "--out", str(out)]
    assert main(args) == 0
    report = json.loads((out / "attack.json").read_text())
    assert report["controller"] == "GT-DDP-MPC (wind estimate, wind budget 0.5 m/s)"
    worst = torch.tensor(report["worst_z"])
    assert tuple(worst.shape) == (2, 3) and float(worst.abs().max()) <= 1.0
    assert report["worst_cost"] is not None and report["worst_cost"] > 0
    capsys.readouterr()
    bad = args[:5] + ["psychic"] + args[6:-1] + [str(tmp_path / "bad")]
    assert main(bad) == 2  # the flight case's own refusal, by name
    assert "estimator: expected one of" in capsys.readouterr().err
