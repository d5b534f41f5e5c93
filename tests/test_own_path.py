"""A user's own path: a rotorpy trajectory, a Python function and a CSV of waypoints, checked
against rotorpy's own evaluation and closed forms, and flown by the MPC and the SE3 baseline."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from rotorpy.trajectories.circular_traj import ThreeDCircularTraj
from rotorpy.trajectories.minsnap import MinSnap

from torch_gtddp.cli import main
from torch_gtddp.flight.cases import FlightCase, fly_case, reference_positions
from torch_gtddp.flight.controllers import SE3Controller
from torch_gtddp.models.figure8 import OMEGA, figure8_period, figure8_position, figure8_problem, figure8_task
from torch_gtddp.models.paths import Path, csv_path, function_path, rotorpy_path, waypoint_path
from torch_gtddp.models.quadrotor import QuadrotorDynamics, rotation_matrix
from torch_gtddp.models.vehicles import vehicle_params

HUMMINGBIRD = vehicle_params("rotorpy-hummingbird")
# Three waypoints 0.36 m apart at 0.45 m/s: 1.66 s, gentle enough for the hummingbird.
WAYPOINTS = np.array([[0.0, 0.0, 1.0], [0.3, 0.2, 1.1], [0.6, 0.0, 1.0]])
V_AVG = 0.45


@pytest.fixture(scope="module")
def minsnap():
    return MinSnap(WAYPOINTS, v_avg=V_AVG, verbose=False)


def rotorpy_flat(trajectory, times, key):
    return torch.tensor(np.stack([trajectory.update(float(t))[key] for t in times]), dtype=torch.float64)


def test_a_minimum_snap_path_is_rotorpys_polynomials_and_its_target_flies_them(minsnap):
    path = rotorpy_path(minsnap)
    end = float(minsnap.t_keyframes[-1])
    assert path.period == pytest.approx(end, rel=1e-15)
    # Off the knots, on them, and past the end (rotorpy holds its last waypoint).
    times = torch.cat((torch.linspace(0.0, end, 29, dtype=torch.float64),
                       torch.tensor(minsnap.t_keyframes), torch.tensor([end + 0.3])))
    assert torch.allclose(path.position(times), rotorpy_flat(minsnap, times, "x"), atol=1e-12)

    # The flatness target at the table's knots: its velocity row is x_dot, and the thrust its rotor
    # speeds give, along its attitude's body z axis, less gravity, is x_ddot.
    dt = 0.01
    task = figure8_task(path=path, duration=end, dt=dt, adversary=False)
    knots = (dt / 4) * torch.arange(0, int(end / (dt / 4)), 7, dtype=torch.float64)
    x_ref, _ = task.reference(knots)
    assert torch.allclose(x_ref[:, :3], rotorpy_flat(minsnap, knots, "x"), atol=1e-12)
    assert torch.allclose(x_ref[:, 6:9], rotorpy_flat(minsnap, knots, "x_dot"), atol=1e-10)
    thrust = QuadrotorDynamics(HUMMINGBIRD).wrench_from_motor_speeds(x_ref[:, 12:16])[:, 0]
    b3 = rotation_matrix(x_ref[:, 3:6])[..., 2]
    acceleration = b3 * (thrust / HUMMINGBIRD.mass)[:, None] - torch.tensor((0.0, 0.0, HUMMINGBIRD.gravity))
    assert torch.allclose(acceleration, rotorpy_flat(minsnap, knots, "x_ddot"), atol=1e-6)

    # The SE3 baseline's flat outputs up to the snap are rotorpy's own.
    se3 = SE3Controller(path, times=knots[::20])
    for t in knots[::20].tolist():
        flat, expected = se3.flat_output(t), minsnap.update(t)
        for key in ("x", "x_dot", "x_ddot", "x_dddot", "x_ddddot"):
            assert np.allclose(flat[key], expected[key], atol=1e-9), (key, t)


@pytest.mark.outcome
def test_the_mpc_and_the_se3_baseline_fly_a_rotorpy_minimum_snap_path(minsnap):
    path = rotorpy_path(minsnap)
    times = torch.linspace(0.0, path.period, 50, dtype=torch.float64)
    assert torch.allclose(reference_positions(FlightCase(path=path), times), rotorpy_flat(minsnap, times, "x"),
                          atol=1e-12)
    # To the second waypoint and past it, 0.36 m from the start.
    common = dict(path=path, start_error=0.0, truth="model", duration=0.9)
    mpc = fly_case(FlightCase(controller="mpc", horizon=0.1, resolve_every=2, **common))
    se3 = fly_case(FlightCase(controller="se3", **common))
    travelled = float(np.linalg.norm(WAYPOINTS[1] - WAYPOINTS[0]))
    for flight, tolerance in ((mpc, 0.01), (se3, 0.1)):
        assert not bool(flight.crashed.any()), flight.controller
        # The RMSE is against the path: recomputed from rotorpy's own positions at the samples.
        error = (flight.x[0, :, :3] - rotorpy_flat(minsnap, flight.t, "x")).norm(dim=-1)
        assert float(flight.rmse[0]) == pytest.approx(float(error.pow(2).mean().sqrt()), rel=1e-9)
        # Tracked: small against the distance flown, to the end.
        assert float(flight.rmse[0]) < tolerance * travelled, flight.controller
        assert float(error[-1]) < 2 * tolerance * travelled, flight.controller
    # On its own model the MPC's target is exact: it flies the path to a fraction of a millimetre.
    assert float(mpc.rmse[0]) < 1e-3


def test_a_generic_rotorpy_trajectory_is_fitted_to_its_positions():
    circle = ThreeDCircularTraj(center=np.array([0.0, 0.0, 1.0]), radius=np.array([0.5, 0.4, 0.2]),
                                freq=np.array([0.2, 0.2, 0.1]))
    path = rotorpy_path(circle, duration=3.0, spacing=0.05)
    times = torch.linspace(0.013, 2.987, 41, dtype=torch.float64)
    assert torch.allclose(path.position(times), rotorpy_flat(circle, times, "x"), atol=1e-10)
    velocity = torch.func.vmap(torch.func.jacfwd(path.position_fn))(times)
    assert torch.allclose(velocity, rotorpy_flat(circle, times, "x_dot"), atol=1e-8)
    # The fifth derivative in closed form: x = 0.5 cos(w t) -> -0.5 w^5 sin(w t).
    fifth = path.position_fn
    for _ in range(5):
        fifth = torch.func.jacfwd(fifth)
    w = 2 * math.pi * 0.2
    assert torch.allclose(torch.func.vmap(fifth)(times)[:, 0], -0.5 * w**5 * torch.sin(w * times), atol=5e-3)
    with pytest.raises(ValueError, match="duration: a ThreeDCircularTraj has no keyframes"):
        rotorpy_path(circle)
    with pytest.raises(ValueError, match="trajectory: ThreeDCircularTraj commands yaw"):
        rotorpy_path(ThreeDCircularTraj(yaw_bool=True), duration=1.0)
    with pytest.raises(ValueError, match="trajectory: expected a rotorpy trajectory"):
        rotorpy_path(object(), duration=1.0)


def eight_derivative(k: int):
    """The figure-eight's k-th derivative in closed form, per sample t () -> (3,)."""
    a, b, w = 0.8, 0.6, OMEGA

    def derivative(t):
        x = a * (0.5 * w) ** k * torch.cos(0.5 * w * t + k * math.pi / 2)
        y = b * w**k * torch.sin(w * t + k * math.pi / 2)
        return torch.stack((x, y, torch.full_like(t, 1.0 if k == 0 else 0.0)))

    return derivative


def test_a_python_function_path_is_the_registered_eight_when_it_is_the_same_function():
    def own(t):
        return figure8_position(t)

    settings = dict(t_f=0.3, dt=0.01, adversary=False)
    by_name = figure8_problem(path="figure8", **settings)
    by_function = figure8_problem(path=function_path(own, period=figure8_period()), **settings)
    assert torch.allclose(by_function.x0, by_name.x0, atol=1e-12)
    assert torch.allclose(by_function.u_init, by_name.u_init, atol=1e-12)
    # Moved by 1 m in x, its derivatives given explicitly in closed form (never differentiated):
    # the target moves by 1 m, its attitude, velocity and input those of the registered eight.
    offset = torch.tensor((1.0, 0.0, 0.0), dtype=torch.float64)
    moved = function_path(lambda t: eight_derivative(0)(t) + offset, period=figure8_period(),
                          derivatives=[eight_derivative(k) for k in range(1, 6)])
    by_formulas = figure8_problem(path=moved, **settings)
    assert torch.allclose(by_formulas.x0[:, :3] - by_name.x0[:, :3], offset, atol=1e-12)
    assert torch.allclose(by_formulas.x0[:, 3:], by_name.x0[:, 3:], atol=1e-9)
    assert torch.allclose(by_formulas.u_init, by_name.u_init, atol=1e-9)
    assert FlightCase(path=moved).flight_time == FlightCase(path="figure8").flight_time


def test_timed_waypoints_are_rotorpys_minimum_snap_at_those_times(minsnap):
    # At MinSnap's own time allocation (its midpoint speed limit out of reach) the fit is MinSnap's.
    unlimited = MinSnap(WAYPOINTS, v_avg=V_AVG, v_max=100.0, verbose=False)
    path = waypoint_path(unlimited.t_keyframes, WAYPOINTS)
    times = torch.linspace(0.0, path.period, 31, dtype=torch.float64)
    assert torch.allclose(path.position(times), rotorpy_flat(unlimited, times, "x"), atol=1e-8)
    # At other times the spline still passes through every waypoint at its own time, at rest at the ends.
    retimed = waypoint_path([0.5, 1.5, 3.0], WAYPOINTS)
    assert torch.allclose(retimed.position(torch.tensor([0.0, 0.5, 1.5, 3.0, 4.0], dtype=torch.float64)),
                          torch.tensor(WAYPOINTS[[0, 0, 1, 2, 2]]), atol=1e-8)
    velocity = torch.func.vmap(torch.func.jacfwd(retimed.position_fn))(torch.tensor([0.5, 3.0], dtype=torch.float64))
    assert float(velocity.abs().max()) < 1e-8
    assert retimed.period == 3.0


def write_waypoints(file, header, rows):
    file.write_text("\n".join([",".join(header)] + [",".join(f"{v:.17g}" for v in row) for row in rows]) + "\n")
    return file


def test_fly_trajectory_flies_the_csvs_waypoints_and_writes_its_report(minsnap, tmp_path, monkeypatch):
    from torch_gtddp.cli import fly as fly_command

    unlimited = MinSnap(WAYPOINTS, v_avg=V_AVG, v_max=100.0, verbose=False)
    rows = [(t, *p, 0.0) for t, p in zip(unlimited.t_keyframes, WAYPOINTS)]
    waypoints = write_waypoints(tmp_path / "waypoints.csv", ("t", "x", "y", "z", "yaw"), rows)
    flights = []
    real = fly_command.fly_case
    monkeypatch.setattr(fly_command, "fly_case", lambda case, progress=False: flights.append(real(case)) or flights[-1])
    report = tmp_path / "fly.json"
    argv = ["fly", "--trajectory", str(waypoints), "--controller", "se3", "--truth", "model", "--duration", "0.3",
            "--json", str(report), "--quiet"]
    assert main(argv) == 0
    data = json.loads(report.read_text())
    flight = flights[0]
    assert data["case"]["path"] == "waypoints.csv" and data["controller"] == "SE3"
    # The report's RMSE is against rotorpy's minimum-snap through the file's waypoints.
    error = (flight.x[0, :, :3] - rotorpy_flat(unlimited, flight.t, "x")).norm(dim=-1)
    assert data["rmse_m"][0] == pytest.approx(float(error.pow(2).mean().sqrt()), rel=1e-6)
    assert flight.t[-1].item() == pytest.approx(0.3)


@pytest.fixture
def never_flies(monkeypatch):
    def fly_case(case, *, progress=False):
        raise AssertionError("fly_case was called")

    monkeypatch.setattr("torch_gtddp.cli.fly.fly_case", fly_case)


@pytest.mark.parametrize(("header", "rows", "named"), [
    (("t", "x", "y"), [(0, 0, 0), (1, 1, 0)], "--trajectory: bad.csv has no column z"),
    (("t", "x", "y", "z"), [(0, 0, 0, 1), (1, 1, 0, 1), (1, 2, 0, 1)], "--trajectory: bad.csv column t: expected "
                                                                      "strictly increasing times"),
    (("t", "x", "y", "z"), [(0, 0, 0, 1)], "--trajectory: bad.csv has 1 waypoint(s); a path needs at least 2"),
    (("t", "x", "y", "z", "yaw"), [(0, 0, 0, 1, 0), (1, 1, 0, 1, 0.5)], "--trajectory: bad.csv column yaw is not 0"),
])
def test_a_bad_waypoint_file_is_refused_by_name_before_any_flight(never_flies, tmp_path, capsys, header, rows, named):
    bad = write_waypoints(tmp_path / "bad.csv", header, rows)
    assert main(["fly", "--trajectory", str(bad), "--quiet"]) == 2
    assert named in capsys.readouterr().err
    with pytest.raises(ValueError, match="^file: bad.csv"):
        csv_path(bad)


@pytest.mark.parametrize(("argv", "named"), [
    (["fly"], "path: expected one of ('figure8', 'inclined_circle', 'hover'), or --trajectory FILE"),
    (["fly", "figure8", "--trajectory", "w.csv"], "--trajectory: flies the file's own path; leave out"),
    (["fly", "--trajectory", "missing.csv"], "--trajectory: no such file 'missing.csv'"),
])
def test_the_path_and_the_trajectory_flag_are_one_or_the_other(never_flies, capsys, argv, named):
    assert main(argv) == 2
    assert named in capsys.readouterr().err


def test_bad_paths_in_python_are_refused_by_name():
    with pytest.raises(ValueError, match="times: expected strictly increasing times"):
        waypoint_path([0.0, 2.0, 1.0], WAYPOINTS)
    with pytest.raises(ValueError, match=r"times: expected \(N,\) with at least 2 waypoints"):
        waypoint_path([0.0], WAYPOINTS[:1])
    with pytest.raises(ValueError, match="points: expected shape"):
        waypoint_path([0.0, 1.0, 2.0], WAYPOINTS[:, :2])
    with pytest.raises(ValueError, match="path: expected one of .* or a torch_gtddp.models.paths.Path"):
        FlightCase(path=figure8_position)
    with pytest.raises(ValueError, match="omega: sets the rate of a registered path"):
        figure8_problem(path=Path(figure8_position, 10.0, "eight"), omega=1.0)
    with pytest.raises(ValueError, match="period: expected a finite number of seconds > 0"):
        function_path(figure8_position, period=0.0)
    with pytest.raises(ValueError, match="derivatives: expected 5 functions"):
        function_path(figure8_position, period=1.0, derivatives=[eight_derivative(1)])
