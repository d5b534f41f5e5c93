"""Vehicle presets, the general mixer, the motor-command input map and the step rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torch_gtddp.models.quadrotor import QuadrotorDynamics, QuadrotorParams, euler_rates
from torch_gtddp.models.vehicles import VEHICLES, vehicle_params
from torch_gtddp.quaternions import euler_zxy_from_quaternion

F64 = torch.float64


def test_grasp_preset_is_the_default_and_keeps_the_plus_mixer():
    params = vehicle_params("grasp")
    assert params == QuadrotorParams()
    model = QuadrotorDynamics(params)
    kf, km, arm = params.thrust_coefficient, params.moment_coefficient, params.arm_length
    expected = torch.tensor(
        [[kf, kf, kf, kf], [0, arm * kf, 0, -arm * kf], [-arm * kf, 0, arm * kf, 0], [km, -km, km, -km]], dtype=F64
    )
    assert torch.equal(model.mixer_matrix(), expected)
    # The closed-form inverse of the "+" mixer: thrust splits evenly, moments by pairs.
    inverse = model.input_matrix()[12:] * (2.0 * model.hover_motor_speed / params.motor_gain)
    closed_form = torch.tensor(
        [
            [1 / (4 * kf), 0, -1 / (2 * arm * kf), 1 / (4 * km)],
            [1 / (4 * kf), 1 / (2 * arm * kf), 0, -1 / (4 * km)],
            [1 / (4 * kf), 0, 1 / (2 * arm * kf), 1 / (4 * km)],
            [1 / (4 * kf), -1 / (2 * arm * kf), 0, -1 / (4 * km)],
        ],
        dtype=F64,
    )
    torch.testing.assert_close(inverse, closed_form, rtol=1e-14, atol=0.0)


def test_unknown_vehicle_lists_the_names():
    with pytest.raises(ValueError, match="grasp, rotorpy-hummingbird.*'crazyflie'"):
        vehicle_params("crazyflie")
    assert VEHICLES == ("grasp", "rotorpy-hummingbird")


def test_x_layout_mixer_inverse_is_an_inverse():
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    gain = model.params.motor_gain / (2.0 * model.hover_motor_speed)
    torch.testing.assert_close(model.mixer_matrix() @ model.input_matrix()[12:] / gain, torch.eye(4, dtype=F64))
    # The "x" layout: rotor 1 front-left raises roll and lowers pitch moment, as r x F says.
    a = model.mixer_matrix()
    assert a[1, 0] > 0 and a[2, 0] < 0 and a[1, 1] < 0 and a[2, 1] < 0


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("layout", "h", "layout must be one of"),
        ("rotor_directions", (1, 1, -1, 0), "rotor_directions must be 4 values"),
        ("rotor_directions", (1, 1, 1, -1), "rotor_directions must hold two"),
        ("rotor_positions", ((0.175, 0.0),) * 3, "rotor_positions must be 4"),
        ("rotor_positions", ((0.2, 0.0), (0.0, 0.175), (-0.175, 0.0), (0.0, -0.175)), r"rotor_positions\[0\]"),
        ("rotor_positions", ((0.0, 0.175), (0.175, 0.0), (-0.175, 0.0), (0.0, -0.175)), r"rotor_positions\[0\]"),
        ("rotor_speed_min", -1.0, "rotor_speed_min"),
        ("rotor_speed_max", 100.0, "rotor_speed_max"),
        ("parasitic_drag", (0.1, -0.1, 0.0), "parasitic_drag"),
        ("rotor_drag_coefficient", math.nan, "rotor_drag_coefficient"),
    ],
)
def test_invalid_vehicle_fields_are_rejected_by_name(field, value, message):
    with pytest.raises(ValueError, match=message):
        QuadrotorParams(**{field: value})


def test_motor_command_round_trip_and_exact_motor_rows():
    generator = torch.Generator().manual_seed(3)
    for name in VEHICLES:
        model = QuadrotorDynamics(vehicle_params(name))
        w_h = model.hover_motor_speed
        command = w_h * (0.5 + torch.rand(7, 4, generator=generator, dtype=F64))
        u = model.input_from_motor_command(command)
        torch.testing.assert_close(model.motor_command_for_input(u), command, rtol=1e-13, atol=0.0)
        torch.testing.assert_close(model.input_from_motor_command(model.motor_command_for_input(u)), u)
        # The model's motor rows under that u are k_m (w_cmd - w), exactly the first-order motor.
        x = model.hover_state().expand(7, 16).clone()
        x[:, 12:] = w_h * (0.5 + torch.rand(7, 4, generator=generator, dtype=F64))
        rates = model(x, u, torch.zeros_like(u))[:, 12:]
        torch.testing.assert_close(rates, model.params.motor_gain * (command - x[:, 12:]), rtol=1e-10, atol=1e-9)
        assert torch.equal(model.input_from_motor_command(torch.full((4,), w_h, dtype=F64)), torch.zeros(4, dtype=F64))


def test_stable_integrator_choice():
    assert vehicle_params("grasp").stable_integrator(0.01) == "euler"
    assert vehicle_params("rotorpy-hummingbird").stable_integrator(0.01) == "rk4"
    assert vehicle_params("rotorpy-hummingbird").stable_integrator(0.005) == "euler"
    with pytest.raises(ValueError, match="dt"):
        vehicle_params("rotorpy-hummingbird").stable_integrator(0.02)


def euler_step(f, x, dt):
    return x + dt * f(x)


def rk4_step(f, x, dt):
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_euler_at_dt_001_does_not_decay_on_the_hummingbird_motors_while_rk4_does():
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    dt, steps, k_m = 0.01, 20, model.params.motor_gain
    assert k_m * dt == pytest.approx(2.0)
    command = torch.full((4,), model.hover_motor_speed + 50.0, dtype=F64)
    u = model.input_from_motor_command(command)

    def f(x):
        return model(x, u, torch.zeros_like(u))

    x_euler = x_rk4 = model.hover_state()
    error0 = (model.hover_state()[12:] - command).abs().max()
    euler_errors, rk4_errors = [], []
    for _ in range(steps):
        x_euler, x_rk4 = euler_step(f, x_euler, dt), rk4_step(f, x_rk4, dt)
        euler_errors.append((x_euler[12:] - command).abs().max() / error0)
        rk4_errors.append((x_rk4[12:] - command).abs().max() / error0)
    # Euler's factor 1 - k_m dt = -1: the motor error flips sign and never shrinks.
    torch.testing.assert_close(torch.stack(euler_errors), torch.ones(steps, dtype=F64), rtol=1e-9, atol=0.0)
    # RK4's factor is its stability polynomial at z = k_m dt = 2: 1 - z + z^2/2 - z^3/6 + z^4/24 = 1/3.
    z = k_m * dt
    factor = 1 - z + z**2 / 2 - z**3 / 6 + z**4 / 24
    expected = torch.tensor([factor ** (k + 1) for k in range(steps)], dtype=F64)
    torch.testing.assert_close(torch.stack(rk4_errors), expected, rtol=1e-8, atol=1e-13)
    # ...so it converges to the command as the exact exp(-k_m t) does: within 1e-9 by t = 0.2 s.
    exact = math.exp(-k_m * dt * steps)
    assert abs(rk4_errors[-1] - exact) < 1e-9


# ------------------------------------------------------------------------- rotorpy
def test_hummingbird_preset_matches_rotorpy():
    pytest.importorskip("rotorpy")
    from rotorpy.vehicles.hummingbird_params import quad_params as q

    p = vehicle_params("rotorpy-hummingbird")
    assert (p.mass, p.inertia_xx, p.inertia_yy, p.inertia_zz) == (q["mass"], q["Ixx"], q["Iyy"], q["Izz"])
    # Our model's inertia is diagonal; rotorpy's products of inertia are zero, so nothing is dropped.
    assert q["Ixy"] == q["Iyz"] == q["Ixz"] == 0.0
    assert (p.thrust_coefficient, p.moment_coefficient) == (q["k_eta"], q["k_m"])
    assert p.motor_gain == 1.0 / q["tau_m"]
    assert (p.rotor_speed_min, p.rotor_speed_max) == (q["rotor_speed_min"], q["rotor_speed_max"])
    assert q["num_rotors"] == 4
    rotor_pos = np.array([q["rotor_pos"][key] for key in ("r1", "r2", "r3", "r4")])
    assert np.all(rotor_pos[:, 2] == 0.0)
    assert np.array_equal(np.array(p.rotor_positions), rotor_pos[:, :2])
    assert p.rotor_directions == tuple(int(d) for d in q["rotor_directions"])
    assert p.parasitic_drag == (q["c_Dx"], q["c_Dy"], q["c_Dz"])
    assert (p.rotor_drag_coefficient, p.induced_inflow_coefficient) == (q["k_d"], q["k_z"])
    assert (p.translational_lift_coefficient, p.flapping_coefficient) == (q["k_h"], q["k_flap"])


def rotorpy_vehicle():
    pytest.importorskip("rotorpy")
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor

    return Multirotor(quad_params, aero=False, control_abstraction="cmd_motor_speeds")


def test_wrench_equals_rotorpys_body_wrench():
    vehicle = rotorpy_vehicle()
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    rng = np.random.default_rng(4)
    for _ in range(5):
        speeds = rng.uniform(0.0, 1500.0, size=4)
        # rotorpy/vehicles/multirotor.py, Multirotor.compute_body_wrench: thrust k_eta w^2 on z_B,
        # moments r_i x F_i + rotor_directions * k_m w^2; the body rates and airspeed only enter with aero.
        force, moment = vehicle.compute_body_wrench(rng.normal(size=3), speeds, rng.normal(size=3))
        ours = model.wrench_from_motor_speeds(torch.from_numpy(speeds)).numpy()
        assert np.allclose(force, [0.0, 0.0, ours[0]], rtol=1e-13, atol=1e-15)
        assert np.allclose(moment, ours[1:], rtol=1e-12, atol=1e-16)


def test_state_derivative_equals_rotorpys_with_aero_off():
    vehicle = rotorpy_vehicle()
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    rng = np.random.default_rng(5)
    for _ in range(6):
        quat = Rotation.random(random_state=rng).as_quat()  # (x, y, z, w), body to world
        state = {
            "x": rng.normal(size=3),
            "v": rng.normal(size=3),
            "q": quat,
            "w": rng.normal(scale=3.0, size=3),
            "wind": np.zeros(3),
            "rotor_speeds": rng.uniform(200.0, 900.0, size=4),
        }
        command = rng.uniform(200.0, 900.0, size=4)
        s_dot = vehicle._s_dot_fn(0.0, vehicle._pack_state(state), command)

        euler = euler_zxy_from_quaternion(torch.from_numpy(quat))
        if abs(float(euler[0])) > 1.3:  # stay away from the Z-X-Y singularity at roll +-90 deg
            continue
        x = torch.cat(
            [torch.from_numpy(state["x"]), euler] + [torch.from_numpy(state[key]) for key in ("v", "w", "rotor_speeds")]
        )
        u = model.input_from_motor_command(torch.from_numpy(command))
        ours = model(x, u, torch.zeros_like(u)).numpy()
        assert np.allclose(ours[0:3], s_dot[0:3], rtol=1e-12, atol=1e-14)  # velocity
        assert np.allclose(ours[6:9], s_dot[3:6], rtol=1e-11, atol=1e-12)  # acceleration, world
        assert np.allclose(ours[9:12], s_dot[10:13], rtol=1e-11, atol=1e-10)  # angular acceleration, body
        assert np.allclose(ours[12:16], s_dot[16:20], rtol=1e-10, atol=1e-8)  # motors
        # Euler rates against rotorpy's quaternion rate, by central differences of our conversion.
        eps = 1e-6
        q_dot = s_dot[6:10]
        plus = euler_zxy_from_quaternion(torch.from_numpy(quat + eps * q_dot))
        minus = euler_zxy_from_quaternion(torch.from_numpy(quat - eps * q_dot))
        assert np.allclose(ours[3:6], ((plus - minus) / (2 * eps)).numpy(), rtol=1e-6, atol=1e-6)
        assert np.allclose(euler_rates(euler, torch.from_numpy(state["w"])).numpy(), ours[3:6], rtol=1e-14, atol=1e-14)


def test_flip_problem_takes_a_vehicle():
    from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem

    problem = quadrotor_flip_problem(vehicle="rotorpy-hummingbird")
    hover = math.sqrt(0.5 * 9.81 / (4 * 5.57e-06))
    torch.testing.assert_close(problem.x0[0, 12:], torch.full((4,), hover, dtype=F64))
    with pytest.raises(ValueError, match="vehicle"):
        quadrotor_flip_problem(vehicle="nope")
