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


def _steady_filter(options: WindEstimatorOptions) -> tuple[torch.Tensor, torch.Tensor]:
    """The filter at hover in closed form, per axis (3,): its steady covariance P and the factor
    a = 1 - K H by which it shrinks an estimate's error each interval.

    At hover the drag model is linear in the wind along each axis, v' = -j (v - w) + (what does
    not depend on v or w), j = 4 k w_h / m with k = k_d horizontally, k_z vertically, so one RK4
    step of h = DT measures H = dv_h/dw = 1 - R(-h j), R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24, and
    the axes decouple. A scalar Kalman filter with the random walk's Q = q^2 h and the noise
    R = sigma_a^2 h settles where P = (P + Q) R / (H^2 (P + Q) + R), i.e.
    H^2 P^2 + H^2 Q P - Q R = 0; then a = P / (P + Q).
    """
    p = vehicle_params(VEHICLE)
    k = torch.tensor([p.rotor_drag_coefficient] * 2 + [p.induced_inflow_coefficient], dtype=torch.float64)
    z = -DT * 4 * k * p.hover_motor_speed / p.mass
    H = -(z + z**2 / 2 + z**3 / 6 + z**4 / 24)
    Q, R = options.process_noise**2 * DT, options.measurement_noise**2 * DT
    P = (-(H**2) * Q + torch.sqrt(H**4 * Q**2 + 4 * H**2 * Q * R)) / (2 * H**2)
    return P, P / (P + Q)


def test_a_constant_wind_is_recovered_from_noise_free_measurements(drag):
    model, task = drag
    options = WindEstimatorOptions()
    wind = torch.tensor([[2.0, -1.5, 0.5], [-3.0, 0.0, 0.0]], dtype=torch.float64)
    estimator = WindEstimator(task, options, runs=2, interval=DT)
    estimates = _fly(model, task, wind[:, None].expand(2, 150, 3), 150, estimator)
    assert estimates[0].abs().max() < 0.6  # the bounded first step (0.5 m/s), not a jump to the wind
    # The error shrinks by at least the steady factor a each interval once the steps are no longer
    # bounded (at most |w| / max_step = 6 intervals): the covariance falls to its fixed point from
    # the larger prior, so the gain only starts larger. What is left is the truth's finer
    # integration (1e-8, measured on the step response).
    P, a = _steady_filter(options)
    bounded = math.ceil(3.0 / options.max_step)
    for k in (100, 149):
        envelope = 3.0 * float(a.max()) ** (k + 1 - bounded)
        assert float((estimates[k] - wind).abs().max()) < envelope + 1e-7
    # The covariance does not depend on the measurements: after 1.5 s (13 time constants) it is
    # the Riccati fixed point on each axis, the axes uncorrelated.
    torch.testing.assert_close(estimator.covariance, torch.diag_embed(P).expand(2, 3, 3), rtol=1e-3, atol=1e-9)


def test_a_step_in_the_wind_is_followed_at_the_filters_time_constant(drag):
    # The steady filter is the first-order low-pass e_k+1 = a e_k of the error (`_steady_filter`):
    # after a 2 m/s step along x that is read first after the interval k = 100, the estimate is
    # 2 (1 - a^(k - 99)), the rise to 63 % taking the time constant tau = -h / ln a (about q j / sigma_a
    # for small h), to the interval.
    model, task = drag
    options = WindEstimatorOptions()
    _, a = _steady_filter(options)
    tau = -DT / math.log(float(a[0]))
    winds = torch.zeros(1, 300, 3, dtype=torch.float64)
    winds[:, 100:, 0] = 2.0
    estimator = WindEstimator(task, options, runs=1, interval=DT)
    estimates = torch.stack(_fly(model, task, winds, 300, estimator))[:, 0]
    k = torch.arange(100, 300, dtype=torch.float64)
    torch.testing.assert_close(estimates[100:, 0], 2.0 * (1 - a[0] ** (k - 99)), rtol=0, atol=0.02)
    rise = next(k for k in range(100, 300) if estimates[k, 0] >= 2.0 * (1 - math.exp(-1))) - 99
    assert tau <= rise * DT < tau + DT
    assert estimates[:100].abs().max() < 1e-9 and estimates[100:, 1:].abs().max() < 1e-6  # no wind there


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
