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
