"""The closed-loop runner: against rotorpy's own behaviour, determinism per seed, chunking, feedback and wind."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.core.result import SolveResult
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.runner import concatenate
from torch_gtddp.flight.solutions import fly_solution, realized_cost
from torch_gtddp.flight.truths import BatchedRotorpyTruth, quadrotor_model_truth
from torch_gtddp.models.figure8 import figure8_position, figure8_problem
from torch_gtddp.models.quadrotor import QuadrotorDynamics, wrapped_difference
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.simulator.vehicle import rotorpy_quad_params
from torch_gtddp.simulator.wind import Wind


@pytest.fixture(scope="module")
def solved():
    """DDP on one second of the figure-eight, analytic rotorpy-hummingbird, rk4 at dt = 0.01."""
    problem = figure8_problem(t_f=1.0, adversary=False)
    options = SolverOptions(integrator="rk4", max_iter=5, gamma=1.0, step_rule="backtracking",
                            regularization="adaptive")
    return problem, solve(problem, options=options)


def reference(t):
    return figure8_position(torch.as_tensor(t, dtype=torch.float64)).numpy()


# ----------------------------------------------------------------- policy, pure functions
def test_the_policy_holds_discrete_knots_and_interpolates_continuous_ones():
    times = torch.tensor([0.0, 0.1, 0.2], dtype=torch.float64)
    x = torch.zeros(1, 3, 16, dtype=torch.float64)
    x[0, :, 0] = torch.tensor([0.0, 1.0, 3.0])
    K = torch.zeros(1, 2, 4, 16, dtype=torch.float64)
    K[0, :, 0, 0] = torch.tensor([-1.0, -2.0])
    u = torch.zeros(1, 2, 4, dtype=torch.float64)
    u[0, :, 0] = torch.tensor([1.0, 2.0])
    held = FeedbackPolicy(times, x, u, K)
    state = torch.zeros(1, 16, dtype=torch.float64)
    # t = 0.15: u_1 = 2 held, x*(0.15) = 2 (linear), K_1 = -2: u = 2 + (-2)(0 - 2) = 6.
    assert float(held.control(0.15, state)[0, 0]) == pytest.approx(6.0)
    # On a knot (with rounding just below it) the knot's own interval applies.
    assert float(held.control(0.1 - 1e-12, state)[0, 0]) == pytest.approx(2.0 + 2.0 * 1.0)
    # An integrator's stage at t_k+1 that still belongs to interval k reads interval k's control.
    assert float(held.feedforward(0.1, 0)[0, 0]) == 1.0
    u_linear = torch.zeros(1, 3, 4, dtype=torch.float64)
    u_linear[0, :, 0] = torch.tensor([1.0, 2.0, 4.0])
    linear = FeedbackPolicy(times, x, u_linear, torch.zeros(1, 3, 4, 16, dtype=torch.float64))
    assert float(linear.control(0.15, state)[0, 0]) == pytest.approx(3.0)
    assert float(linear.control(5.0, state)[0, 0]) == pytest.approx(4.0)  # held past t_f


def test_the_wrapped_difference_only_wraps_the_euler_entries():
    x, x_bar = torch.zeros(16, dtype=torch.float64), torch.zeros(16, dtype=torch.float64)
    x[4], x_bar[4] = 0.1, 2 * math.pi  # a measured pitch of 0.1 against a nominal 2 pi (the flip)
    x[0] = 7.0
    out = wrapped_difference(x, x_bar)
    assert float(out[4]) == pytest.approx(0.1) and float(out[0]) == 7.0


def test_bad_inputs_name_the_argument(solved):
    _, result = solved
    with pytest.raises(ValueError, match="kind"):
        Wind(kind="gale")
    with pytest.raises(ValueError, match="member"):
        FeedbackPolicy.from_result(result, 3)
    with pytest.raises(ValueError, match="seeds"):
        fly_solution(result, truth="rotorpy-no-aero", seeds=[-1])
    with pytest.raises(ValueError, match="initial_errors"):
        fly_solution(result, truth="rotorpy-no-aero", seeds=[0, 1], initial_errors=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="truth"):
        fly_solution(result, truth="gazebo")


# ------------------------------------------------------------------------- truths
def test_own_model_as_truth_reproduces_the_discrete_rollout(solved):
    # One rk4 step per 10 ms with the command held is the solver's own step map (eq. 25 with
    # rk4): the runner's loop, mixer and its inverse reproduce the nominal to rounding.
    _, result = solved
    truth = quadrotor_model_truth(QuadrotorDynamics(vehicle_params("rotorpy-hummingbird")), substeps=1)
    flight = fly_solution(result, truth=truth, duration=0.3)
    assert torch.allclose(flight.x[0], result.x[0, :31], atol=1e-9, rtol=0)


def test_rotorpy_without_aero_reproduces_the_nominal(solved, tmp_path):
    pytest.importorskip("rotorpy")
    _, result = solved
    flight = fly_solution(result, truth="rotorpy-no-aero", reference=reference)
    # rotorpy integrates the same rigid body and motors (RK45) with the same command held
    # over each 10 ms step as the discrete model does; what is left is rk4's error on the
    # 5 ms motors (k_m dt = 2) times the command's change per step, and RK45's tolerance.
    # 0.1 mm is 1 % of the 1 cm an unmodelled hold (0.5 |a_dot| dt^2-level per step over
    # 100 steps) would leave, and 1e-3 of the tracking errors of interest.
    error = (flight.x[0, :, :3] - result.x[0, :, :3]).norm(dim=-1)
    assert error.max() < 1e-4
    assert float(flight.rmse[0]) < 1e-4
    assert not bool(flight.crashed[0])
    # A saved result flies exactly as the one in memory.
    path = result.save(tmp_path / "figure8.pt")
    again = fly_solution(path, truth="rotorpy-no-aero", reference=reference)
    assert torch.equal(again.x, flight.x) and torch.equal(again.command, flight.command)
    assert torch.equal(fly_solution(SolveResult.load(path), truth="rotorpy-no-aero").x, flight.x)
    # rotorpy's batched simulator (torchdiffeq's dopri5 over each step) flies the same flight.
    batched = fly_solution(result, truth=BatchedRotorpyTruth(aero=False), reference=reference)
    assert float((batched.x[0, :, :3] - flight.x[0, :, :3]).norm(dim=-1).max()) < 1e-5


def test_the_realised_cost_of_a_flight_from_off_the_path_is_the_solves_cost():
    pytest.importorskip("rotorpy")
    # From 5 cm off the path the cost is ~0.09, 7 % of it terminal: on the path it would be
    # ~1e-9, and any tolerance an absolute one. rotorpy flies the nominal to ~0.1 mm (the test
    # above), which moves a cost quadratic in a 5 cm error by 2 x 0.1 / 50 = 0.4 % at most.
    problem = figure8_problem(t_f=0.5, adversary=False,
                              start_errors=torch.tensor([[0.0, 0.05, 0.0]], dtype=torch.float64))
    result = solve(problem, options=SolverOptions(integrator="rk4", max_iter=3, gamma=1.0,
                                                  step_rule="backtracking", regularization="adaptive"))
    flight = fly_solution(result, truth="rotorpy-no-aero")
    assert float(result.cost[0]) > 0.05
    assert float(realized_cost(problem, flight)[0]) == pytest.approx(float(result.cost[0]), rel=5e-3)


def test_runs_are_deterministic_per_seed_and_chunkable(solved):
    pytest.importorskip("rotorpy")
    _, result = solved
    gusts = Wind.dryden((1.0, 0.0, 0.0), (1.0, 1.0, 0.3), pre_run_s=1.0)
    errors = np.array([[0.0, 0.05, 0.0], [0.03, 0.0, 0.0], [0.0, 0.0, 0.02]])
    before = np.random.get_state()[1].copy()
    kwargs = dict(wind=gusts, duration=0.2, reference=reference)
    whole = fly_solution(result, seeds=[3, 4, 3], initial_errors=errors, **kwargs)
    assert np.array_equal(np.random.get_state()[1], before)  # numpy's global generator is restored
    parts = concatenate([fly_solution(result, seeds=[3], initial_errors=errors[:1], **kwargs),
                         fly_solution(result, seeds=[4, 3], initial_errors=errors[1:], **kwargs)])
    for name in ("x", "command", "exogenous", "rmse"):
        assert torch.equal(getattr(whole, name), getattr(parts, name)), name
    # Seeds 3 and 4 draw different gusts; the same seed the same ones.
    assert not torch.equal(whole.exogenous[0], whole.exogenous[1])
    assert torch.equal(whole.exogenous[0], whole.exogenous[2])


def test_feedback_reduces_an_initial_position_error(solved):
    pytest.importorskip("rotorpy")
    _, result = solved
    offset = np.array([[0.0, 0.1, 0.0]])
    closed = fly_solution(result, truth="rotorpy-no-aero", initial_errors=offset, reference=reference)
    opened = fly_solution(result, truth="rotorpy-no-aero", initial_errors=offset, feedback=False, reference=reference)
    final_closed = float((closed.x[0, -1, :3] - result.x[0, -1, :3]).norm())
    final_open = float((opened.x[0, -1, :3] - result.x[0, -1, :3]).norm())
    # Open loop, nothing removes the offset (the dynamics are translation-invariant): it stays
    # 0.1 m. The policy's K_u halves it within the second (measured: ~0.04 m).
    assert final_open == pytest.approx(0.1, abs=0.01)
    assert final_closed < 0.6 * final_open
    assert float(closed.rmse[0]) < float(opened.rmse[0])


def test_the_wind_model_adds_no_force_in_still_air_at_rest():
    pytest.importorskip("rotorpy")
    from rotorpy.vehicles.multirotor import Multirotor
    from scipy.spatial.transform import Rotation

    params = rotorpy_quad_params("rotorpy-hummingbird")
    with_aero = Multirotor(params, aero=True, control_abstraction="cmd_motor_speeds")
    without = Multirotor(params, aero=False, control_abstraction="cmd_motor_speeds")
    rng = np.random.default_rng(6)
    command = rng.uniform(300.0, 800.0, size=4)

    def rates(vehicle, velocity, wind):
        state = {"x": np.zeros(3), "v": velocity, "q": Rotation.random(random_state=rng).as_quat(),
                 "w": np.zeros(3), "wind": wind, "rotor_speeds": command.copy()}
        return vehicle._s_dot_fn(0.0, vehicle._pack_state(state), command)

    rng = np.random.default_rng(6)
    still = rates(with_aero, np.zeros(3), np.zeros(3))
    rng = np.random.default_rng(6)
    assert np.allclose(still, rates(without, np.zeros(3), np.zeros(3)), rtol=0, atol=1e-12)
    # Moving with the air is at rest in it: a wind equal to the velocity adds no force either.
    drift = np.array([1.0, -2.0, 0.5])
    rng = np.random.default_rng(7)
    carried = rates(with_aero, drift, drift)
    rng = np.random.default_rng(7)
    assert np.allclose(carried[3:6], rates(without, drift, drift)[3:6], rtol=0, atol=1e-12)
    # And a headwind does (the check is not blind).
    rng = np.random.default_rng(7)
    assert not np.allclose(rates(with_aero, drift, np.zeros(3))[3:6], carried[3:6], atol=1e-6)


def test_the_wind_reaches_rotorpy_and_degrades_the_tracking(solved):
    # The same policy and start in still air and in a 4 m/s crosswind, aero on, in both rotorpy
    # truths: the wind pushes the vehicle off the path, by the drag a model without it cannot
    # plan for, and the two simulators agree on it.
    _, result = solved
    still = fly_solution(result, truth="rotorpy", reference=reference)
    for truth in ("rotorpy", "rotorpy-batched"):
        windy = fly_solution(result, truth=truth, wind=Wind.constant((0.0, 4.0, 0.0)), reference=reference)
        assert torch.allclose(windy.exogenous[0], torch.tensor([0.0, 4.0, 0.0], dtype=torch.float64))
        assert float(windy.rmse[0]) > 5 * float(still.rmse[0]) and float(windy.rmse[0]) > 0.01, truth
    # rotorpy's drag pulls the vehicle downwind (+y), not just anywhere.
    assert float(windy.x[0, -1, 1] - still.x[0, -1, 1]) > 0.01


def test_rotorpys_se3_controller_tracks_the_eight_in_still_air():
    pytest.importorskip("rotorpy")
    from torch_gtddp.flight.cases import FlightCase, fly_case

    flight = fly_case(FlightCase(controller="se3", runs=2, duration=1.0, start_error=0.0, truth="rotorpy"))
    # rotorpy's stock gains: centimetres, not decimetres, on one second of the eight from on the path.
    assert not bool(flight.crashed.any()) and float(flight.rmse.max()) < 0.05
