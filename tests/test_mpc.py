"""Receding-horizon GT-DDP (torch_gtddp.mpc): the real-time iteration, its kernels, the shift, the estimate."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
import torch

from torch_gtddp import Problem, SolverOptions, solve
from torch_gtddp.discrete.backward import backward_pass
from torch_gtddp.discrete.discretization import rk4_step
from torch_gtddp.discrete.forward import linear_rollout
from torch_gtddp.models.costs import QuadraticRunningCost, QuadraticTerminalCost
from torch_gtddp.models.figure8 import figure8_task
from torch_gtddp.models.pendulum import PendulumDynamics
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.mpc import AnyTime, EstimatorOptions, MPCController, MPCOptions, Task, kernels

F64 = torch.float64


def _random_game(B, N, n, m_u, m_v, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = m_u + m_v
    A = torch.eye(n, dtype=dtype) + 0.1 * torch.randn(B, N, n, n, generator=g, dtype=dtype)
    B_c = 0.3 * torch.randn(B, N, n, m, generator=g, dtype=dtype)
    defects = 0.01 * torch.randn(B, N, n, generator=g, dtype=dtype)
    grad = torch.randn(B, N, n + m, generator=g, dtype=dtype)
    hess = torch.zeros(B, N, n + m, n + m, dtype=dtype)
    hess[..., :n, :n] = torch.eye(n, dtype=dtype)
    hess[..., n:n + m_u, n:n + m_u] = 0.5 * torch.eye(m_u, dtype=dtype)
    hess[..., n + m_u:, n + m_u:] = -3.0 * torch.eye(m_v, dtype=dtype)
    V_x = torch.randn(B, n, generator=g, dtype=dtype)
    V_xx = 2.0 * torch.eye(n, dtype=dtype).expand(B, n, n).clone()
    return A, B_c, defects, grad, hess, V_x, V_xx


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_kernels_equal_the_pytorch_recursions(dtype):
    # Damping on some members, and a weak maximiser curvature on member 2 so that Remark 2
    # clamps its Theta_vv (no saddle point there): every branch of the kernel.
    B, N, n, m_u, m_v = 4, 12, 5, 2, 2
    A, B_c, defects, grad, hess, V_x, V_xx = _random_game(B, N, n, m_u, m_v, dtype)
    hess[2, :, n + m_u:, n + m_u:] = -1e-3 * torch.eye(m_v, dtype=dtype)
    mu_u = torch.tensor([0.0, 0.5, 0.0, 2.0], dtype=dtype)
    mu_v = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype)
    xi = 0.1  # Remark 2's floor, large enough that a clamped knot stays well conditioned in float32
    reference = backward_pass(A, B_c, grad, hess, V_x, V_xx, m_u, xi, xi, damping=(mu_u, mu_v), defects=defects)
    F = torch.cat([A, B_c], dim=-1)
    l, K, flags = kernels.backward_pass(F.numpy(), defects.numpy(), grad.numpy(), hess.numpy(), V_x.numpy(),
                                        V_xx.numpy(), mu_u.numpy(), mu_v.numpy(), m_u, xi, xi,
                                        np.ones(B, dtype=bool))
    tol = dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(torch.from_numpy(l), reference.l, **tol)
    torch.testing.assert_close(torch.from_numpy(K), reference.K, **tol)
    torch.testing.assert_close(torch.from_numpy(flags[:, 3]), reference.expected_change, **tol)
    assert flags[:, :3].round().astype(int).tolist() == torch.stack(
        [reference.clamped_u, reference.clamped_v, reference.no_saddle], 1).tolist()
    assert reference.no_saddle[2] > 0 and (flags[:, 4] == 1).all()

    dx0 = torch.randn(B, n, dtype=dtype)
    dx_ref, dc_ref = linear_rollout(A, B_c, reference.l, reference.K, dx0, 0.7, defects)
    dx, dc = kernels.linear_forward(F.numpy(), defects.numpy(), reference.l.numpy(), reference.K.numpy(),
                                    dx0.numpy(), 0.7)
    torch.testing.assert_close(torch.from_numpy(dx), dx_ref, **tol)
    torch.testing.assert_close(torch.from_numpy(dc), dc_ref, **tol)


def test_a_non_finite_member_is_flagged_and_leaves_the_others_alone():
    B, N, n, m_u, m_v = 3, 6, 4, 1, 1
    A, B_c, defects, grad, hess, V_x, V_xx = _random_game(B, N, n, m_u, m_v, F64, seed=1)
    F = torch.cat([A, B_c], dim=-1)
    arrays = [a.numpy() for a in (F, defects, grad, hess, V_x, V_xx)]
    zeros = np.zeros(B)
    l, K, flags = kernels.backward_pass(*arrays, zeros, zeros, m_u, 1e-8, 1e-8, np.ones(B, dtype=bool))
    arrays[0] = arrays[0].copy()
    arrays[0][1, 3, 0, 0] = np.nan
    l2, K2, flags2 = kernels.backward_pass(*arrays, zeros, zeros, m_u, 1e-8, 1e-8, np.ones(B, dtype=bool))
    assert flags2[:, 4].tolist() == [1.0, 0.0, 1.0]
    for b in (0, 2):  # bit for bit
        assert np.array_equal(l[b], l2[b]) and np.array_equal(K[b], K2[b])


def test_a_singular_system_in_a_kernel_gives_non_finite_values_not_an_exception():
    # A zero pivot divides by zero: the member is then flagged non-finite, where numba's
    # default error model would raise ZeroDivisionError for the whole batch.
    R = np.ones((2, 1))
    kernels._solve_in_place(np.zeros((2, 2)), R)
    assert not np.isfinite(R).all()


# --------------------------------------------------------------------------- LQ
def _double_integrator_task(R_v: float | None, Q_f: torch.Tensor, dt: float) -> Task:
    """x = [position, velocity], u (and v) a force on a unit mass, regulated to x = 0."""

    class Linear(torch.nn.Module):
        def forward(self, x, u, v, t):
            force = u.sum(-1) + v.sum(-1)
            return torch.stack([x[..., 1], force], dim=-1)

    m_v = 0 if R_v is None else 1
    running = QuadraticRunningCost(torch.diag(torch.tensor([1.0, 0.1], dtype=F64)), torch.full((1, 1), 0.1, dtype=F64),
                                   torch.full((m_v, m_v), R_v or 1.0, dtype=F64), torch.zeros(2, dtype=F64))
    return Task(Linear(), running, AnyTime(QuadraticTerminalCost(Q_f, torch.zeros(2, dtype=F64))), n=2, m_u=1,
                m_v=m_v, dt=dt, batched=True, disturbance_rows=(1,))


def _discrete_system(dt):
    # Euler: x+ = (I + dt A) x + dt B c.
    A = np.eye(2) + dt * np.array([[0.0, 1.0], [0.0, 0.0]])
    return A, dt * np.array([[0.0], [1.0]])


def _game_riccati_fixed_point(dt, R_v, iterations=20000):
    """The stationary value P of the discrete LQ game (numpy, the recursion iterated to its fixed point)."""
    A, b = _discrete_system(dt)
    B = np.hstack([b, b])
    Q = 2 * np.diag([1.0, 0.1]) * dt
    R = 2 * np.diag([0.1, -R_v]) * dt
    P = np.zeros((2, 2))
    for _ in range(iterations):
        P_new = Q + A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        if np.abs(P_new - P).max() < 1e-15 * np.abs(P).max():
            return P_new
        P = P_new
    raise AssertionError("no fixed point")


@pytest.mark.parametrize("game", [False, True])
def test_lq_mpc_with_the_tasks_horizon_reproduces_the_offline_closed_loop(game):
    # With the stationary value as the terminal cost, the horizon's policy is the same at
    # every step, so MPC (one iteration a step: exact for an LQ game) must fly exactly what
    # the offline solution's feedback policy flies, disturbance and all.
    dt, N = 0.05, 40
    R_v = 3.0 if game else None
    if game:
        P = _game_riccati_fixed_point(dt, R_v)
    else:
        A, b = _discrete_system(dt)
        P = scipy.linalg.solve_discrete_are(A, b, 2 * np.diag([1.0, 0.1]) * dt, 2 * np.array([[0.1]]) * dt)
    Q_f = torch.tensor(P / 2, dtype=F64)  # phi = x' Q_f x with the costs' scale 1
    task = _double_integrator_task(R_v, Q_f, dt)
    x0 = torch.tensor([[1.0, -0.5], [-0.3, 0.2]], dtype=F64)
    solver = SolverOptions(gamma=1.0, integrator="euler", max_iter=3)
    offline = solve(Problem(task.dynamics, task.running_cost, lambda x: task.terminal_cost(x, 0.0), n=2, m_u=1,
                            m_v=task.m_v, t_f=N * dt, dt=dt, x0=x0, batched=True), options=solver)
    push = torch.tensor([0.0, 0.3], dtype=F64)  # an unmodelled constant force on the plant

    def plant(x, u):
        return x + dt * (task.dynamics(x, u, torch.zeros(2, task.m_v, dtype=F64), 0.0) + push)

    x_policy, x_mpc = x0.clone(), x0.clone()
    controller = MPCController(task, MPCOptions(horizon=N * dt, estimator=None, solver=solver), runs=2)
    controller.reset(0.0, x0)
    for k in range(N):
        u_policy = offline.u[:, k] + (offline.K_u[:, k] @ (x_policy - offline.x[:, k]).unsqueeze(-1)).squeeze(-1)
        u_mpc = controller.control(k * dt, x_mpc)
        torch.testing.assert_close(u_mpc, u_policy, rtol=1e-9, atol=1e-11)
        x_policy, x_mpc = plant(x_policy, u_policy), plant(x_mpc, u_mpc)
    assert float((x_policy - offline.x[:, -1]).abs().max()) > 0.05  # the push did move the closed loop
    assert int(controller.failures.sum()) == 0


@pytest.mark.outcome
def test_the_real_time_iteration_converges_to_the_solvers_saddle_point_with_and_without_bounds():
    # The real-time iteration's fixed point is the horizon's saddle point: from the same
    # first guess, iterated in place, it lands where `solve` does.
    dt, N = 0.02, 40
    dynamics = PendulumDynamics()
    running = QuadraticRunningCost(torch.diag(torch.tensor([1.0, 0.1], dtype=F64)), torch.full((1, 1), 0.01, dtype=F64),
                                   torch.full((1, 1), 5.0, dtype=F64), torch.zeros(2, dtype=F64))
    terminal = QuadraticTerminalCost(torch.diag(torch.tensor([5.0, 0.5], dtype=F64)), torch.zeros(2, dtype=F64))
    x0 = torch.tensor([[0.6, 0.0], [-0.4, 0.5]], dtype=F64)
    for u_bounds, v_bounds in ((None, None), ((-2.0, 2.0), (-0.5, 0.5))):
        task = Task(dynamics, running, AnyTime(terminal), n=2, m_u=1, m_v=1, dt=dt, batched=True, u_bounds=u_bounds,
                    v_bounds=v_bounds)
        solver = SolverOptions(gamma=1.0, integrator="rk4", max_iter=50, step_rule="backtracking",
                               tol_expected=1e-12)
        reference = solve(Problem(dynamics, running, terminal, n=2, m_u=1, m_v=1, t_f=N * dt, dt=dt, x0=x0,
                                  batched=True, u_bounds=u_bounds, v_bounds=v_bounds), options=solver)
        assert all(s.value == "converged" for s in reference.status), reference.messages
        controller = MPCController(task, MPCOptions(horizon=N * dt, estimator=None, solver=solver,
                                                    first_iterations=40), runs=2)
        controller.reset(0.0, x0)
        torch.testing.assert_close(controller.nominal.u, reference.u, rtol=1e-7, atol=1e-8)
        torch.testing.assert_close(controller.nominal.x, reference.x, rtol=1e-7, atol=1e-8)
        if u_bounds is not None:
            assert float(reference.u.abs().max()) == pytest.approx(2.0)  # the bound binds


# ------------------------------------------------------------------ the quadrotor
def _hover_task(**kwargs) -> Task:
    return figure8_task(path="hover", duration=4.0, dt=0.01, **kwargs)


def _plant(dt, push=None):
    """Our quadrotor model as the plant (RK4 over the control interval, input held), with an
    optional constant acceleration ``push`` (16,) on its rate rows."""
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    pushed = model if push is None else (lambda x, u, v, t: model(x, u, v, t) + push)
    step = rk4_step(pushed, dt)

    def advance(x, u):
        return step(x, u, torch.zeros_like(u), torch.zeros((), dtype=F64))

    return advance


@pytest.mark.outcome
@pytest.mark.parametrize("adversary", [True, False])
def test_the_shifted_warm_start_of_a_converged_solution_is_converged_after_one_iteration(adversary):
    # The figure-eight flown on its target by the undisturbed model. The target is not a
    # trajectory of the RK4 step exactly (its commands are held over each step), so the new
    # tail moves the optimum a little (5e-5 relative); one iteration is a Newton step from
    # there, after which a second moves nothing beyond 1e-8, and `solve` from the shifted
    # solution has its final cost after its first iteration. A shift off by a knot, or a
    # clock or tail at the wrong time, would leave far more to do.
    task = figure8_task(duration=3.0, dt=0.01, adversary=adversary)
    controller = MPCController(task, MPCOptions(horizon=1.0, estimator=None), runs=2)
    x0 = task.reference(torch.zeros(1, dtype=F64))[0].expand(2, 16).clone()
    controller.reset(0.0, x0)
    x = _plant(task.dt)(x0, controller.control(0.0, x0))
    controller._shift(1)
    shifted = controller.nominal
    controller._solve(task.dt, x, 1)
    first = MPCController._step_size(shifted, controller.nominal)
    once = controller.nominal
    controller._solve(task.dt, x, 1)
    second = MPCController._step_size(once, controller.nominal)
    assert bool((second < 1e-8).all()) and bool((second < 1e-3 * first).all()), (first, second)
    controller.nominal = shifted
    controller._solve(task.dt, x, None)
    history = controller._result.cost_history
    torch.testing.assert_close(history[:, 1], controller._result.cost, rtol=1e-10, atol=0)
    assert all(s.value == "converged" for s in controller._result.status)


def test_the_estimate_makes_the_tracking_offset_free_under_a_constant_force():
    # A constant 0.8 m/s^2 push along x and 0.4 along z, unknown to the model: with the
    # estimate the hover ends on its target, without it the MPC holds a steady offset.
    push = torch.zeros(16, dtype=F64)
    push[6], push[8] = 0.8, 0.4
    ends = {}
    for estimator in (EstimatorOptions(bandwidth=4.0), None):
        task = _hover_task(adversary=False)
        controller = MPCController(task, MPCOptions(horizon=0.6, estimator=estimator), runs=1)
        plant = _plant(task.dt, push)
        x = task.reference(torch.zeros(1, dtype=F64))[0].clone()
        controller.reset(0.0, x)
        for k in range(300):  # 3 s, twelve time constants of the estimate
            x = plant(x, controller.control(k * task.dt, x))
        ends[estimator is not None] = float((x[0, :3] - torch.tensor([0.0, 0.0, 1.0], dtype=F64)).norm())
        if estimator is not None:
            torch.testing.assert_close(controller.estimate[0, :3], push[6:9], rtol=0, atol=1e-4)
    assert ends[True] < 1e-4, ends
    assert ends[False] > 1e-2, ends


@pytest.mark.parametrize("kernel", ["numba", "torch"])
def test_a_batched_mpc_equals_its_runs_one_at_a_time_and_a_failed_run_leaves_the_others(kernel):
    task = _hover_task()
    # Eight iterations of the first solve: what is compared is the batch against its runs.
    options = MPCOptions(horizon=0.4, kernel=kernel, solver=dataclasses.replace(MPCOptions().solver, max_iter=8))
    starts = task.reference(torch.zeros(1, dtype=F64))[0].expand(3, 16).clone()
    starts[:, :3] += torch.tensor([[0.1, 0.0, 0.0], [0.0, -0.1, 0.05], [-0.05, 0.05, 0.0]], dtype=F64)
    plant = _plant(task.dt)

    def fly(x, poison=None):
        controller = MPCController(task, options, runs=x.shape[0])
        controller.reset(0.0, x)
        us = []
        for k in range(8):
            measured = x.clone()
            if poison is not None and k == 4:
                measured[poison] = math.nan  # a glitch: that run's solve is not finite
            u = controller.control(k * task.dt, measured)
            us.append(u)
            x = plant(x, torch.nan_to_num(u))
        return torch.stack(us, 1), controller.failures

    # Equal to rounding (a batch of 3 may reduce in another order than a batch of 1 on another
    # CPU); a run that saw its neighbours' steps, damping or failure would be off far more.
    to_rounding = dict(rtol=1e-9, atol=1e-9)  # the commands are O(1)
    batched, failures = fly(starts)
    assert int(failures.sum()) == 0
    for r in (0, 2):  # the runs beside the one poisoned below: each alone is what the batch flew
        alone, _ = fly(starts[r:r + 1])
        torch.testing.assert_close(alone[0], batched[r], **to_rounding, msg=lambda m, r=r: f"run {r}: {m}")
    poisoned, failures = fly(starts, poison=1)
    assert failures.tolist() == [0, 1, 0]
    for r in (0, 2):
        torch.testing.assert_close(poisoned[r], batched[r], **to_rounding, msg=lambda m, r=r: f"run {r}: {m}")
