"""MPC on a learned wind-input model in rotorpy: the wind known, estimated, or played against."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest
import torch
from helpers import rotor_drag_model

from torch_gtddp.cli import main
from torch_gtddp.flight.cases import FlightCase, fly_cases
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.simulator.wind import Wind
from torch_gtddp.training.checkpoint import save_model

VEHICLE = "rotorpy-hummingbird"


@pytest.fixture(scope="module")
def learned_model(tmp_path_factory):
    """A wind-input model trained on five 2 s rotorpy flights in constant wind (the default
    linear head on the aero products, fitted in closed form), saved as a checkpoint."""
    pytest.importorskip("rotorpy")
    from torch_gtddp.training.fit import DEFAULT_MODEL_CONFIG, TrainingOptions, train_model
    from torch_gtddp.training.simulate import simulate_flights

    logs = [log for log, _ in simulate_flights(5, seed=3, wind="constant", duration=2.0, progress=False)]
    config = dataclasses.replace(DEFAULT_MODEL_CONFIG, vehicle=VEHICLE, wind_input=True)
    model, _ = train_model(logs, config, TrainingOptions(progress=False))
    return save_model(model, tmp_path_factory.mktemp("learned") / "model.pt")


@pytest.mark.outcome
def test_learned_mpc_told_the_true_wind_tracks_better_than_told_there_is_none(learned_model):
    common = dict(path="figure8", controller="mpc", adversary=False, model=str(learned_model), horizon=0.3,
                  duration=1.0, runs=1, start_error=0.0, wind=Wind.constant((0.0, 4.4, 0.0)))
    known, blind = fly_cases([FlightCase(estimator="known-wind", **common)]) + fly_cases(
        [FlightCase(estimator="off", **common)])
    assert not bool(known.crashed.any() | blind.crashed.any())
    # The known wind is what the estimate reads, step by step.
    torch.testing.assert_close(known.stats["estimates"], known.exogenous[:, :-1])
    assert float(known.rmse.max()) < 0.5 * float(blind.rmse.min())


def test_fly_with_the_wind_estimate_and_the_budgeted_wind_game_reports_both(tmp_path, capsys, monkeypatch):
    from torch_gtddp.cli import fly as fly_cli

    flown = []

    def keeping_the_flight(flight, case):
        flown.append(flight)
        return report_of(flight, case)

    report_of = fly_cli.flight_report
    monkeypatch.setattr(fly_cli, "flight_report", keeping_the_flight)
    model = save_model(rotor_drag_model(VEHICLE), tmp_path / "drag.pt")
    out, report = tmp_path / "pngs", tmp_path / "fly.json"
    argv = ["fly", "hover", "--truth", "model", "--model", str(model), "--estimator", "wind", "--wind-budget", "0.5",
            "--runs", "2", "--duration", "0.3", "--horizon", "0.2", "--wind", "constant", "--wind-vector", "2", "0",
            "0", "--json", str(report), "--out", str(out), "--quiet"]
    assert main(argv) == 0
    data = json.loads(report.read_text())
    assert data["controller"] == "GT-DDP-MPC (wind estimate, wind budget 0.5 m/s)"
    (flight,) = flown
    assert not bool(flight.crashed.any())
    # The figures against the flight's own series: the estimate planned with at step k against the
    # true wind of step k (2 m/s along x), measured from after_s on (a flight shorter than that:
    # its last step).
    estimates, wind = flight.stats["estimates"].numpy(), flight.exogenous.numpy()
    steps = estimates.shape[1]
    assert wind.shape[1] == steps + 1 and np.all(wind == [2.0, 0.0, 0.0])
    estimate = data["wind_estimate"]
    start = min(round(estimate["after_s"] / float(flight.t[1] - flight.t[0])), steps - 1)
    error = estimates[:, start:] - np.array([2.0, 0.0, 0.0])
    np.testing.assert_allclose(estimate["rms_m_s"], np.sqrt((error**2).sum(-1).mean(-1)), rtol=1e-12)
    # Our own model as the truth is blind to the wind: the estimate is the wind that explains what
    # the drag model predicts and the truth does not do (its drag), not the 2 m/s blown.
    assert min(estimate["rms_m_s"]) > 0.1
    assert estimate["lag_s"] == {"x": None, "y": None, "z": None}  # a constant wind has no lag to measure
    # The worst case: the largest planned deviation from the estimate, inside the 0.5 m/s box.
    deviation = flight.stats["planned_v"].numpy()
    assert deviation.shape == estimates.shape and np.abs(deviation).max() <= 0.5 * (1 + 1e-9)
    worst = data["worst_case_wind"]
    assert worst["budget_m_s"] == 0.5
    assert worst["max_m_s"] == pytest.approx(float(np.linalg.norm(deviation, axis=-1).max()), rel=1e-12)
    assert worst["max_m_s"] > 0  # the wind plays: the game is not DDP
    for name in ("paths.png", "wind_estimate.png", "worst_wind.png"):
        assert (out / name).stat().st_size > 0
    assert "worst-case wind" in capsys.readouterr().out


def test_the_estimate_of_step_k_is_compared_with_the_wind_of_step_k(tmp_path):
    from torch_gtddp.flight.wind_figures import wind_estimate_error, wind_estimate_lag

    # The known wind, told a wind that changes every step along x and y: the estimate planned with
    # at step k is the wind held over step k, so against it the error is nought and the lag none.
    model = save_model(rotor_drag_model(VEHICLE), tmp_path / "drag.pt")
    case = FlightCase(path="hover", controller="mpc", truth="model", adversary=False, model=str(model), horizon=0.1,
                      duration=0.3, runs=1, estimator="known-wind",
                      wind=Wind.sinusoid((1.0, 0.0, 0.0), (1.0, 0.5, 0.0), (2.0, 3.0, 0.2)))
    (flight,) = fly_cases([case])
    estimates, wind = flight.stats["estimates"], flight.exogenous
    dt = float(flight.t[1] - flight.t[0])
    assert float((wind[:, 1:, :2] - wind[:, :-1, :2]).abs().amax((0, 1)).min()) > 1e-2  # a step late would show
    torch.testing.assert_close(estimates, wind[:, :-1], rtol=0, atol=0)
    assert wind_estimate_lag(flight) == {"x": 0.0, "y": 0.0, "z": None}
    assert wind_estimate_error(flight, after=0.0)["rms_m_s"] == [0.0]
    # An estimate that trails the wind by three steps: the lag found is those three steps, and the
    # RMS error that of the delayed copy.
    late = torch.cat((wind[:, :1].expand(-1, 3, -1), wind[:, :-4]), 1)
    trailing = dataclasses.replace(flight, stats={**flight.stats, "estimates": late})
    lags = wind_estimate_lag(trailing)
    assert lags["x"] == pytest.approx(3 * dt) and lags["y"] == pytest.approx(3 * dt) and lags["z"] is None
    error = (late - wind[:, :-1]).numpy()
    rms = wind_estimate_error(trailing, after=0.0)["rms_m_s"]
    np.testing.assert_allclose(rms, np.sqrt((error**2).sum(-1).mean(-1)), rtol=1e-12)


@pytest.mark.parametrize(("argv", "named"), [
    (["fly", "figure8", "--estimator", "wind", "--wind-budget", "1", "--no-adversary"],
     "--wind-budget: the budgeted wind game needs"),
    (["fly", "figure8", "--wind-budget", "1"], "--wind-budget: the budgeted wind game needs"),
    (["fly", "figure8", "--estimator", "psychic"], "invalid choice"),
])
def test_wind_estimates_and_wind_games_are_refused_without_what_they_need(capsys, argv, named):
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's own refusal of a choice
        code = stop.code
    assert code == 2
    assert named in capsys.readouterr().err


def _accel_rmse_by_hand(flight, model, run: int) -> float:
    """The model's one-step RMSE [m/s^2] on one run of a flight, from the flight's own samples: the
    model's acceleration at each interior sample, under the command as the vehicle took it (clipped
    to the rotor limits) and the wind, against central differences of the velocity."""
    params = vehicle_params(VEHICLE)
    x, wind = flight.x[run], flight.exogenous[run]
    u = flight.command[run].clamp(params.rotor_speed_min, params.rotor_speed_max)
    dt = float(flight.t[1] - flight.t[0])
    with torch.no_grad():
        central = (x[2:, 6:9] - x[:-2, 6:9]) / (2 * dt)
        error = model.state_derivative(x[1:-1], u[1:], wind[1:-1])[:, 6:9] - central
    return float(error.square().sum(-1).mean().sqrt())


def test_a_flight_sweep_records_the_wind_estimate_and_the_models_errors_where_there_are_some(tmp_path,
                                                                                         monkeypatch):
    from torch_gtddp.sweeps import flight_task, run_sweep, spec_from_dict

    flown = []  # (case, flight) of every flight the sweep flies, kept for the figures below

    def keeping_the_flights(cases, **kwargs):
        flights = fly_cases(cases, **kwargs)
        flown.extend(zip(cases, flights))
        return flights

    monkeypatch.setattr(flight_task, "fly_cases", keeping_the_flights)

    model = save_model(rotor_drag_model(VEHICLE), tmp_path / "drag.pt")
    spec = spec_from_dict({
        "name": "wind metrics", "task": "flight", "draws": 2, "seed": 1,
        "fixed": {"path": "hover", "controller": "mpc", "truth": "model", "duration": 1.2, "horizon": 0.2,
                  "adversary": False, "model": str(model), "wind": {"kind": "constant", "vector": [1.0, 0.0, 0.0]}},
        "axes": {"estimator": {"values": ["generic", "wind"]}},
        "metrics": ["rmse", "wind_estimate_rms", "worst_wind_max", "model_accel_rmse", "model_position_error_1s",
                    "latency_p50_ms"],
    })
    started = time.perf_counter()
    table = run_sweep(spec, tmp_path / "sweep").raise_if_failed().table.to_pandas().sort_values(["estimator", "draw"])
    elapsed_ms = 1e3 * (time.perf_counter() - started)
    generic, wind = table[table.estimator == "generic"], table[table.estimator == "wind"]
    assert generic.wind_estimate_rms.isna().all() and np.isfinite(wind.wind_estimate_rms).all()
    assert table.worst_wind_max.isna().all()  # no wind game
    # The model's errors are those of the runs flown, worked out here from the flight's samples: the
    # truth lacks the drag the model predicts, so they are far from nought.
    (flight,) = [f for case, f in flown if case.estimator == "wind"]
    # The median solve step is at most twice the mean one, and a flight's solve steps together took
    # less than the sweep: a latency in microseconds or nanoseconds would not fit.
    solves = len(flight.stats["latency_ms"])
    assert solves >= 100 and ((table.latency_p50_ms > 0) & (table.latency_p50_ms <= 2 * elapsed_ms / solves)).all()
    expected = [_accel_rmse_by_hand(flight, rotor_drag_model(VEHICLE), run) for run in range(2)]
    np.testing.assert_allclose(wind.model_accel_rmse, expected, rtol=1e-9)
    assert min(expected) > 0.1 and (wind.model_position_error_1s > 0.1).all()


def test_a_model_that_is_the_truth_scores_no_error_on_the_flights_it_flies():
    from torch_gtddp.flight.model_quality import model_errors
    from torch_gtddp.flight.runner import fly
    from torch_gtddp.flight.truths import quadrotor_model_truth

    drag = rotor_drag_model(VEHICLE)
    hover = drag.analytic.hover_state()

    class Hover:
        name = "hover"

        def reset(self, t0, x):
            pass

        def control(self, t, x):  # the hover speeds plus a slow wobble, so that the flight moves
            return hover[12:].expand(x.shape[0], 4) * (1 + 0.01 * math.sin(3 * t) * torch.tensor([1, 0, -1, 0]))

    x0 = hover.expand(2, 16).clone()
    wind = torch.zeros(2, 151, 3, dtype=torch.float64)
    wind[0, :, 0], wind[1, :, 1] = 2.0, -1.0
    flight = fly(Hover(), quadrotor_model_truth(drag, substeps=8), x0, duration=1.5, rate=100.0, exogenous=wind)
    errors = model_errors(flight, drag)
    assert (errors["model_accel_rmse"] < 2e-3).all()  # central differences of the logged velocity
    assert (errors["model_position_error_1s"] < 1e-5).all()  # two rk4 substeps against eight
