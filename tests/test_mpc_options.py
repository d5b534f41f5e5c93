"""MPC off the default path: a plan re-solved every k steps, the parallel kernels, the steady target."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
import scipy.optimize
import torch

from tests.test_mpc import _double_integrator_task, _random_game
from torch_gtddp.discrete.backward import backward_pass
from torch_gtddp.discrete.forward import linear_rollout
from torch_gtddp.mpc import MPCController, MPCOptions, Task, kernels
from torch_gtddp.mpc.target import SteadyTarget

F64 = torch.float64


# ------------------------------------------------------------ resolve_every
def test_between_solves_the_controller_flies_the_plans_feedback_law():
    dt, every, steps = 0.05, 3, 10
    task = _double_integrator_task(None, torch.diag(torch.tensor([5.0, 1.0], dtype=F64)), dt)

    def controller(resolve_every):
        options = MPCOptions(horizon=12 * dt, resolve_every=resolve_every, kernel="torch", estimator=None)
        return MPCController(task, options, runs=2)

    sparse, reference = controller(every), controller(1)
    x = torch.tensor([[1.0, 0.0], [-0.5, 0.4]], dtype=F64)
    push = torch.tensor([0.0, 0.6], dtype=F64)  # a force the plan does not know: the states leave it
    sparse.reset(0.0, x)
    reference.reset(0.0, x)
    for j in range(steps):
        u = sparse.control(j * dt, x)
        if j % every == 0:
            # A solve step: the controller asked only now, with the same measurement, plans the same.
            torch.testing.assert_close(u, reference.control(j * dt, x), rtol=1e-12, atol=1e-12)
            plan_x, plan_u = reference.nominal.x.clone(), reference.nominal.u.clone()
            gains = reference.gains[..., : task.m_u, :].clone()
        else:
            i = j % every
            feedback = plan_u[:, i] + (gains[:, i] @ (x - plan_x[:, i]).unsqueeze(-1)).squeeze(-1)
            torch.testing.assert_close(u, feedback, rtol=1e-12, atol=1e-12)
            assert (x - plan_x[:, i]).abs().max() > 1e-3  # the feedback term matters here
        x = x + dt * torch.stack([x[:, 1], u.sum(-1) + push[1]], dim=-1)  # Euler, as the task's model
    assert len(sparse.latency_ms) == len(range(every, steps, every))  # solves at steps 3, 6, 9 only


# ------------------------------------------------------------ the parallel kernels
def test_the_parallel_kernels_equal_the_pytorch_recursions_member_by_member(monkeypatch):
    B, N, n, m_u, m_v = kernels.PARALLEL_FROM, 6, 4, 2, 1
    A, B_c, defects, grad, hess, V_x, V_xx = _random_game(B, N, n, m_u, m_v, F64, seed=3)
    mu_u = torch.linspace(0.0, 1.5, B, dtype=F64)
    mu_v = torch.linspace(0.5, 0.0, B, dtype=F64)
    xi = 1e-6
    reference = backward_pass(A, B_c, grad, hess, V_x, V_xx, m_u, xi, xi, damping=(mu_u, mu_v), defects=defects)
    F = torch.cat([A, B_c], dim=-1)
    run = np.ones(B, dtype=bool)
    run[5] = False  # a member not run gets zeros, the others their own pass
    arrays = [a.numpy() for a in (F, defects, grad, hess, V_x, V_xx, mu_u, mu_v)]

    # From PARALLEL_FROM members on, with threads to spare, the parallel compilation is the one called.
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    parallel_chosen = kernels._compiled(B) is kernels._PARALLEL
    assert parallel_chosen == (numba.config.NUMBA_NUM_THREADS >= 2)
    assert kernels._compiled(B - 1) is kernels._SERIAL
    backward, forward = kernels._PARALLEL
    unread = np.zeros((B, 1, 1, 1, 1))
    l, K, flags = backward(*arrays[:6], *arrays[6:], m_u, xi, xi, unread, False, run)
    tol = dict(rtol=1e-10, atol=1e-10)
    members = torch.from_numpy(run)
    torch.testing.assert_close(torch.from_numpy(l)[members], reference.l[members], **tol)
    torch.testing.assert_close(torch.from_numpy(K)[members], reference.K[members], **tol)
    torch.testing.assert_close(torch.from_numpy(flags[:, 3])[members], reference.expected_change[members], **tol)
    assert not l[5].any() and not K[5].any() and (flags[run, 4] == 1).all()
    # With second-order terms of the dynamics (small, symmetric in z): the PyTorch recursion's too.
    nz = F.shape[-1]
    T = 1e-3 * torch.randn(B, N, n, nz, nz, dtype=F64, generator=torch.Generator().manual_seed(5))
    T = T + T.mT
    second = backward_pass(A, B_c, grad, hess, V_x, V_xx, m_u, xi, xi, damping=(mu_u, mu_v), defects=defects,
                           curvature=T)
    l2, K2, flags2 = backward(*arrays[:6], *arrays[6:], m_u, xi, xi, T.numpy(), True, run)
    assert float((second.l - reference.l)[members].abs().max()) > 1e-8  # the terms change the pass
    torch.testing.assert_close(torch.from_numpy(l2)[members], second.l[members], **tol)
    torch.testing.assert_close(torch.from_numpy(K2)[members], second.K[members], **tol)

    dx0 = torch.randn(B, n, dtype=F64, generator=torch.Generator().manual_seed(4))
    dx_ref, dc_ref = linear_rollout(A, B_c, reference.l, reference.K, dx0, 0.7, defects)
    dx, dc = forward(F.numpy(), defects.numpy(), reference.l.numpy(), reference.K.numpy(), dx0.numpy(), 0.7)
    torch.testing.assert_close(torch.from_numpy(dx), dx_ref, **tol)
    torch.testing.assert_close(torch.from_numpy(dc), dc_ref, **tol)


# ------------------------------------------------------------ SteadyTarget
K_SPRING, DRAG = 2.0, 0.4
P_REF = 0.3
U2_REF = 0.2
U1_REF = K_SPRING * math.sin(P_REF) - math.tanh(U2_REF)  # the reference is a steady state
COST_U = (1.0, 3.0)  # the two actuators' weights: the target shares the push between them by these


def pendulum_like(x, u, v, t):
    """p' = w, w' = -k sin p - c w |w| + u1 + tanh u2 (per sample)."""
    p, w = x[0], x[1]
    return torch.stack([w, -K_SPRING * torch.sin(p) - DRAG * w * w.abs() + u[0] + torch.tanh(u[1])])


def reference(t):
    x_ref = torch.tensor([P_REF, 0.0], dtype=F64).expand(t.shape[0], 2)
    u_ref = torch.tensor([U1_REF, U2_REF], dtype=F64).expand(t.shape[0], 2)
    return x_ref, u_ref


def running_cost(x, u, v, t):
    dx = x - torch.tensor([P_REF, 0.0], dtype=F64)
    du = u - torch.tensor([U1_REF, U2_REF], dtype=F64)
    return 0.1 * dx[0] ** 2 + 0.5 * dx[1] ** 2 + COST_U[0] * du[0] ** 2 + COST_U[1] * du[1] ** 2


def steady_task() -> Task:
    return Task(pendulum_like, running_cost, lambda x, t: (x * x).sum(), n=2, m_u=2, m_v=0, dt=0.02,
                reference=reference, disturbance_rows=(1,), tracked_rows=(0,))


def least_cost_balance(d: float) -> tuple[float, float]:
    """(du1, du2) by scipy: with p held (tracked) and w = 0 (p' = 0), du1 + tanh(u2 + du2) - tanh(u2)
    must cancel d; du1 is that, and du2 minimises the cost along it."""
    def du1(du2):
        return -d - (math.tanh(U2_REF + du2) - math.tanh(U2_REF))

    best = scipy.optimize.minimize_scalar(lambda du2: COST_U[0] * du1(du2) ** 2 + COST_U[1] * du2**2,
                                          bracket=(-1.0, 1.0), tol=1e-12)
    return du1(best.x), best.x


def test_the_steady_target_is_the_least_cost_state_and_control_that_hold_the_tracked_rows():
    pushes = (0.8, -0.5)
    target = SteadyTarget(steady_task(), runs=2, every=1)
    dx, du = target.update(0.0, torch.tensor([[d] for d in pushes], dtype=F64), steps=8)
    for member, d in enumerate(pushes):
        assert abs(float(dx[member, 0])) < 1e-12  # the tracked row stays on the reference
        assert abs(float(dx[member, 1])) < 1e-10  # steady: p' = w = 0
        np.testing.assert_allclose(du[member].numpy(), least_cost_balance(d), rtol=1e-6, atol=1e-9)
    # The push is balanced: the disturbed rates at the target are the reference's own.
    rates = pendulum_like(torch.tensor([P_REF, 0.0], dtype=F64) + dx[0],
                          torch.tensor([U1_REF, U2_REF], dtype=F64) + du[0], None, None)
    torch.testing.assert_close(rates + torch.tensor([0.0, pushes[0]], dtype=F64), torch.zeros(2, dtype=F64),
                               rtol=0, atol=1e-10)


def test_the_steady_target_takes_a_newton_step_on_every_kth_update_only():
    target = SteadyTarget(steady_task(), runs=1, every=3)
    estimate = torch.tensor([[0.8]], dtype=F64)
    seen = [target.update(0.0, estimate)[1].clone() for _ in range(7)]
    assert not torch.equal(seen[0], torch.zeros_like(seen[0]))
    for held in (1, 2, 4, 5):  # the calls between steps return the target as it is
        assert torch.equal(seen[held], seen[held - 1])
    for stepped in (3, 6):
        assert not torch.equal(seen[stepped], seen[stepped - 1])
    # Newton converges: three steps taken, the target within reach of scipy's.
    np.testing.assert_allclose(seen[-1][0].numpy(), least_cost_balance(0.8), rtol=1e-4, atol=1e-6)
    target.reset()
    assert torch.equal(target.deviation, torch.zeros_like(target.deviation))


def test_a_steady_target_needs_tracked_rows_and_a_disturbance():
    task = steady_task()
    with pytest.raises(ValueError, match="^task: a steady target needs tracked_rows"):
        SteadyTarget(Task(pendulum_like, running_cost, task.terminal_cost, n=2, m_u=2, m_v=0, dt=0.02,
                          reference=reference, disturbance_rows=(1,)), runs=1)
    with pytest.raises(ValueError, match="^enters: 'wind' needs a task whose model takes the wind"):
        SteadyTarget(task, runs=1, enters="wind")
