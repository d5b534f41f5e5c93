"""The forward pass by shooting (``ode_solver="exponential"``): its interval maps against closed
forms, its Newton step against the exact solution of a linear flight, and its flights and costs
against a sequential dopri5 rollout at a tolerance 1e4 times tighter."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.continuous import method as continuous
from torch_gtddp.continuous import shooting
from torch_gtddp.continuous.forward import rollout
from torch_gtddp.models.pendulum import pendulum_problem

DT = torch.float64
SHOOTING = SolverOptions(method="continuous", ode_solver="exponential")


def test_the_interval_maps_of_a_diagonal_flow_are_the_closed_form_of_its_interval_means():
    # A diagonal A and b that change from one grid time to the next: each interval's map is
    # the exact flow of the mean of its two ends' coefficients, exp(a h) and (e^(a h) - 1)/a b.
    a_knots = torch.tensor([[-3.0, 0.5], [-1.0, 1.5], [-2.0, 0.1], [-4.0, 0.9]], dtype=DT)  # (N+1, n)
    b_knots = torch.tensor([[2.0, -1.0], [1.0, 0.0], [3.0, -2.0], [0.5, 1.0]], dtype=DT)
    A = torch.diag_embed(a_knots).expand(2, 4, 2, 2)  # (B, N+1, n, n)
    Phi, psi = shooting.interval_propagators(A, b_knots.expand(2, 4, 2), 0.1)
    a, b = 0.5 * (a_knots[:-1] + a_knots[1:]), 0.5 * (b_knots[:-1] + b_knots[1:])
    exact = torch.exp(0.1 * a)
    torch.testing.assert_close(torch.diagonal(Phi, dim1=-2, dim2=-1), exact.expand(2, 3, 2), rtol=1e-14, atol=0)
    torch.testing.assert_close(psi, ((exact - 1) / a * b).expand(2, 3, 2), rtol=1e-13, atol=0)
    assert float(Phi[..., 0, 1].abs().max()) == 0.0


def test_one_newton_step_solves_a_linear_flight_from_any_guess():
    generator = torch.Generator().manual_seed(0)
    Phi = 0.3 * torch.randn(3, 6, 4, 4, generator=generator, dtype=DT) + torch.eye(4, dtype=DT)
    psi = torch.randn(3, 6, 4, generator=generator, dtype=DT)
    x0 = torch.randn(3, 4, generator=generator, dtype=DT)
    exact = shooting.linear_flight(x0, Phi, psi)
    guess = torch.randn(3, 7, 4, generator=generator, dtype=DT)
    guess[:, 0] = x0
    ends = (Phi @ guess[:, :-1].unsqueeze(-1)).squeeze(-1) + psi  # each interval's exact flight
    torch.testing.assert_close(shooting.newton_sweep(guess, ends, Phi), exact, rtol=1e-12, atol=1e-12)
    assert float((guess - exact).abs().max()) > 1.0


def _pendulum_step(batch: int = 2):
    problem = pendulum_problem(batch=batch)
    nominal, _ = continuous.initial(problem, SHOOTING)
    policy = continuous.backward(problem, nominal, problem.params, SHOOTING)
    return problem, nominal, policy


def test_the_shooting_forward_pass_gives_the_sequential_flight_and_cost():
    # The pendulum's first step, a swing of about 2 rad from the hanging start: the guess (the
    # linearised closed loop) misses by radians, so this takes the Newton corrections.
    problem, nominal, policy = _pendulum_step()
    new, cost = continuous.forward(problem, nominal, policy, problem.params, SHOOTING)
    tight = dataclasses.replace(SHOOTING, ode_solver="dopri5", rtol=1e-12, atol=1e-14)
    reference, reference_cost, _ = rollout(problem, problem.x0, new.u, new.v, problem.params, tight)
    torch.testing.assert_close(new.x, reference.x, rtol=0, atol=1e-6)
    torch.testing.assert_close(cost, reference_cost, rtol=1e-7, atol=0)
    assert float((new.x - nominal.x).abs().max()) > 1.0
    # Against the sequential passes at the same tolerance: the same controls to the tolerance.
    sequential, sequential_cost = continuous.forward(problem, nominal, policy, problem.params,
                                                     dataclasses.replace(SHOOTING, ode_solver="dopri5"))
    torch.testing.assert_close(new.u, sequential.u, rtol=0, atol=1e-5)
    torch.testing.assert_close(cost, sequential_cost, rtol=1e-7, atol=0)


@pytest.mark.outcome
def test_a_small_step_needs_at_most_two_integrations_of_the_intervals():
    # Near convergence the guess is already close: one correction leaves the defects within
    # the tolerance. Counted by the right-hand side's evaluations: each integration of all
    # intervals takes 7 or more, the sequential pass hundreds.
    problem, nominal, policy = _pendulum_step(batch=1)
    small = dataclasses.replace(policy, l=1e-3 * policy.l, stats={})
    calls = []
    original = shooting.interval_flights

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    shooting.interval_flights = counted
    try:
        new, cost = continuous.forward(problem, nominal, small, problem.params, SHOOTING)
    finally:
        shooting.interval_flights = original
    assert len(calls) <= 4  # closed loop and open loop, at most two each
    tight = dataclasses.replace(SHOOTING, ode_solver="dopri5", rtol=1e-12, atol=1e-14)
    _, reference_cost, _ = rollout(problem, problem.x0, new.u, new.v, problem.params, tight)
    torch.testing.assert_close(cost, reference_cost, rtol=1e-7, atol=0)


@pytest.mark.outcome
def test_a_member_that_escapes_fails_alone():
    problem, nominal, policy = _pendulum_step()
    l = policy.l.clone()
    l[1] *= 1e4  # member 1's step flings it far beyond max_state
    wild = dataclasses.replace(policy, l=l, stats={})
    options = dataclasses.replace(SHOOTING, max_state=1e3)
    new, cost = continuous.forward(problem, nominal, wild, problem.params, options)
    alone = pendulum_problem(batch=2)
    assert not math.isfinite(float(cost[1]))
    _, solo_cost = continuous.forward(alone, nominal, dataclasses.replace(policy, stats={}), alone.params, options)
    # The batch shares each integration's step: the same cost to the tolerance, not to the bit.
    torch.testing.assert_close(cost[0], solo_cost[0], rtol=1e-7, atol=0)


@pytest.mark.outcome
def test_the_pendulum_solve_by_shooting_reaches_the_tight_dopri5_cost():
    problem = pendulum_problem()
    reference = solve(problem, options=SolverOptions(method="continuous", rtol=1e-10, atol=1e-12))
    result = solve(problem, options=SHOOTING)
    assert result.converged.all()
    torch.testing.assert_close(result.cost, reference.cost, rtol=1e-6, atol=0)
    torch.testing.assert_close(result.u, reference.u, rtol=0, atol=1e-4 * float(reference.u.abs().max()))


@pytest.mark.outcome
def test_only_the_stiff_member_is_integrated_by_rosenbrock23_and_both_meet_their_closed_forms():
    # x' = -k (x - f) per member: k = 1 (smooth) and k = 1e5 (k dt = 1e3: dopri5 would be held
    # to |h k| < 3.3, 300 steps an interval). The batch's dopri5 integration blows its budget,
    # is split, and only the stiff member goes to rosenbrock23. Against the closed forms
    # x(dt) = f + (x0 - f) e^(-k dt) and int x = f dt + (x0 - f)(1 - e^(-k dt))/k.
    k = torch.tensor([1.0, 1e5], dtype=DT)
    f, dt = 2.0, 0.01
    starts = torch.tensor([[[0.0], [1.0], [3.0]], [[-1.0], [2.0], [5.0]]], dtype=DT)  # (B, N, n)

    def rates(s, y, members):
        rate = k if members is None else k[members]
        x = y[..., :1]
        return torch.cat([-rate[:, None, None] * (x - f), x], dim=-1)

    options = SolverOptions(method="continuous", ode_solver="exponential", rtol=1e-8, atol=1e-10)
    ends, integrals, failed, nfe, stiff = shooting.interval_flights(rates, starts, dt, options)
    assert stiff.tolist() == [False, True] and not bool(failed.any()) and nfe > shooting.STIFF_EVALUATIONS
    decay = torch.exp(-k * dt)[:, None, None]
    torch.testing.assert_close(ends, f + (starts - f) * decay, rtol=0, atol=1e-8)
    exact = (f * dt + (starts - f) * (1 - decay) / k[:, None, None])[..., 0]
    torch.testing.assert_close(integrals[0], exact[0], rtol=1e-9, atol=0)  # dopri5's, to its tolerance
    torch.testing.assert_close(integrals[1], exact[1], rtol=1e-6, atol=0)


@pytest.mark.outcome
def test_a_float32_solve_by_shooting_stays_float32_and_reaches_the_float64_cost():
    options = SolverOptions(method="continuous", ode_solver="exponential", rtol=1e-5, atol=1e-7)
    result = solve(pendulum_problem(dtype=torch.float32, batch=2), options=options)
    reference = solve(pendulum_problem(batch=2), options=SolverOptions(method="continuous", rtol=1e-10, atol=1e-12))
    assert result.converged.all() and result.x.dtype == torch.float32 and result.cost.dtype == torch.float32
    torch.testing.assert_close(result.cost.double(), reference.cost, rtol=1e-4, atol=0)  # 1.2e-5 here
