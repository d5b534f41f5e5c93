"""MPC on a learned wind-input model in rotorpy: the wind known, estimated, or played against."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from helpers import rotor_drag_model

from torch_gtddp.cli import main
from torch_gtddp.flight.cases import FlightCase, fly_cases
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
                  duration=1.5, runs=2, start_error=0.0, wind=Wind.constant((0.0, 4.4, 0.0)))
    known, blind = fly_cases([FlightCase(estimator="known-wind", **common)]) + fly_cases(
        [FlightCase(estimator="off", **common)])
    assert not bool(known.crashed.any() | blind.crashed.any())
    # The known wind is what the estimate reads, step by step.
    torch.testing.assert_close(known.stats["estimates"], known.exogenous[:, :-1])
    assert float(known.rmse.max()) < 0.5 * float(blind.rmse.min())


def test_fly_with_the_wind_estimate_and_the_budgeted_wind_game_reports_both(tmp_path, capsys):
    model = save_model(rotor_drag_model(VEHICLE), tmp_path / "drag.pt")
    out, report = tmp_path / "pngs", tmp_path / "fly.json"
    argv = ["fly", "hover", "--truth", "model", "--model", str(model), "--estimator", "wind", "--wind-budget", "0.5",
            "--runs", "2", "--duration", "0.3", "--horizon", "0.2", "--wind", "constant", "--wind-vector", "2", "0",
            "0", "--json", str(report), "--out", str(out), "--quiet"]
    assert main(argv) == 0
    data = json.loads(report.read_text())
    assert data["controller"] == "GT-DDP-MPC (wind estimate, wind budget 0.5 m/s)"
    # Our own model as the truth is blind to the wind: the estimate is the wind that explains what
    # the drag model predicts and the truth does not do (its drag), finite and bounded.
    estimate = data["wind_estimate"]
    assert all(math.isfinite(v) for v in estimate["rms_m_s"]) and set(estimate["lag_s"]) == {"x", "y", "z"}
    worst = data["worst_case_wind"]
    assert worst["budget_m_s"] == 0.5 and 0 <= worst["max_m_s"] <= 0.5 * math.sqrt(3) * (1 + 1e-9)
    for name in ("paths.png", "wind_estimate.png", "worst_wind.png"):
        assert (out / name).stat().st_size > 0
    assert "worst-case wind" in capsys.readouterr().out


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


def test_a_flight_sweep_records_the_wind_estimate_and_the_models_errors_where_there_are_some(tmp_path):
    from torch_gtddp.flight.model_quality import model_errors
    from torch_gtddp.sweeps import run_sweep, spec_from_dict

    model = save_model(rotor_drag_model(VEHICLE), tmp_path / "drag.pt")
    spec = spec_from_dict({
        "name": "wind metrics", "task": "flight", "draws": 2, "seed": 1,
        "fixed": {"path": "hover", "controller": "mpc", "truth": "model", "duration": 1.2, "horizon": 0.2,
                  "adversary": False, "model": str(model), "wind": {"kind": "constant", "vector": [1.0, 0.0, 0.0]}},
        "axes": {"estimator": {"values": ["generic", "wind"]}},
        "metrics": ["rmse", "wind_estimate_rms", "worst_wind_max", "model_accel_rmse", "model_position_error_1s",
                    "latency_p50_ms"],
    })
    table = run_sweep(spec, tmp_path / "sweep").raise_if_failed().table.to_pandas().sort_values(["estimator", "draw"])
    generic, wind = table[table.estimator == "generic"], table[table.estimator == "wind"]
    assert generic.wind_estimate_rms.isna().all() and np.isfinite(wind.wind_estimate_rms).all()
    assert table.worst_wind_max.isna().all()  # no wind game
    assert (table.latency_p50_ms > 0).all()
    # The model's errors are those of the runs flown: the same figures as model_errors on the flight.
    flight = fly_cases([FlightCase(path="hover", controller="mpc", truth="model", duration=1.2, horizon=0.2,
                                   adversary=False, model=str(model), estimator="wind", runs=2, seed=1,
                                   wind=Wind.constant((1.0, 0.0, 0.0)))])[0]
    expected = model_errors(flight, rotor_drag_model(VEHICLE))
    np.testing.assert_allclose(wind.model_accel_rmse, expected["model_accel_rmse"], rtol=1e-9)
    np.testing.assert_allclose(wind.model_position_error_1s, expected["model_position_error_1s"], rtol=1e-9)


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
