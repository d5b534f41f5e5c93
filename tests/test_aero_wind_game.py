"""The analytic model with rotorpy's drag in the wind, and the budgeted games it allows without a learned model."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from torch_gtddp.cli import main
from torch_gtddp.flight.cases import FlightCase, fly_case, policy_solve
from torch_gtddp.models.adversary import quadrotor_dynamics, with_adversary_kind
from torch_gtddp.models.aero_quadrotor import AeroModelConfig, AeroQuadrotorDynamics
from torch_gtddp.models.figure8 import figure8_task
from torch_gtddp.models.quadrotor import EULER, QuadrotorDynamics, rotation_matrix
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.simulator.wind import Wind

VEHICLE = "rotorpy-hummingbird"
F64 = torch.float64


def _states(model, count: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """States (count, 16) tilted, moving, rotating and with unequal rotors; inputs (count, 4); winds (count, 3)."""
    g = torch.Generator().manual_seed(seed)
    x = model.analytic.hover_state().repeat(count, 1)
    x[:, 0:3] = torch.randn(count, 3, generator=g, dtype=F64)
    x[:, EULER] += 0.4 * torch.randn(count, 3, generator=g, dtype=F64)
    x[:, 6:9] = 2.0 * torch.randn(count, 3, generator=g, dtype=F64)
    x[:, 9:12] = torch.randn(count, 3, generator=g, dtype=F64)
    x[:, 12:16] += 40.0 * torch.randn(count, 4, generator=g, dtype=F64)
    u = 0.1 * torch.randn(count, 4, generator=g, dtype=F64)
    wind = 3.0 * torch.randn(count, 3, generator=g, dtype=F64)
    return x, u, wind


def _central_differences(fn, z: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """d fn / d z (..., n_out, n_z) by central differences, one column per component of z (..., n_z)."""
    columns = []
    for j in range(z.shape[-1]):
        step = torch.zeros_like(z)
        step[..., j] = eps
        columns.append((fn(z + step) - fn(z - step)) / (2 * eps))
    return torch.stack(columns, dim=-1)


@pytest.fixture(scope="module")
def flapping_model():
    # rotorpy's hummingbird has k_flap = 0; a small one here so that the flapping term is checked too.
    return AeroQuadrotorDynamics(params=dataclasses.replace(vehicle_params(VEHICLE), flapping_coefficient=2e-6))


def test_the_jacobians_are_the_central_differences_of_the_dynamics(flapping_model):
    model = flapping_model
    x, u, wind = _states(model, 6)
    x[0, 6:9] = wind[0]  # still air relative to the body: the frame drag's |v_a| at zero
    x[0, 9:12] = 0.0
    F_x, F_u, F_w = model.input_jacobians(x, u, wind)
    for name, J, z, fn in (("x", F_x, x, lambda z: model.state_derivative(z, u, wind)),
                           ("u", F_u, u, lambda z: model.state_derivative(x, z, wind)),
                           ("wind", F_w, wind, lambda z: model.state_derivative(x, u, z))):
        reference = _central_differences(fn, z)
        scale = reference.abs().amax(dim=(0, 1)).clamp_min(1.0)  # per column
        assert float(((J - reference).abs() / scale).max()) < 1e-7, name
    assert float(F_w[..., 6:12, :].abs().max()) > 0.1  # the wind acts, through the drag only
    assert torch.equal(F_w[..., :6, :], torch.zeros_like(F_w[..., :6, :]))
    # F(x, u, v, t) in both channels: v adds to u in the fixed wind, or v is the wind.
    control = model.with_wind(wind[1])
    _, F_u_c, F_v_c = control.jacobians(x, u, u, None)
    assert torch.equal(F_v_c, F_u_c)
    gusty = with_adversary_kind(model, "wind")
    F_x_w, _, F_v_w = gusty.jacobians(x, u, wind, None)
    torch.testing.assert_close(F_v_w, F_w, rtol=0, atol=0)
    torch.testing.assert_close(F_x_w, F_x, rtol=0, atol=0)
    assert torch.equal(gusty(x, u, wind), model.state_derivative(x, u, wind))
    assert torch.equal(control(x, u, torch.zeros_like(u)), model.state_derivative(x, u, wind[1].expand(6, 3)))


def test_the_drag_is_rotorpys_compute_body_wrench():
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor

    model = AeroQuadrotorDynamics(AeroModelConfig(vehicle=VEHICLE))
    with_aero, without = Multirotor(quad_params, aero=True), Multirotor(quad_params, aero=False)
    x, _, wind = _states(model, 5, seed=3)
    x[:2, 12:16] = model.analytic.hover_motor_speed  # the hover rotor speeds, then unequal ones
    force, moment = model.aero_wrench(x, wind)
    largest = 0.0
    for i in range(x.shape[0]):
        R = rotation_matrix(x[i, EULER]).numpy()
        airspeed = R.T @ (x[i, 6:9] - wind[i]).numpy()
        args = (x[i, 9:12].numpy(), x[i, 12:16].numpy(), airspeed)
        (F_aero, M_aero), (F_rigid, M_rigid) = with_aero.compute_body_wrench(*args), without.compute_body_wrench(*args)
        np.testing.assert_allclose(force[i].numpy(), F_aero - F_rigid, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(moment[i].numpy(), M_aero - M_rigid, rtol=1e-12, atol=1e-15)
        largest = max(largest, float(np.abs(F_aero - F_rigid).max()))
    assert largest > 0.3  # N: a real force at these airspeeds, not a comparison of zeros
    # The rest of rotorpy's wrench (rotor thrusts and moments) is the rigid body's own.
    rigid = model.analytic.wrench_from_motor_speeds(x[0, 12:16]).numpy()
    F_rigid, M_rigid = without.compute_body_wrench(x[0, 9:12].numpy(), x[0, 12:16].numpy(), np.zeros(3))
    np.testing.assert_allclose(np.r_[F_rigid[2], M_rigid], rigid, rtol=1e-12, atol=1e-15)


def test_without_aerodynamic_coefficients_it_is_the_analytic_model_exactly():
    params = dataclasses.replace(vehicle_params(VEHICLE), parasitic_drag=(0.0, 0.0, 0.0), rotor_drag_coefficient=0.0,
                                 induced_inflow_coefficient=0.0, translational_lift_coefficient=0.0,
                                 flapping_coefficient=0.0)
    model, analytic = AeroQuadrotorDynamics(params=params), QuadrotorDynamics(params)
    x, u, wind = _states(model, 4, seed=1)
    v = 0.05 * torch.ones_like(u)
    assert torch.equal(model.with_wind(wind[0])(x, u, v), analytic(x, u, v))
    assert torch.equal(with_adversary_kind(model, "wind")(x, u, wind), analytic(x, u, torch.zeros_like(u)))
    for ours, theirs in zip(model.jacobians(x, u, v), analytic.jacobians(x, u, v)):
        assert torch.equal(ours, theirs)
    # The vehicle's own coefficients change it.
    assert not torch.equal(AeroQuadrotorDynamics()(x, u, v), analytic(x, u, v))


def test_it_takes_the_wind_pipeline_as_a_learned_wind_input_model_does():
    model = quadrotor_dynamics(AeroQuadrotorDynamics(), VEHICLE, "wind")
    assert model.m_v == 3 and model.config.adversary == "wind"
    with pytest.raises(ValueError, match="vehicle"):
        quadrotor_dynamics(AeroQuadrotorDynamics(), "grasp", "wind")
    task = figure8_task(duration=1.0, model=AeroQuadrotorDynamics(), vehicle=VEHICLE, adversary_kind="wind",
                        v_bounds=((-1.0,) * 3, (1.0,) * 3))
    assert task.m_v == 3 and task.wind is not None and task.batched
    x, u = task.reference(torch.tensor([0.3], dtype=F64))
    v, w = torch.tensor([[0.3, -0.2, 0.1]], dtype=F64), torch.tensor([[1.0, 2.0, -0.5]], dtype=F64)
    torch.testing.assert_close(task.wind.dynamics(x, u, v, 0.0, w), model.state_derivative(x, u, w + v))
    F_x, _, F_v = task.wind.dynamics.jacobians(x, u, v, 0.0, w)
    reference = _central_differences(lambda z: task.wind.dynamics(x, u, z, 0.0, w), v)
    torch.testing.assert_close(F_v, reference, rtol=1e-6, atol=1e-8)


def _inside(planned: torch.Tensor, box: tuple[float, ...]) -> tuple[bool, float]:
    """Whether every planned v lies in the box (to 1e-9), and the fraction of steps on it."""
    box = torch.tensor(box, dtype=planned.dtype)
    inside = bool((planned.abs() <= box + 1e-9).all())
    on_box = ((planned.abs() >= box * (1 - 1e-9)) & (box > 0)).any(-1).float().mean()
    return inside, float(on_box)


def test_the_wind_game_flies_on_the_analytic_model_with_its_worst_wind_inside_the_budget():
    budget = 0.3
    case = FlightCase(path="figure8", estimator="wind", wind_budget=budget, truth="rotorpy-batched", runs=2,
                      duration=0.3, dt=0.01, horizon=0.3, wind=Wind.constant((2.0, 0.0, 0.0)))
    assert case.planning_model == "analytic-aero"
    flight = fly_case(case)
    assert not flight.crashed.any()
    planned = flight.stats["planned_v"]
    assert tuple(planned.shape) == (2, 30, 3)
    inside, on_box = _inside(planned, (budget,) * 3)
    assert inside and on_box > 0.02  # the box binds: the game wants more wind than it may have
    # rotorpy's wind is seen through the same drag law: the estimate finds it within 0.3 s.
    np.testing.assert_allclose(flight.stats["estimates"][:, -1].numpy(), [[2.0, 0.0, 0.0]] * 2, atol=0.1)


def test_the_control_budget_bounds_the_worst_case_input_in_newtons_and_newton_metres():
    budget = (0.05, 0.001)
    box = (budget[0],) + (budget[1],) * 3
    case = FlightCase(path="figure8", control_budget=budget, truth="model", runs=2, duration=0.3, dt=0.01,
                      horizon=0.3)
    assert case.planning_model == "analytic" and case.v_bounds == (tuple(-b for b in box), box)
    assert case.label == "GT-DDP-MPC (estimate, control budget 0.05 N, 0.001 N m)"
    flight = fly_case(case)
    assert not flight.crashed.any()
    inside, on_box = _inside(flight.stats["planned_v"], box)
    assert inside and on_box > 0.5
    # The offline policy's game takes a box too; it starts on the path, where the worst case is
    # micro-newtons (4.6e-6 N, 1.9e-7 N m unbounded): a box that small binds.
    small = (1e-6, 1e-8)
    offline = dataclasses.replace(case, controller="policy", control_budget=small, max_iter=3)
    inside, on_box = _inside(policy_solve(offline).v, (small[0],) + (small[1],) * 3)
    assert inside and on_box > 0.5
    unbounded = policy_solve(dataclasses.replace(offline, control_budget=None)).v
    assert float(unbounded[..., 0].abs().max()) > 2 * small[0]


@pytest.mark.parametrize(("changes", "named"), [
    ({"control_budget": (-0.1, 0.01)}, "control_budget: expected (force [N], moment [N m])"),
    ({"control_budget": (float("inf"), 0.01)}, "control_budget: expected"),
    ({"control_budget": (0.1,)}, "control_budget: expected"),
    ({"control_budget": (0.1, 0.01), "adversary": False}, "control_budget: the budgeted control-channel game needs"),
    ({"control_budget": (0.1, 0.01), "controller": "se3"}, "control_budget: the budgeted control-channel game needs"),
    ({"control_budget": (0.1, 0.01), "wind_budget": 1.0, "estimator": "wind"}, "control_budget: the game has one"),
    ({"control_budget": (0.1, 0.01), "compile": True}, "compile: a budgeted game's box"),
    ({"wind_budget": 1.0}, "wind_budget: the budgeted wind game needs"),
    ({"wind_budget": -1.0, "estimator": "wind"}, "wind_budget: expected a finite number >= 0"),
])
def test_bad_budgets_are_refused_with_the_argument_named(changes, named):
    with pytest.raises(ValueError, match=named.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        FlightCase(**changes)


def test_fly_takes_both_budgets_without_a_model(tmp_path, capsys):
    report = tmp_path / "report.json"
    argv = ["fly", "hover", "--truth", "model", "--estimator", "wind", "--control-budget", "0.05", "0.001", "--runs",
            "1", "--duration", "0.05", "--horizon", "0.05", "--start-error", "0.05", "--json", str(report), "--quiet"]
    assert main(argv) == 0
    data = json.loads(report.read_text())
    assert data["controller"] == "GT-DDP-MPC (wind estimate, control budget 0.05 N, 0.001 N m)"
    worst = data["worst_case_control"]
    assert worst["max_force_N"] <= 0.05 + 1e-9 and worst["max_moment_N_m"] <= 0.001 + 1e-9
    assert "worst-case input" in capsys.readouterr().out
    assert main(["fly", "figure8", "--control-budget", "0.1", "-1"]) == 2
    assert "--control-budget: expected (force [N], moment [N m])" in capsys.readouterr().err
    assert main(["fly", "figure8", "--wind-budget", "1"]) == 2  # still: the wind game needs a wind estimate
    assert "--wind-budget: the budgeted wind game needs" in capsys.readouterr().err
