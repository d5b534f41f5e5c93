"""The rotorpy truth simulator: reproducible for a seed, written logs load, settings recorded."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

pytest.importorskip("rotorpy")

from torch_gtddp.cli.simulate import register  # noqa: E402
from torch_gtddp.simulator.wind import dryden_unit_std  # noqa: E402
from torch_gtddp.training.logs import LOG_KEYS, load_log, load_logs  # noqa: E402
from torch_gtddp.training.simulate import simulate_flights, simulate_to_folder  # noqa: E402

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


def test_envelope_options_draw_within_their_bounds_and_mil_gusts_match_the_specification():
    from torch_gtddp.training.simulate import SimulationEnvelope, draw_path, draw_wind, minsnap_peak_speed

    envelope = SimulationEnvelope(max_speed=2.5, wind_speed=(1.0, 5.0), gusts="moderate")
    rng = np.random.default_rng(4)
    for _ in range(6):
        wind = draw_wind(rng, "windy", envelope)
        assert wind["kind"] in ("constant", "dryden")  # windy: never still air
        if wind["kind"] == "constant":
            assert 1.0 <= np.hypot(*wind["wind"][:2]) <= 5.0
        else:
            assert 1.0 <= np.hypot(*wind["avg_wind"][:2]) <= 5.0
            # MIL-F-8785C at h = 2 m = 6.56 ft: sigma_w = 0.1 W20 (30 kt moderate), sigma_u = sigma_w / (0.177 +
            # 0.000823 h)^0.4.
            sigma_w = 0.1 * 30 * 0.514444
            assert wind["gust_std"] == pytest.approx([sigma_w / (0.177 + 0.000823 * 2 / 0.3048) ** 0.4] * 2 + [sigma_w])
    paths = [draw_path(rng, envelope) for _ in range(12)]
    for path in paths:
        if path["kind"] in ("circle", "figure_eight"):
            speed = 2 * np.pi * path["radius"][0] * path["freq"][0] if path["kind"] == "circle" else \
                path["a"] * np.hypot(path["A"], 2 * path["B"])
            assert 0.5 <= speed <= 2.5 + 1e-9
    minsnap = [p for p in paths if p["kind"] == "minsnap"]
    assert minsnap  # this seed draws some
    path = minsnap[0]
    assert minsnap_peak_speed(np.array(path["points"]), path["v_avg"]) == pytest.approx(path["peak_speed"], rel=1e-3)
    assert 0.5 <= path["peak_speed"] <= 2.5
    with pytest.raises(ValueError, match="gusts"):
        SimulationEnvelope(gusts="stormy")


def test_settling_drops_the_start_of_the_same_flight():
    from torch_gtddp.training.simulate import SimulationEnvelope

    whole = simulate_flights(1, seed=21, wind="constant", duration=0.5, progress=False)[0][0]
    settled = simulate_flights(1, seed=21, wind="constant", duration=0.3, progress=False,
                               envelope=SimulationEnvelope(settle=0.2))[0][0]  # fmt: skip
    assert settled.num_samples == 31 and float(settled.t[0]) == 0.0
    for key in ("pos", "vel", "quat", "rotor_speeds", "rotor_speeds_cmd", "wind"):
        torch.testing.assert_close(getattr(settled, key), getattr(whole, key)[20:51], rtol=0, atol=0, msg=key)
