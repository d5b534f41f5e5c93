"""The discrete rollouts in the numba kernel (discrete/rollout_kernel.py) equal the PyTorch rollouts."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.core.derivatives import over_members
from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.discrete import method, rollout_kernel
from torch_gtddp.discrete.discretization import STEP_MAPS
from torch_gtddp.discrete.forward import policy_rollout, rollout
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem

F64 = torch.float64
TOL = dict(rtol=1e-12, atol=1e-12)


def _policy(B, N, n, m, seed):
    g = torch.Generator().manual_seed(seed)
    x_bar = torch.randn(B, N + 1, n, generator=g, dtype=F64)
    c_bar = torch.randn(B, N, m, generator=g, dtype=F64)
    l = torch.randn(B, N, m, generator=g, dtype=F64)
    K = torch.randn(B, N, m, n, generator=g, dtype=F64)
    return x_bar, c_bar, l, K


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("bounded", [False, True])
def test_the_policy_rollout_equals_the_torch_one(integrator, bounded):
    dynamics = PendulumDynamics()
    B, N, dt, m_u = 70, 30, 0.02, 1  # 70 members: one block of 64 and a part of the next
    x_bar, c_bar, l, K = _policy(B, N, 2, 2, seed=1)
    bounds = (torch.full((B, 2), -0.5, dtype=F64), torch.full((B, 2), 0.8, dtype=F64)) if bounded else None
    nominal = Trajectory(x_bar, c_bar[..., :m_u], c_bar[..., m_u:], bounds)
    times = torch.arange(N + 1, dtype=F64) * dt
    step = over_members(STEP_MAPS[integrator](dynamics, dt), None, True)
    want = policy_rollout(step, nominal, Policy(l, K, *([None] * 6)), 0.7, times)
    rate = rollout_kernel.kernel_rate(dynamics, integrator, x_bar)
    x, c = rollout_kernel.policy_rollout(rate, integrator, dt, x_bar[:, 0], x_bar, c_bar + 0.7 * l, K, times, m_u,
                                         bounds)
    torch.testing.assert_close(x, want.x, **TOL)
    torch.testing.assert_close(c, torch.cat([want.u, want.v], dim=-1), **TOL)
    if bounded:
        assert bool(((c >= -0.5) & (c <= 0.8)).all()) and bool((c == 0.8).any()) and bool((c == -0.5).any())


def test_the_open_loop_rollout_equals_the_torch_one():
    dynamics = PendulumDynamics()
    B, N, dt = 5, 40, 0.01
    x_bar, c, _, _ = _policy(B, N, 2, 2, seed=2)
    times = torch.arange(N + 1, dtype=F64) * dt
    step = over_members(STEP_MAPS["rk4"](dynamics, dt), None, True)
    want = rollout(step, x_bar[:, 0], c[..., :1], c[..., 1:], times)
    rate = rollout_kernel.kernel_rate(dynamics, "rk4", x_bar)
    x, _ = rollout_kernel.policy_rollout(rate, "rk4", dt, x_bar[:, 0], x_bar, c, None, times, 1, None)
    torch.testing.assert_close(x, want, **TOL)


def test_solve_takes_the_kernel_and_reaches_the_torch_paths_iterates(monkeypatch):
    problem = pendulum_problem(theta0=math.pi + torch.linspace(-0.6, 0.6, 4, dtype=F64))
    calls = []
    kernel = rollout_kernel.policy_rollout
    monkeypatch.setattr(rollout_kernel, "policy_rollout", lambda *a: calls.append(1) or kernel(*a))
    linearized = SolverOptions(max_iter=30, integrator="rk4", forward_pass="linearized")
    for options in (SolverOptions(max_iter=30), linearized):
        fast = solve(problem, options=options)
        ran = len(calls)
        reference = solve(problem, options=dataclasses.replace(options, kernel="torch"))
        assert len(calls) == ran >= int(fast.iterations.max()) + 1  # the first rollout and every forward pass
        calls.clear()
        assert all(s is Status.CONVERGED for s in reference.status)
        assert fast.status == reference.status and fast.iterations.tolist() == reference.iterations.tolist()
        for name in ("x", "u", "v", "cost"):
            torch.testing.assert_close(getattr(fast, name), getattr(reference, name), rtol=1e-12, atol=1e-12)


def test_the_kernel_gives_way_where_it_cannot_run():
    dynamics = PendulumDynamics()
    x = torch.zeros(3, 2, dtype=F64)
    assert rollout_kernel.kernel_rate(dynamics, "rk4", x) is not None
    assert rollout_kernel.kernel_rate(dynamics, "rk4", x.float()) is None  # float64 only
    assert rollout_kernel.kernel_rate(dynamics, "rk4", x.requires_grad_()) is None  # a graph to follow
    assert rollout_kernel.kernel_rate(dynamics, "midpoint", x.detach()) is None
    assert rollout_kernel.kernel_rate(lambda x, u, v, t: x, "rk4", x.detach()) is None  # no compiled rate
    problem = pendulum_problem()
    for options in (SolverOptions(kernel="torch"), SolverOptions(compile=True)):
        assert method._rollout_rate(problem, options, None, problem.x0) is None
    assert method._rollout_rate(problem, SolverOptions(), torch.zeros(1, 3, dtype=F64), problem.x0) is None
    # float32 solves run the torch rollout, and still converge.
    result = solve(pendulum_problem(dtype=torch.float32), options=SolverOptions(max_iter=30))
    assert result.status[0] is Status.CONVERGED


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("with_maximiser", [True, False])
def test_the_quadrotors_rollout_equals_the_torch_one(integrator, with_maximiser):
    from torch_gtddp.models.adversary import WithoutAdversary
    from torch_gtddp.models.quadrotor import QuadrotorDynamics
    from torch_gtddp.models.vehicles import vehicle_params

    model = QuadrotorDynamics(vehicle_params("grasp"))
    dynamics = model if with_maximiser else WithoutAdversary(model, 4)
    B, N, dt, n = 3, 50, 0.01, 16
    m = 8 if with_maximiser else 4
    g = torch.Generator().manual_seed(4)
    x_bar = model.hover_state().repeat(B, N + 1, 1)
    x_bar[..., :12] += 0.3 * torch.randn(B, N + 1, 12, generator=g, dtype=F64)
    c_bar = 1e-3 * torch.randn(B, N, m, generator=g, dtype=F64)  # N and N m: the moments move a light vehicle fast
    K = 1e-5 * torch.randn(B, N, m, n, generator=g, dtype=F64)
    times = torch.arange(N + 1, dtype=F64) * dt
    nominal = Trajectory(x_bar, c_bar[..., :4], c_bar[..., 4:], None)
    step = over_members(STEP_MAPS[integrator](dynamics, dt), None, True)
    want = policy_rollout(step, nominal, Policy(torch.zeros_like(c_bar), K, *([None] * 6)), 1.0, times)
    rate = rollout_kernel.kernel_rate(dynamics, integrator, x_bar)
    x, c = rollout_kernel.policy_rollout(rate, integrator, dt, x_bar[:, 0], x_bar, c_bar, K, times, 4, None)
    scale = want.x.abs().amax(dim=(0, 1))  # per state: rotor speeds of 1e3, angles of 1
    assert bool(torch.isfinite(want.x).all())
    torch.testing.assert_close(x / scale, want.x / scale, **TOL)
    torch.testing.assert_close(c, torch.cat([want.u, want.v], dim=-1), **TOL)

    class Heavier(QuadrotorDynamics):  # a subclass may change the dynamics: no compiled rate
        def drift(self, x):
            return 2 * super().drift(x)

    assert Heavier(vehicle_params("grasp")).rate_kernel() is None


def test_a_batched_time_invariant_cost_is_called_once_on_every_knot_with_vmaps_values():
    from torch_gtddp.core.derivatives import evaluate_at_knots

    cost = pendulum_problem().running_cost
    g = torch.Generator().manual_seed(5)
    x, u, v = (torch.randn(3, 20, k, generator=g, dtype=F64) for k in (2, 1, 1))
    t = torch.arange(20, dtype=F64) * 0.01
    calls = []
    counted = type(cost).forward
    direct = evaluate_at_knots(lambda *a: calls.append(a[0].shape) or counted(cost, *a), x, u, v, t)
    assert calls == [(2,)]  # vmapped: one traced call on a sample
    calls.clear()
    wrapper = lambda *a: calls.append(a[0].shape) or counted(cost, *a)  # noqa: E731
    wrapper.time_invariant = True
    once = evaluate_at_knots(wrapper, x, u, v, t, batched=True)
    assert calls == [(60, 2)]  # every member and knot in one call
    torch.testing.assert_close(once, direct, rtol=0, atol=0)
    want = torch.stack([torch.stack([cost(x[b, k], u[b, k], v[b, k], t[k]) for k in range(20)]) for b in range(3)])
    torch.testing.assert_close(once, want, rtol=1e-15, atol=1e-15)
