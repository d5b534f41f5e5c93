"""Training data, rollouts, training and checkpoints (training/dataset.py, rollout.py, fit.py, checkpoint.py)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import rotor_drag_model

from torch_gtddp.models.quadrotor import QuadrotorDynamics, rotation_matrix
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.quaternions import quaternion_from_euler_zxy
from torch_gtddp.training.checkpoint import FORMAT, load_checkpoint, load_model, save_model
from torch_gtddp.training.dataset import flight_tensors, one_step_samples, rollout_windows, split_flights
from torch_gtddp.training.fit import TrainingOptions, train_model
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.model import LearnedModelConfig, LearnedQuadrotorDynamics, freeze
from torch_gtddp.training.rollout import analytic_derivative, rollout_held_inputs

VEHICLE = "rotorpy-hummingbird"


def sinusoid_log(num_samples: int = 51, dt: float = 0.02) -> FlightLog:
    """A log whose velocity and body rates are sines and a square, so central differences
    have a closed form: (sin(w(t+h)) - sin(w(t-h))) / 2h = w cos(wt) sin(wh) / (wh)."""
    t = torch.arange(num_samples, dtype=torch.float64) * dt
    vel = torch.stack((torch.sin(2 * t), t**2, torch.cos(3 * t)), -1)
    rates = torch.stack((torch.sin(5 * t), -torch.cos(t), 0.5 * t**2), -1)
    euler = torch.stack((0.1 * torch.sin(t), 0.05 * t, 0.2 * torch.cos(t)), -1)
    w_h = vehicle_params(VEHICLE).hover_motor_speed
    rotors = torch.full((num_samples, 4), w_h, dtype=torch.float64)
    return FlightLog(
        t=t,
        pos=torch.zeros(num_samples, 3, dtype=torch.float64),
        vel=vel,
        quat=quaternion_from_euler_zxy(euler),
        body_rates=rates,
        rotor_speeds=rotors,
        rotor_speeds_cmd=rotors + 10.0,
        wind=None,
        source="sinusoid",
    )


def test_central_difference_targets_match_closed_form():
    log = sinusoid_log()
    flight = flight_tensors(log, QuadrotorDynamics(vehicle_params(VEHICLE)))
    t, h = log.t[1:-1], log.dt

    def sinc(w: float) -> float:
        return math.sin(w * h) / (w * h)

    accel = torch.stack((2 * torch.cos(2 * t) * sinc(2), 2 * t, -3 * torch.sin(3 * t) * sinc(3)), -1)
    angular = torch.stack((5 * torch.cos(5 * t) * sinc(5), torch.sin(t) * sinc(1), t), -1)
    torch.testing.assert_close(flight.accel, accel, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(flight.angular_accel, angular, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(flight.wind, torch.zeros(51, 3, dtype=torch.float64))  # no wind logged
    samples = one_step_samples([flight, flight])
    assert len(samples) == 2 * 49 and torch.equal(samples.x[:49], flight.x[1:-1])


def test_inputs_reproduce_the_logged_command_through_the_model():
    log = sinusoid_log()
    dynamics = QuadrotorDynamics(vehicle_params(VEHICLE))
    flight = flight_tensors(log, dynamics)
    torch.testing.assert_close(dynamics.motor_command_for_input(flight.u), log.rotor_speeds_cmd)


def test_windows_are_cut_inside_flights():
    flight = flight_tensors(sinusoid_log(), QuadrotorDynamics(vehicle_params(VEHICLE)))
    windows = rollout_windows([flight], duration=0.2, stride=0.1)
    # dt = 0.02: 10 steps per window, starts every 5 samples at 0, 5, ..., 40 (T = 51).
    assert windows.x.shape == (9, 11, 16) and windows.u.shape == (9, 10, 4) and windows.wind.shape == (9, 10, 3)
    torch.testing.assert_close(windows.x[2], flight.x[10:21])
    torch.testing.assert_close(windows.u[2], flight.u[10:20])
    with pytest.raises(ValueError, match="duration"):
        rollout_windows([flight], duration=5.0, stride=0.1)


def test_split_is_by_flight_disjoint_and_seeded():
    split = split_flights(16, seed=3)
    parts = [set(split.train), set(split.validation), set(split.test)]
    assert set().union(*parts) == set(range(16)) and sum(map(len, parts)) == 16
    assert len(split.validation) == 2 and len(split.test) == 2
    assert split == split_flights(16, seed=3) and split != split_flights(16, seed=4)
    with pytest.raises(ValueError, match="num_flights"):
        split_flights(2)


def test_rk4_rollout_follows_the_motors_exact_exponential():
    # Hover attitude, a held command: w(t) = w_c + (w_0 - w_c) exp(-k_m t) exactly. k_m dt = 2
    # at the log step; two rk4 substeps keep the error per step below 1 %.
    dynamics = QuadrotorDynamics(vehicle_params(VEHICLE))
    k_m, dt, steps = dynamics.params.motor_gain, 0.01, 10
    x0 = dynamics.hover_state().unsqueeze(0)
    command = torch.full((1, 4), dynamics.hover_motor_speed + 50.0, dtype=torch.float64)
    u = dynamics.input_from_motor_command(command).unsqueeze(1).expand(1, steps, 4)
    states = rollout_held_inputs(analytic_derivative(dynamics), x0, u, torch.zeros(1, steps, 3), dt, substeps=2)
    t = torch.arange(steps + 1, dtype=torch.float64) * dt
    exact = command[0, 0] + (x0[0, 12] - command[0, 0]) * torch.exp(-k_m * t)
    assert (states[0, :, 12] - exact).abs().max() < 0.01 * 50.0
    # Thrust above the weight and no moment: straight up.
    assert states[0, -1, 8] > 0 and states[0, -1, 6:8].abs().max() < 1e-9
    with pytest.raises(ValueError, match="substeps"):
        rollout_held_inputs(analytic_derivative(dynamics), x0, u, torch.zeros(1, steps, 3), dt, substeps=0)
    with pytest.raises(ValueError, match="wind"):
        rollout_held_inputs(analytic_derivative(dynamics), x0, u, torch.zeros(1, steps - 1, 3), dt)


def test_training_options_reject_bad_values():
    with pytest.raises(ValueError, match="epochs"):
        TrainingOptions(epochs=0)
    with pytest.raises(ValueError, match="dtype"):
        TrainingOptions(dtype="float16")
    with pytest.raises(ValueError, match="rollout_steps_per_epoch"):
        TrainingOptions(steps_per_epoch=2, rollout_steps_per_epoch=3)


# ---------------------------------------------------------------- checkpoints
def trained_like_model(**config) -> LearnedQuadrotorDynamics:
    model = LearnedQuadrotorDynamics(LearnedModelConfig(vehicle=VEHICLE, **config))
    with torch.no_grad():
        for p in model.network.parameters():
            p.copy_(0.3 * torch.randn_like(p))
    model.set_normalization(
        torch.randn(17, dtype=torch.float64), 1 + torch.rand(17, dtype=torch.float64),
        torch.randn(6, dtype=torch.float64), 1 + torch.rand(6, dtype=torch.float64),
    )
    return freeze(model)


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path):
    model = trained_like_model(wind_input=True, adversary="wind")
    path = save_model(model, tmp_path / "m.pt", {"training": {"epochs": 3}})
    loaded, metadata = load_checkpoint(path)
    assert loaded.config == model.config and not loaded.training
    assert not any(p.requires_grad for p in loaded.parameters())
    assert metadata["training"] == {"epochs": 3} and metadata["model"]["m_v"] == 3
    assert metadata["versions"]["torch"] is not None
    x = model.analytic.hover_state().repeat(4, 1) + 0.1 * torch.randn(4, 16, dtype=torch.float64)
    u, w = 0.1 * torch.randn(4, 4, dtype=torch.float64), torch.randn(4, 3, dtype=torch.float64)
    assert torch.equal(loaded(x, u, w, 0.0), model(x, u, w, 0.0))
    with pytest.raises(ValueError, match="exists"):
        save_model(model, path)


def test_truncated_checkpoint_is_rejected_naming_the_path(tmp_path):
    path = save_model(trained_like_model(), tmp_path / "m.pt")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"m\.pt.*(truncated|corrupt)"):
        load_model(path)


def test_mismatched_checkpoint_is_rejected(tmp_path):
    path = save_model(trained_like_model(), tmp_path / "m.pt")
    payload = torch.load(path, weights_only=True)
    # Claim other hidden sizes than the weights have.
    payload["metadata"] = payload["metadata"].replace('"hidden_sizes": [64, 64]', '"hidden_sizes": [32, 32]')
    torch.save(payload, tmp_path / "shapes.pt")
    with pytest.raises(ValueError, match=r"shapes\.pt.*do not match"):
        load_model(tmp_path / "shapes.pt")
    payload["format"] = "something.else"
    torch.save(payload, tmp_path / "marker.pt")
    with pytest.raises(ValueError, match=r"marker\.pt.*format marker"):
        load_model(tmp_path / "marker.pt")
    assert FORMAT != "something.else"


# ------------------------------------------------------------ a short training
@pytest.fixture(scope="module")
def rotorpy_logs() -> list[FlightLog]:
    """Five 2 s rotorpy flights in constant wind, simulated once for the module."""
    pytest.importorskip("rotorpy")
    from torch_gtddp.training.simulate import simulate_flights

    return [log for log, _ in simulate_flights(5, seed=11, wind="constant", duration=2.0, progress=False)]


@pytest.mark.outcome
def test_short_training_on_simulator_logs_beats_the_analytic_model(rotorpy_logs):
    from torch_gtddp.training.evaluate import EvaluationOptions, evaluate_models

    logs = rotorpy_logs
    # Three flights to train on, one to validate, one held out; a small network, a few epochs.
    # (With one training flight the network extrapolates to the held-out flight's other wind
    # and loses to the analytic model: 2.7 against 1.3 m/s^2, measured; this setup: 0.54.)
    # Rollouts cost most here (each epoch: one 8-window training batch and the validation
    # windows), one-step batches little, so many one-step steps and short 0.1 s windows.
    options = TrainingOptions(
        epochs=5, steps_per_epoch=40, rollout_steps_per_epoch=1, rollout_batch_size=8, window_duration=0.1,
        rollout_weight=0.1, validation_fraction=0.2, test_fraction=0.2, progress=False,
    )
    config = LearnedModelConfig(vehicle=VEHICLE, wind_input=True, hidden_sizes=(16, 16))
    model, report = train_model(logs, config, options)
    assert len(report.split["test"]) == 1 and report.epochs_run == options.epochs and not report.stopped_early
    assert report.best_epoch == min(range(options.epochs), key=report.validation_loss.__getitem__)
    assert not set(report.split["test"]) & set(report.split["train"] + report.split["validation"])
    held_out = [logs[i] for i in report.split["test"]]
    results = evaluate_models(held_out, model, EvaluationOptions(horizons=(0.5,)))
    # Translational only: on a 2 s flight near hover the analytic angular error is already
    # small, below what three training flights of 2 s can teach.
    assert results["learned"]["accel_rmse"] < 0.8 * results["analytic"]["accel_rmse"]


def test_linear_head_on_aero_products_represents_rotor_drag_exactly():
    # rotorpy's rotor drag on the body, H = -sum_i w_i diag(k_d, k_d, k_z) v_a (hub motion aside), is
    # linear in the products w_i v_a: a linear head with weights -k / m on them is that force over m.
    from torch_gtddp.training.features import AERO_PRODUCT_NAMES

    model = rotor_drag_model(VEHICLE)
    assert model.feature_mean.shape[0] == 17 + len(AERO_PRODUCT_NAMES)
    p = vehicle_params(VEHICLE)
    k = (p.rotor_drag_coefficient, p.rotor_drag_coefficient, p.induced_inflow_coefficient)
    generator = torch.Generator().manual_seed(5)
    x = model.analytic.hover_state().repeat(6, 1)
    x[:, 3:12] += torch.randn(6, 9, generator=generator, dtype=torch.float64)
    x[:, 12:] += 50 * torch.randn(6, 4, generator=generator, dtype=torch.float64)
    wind = torch.randn(6, 3, generator=generator, dtype=torch.float64)
    rotation = rotation_matrix(x[:, 3:6])
    airspeed = (rotation.transpose(-1, -2) @ (x[:, 6:9] - wind).unsqueeze(-1)).squeeze(-1)
    expected = -torch.tensor(k, dtype=torch.float64) / p.mass * x[:, 12:16].sum(-1, keepdim=True) * airspeed
    learned = model.learned_accelerations(x, torch.zeros(6, 4, dtype=torch.float64), wind)
    torch.testing.assert_close(learned[:, :3], expected, rtol=1e-12, atol=1e-12)
    assert learned[:, 3:].abs().max() == 0
    with pytest.raises(ValueError, match="linear_head"):
        LearnedModelConfig(vehicle=VEHICLE, linear_head=True)
