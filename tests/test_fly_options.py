"""``python -m torch_gtddp fly``'s options: each changes what is flown, checked on the flown data.

Every flight is tiny (a hover, a fraction of a second, one or two runs). Each check is an
independent computation from the flown states and commands: the wind against its closed form,
the vehicle's mass from its own thrust and acceleration, rotorpy's SE3 controller called
directly, the count of solves from the control steps, the saddle point's first-order condition.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torch_gtddp.cli import fly as fly_command
from torch_gtddp.cli import main

G = 9.81  # rotorpy's gravity [m/s^2]
HOVER = [0.0, 0.0, 1.0]  # m, the hover path's point


@pytest.fixture
def flown(monkeypatch):
    """The `Flight` of each ``fly`` call, as the command flew it."""
    flights = []
    real = fly_command.fly_case

    def fly_case(case, *, progress=False):
        flights.append(real(case))
        return flights[-1]

    monkeypatch.setattr(fly_command, "fly_case", fly_case)
    return flights


def fly(tmp_path, argv: list[str]) -> dict:
    """Run ``fly`` with ``argv`` and return its JSON report, read strictly (no NaN)."""
    report = tmp_path / "fly.json"
    assert main(["fly", *argv, "--json", str(report), "--quiet", "--overwrite"]) == 0
    return json.loads(report.read_text(), parse_constant=lambda name: pytest.fail(f"{name} in the JSON"))


def rotorpy_params() -> dict:
    from rotorpy.vehicles.hummingbird_params import quad_params

    return quad_params


def flown_mass(flight) -> float:
    """The mass [kg] that the flown run 0 behaves as: its rotors' vertical thrust, k_eta sum w^2
    cos(phi) cos(theta) (the rotor speeds are states 12-15), integrated over the flight by the
    trapezoid rule, over its change of vertical momentum plus gravity's impulse."""
    k_eta = rotorpy_params()["k_eta"]
    x, t = flight.x[0].numpy(), flight.t.numpy()
    vertical_thrust = k_eta * (x[:, 12:16] ** 2).sum(-1) * np.cos(x[:, 3]) * np.cos(x[:, 4])
    impulse = float(np.sum(0.5 * (vertical_thrust[1:] + vertical_thrust[:-1]) * np.diff(t)))
    return impulse / (x[-1, 8] - x[0, 8] + G * (t[-1] - t[0]))


@pytest.mark.outcome
def test_a_flight_where_every_run_crashes_is_still_reported(tmp_path, capsys):
    # A 300 m/s wind blows every run past rotorpy's 20 m/s safety limit in the first step:
    # every figure of the runs is missing, and the report says so instead of failing.
    out = tmp_path / "figures"
    argv = ["hover", "--estimator", "wind", "--wind-budget", "1", "--Rv", "0.3", "--wind", "sinusoid",
            "--wind-vector", "300", "0", "0", "--gust-intensity", "2", "2", "0", "--gust-frequency", "0.6", "0.6",
            "0.2", "--runs", "2", "--duration", "0.01", "--horizon", "0.02", "--out", str(out)]
    data = fly(tmp_path, argv)
    summary = capsys.readouterr().out
    assert data["runs"] == 2 and data["crashed"] == 2 and data["crashed_runs"] == [0, 1]
    assert data["rmse_m"] == [None, None] and data["rmse_mean_m"] is None and data["rmse_ci95_m"] is None
    estimate = data["wind_estimate"]
    assert estimate["rms_m_s"] == [None, None] and estimate["rms_mean_m_s"] is None
    assert all(lag is None for lag in estimate["lag_s"].values())
    worst = data["worst_case_wind"]
    assert worst["budget_m_s"] == 1.0
    assert [worst[name] for name in ("max_m_s", "mean_m_s", "on_box_fraction", "mean_direction")] == [None] * 4
    assert "2 runs, 2 crashed" in summary and "position RMSE [m]: -\n" in summary
    assert "wind estimate: RMS error after 1 s - m/s" in summary and "up to - m/s" in summary
    # Every figure that a flight of one step can draw (no re-solve: no latency histogram).
    assert {p.name for p in out.iterdir()} == {"paths.png", "tracking_error.png", "rotor_speeds.png",
                                              "wind_estimate.png", "worst_wind.png"}


def test_se3_in_rotorpy_flies_rotorpys_controller_on_the_heavier_vehicle(tmp_path, flown):
    from rotorpy.controllers.quadrotor_control import SE3Control

    from torch_gtddp.flight.rotorpy_states import rotorpy_state

    data = fly(tmp_path, ["hover", "--controller", "se3", "--truth", "rotorpy", "--mass-scale", "1.5",
                          "--start-error", "0", "--dt", "0.005", "--duration", "0.3"])
    flight = flown[0]
    assert data["truth"].startswith("rotorpy(") and "mass x1.5" in data["truth"]  # not the batched vehicle
    assert data["controller"] == "SE3" and "latency_ms" not in data  # no solves
    # rotorpy's own controller, with the vehicle's nominal parameters, on the first state.
    state = {key: value[0].numpy() for key, value in rotorpy_state(flight.x[:1, 0]).items()}
    flat = {"x": np.array(HOVER), "x_dot": np.zeros(3), "x_ddot": np.zeros(3), "x_dddot": np.zeros(3),
            "x_ddddot": np.zeros(3), "yaw": 0.0, "yaw_dot": 0.0, "yaw_ddot": 0.0}
    expected = SE3Control(rotorpy_params()).update(0.0, state, flat)["cmd_motor_speeds"]
    np.testing.assert_allclose(flight.command[0, 0].numpy(), expected, rtol=1e-9)
    # The vehicle flown is 1.5 times rotorpy's 0.5 kg (its drag at these speeds is below 1 %).
    assert flown_mass(flight) == pytest.approx(1.5 * rotorpy_params()["mass"], rel=0.03)
    assert data["rmse_m"][0] == pytest.approx(_rmse(flight), rel=1e-12)


def test_the_sling_load_hangs_its_weight_on_the_vehicle(tmp_path, flown):
    data = fly(tmp_path, ["hover", "--controller", "se3", "--sling", "--start-error", "0", "--dt", "0.005",
                          "--duration", "0.3"])
    assert "SlingLoad" in data["truth"] and data["case"]["sling"] is True
    # The load (21 % of the vehicle's mass) hangs still below and moves with it: the vehicle's
    # thrust carries 1.21 times its mass.
    assert flown_mass(flown[0]) == pytest.approx(1.21 * rotorpy_params()["mass"], rel=0.02)


def _rmse(flight) -> float:
    error = flight.x[0, :, :3] - torch.tensor(HOVER, dtype=torch.float64)
    return float((error ** 2).sum(-1).mean().sqrt())


def test_mpc_options_set_the_controller_that_flies(tmp_path, flown):
    # DDP (no maximiser), no disturbance estimate, a 0.005 s step and a solve every third step.
    data = fly(tmp_path, ["hover", "--truth", "model", "--no-adversary", "--estimator", "off", "--dt", "0.005",
                          "--resolve-every", "3", "--duration", "0.05", "--horizon", "0.025"])
    flight = flown[0]
    np.testing.assert_allclose(np.diff(flight.t.numpy()), 0.005, rtol=1e-9)
    assert flight.x.shape[1] == 11  # 0.05 s at 0.005 s
    # The plan of t = 0 is solved before the first step; a new one at every third step after.
    steps = 10
    assert data["latency_ms"]["solves"] == len(range(3, steps, 3))
    assert data["controller"] == "DDP-MPC (no estimate)"
    assert "estimates" not in flight.stats  # no estimate was kept
    assert flight.stats["planned_v"].shape[-1] == 0  # no maximiser's plan
    assert data["fallbacks"] == [0]
    assert data["rmse_m"][0] == pytest.approx(_rmse(flight), rel=1e-12)


def test_iterations_0_solves_each_horizon_to_convergence(tmp_path, flown):
    # One re-solve, at the second step, from the same first plan and state: one real-time
    # iteration and a solve to convergence give different controls there, the same before.
    argv = ["hover", "--truth", "model", "--estimator", "off", "--no-adversary", "--duration", "0.02",
            "--horizon", "0.02"]
    converged = fly(tmp_path, argv + ["--iterations", "0"])
    fly(tmp_path, argv + ["--iterations", "1"])
    assert converged["case"]["iterations"] is None and converged["latency_ms"]["solves"] == 1
    to_convergence, one_iteration = flown
    assert torch.equal(to_convergence.command[:, 0], one_iteration.command[:, 0])
    assert float((to_convergence.command[:, 1] - one_iteration.command[:, 1]).abs().max()) > 1e-6


def test_a_known_wind_is_the_sinusoid_the_truth_flies_in(tmp_path, flown):
    data = fly(tmp_path, ["hover", "--estimator", "known-wind", "--wind", "sinusoid", "--wind-vector", "1", "0", "0",
                          "--gust-intensity", "0.5", "0", "0.3", "--gust-frequency", "2", "0.2", "1",
                          "--duration", "0.05", "--horizon", "0.05"])
    flight = flown[0]
    t = flight.t.numpy()[:, None]
    expected = np.array([1.0, 0.0, 0.0]) + np.array([0.5, 0.0, 0.3]) * np.sin(2 * np.pi * np.array([2, 0.2, 1]) * t)
    np.testing.assert_allclose(flight.exogenous[0].numpy(), expected, rtol=0, atol=1e-12)
    # The MPC planned with the truth's own wind at every step, not an estimate of it.
    np.testing.assert_allclose(flight.stats["estimates"][0].numpy(), expected[:-1], rtol=0, atol=1e-12)
    assert data["controller"] == "GT-DDP-MPC (known wind)"
    assert data["wind_estimate"]["rms_mean_m_s"] == pytest.approx(0.0, abs=1e-12)


def test_dryden_gusts_have_the_intensity_asked_for(tmp_path, flown):
    # Independent runs of a gust pre-run to its steady state: at any instant their spread is the
    # gust's standard deviation; 40 runs estimate it within 11 % (one standard error).
    fly(tmp_path, ["hover", "--controller", "se3", "--truth", "rotorpy", "--wind", "dryden", "--wind-vector", "2", "0",
                   "0", "--gust-intensity", "0", "1", "0", "--runs", "40", "--duration", "0.01"])
    wind = flown[0].exogenous[:, 0].numpy()  # (runs, 3) at t = 0
    assert np.all(wind[:, 0] == 2.0) and np.all(wind[:, 2] == 0.0)  # no gusts on x and z
    assert np.std(wind[:, 1], ddof=1) == pytest.approx(1.0, rel=0.45)
    assert abs(np.mean(wind[:, 1])) < 4 / math.sqrt(40)


def test_an_offline_policy_flies_without_solving_at_the_given_Rv(tmp_path, flown):
    argv = ["hover", "--controller", "policy", "--truth", "model", "--start-error", "0.2", "--duration", "0.1"]
    default = fly(tmp_path, argv)
    weak = fly(tmp_path, argv + ["--Rv", "200"])
    assert default["controller"] == "GT-DDP policy" and "latency_ms" not in default  # no solves in flight
    assert default["case"]["R_v"] is None and weak["case"]["R_v"] == 200.0
    # Both fly from the same start: only the policy, solved at another R_v, differs.
    assert torch.equal(flown[0].x[:, 0], flown[1].x[:, 0])
    assert float((flown[0].command - flown[1].command).abs().max()) > 1e-6
    for data, flight in zip((default, weak), flown):
        assert data["rmse_m"][0] == pytest.approx(_rmse(flight), rel=1e-12)


def test_a_flights_report_gives_its_deadline_misses(tmp_path, flown, capsys):
    # A 1 ns deadline, enforced, no step meets; without one the steps are timed against the
    # 10 ms control period and every plan is flown. Two threads: not the step's own choice at B = 1.
    argv = ["hover", "--truth", "model", "--no-adversary", "--estimator", "off", "--duration", "0.03",
            "--horizon", "0.02", "--threads", "2"]
    late = fly(tmp_path, argv + ["--deadline-ms", "1e-6"])
    printed = capsys.readouterr().out
    timed = fly(tmp_path, argv)
    steps = 3  # 0.03 s at 0.01 s
    for data, flight in zip((late, timed), flown):
        deadline = data["deadline"]
        assert deadline["steps"] == steps == len(flight.stats["step_ms"])
        assert deadline["slowest_step_ms"] == pytest.approx(max(flight.stats["step_ms"]), rel=1e-12)
        assert data["case"]["threads"] == 2 and data["step_threads"] == 2
    assert late["deadline"]["enforced"] and late["deadline"]["deadline_ms"] == 1e-6 and late["deadline"]["missed"] == 3
    assert late["deadline"]["worst_miss_ms"] == pytest.approx(late["deadline"]["slowest_step_ms"] - 1e-6, rel=1e-12)
    assert "deadline 1e-06 ms (enforced): 3 of 3 steps missed it, the worst by" in printed
    assert not timed["deadline"]["enforced"] and timed["deadline"]["deadline_ms"] == pytest.approx(10.0)
    assert timed["deadline"]["missed"] == sum(s > 10.0 for s in flown[1].stats["step_ms"])
    # Both fly the first plan at step 0; at step 1 the late flight flies that plan on, the other the new one.
    assert torch.equal(flown[0].command[:, 0], flown[1].command[:, 0])
    assert float((flown[0].command[:, 1] - flown[1].command[:, 1]).abs().max()) > 1e-6


@pytest.mark.parametrize(("flag", "value", "named"), [
    ("--threads", "0", "--threads: expected an integer >= 1, got 0"),
    ("--deadline-ms", "-1", "--deadline-ms: expected a finite number"),
])
def test_bad_threads_and_deadlines_are_refused_by_name(capsys, flag, value, named):
    assert main(["fly", "hover", flag, value]) == 2
    assert named in capsys.readouterr().err
