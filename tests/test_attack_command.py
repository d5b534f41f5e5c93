"""The attack command end to end, and a flight case as an attack target against `fly_case`."""

import json

import pytest
import torch

from torch_gtddp.cli import main
from torch_gtddp.flight.attack import FlightCaseTarget, flight_box
from torch_gtddp.flight.cases import FlightCase, fly_case
from torch_gtddp.flight.rotorpy_bridge import Wind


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
