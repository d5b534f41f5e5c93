"""The rotorpy truth simulator: reproducible for a seed, written logs load, settings recorded."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

pytest.importorskip("rotorpy")

from torch_gtddp.cli.simulate import register  # noqa: E402
from torch_gtddp.training.logs import LOG_KEYS, load_log, load_logs  # noqa: E402
from torch_gtddp.training.simulate import dryden_unit_std, simulate_flights, simulate_to_folder  # noqa: E402

KEYS = LOG_KEYS + ("wind",)


def same_logs(first, second) -> bool:
    return all(torch.equal(getattr(a, key), getattr(b, key)) for (a, _), (b, _) in zip(first, second) for key in KEYS)


@pytest.fixture(scope="module")
def two_flights():
    return simulate_flights(2, seed=7, wind="dryden", duration=1.5, progress=False)


def test_same_seed_same_flights_other_seed_other_flights(two_flights):
    again = simulate_flights(2, seed=7, wind="dryden", duration=1.5, progress=False)
    assert same_logs(two_flights, again)
    assert [s["path"] for _, s in two_flights] == [s["path"] for _, s in again]
    other = simulate_flights(1, seed=8, wind="dryden", duration=1.5, progress=False)
    assert not torch.equal(other[0][0].pos, two_flights[0][0].pos)


def test_flights_are_sane_and_the_command_is_what_rotorpy_applied(two_flights):
    for log, settings in two_flights:
        assert log.t.shape == (151,) and log.dt == pytest.approx(0.01, rel=1e-12)
        assert settings["wind"]["kind"] == "dryden" and settings["path"]["kind"] in (
            "circle", "figure_eight", "minsnap", "hover",
        )  # fmt: skip
        assert log.wind.abs().max() > 0
        # The motors follow w_dot = (w_cmd - w) / tau_m with w_cmd held over the step: the
        # exact solution of that linear ODE gives the next rotor speed (rotorpy integrates it with
        # scipy's RK45 at its default rtol = 1e-3, hence the tolerance).
        decay = np.exp(-0.01 / 0.005)
        predicted = log.rotor_speeds_cmd[:-1] + (log.rotor_speeds[:-1] - log.rotor_speeds_cmd[:-1]) * decay
        torch.testing.assert_close(log.rotor_speeds[1:], predicted, rtol=3e-3, atol=0.5)


def test_dryden_scaling_matches_a_long_run_of_rotorpys_filter():
    from rotorpy.wind.dryden_winds import DrydenGust

    np.random.seed(0)
    gust = DrydenGust(dt=0.01, avg_wind=np.zeros(3), sig_wind=np.ones(3), altitude=2.0)
    samples = np.array([gust.update(0.0, None)[2] for _ in range(30000)])[2000:]
    # The vertical filter's time constant is ~1.6 s, so 280 s hold ~170 independent samples.
    assert samples.std() == pytest.approx(dryden_unit_std(0.01)[2], rel=0.15)


def test_written_run_loads_records_settings_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "run"
    paths = simulate_to_folder(out, 2, seed=3, wind="constant", duration=0.5, progress=False)
    assert [p.name for p in paths] == ["flight_000.npz", "flight_001.npz"]
    logs = load_logs(out)
    assert len(logs) == 2 and load_log(paths[0]).t.shape == (51,)
    settings = json.loads((out / "settings.json").read_text())
    assert settings["seed"] == 3 and settings["duration"] == 0.5 and settings["vehicle"] == "rotorpy-hummingbird"
    assert settings["rotorpy_version"]
    for log, flight in zip(logs, settings["flights"]):
        assert flight["wind"]["kind"] == "constant"
        torch.testing.assert_close(log.wind[0], torch.tensor(flight["wind"]["wind"], dtype=torch.float64))
    with pytest.raises(FileExistsError, match="flight_000.npz"):
        simulate_to_folder(out, 1, seed=3, duration=0.5, progress=False)
    simulate_to_folder(out, 1, seed=4, duration=0.5, progress=False, overwrite=True, file_format="csv")
    assert sorted(p.name for p in out.iterdir()) == ["flight_000.csv", "settings.json"]


def test_cli_contract(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["simulate", "--flights", "1", "--out", str(tmp_path), "--seed", "1", "--wind", "gale"])
    assert args.run(args) == 2
    assert "error: wind" in capsys.readouterr().err
    argv = ["simulate", "--flights", "1", "--out", str(tmp_path), "--seed", "1", "--duration", "0.3", "--quiet"]
    args = parser.parse_args(argv)
    assert args.run(args) == 0 and (tmp_path / "flight_000.npz").is_file()
    assert args.run(args) == 2  # refuses to overwrite
