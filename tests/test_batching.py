"""Batch members are independent: a batch equals single solves, and divergence stays local."""

import dataclasses
import math

import pytest
import torch

from torch_gtddp import Problem, SolverOptions, Status, solve
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem

OPTIONS = SolverOptions(max_iter=30)


@pytest.mark.outcome
def test_batch_of_eight_equals_eight_single_solves():
    theta0 = math.pi + torch.linspace(-0.6, 0.6, 8, dtype=torch.float64)
    batch = solve(pendulum_problem(theta0=theta0), options=OPTIONS)
    for b in range(8):
        single = solve(pendulum_problem(theta0=theta0[b:b + 1]), options=OPTIONS)
        assert single.iterations[0] == batch.iterations[b]
        assert single.status[0] == batch.status[b]
        for name in ("x", "u", "v", "l_u", "K_u", "l_v", "K_v", "cost"):
            torch.testing.assert_close(getattr(batch, name)[b], getattr(single, name)[0], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(
            batch.cost_history[b, : int(single.iterations[0]) + 1], single.cost_history[0], rtol=1e-10, atol=1e-10
        )


def _exploding_pendulum(blow_up):
    """The paper's pendulum whose member p = 1 gets a theta^2 term that escapes in finite time."""
    base = pendulum_problem()
    pendulum = PendulumDynamics()

    def dynamics(x, u, v, t, p):
        return pendulum(x, u, v, t) + p[0] * torch.stack([10 * x[0] ** 2, torch.zeros_like(x[0])])

    theta0 = math.pi + torch.linspace(-0.6, 0.6, 8, dtype=torch.float64)
    x0 = torch.stack([theta0, torch.zeros(8, dtype=torch.float64)], dim=-1)
    params = torch.zeros(8, 1, dtype=torch.float64)
    params[3] = float(blow_up)
    return Problem(
        dynamics,
        lambda x, u, v, t, p: base.running_cost(x, u, v, t),
        lambda x, p: base.terminal_cost(x),
        n=2, m_u=1, m_v=1, t_f=1.0, dt=0.01, x0=x0, params=params,
    )


@pytest.mark.outcome
def test_a_blown_up_member_is_marked_diverged_and_the_others_are_unchanged():
    calm = solve(_exploding_pendulum(blow_up=False), options=OPTIONS)
    mixed = solve(_exploding_pendulum(blow_up=True), options=OPTIONS)
    assert mixed.status[3] is Status.DIVERGED
    assert "diverged" in mixed.messages[3]
    others = [b for b in range(8) if b != 3]
    assert all(mixed.status[b] is Status.CONVERGED for b in others)
    for name in ("x", "u", "v", "K_u", "cost"):
        torch.testing.assert_close(getattr(mixed, name)[others], getattr(calm, name)[others], rtol=0, atol=0)
    assert torch.isfinite(mixed.cost[others]).all()


def test_ddp_equals_gtddp_with_a_negligible_adversary():
    ddp = solve(pendulum_problem(adversary=False), options=OPTIONS)
    gt = solve(pendulum_problem(R_v=1e9), options=OPTIONS)
    assert ddp.v.shape[-1] == 0 and ddp.K_v.shape[-2] == 0
    torch.testing.assert_close(ddp.cost, gt.cost, rtol=1e-6, atol=0)
    torch.testing.assert_close(ddp.u, gt.u, rtol=0, atol=1e-6)
    torch.testing.assert_close(ddp.K_u, gt.K_u, rtol=0, atol=1e-6)
    assert gt.v.abs().max() < 1e-6


def test_direct_batched_calls_equal_the_vmapped_path():
    fast = pendulum_problem(batch=5)
    assert fast.batched
    plain = dataclasses.replace(fast, batched=False)
    a, b = solve(fast, options=OPTIONS), solve(plain, options=OPTIONS)
    for name in ("x", "u", "v", "K_u", "K_v", "cost", "cost_history"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-10, atol=1e-10)



def _damped_pendulum_step(x, u, v, t, p):
    """A per-sample Euler step (n = 2) whose damping is the member's parameter p (1,)."""
    theta, omega = x[0], x[1]
    rate = torch.stack([omega, -9.81 * torch.sin(theta) - p[0] * omega + u[0] + 0.5 * v[0] + 0.1 * t])
    return x + 0.05 * rate


@pytest.mark.parametrize("bounded", [False, True])
def test_a_rollout_vmapped_once_per_chunk_equals_single_member_rollouts(bounded):
    from torch_gtddp.core.derivatives import over_members
    from torch_gtddp.core.trajectory import Policy, Trajectory
    from torch_gtddp.discrete.forward import policy_rollout, rollout

    g = torch.Generator().manual_seed(3)

    def draw(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    B, N = 4, 12
    x0, params, u, v = draw(B, 2), draw(B, 1).abs(), draw(B, N, 1), draw(B, N, 1)
    l, K = draw(B, N, 2), draw(B, N, 2, 2)
    times = torch.arange(N + 1, dtype=torch.float64) * 0.05
    bounds = (torch.full((B, 2), -0.7, dtype=torch.float64), torch.full((B, 2), 0.9, dtype=torch.float64))
    bounds = bounds if bounded else None
    step = over_members(_damped_pendulum_step, params)
    assert hasattr(step, "per_member")  # the path under test: the whole chunk vmapped per member
    x_nominal = rollout(step, x0, u, v, times)
    policy = dataclasses.replace(Policy.feedback(K), l=l)
    closed = policy_rollout(step, Trajectory(x_nominal, u, v, bounds), policy, 0.5, times)
    for b in range(B):  # the reference: one member at a time, a plain Python loop over knots
        x, xs, cs = x0[b], [x0[b]], []
        for k in range(N):
            x = _damped_pendulum_step(x, u[b, k], v[b, k], times[k], params[b])
        torch.testing.assert_close(x_nominal[b, -1], x, rtol=1e-14, atol=1e-14)
        x = x0[b]
        for k in range(N):
            c = torch.cat([u[b, k], v[b, k]]) + 0.5 * l[b, k] + K[b, k] @ (x - x_nominal[b, k])
            if bounded:
                c = c.clamp(-0.7, 0.9)
            cs.append(c)
            x = _damped_pendulum_step(x, c[:1], c[1:], times[k], params[b])
            xs.append(x)
        torch.testing.assert_close(closed.x[b], torch.stack(xs), rtol=1e-14, atol=1e-14)
        torch.testing.assert_close(torch.cat([closed.u[b], closed.v[b]], dim=-1), torch.stack(cs), rtol=1e-14,
                                   atol=1e-14)
