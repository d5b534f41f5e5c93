"""The MPC on a translational model (trained on logs without rotor speeds) in closed loop: its task,
rotorpy's vehicle under thrust and attitude commands (cmd_ctatt), and `fly --model` end to end."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torch_gtddp.cli import fly as fly_cli
from torch_gtddp.flight.cases import (
    TRANSLATIONAL_BANDWIDTH,
    FlightCase,
    build_controller,
    build_truth,
    fly_case,
    reference_positions,
    start_states,
)
from torch_gtddp.flight.controllers import TRANSLATIONAL_ROWS, CollectiveThrust
from torch_gtddp.flight.runner import fly
from torch_gtddp.flight.truths import CTATT, BatchedRotorpyTruth, TorchTruth
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.translational import TranslationalDynamics, translational_derivative
from torch_gtddp.models.translational_tracking import translational_tracking_task
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.training.checkpoint import save_model
from torch_gtddp.training.thrust_map import ThrustMap
from torch_gtddp.training.translational import LearnedTranslationalDynamics, TranslationalConfig

VEHICLE = vehicle_params("rotorpy-hummingbird")
G = 9.81
# Short flights: 0.6 s at 50 Hz under a 0.5 s horizon (the translational model has no motors).
SHORT = dict(horizon=0.5, dt=0.02, duration=0.6)


def zero_correction_model(thrust_map: ThrustMap) -> LearnedTranslationalDynamics:
    """A learned translational model with no correction: the analytic one, with a thrust map."""
    return LearnedTranslationalDynamics(TranslationalConfig(hidden_sizes=()), thrust_map=thrust_map)


def exact_rotor_map() -> ThrustMap:
    """The hummingbird's own map from rotor-speed commands: s = sum_i k_eta w_i^2 / m."""
    return ThrustMap("rotor_speeds", "quadratic", (VEHICLE.thrust_coefficient / VEHICLE.mass, 0.0, 0.0),
                     mass=VEHICLE.mass)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("translational") / "translational.pt"
    save_model(zero_correction_model(exact_rotor_map()), path, {"training": {"kind": "translational"}})
    return path


def test_the_task_target_flies_the_path_exactly_on_the_analytic_model():
    dt = 0.01
    task = translational_tracking_task(duration=2.0, dt=dt)
    # The target is tabulated at dt / 4 and linear in between: a central difference inside a
    # segment is its slope, which is the model's rate at the segment's middle to O(spacing^2).
    middles = torch.linspace(0.2, 1.8, 9, dtype=torch.float64) + dt / 8
    h = 1e-5
    x, u = task.reference(middles)
    slope = (task.reference(middles + h)[0] - task.reference(middles - h)[0]) / (2 * h)
    rate = TranslationalDynamics()(x, u, torch.zeros_like(u))
    assert torch.allclose(slope, rate, atol=1e-4)
    assert (task.disturbance_rows, task.tracked_rows) == ((3, 4, 5), (0, 1, 2))
    with pytest.raises(ValueError, match="model: translational_tracking_task needs a translational model"):
        translational_tracking_task(duration=1.0, model=QuadrotorDynamics(VEHICLE))


def test_mpc_on_the_translational_model_flies_the_eight_in_rotorpy_as_on_the_ideal_model(checkpoint):
    """rotorpy's vehicle, flown through cmd_ctatt, against the same MPC on the translational model
    itself as the truth (an attitude loop of infinite bandwidth, no drag): they agree to a few mm,
    and both close on the path from the start error."""
    case = FlightCase(path="figure8", model=str(checkpoint), truth="rotorpy", runs=2, **SHORT)
    flight = fly_case(case)
    assert not flight.crashed.any() and CTATT in flight.truth
    ideal_truth = TorchTruth(lambda s, command, exogenous, t: translational_derivative(s, command), substeps=2)
    ideal = fly(build_controller([case]).inner, ideal_truth, start_states(case)[:, list(TRANSLATIONAL_ROWS)],
                duration=case.flight_time, rate=1.0 / case.dt)
    apart = (flight.x[..., :3] - ideal.x[..., :3]).norm(dim=-1)
    assert apart.max() < 0.015
    target = reference_positions(case, flight.t)
    error = (flight.x[..., :3] - target).norm(dim=-1)
    assert (error[:, -1] < 0.3 * error[:, 0]).all()


def independent_rotor_speed(thrust_map: ThrustMap, s: float) -> float:
    """The rotor speed at which s/4 = c2 w^2 + c1 w + c0, by numpy's polynomial roots."""
    c2, c1, c0 = thrust_map.coefficients
    roots = np.roots([c2, c1, c0 - s / 4])
    real = roots[np.isreal(roots)].real
    return float(max(real))  # c2 > 0: the increasing branch is the larger root


class RecordingController:
    """The inner controller's inputs, as it planned them."""

    def __init__(self, inner):
        self.inner, self.inputs = inner, []
        self.name = inner.name

    def reset(self, t0, x):
        self.inner.reset(t0, x)

    def control(self, t, x):
        u = self.inner.control(t, x)
        self.inputs.append(u.clone())
        return u


def test_the_command_sent_is_the_plans_thrust_through_the_maps_inverse_and_its_attitude(tmp_path):
    """With a map that is not the vehicle's (3 % low, an offset and a linear term), the thrust sent
    is the vehicle's own thrust 4 k_eta w^2 at the rotor speed w the map gives the planned s for."""
    k = VEHICLE.thrust_coefficient
    thrust_map = ThrustMap("rotor_speeds", "quadratic", (0.97 * k / VEHICLE.mass, 2e-4, -0.05))
    path = tmp_path / "biased.pt"
    save_model(zero_correction_model(thrust_map), path, {"training": {"kind": "translational"}})
    case = FlightCase(path="figure8", model=str(path), truth="rotorpy", runs=1, horizon=0.4, dt=0.02,
                      duration=0.2)
    controller = build_controller([case])
    recorder = RecordingController(controller.inner)
    controller.inner = recorder
    calm = torch.zeros(1, round(case.flight_time / case.dt) + 1, 3, dtype=torch.float64)
    flight = fly(controller, build_truth([case]), start_states(case), duration=case.flight_time, rate=1 / case.dt,
                 exogenous=calm)
    planned = torch.stack(recorder.inputs, dim=1)[0].numpy()  # (T-1, 4)
    sent = flight.command[0].numpy()  # (T-1, 5)
    for u, command in zip(planned, sent):
        w = independent_rotor_speed(thrust_map, G + u[0])
        assert command[0] == pytest.approx(4 * k * w**2, rel=1e-9)
        phi, theta, psi = u[1:4]
        quaternion = Rotation.from_euler("ZXY", [psi, phi, theta]).as_quat()  # x, y, z, w
        assert min(np.abs(command[1:] - quaternion).max(), np.abs(command[1:] + quaternion).max()) < 1e-12
    # The map gives less thrust than the vehicle's rotors at every speed flown: more is sent than m s.
    assert (sent[:, 0] > VEHICLE.mass * (G + planned[:, 0])).all()
    # Without a map the thrust is the mass times the planned specific thrust.
    s = torch.tensor([8.0, 9.81, 11.0], dtype=torch.float64)
    assert torch.allclose(CollectiveThrust(VEHICLE.mass, k).newtons(s), VEHICLE.mass * s, rtol=1e-15)


def test_batched_vehicle_under_cmd_ctatt_steps_a_run_as_alone_beside_a_crashed_one():
    x0 = torch.zeros(2, 16, dtype=torch.float64)
    x0[:, 2] = 1.0
    x0[:, 12:16] = (VEHICLE.mass * G / (4 * VEHICLE.thrust_coefficient)) ** 0.5
    # The crashed run first: rotorpy's own indexing of the stepped runs alone would misread the other's.
    command = torch.tensor([[np.nan] * 5, [0.6 * G, 0.05, 0.0, 0.0, 0.99875]], dtype=torch.float64)
    command[1, 1:] /= command[1, 1:].norm()
    wind = torch.zeros(2, 3, dtype=torch.float64)
    pair, alone = BatchedRotorpyTruth(abstraction=CTATT), BatchedRotorpyTruth(abstraction=CTATT)
    state, single = pair.start(x0), alone.start(x0[1:])
    for k in range(3):  # body rates build up after the first step: the attitude loop reads them
        state = pair.step(state, command, wind, 0.02 * k, 0.02)
        single = alone.step(single, command[1:], wind[1:], 0.02 * k, 0.02)
    both, one = pair.observe(state), alone.observe(single)
    assert torch.allclose(both[1], one[0], atol=1e-7)
    assert both[1, 3] > 0.03  # the commanded roll (0.1 rad) is being flown


def _fly_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    fly_cli.register(parser.add_subparsers())
    return parser


def test_fly_cli_flies_a_translational_checkpoint_end_to_end(checkpoint, tmp_path, capsys):
    report = tmp_path / "flight.json"
    args = _fly_parser().parse_args(["fly", "hover", "--model", str(checkpoint), "--controller", "mpc",
                                     "--horizon", "0.4", "--dt", "0.02", "--duration", "0.6", "--runs", "2",
                                     "--json", str(report), "--quiet"])
    assert args.run(args) == 0
    figures = json.loads(report.read_text())
    assert figures["crashed"] == 0 and CTATT in figures["truth"]
    # Start errors of 5 cm (std) per axis: the hover is held within a few cm, closing on it.
    assert max(figures["rmse_m"]) < 0.06
    args = _fly_parser().parse_args(["fly", "hover", "--model", str(checkpoint), "--estimator", "wind",
                                     "--duration", "0.1", "--quiet"])
    assert args.run(args) == 2
    assert "estimator='wind'" in capsys.readouterr().err


def test_the_estimate_corner_defaults_by_the_planning_models_kind(checkpoint):
    """1 rad/s on a translational model (4 rad/s lets its attitude lag loop through the estimate),
    the estimator's own 4 rad/s on the 16-state models, the case's own where it gives one."""
    translational = FlightCase(path="figure8", model=str(checkpoint), truth="rotorpy", **SHORT)
    assert build_controller([translational]).inner.options.estimator.bandwidth == TRANSLATIONAL_BANDWIDTH == 1.0
    analytic = FlightCase(path="figure8", truth="rotorpy", horizon=0.5, dt=0.01, duration=0.6)
    assert build_controller([analytic]).options.estimator.bandwidth == 4.0
    given = FlightCase(path="figure8", model=str(checkpoint), truth="rotorpy", bandwidth=2.5, **SHORT)
    assert build_controller([given]).inner.options.estimator.bandwidth == 2.5
