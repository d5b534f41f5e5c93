"""The wind estimated through a wind-input model (torch_gtddp/mpc/wind_estimator.py)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import rotor_drag_model

from torch_gtddp.discrete.discretization import rk4_step
from torch_gtddp.models.figure8 import figure8_task
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.mpc import KnownWind, MPCController, MPCOptions, WindEstimator, WindEstimatorOptions

VEHICLE = "rotorpy-hummingbird"
DT = 0.01


@pytest.fixture(scope="module")
def drag():
    model = rotor_drag_model(VEHICLE)
    task = figure8_task(path="hover", duration=1.0, adversary=False, model=model, vehicle=VEHICLE)
    return model, task


def _fly(model, task, winds: torch.Tensor, steps: int, estimator) -> list[torch.Tensor]:
    """Hover input (no feedback) through the drag model in the winds (R, steps, 3), integrated
    finer than the estimator's one RK4 step (10 substeps); the estimate after each step."""
    x_ref, u_ref = task.reference(torch.zeros(1, dtype=torch.float64))
    R = winds.shape[0]
    x = x_ref.expand(R, 16).clone()
    u = u_ref.expand(R, 4).clone()
    truth = rk4_step(lambda x_, u_, v_, t_, w_: model.state_derivative(x_, u_, w_), DT / 10)
    estimates = []
    for k in range(steps):
        x_next = x
        for _ in range(10):
            x_next = truth(x_next, u, u[:, :0], torch.tensor(0.0, dtype=torch.float64), winds[:, k])
        estimates.append(estimator.update(x, u, x_next, k * DT).clone())
        x = x_next
    return estimates


def test_a_constant_wind_is_recovered_from_noise_free_measurements(drag):
    model, task = drag
    wind = torch.tensor([[2.0, -1.5, 0.5], [-3.0, 0.0, 0.0]], dtype=torch.float64)
    estimator = WindEstimator(task, WindEstimatorOptions(), runs=2, interval=DT)
    estimates = _fly(model, task, wind[:, None].expand(2, 150, 3), 150, estimator)
    assert estimates[0].abs().max() < 0.6  # the bounded first step (0.5 m/s), not a jump to the wind
    # After 1 s within 1 cm/s; what is left is the truth's finer integration.
    for k in (100, 149):
        torch.testing.assert_close(estimates[k], wind, rtol=0, atol=1e-2)
    assert torch.linalg.det(estimator.covariance).max() < 1e-3 * WindEstimatorOptions().prior ** 6


def test_a_step_in_the_wind_is_followed_at_the_filters_time_constant(drag):
    # The steady filter is a first-order low-pass of corner q j / sigma_a, j = dF/dw: for rotor drag
    # j = 4 k_d w_h / m along x. Measured: the time to 63 % of a 2 m/s step at t = 1 s.
    model, task = drag
    options = WindEstimatorOptions()
    p = vehicle_params(VEHICLE)
    j = 4 * p.rotor_drag_coefficient * p.hover_motor_speed / p.mass
    tau = options.measurement_noise / (options.process_noise * j)
    winds = torch.zeros(1, 300, 3, dtype=torch.float64)
    winds[:, 100:, 0] = 2.0
    estimator = WindEstimator(task, options, runs=1, interval=DT)
    estimates = torch.stack(_fly(model, task, winds, 300, estimator))[:, 0]
    rise = next(k for k in range(100, 300) if estimates[k, 0] >= 2.0 * (1 - math.exp(-1))) - 99
    assert 0.5 * tau <= rise * DT <= 2.0 * tau
    assert abs(float(estimates[-1, 0]) - 2.0) < 0.02  # within 2 s of the step: there
    assert estimates[-1, 1:].abs().max() < 0.02


def test_a_glitch_or_a_crash_leaves_the_estimate_bounded_or_put(drag):
    model, task = drag
    estimator = WindEstimator(task, WindEstimatorOptions(max_step=0.3), runs=2, interval=DT)
    x_ref, u_ref = task.reference(torch.zeros(1, dtype=torch.float64))
    x, u = x_ref.expand(2, 16).clone(), u_ref.expand(2, 4).clone()
    after = x.clone()
    after[0, 6] += 5.0  # a glitch of 5 m/s in one interval
    after[1] = math.nan  # a crash
    estimate = estimator.update(x, u, after, 0.0)
    assert float(estimate[0].abs().max()) == pytest.approx(0.3)
    assert torch.equal(estimate[1], torch.zeros(3, dtype=torch.float64))


def test_the_known_wind_is_the_wind_of_the_step_that_follows(drag):
    _, task = drag
    winds = torch.arange(2 * 4 * 3, dtype=torch.float64).reshape(2, 4, 3)
    known = KnownWind(winds, DT)
    known.reset(0.5)
    assert torch.equal(known.estimate, winds[:, 0])
    x = torch.zeros(2, 16, dtype=torch.float64)
    assert torch.equal(known.update(x, x[:, :4], x, 0.5 + DT), winds[:, 2])
    controller = MPCController(task, MPCOptions(horizon=0.1), runs=2, estimator=known)
    assert controller.horizon.layout.disturbance == slice(0, 3)
    with pytest.raises(ValueError, match="estimator: expected an estimate of shape"):
        MPCController(task, MPCOptions(horizon=0.1), runs=3, estimator=known)


def test_a_wind_estimate_needs_a_model_that_takes_the_wind():
    task = figure8_task(path="hover", duration=1.0, adversary=False, vehicle=VEHICLE)
    assert task.wind is None
    with pytest.raises(ValueError, match="Task.wind"):
        MPCController(task, MPCOptions(horizon=0.1, estimator=WindEstimatorOptions()), runs=1)
    with pytest.raises(ValueError, match="measurement_noise"):
        WindEstimatorOptions(measurement_noise=0.0)
