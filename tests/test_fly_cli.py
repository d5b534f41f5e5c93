"""``python -m torch_gtddp fly``: bad input refused by name before flying, and a short flight's report."""

from __future__ import annotations

import argparse
import json
import math
import statistics

import pytest
import torch
from scipy import stats as scipy_stats

from torch_gtddp.cli import main


@pytest.fixture
def never_flies(monkeypatch):
    def fly_case(case, *, progress=False):
        raise AssertionError("fly_case was called")

    monkeypatch.setattr("torch_gtddp.cli.fly.fly_case", fly_case)


@pytest.mark.parametrize(("argv", "named"), [
    (["fly", "spiral"], "path: expected one of"),
    (["fly", "figure8", "--controller", "pid"], "--controller: expected one of"),
    (["fly", "figure8", "--horizon", "0.555"], "--horizon: expected a whole multiple of dt"),
    (["fly", "figure8", "--runs", "0"], "--runs: expected an integer >= 1, got 0"),
    (["fly", "figure8", "--wind", "constant", "--wind-vector", "4.4", "0"], "--wind-vector: expected 3 components"),
    (["fly", "figure8", "--wind", "dryden", "--gust-intensity", "1"], "--gust-intensity: expected 3 components"),
    (["fly", "figure8", "--wind", "hurricane"], "--wind: expected one of"),
    (["fly", "figure8", "--wind-vector", "1", "0", "0"], "given with --wind none"),
])
def test_bad_input_is_refused_by_name_before_any_flight(never_flies, capsys, argv, named):
    assert main(argv) == 2
    assert named in capsys.readouterr().err


def test_existing_report_is_not_overwritten(never_flies, tmp_path, capsys):
    report = tmp_path / "fly.json"
    report.write_text("keep me")
    assert main(["fly", "hover", "--json", str(report), "--quiet"]) == 2
    assert report.read_text() == "keep me" and "--overwrite" in capsys.readouterr().err


def test_a_short_mpc_flight_reports_the_runners_figures(tmp_path, monkeypatch, capsys):
    flights = []
    from torch_gtddp.cli import fly as fly_command

    real = fly_command.fly_case
    monkeypatch.setattr(fly_command, "fly_case", lambda case, progress=False: flights.append(real(case)) or flights[-1])
    report = tmp_path / "fly.json"
    argv = ["fly", "hover", "--truth", "model", "--runs", "2", "--duration", "0.2", "--horizon", "0.3",
            "--wind", "constant", "--wind-vector", "2", "0", "0", "--json", str(report), "--quiet"]
    assert main(argv) == 0
    data = json.loads(report.read_text())
    flight = flights[0]
    # The RMSE by hand: the hover target is the start of the path, held.
    target = fly_command.reference_positions(flight_case(argv), flight.t)
    expected = ((flight.x[..., :3] - target) ** 2).sum(-1).mean(-1).sqrt()
    assert data["runs"] == 2 and data["crashed"] == 0
    assert data["rmse_m"] == pytest.approx(expected.tolist(), rel=1e-12)
    assert data["rmse_mean_m"] == pytest.approx(float(expected.mean()), rel=1e-12)
    # The 95 % interval of the mean by Student's t (one degree of freedom), from the flown runs.
    runs = expected.numpy()
    half = scipy_stats.t.ppf(0.975, runs.size - 1) * runs.std(ddof=1) / math.sqrt(runs.size)
    assert data["rmse_ci95_m"] == pytest.approx([runs.mean() - half, runs.mean() + half], rel=1e-9)
    # 0.2 s at 0.01 s is 20 control steps: a solve at each but the first, which flies the start's plan.
    latency = sorted(flight.stats["latency_ms"])
    assert data["latency_ms"]["solves"] == len(latency) == 19
    assert data["latency_ms"]["p50"] == pytest.approx(statistics.median(latency), rel=1e-12)
    assert data["latency_ms"]["max"] == latency[-1]
    assert data["latency_ms"]["per_run_p50"] == pytest.approx(statistics.median(latency) / 2, rel=1e-12)
    assert all(math.isfinite(v) for v in data["rmse_m"])
    assert torch.isfinite(flight.x).all()


def flight_case(argv):
    from torch_gtddp.cli import fly as fly_command

    parser = argparse.ArgumentParser()
    fly_command.register(parser.add_subparsers())
    return fly_command.build_case(parser.parse_args(argv))


def test_a_model_that_cannot_be_loaded_is_refused_by_name(tmp_path, capsys):
    missing = tmp_path / "missing.pt"
    assert main(["fly", "figure8", "--model", str(missing), "--quiet"]) == 2
    assert f"path: {missing} is not a file" in capsys.readouterr().err
