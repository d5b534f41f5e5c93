"""The second-order backward pass (`SolverOptions.second_order`): DDP's terms V_x' f_zz of the dynamics."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import cartpole_problem
from torch.func import grad, hessian, jacrev

from torch_gtddp import Problem, SolverOptions, solve
from torch_gtddp.core import derivatives
from torch_gtddp.core.trajectory import Trajectory
from torch_gtddp.discrete.discretization import STEP_MAPS
from torch_gtddp.discrete.method import backward, initial
from torch_gtddp.mpc import MPCOptions

F64 = torch.float64
DT = 0.3


def _dynamics(x, u, v, t):
    # A pendulum driven through a saturating input map: second derivatives in x, in u, and in both.
    return torch.stack([x[1], 3.0 * torch.sin(x[0]) - 0.2 * x[1] + 2.0 * torch.sin(u[0] + v.sum()) * torch.cos(x[0])])


def _one_knot(game: bool) -> Problem:
    """One knot (N = 1) from a state away from rest, under a nominal force: with a quadratic
    terminal cost the second-order pass is exact, Newton's step on J(u, v)."""
    R_v = 2.0 if game else 0.0

    def running(x, u, v, t):
        return (x**2).sum() + 0.5 * (u**2).sum() - R_v * (v**2).sum()

    return Problem(_dynamics, running, lambda x: 4.0 * (x**2).sum(), n=2, m_u=1, m_v=1 if game else 0, t_f=DT, dt=DT,
                   x0=torch.tensor([[0.7, -0.4], [-1.1, 0.9]], dtype=F64),
                   u_init=torch.full((2, 1, 1), 0.6, dtype=F64))


@pytest.mark.parametrize("kernel", ["numba", "torch"])
@pytest.mark.parametrize("game", [False, True])
def test_one_knot_second_order_step_is_newtons_step(game, kernel):
    problem = _one_knot(game)
    options = SolverOptions(second_order=True, integrator="rk4", kernel=kernel)
    nominal, _ = initial(problem, options)
    step = STEP_MAPS[options.integrator](problem.dynamics, DT)
    m_u = problem.m_u

    def total(c, x0):  # J of one knot as a function of both players' controls
        u, v = c[:m_u], c[m_u:]
        return problem.running_cost(x0, u, v, 0.0) * DT + problem.terminal_cost(step(x0, u, v, 0.0))

    c0 = torch.cat([nominal.u[:, 0], nominal.v[:, 0]], dim=-1)
    g = torch.stack([grad(total)(c, x0) for c, x0 in zip(c0, problem.x0)])
    H = torch.stack([hessian(total)(c, x0) for c, x0 in zip(c0, problem.x0)])
    newton = -torch.linalg.solve(H, g)  # the saddle point of the quadratic model (a minimum for DDP)
    second = backward(problem, nominal, None, options)
    first = backward(problem, nominal, None, dataclasses.replace(options, second_order=False))
    torch.testing.assert_close(second.l[:, 0], newton, rtol=1e-10, atol=1e-12)
    assert float((first.l[:, 0] - newton).abs().max()) > 1e-2  # the first-order pass is not Newton's


def test_step_curvature_equals_differences_of_the_step_jacobians():
    step = STEP_MAPS["rk4"](_dynamics, DT)
    g = torch.Generator().manual_seed(1)
    x, u, v = (torch.randn(2, 3, k, generator=g, dtype=F64) for k in (2, 1, 1))
    t = torch.zeros(3, dtype=F64)
    curvature = derivatives.step_curvature(step, x, u, v, t)  # (B, N, n, nz, nz)
    z = torch.cat([x, u, v], dim=-1)

    def jacobian(z_):  # d step / dz at one point, (n, nz)
        return jacrev(lambda w: step(w[:2], w[2:3], w[3:], 0.0))(z_)

    h = 1e-5
    for b in range(2):
        for k in range(3):
            for j in range(4):
                e = torch.zeros(4, dtype=F64)
                e[j] = h
                column = (jacobian(z[b, k] + e) - jacobian(z[b, k] - e)) / (2 * h)  # d(f_z)/dz_j
                torch.testing.assert_close(curvature[b, k, :, :, j], column, rtol=1e-7, atol=1e-8)


def test_the_kernel_and_the_pytorch_recursion_take_the_same_second_order_terms():
    # A nominal part of the way up, where no member falls back: both recursions' own terms.
    problem = cartpole_problem(batch=3, num_steps=40)
    result = solve(problem, options=SolverOptions(max_iter=6))
    nominal = Trajectory(result.x, result.u, result.v)
    numba, torch_path = (backward(problem, nominal, None, SolverOptions(second_order=True, kernel=k))
                         for k in ("numba", "torch"))
    first = backward(problem, nominal, None, SolverOptions(kernel="torch"))
    assert float((torch_path.l - first.l).abs().max()) > 1e-3  # the terms change the pass here
    torch.testing.assert_close(numba.l, torch_path.l, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(numba.K, torch_path.K, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(numba.expected_change, torch_path.expected_change, rtol=1e-9, atol=1e-12)


def test_an_indefinite_second_order_pass_is_replaced_by_the_first_order_one():
    # From rest, hanging, the pole's curvature makes Theta_uu indefinite at the first pass:
    # each member takes the first-order pass instead, to the bit.
    problem = cartpole_problem(batch=2, num_steps=50)
    options = SolverOptions(second_order=True)
    nominal, _ = initial(problem, options)
    curvature = derivatives.step_curvature(STEP_MAPS["euler"](problem.dynamics, problem.dt), nominal.x[:, :-1],
                                           nominal.u, nominal.v, problem.times[:-1])
    assert float(curvature.abs().max()) > 1e-3  # the terms are there: equality below is the fallback's
    second = backward(problem, nominal, None, options)
    first = backward(problem, nominal, None, dataclasses.replace(options, second_order=False))
    assert torch.equal(second.l, first.l) and torch.equal(second.K, first.K)


@pytest.mark.parametrize("kernel", ["numba", "torch"])
def test_where_one_member_falls_back_the_other_keeps_its_second_order_pass(kernel):
    # Member 0 hangs at rest (its second-order pass needs Remark 2: it falls back); member 1
    # starts from a nominal near the swing-up's solution (its pass stands). Each member's
    # policy must be what it gets alone.
    options = SolverOptions(second_order=True, kernel=kernel)
    single = cartpole_problem(batch=1, num_steps=40)
    hanging, _ = initial(single, options)
    near = solve(single, options=SolverOptions(max_iter=200))
    near = Trajectory(near.x, near.u, near.v)
    pair = cartpole_problem(batch=2, num_steps=40)
    nominal = Trajectory(*(torch.cat([getattr(hanging, f), getattr(near, f)]) for f in ("x", "u", "v")))
    both = backward(pair, nominal, None, options)
    alone = [backward(single, hanging, None, options), backward(single, near, None, options)]
    first = backward(single, near, None, dataclasses.replace(options, second_order=False))
    assert not torch.allclose(alone[1].K, first.K, rtol=1e-6, atol=1e-9)  # member 1 keeps its own pass
    assert torch.equal(alone[0].K, backward(single, hanging, None, dataclasses.replace(options, second_order=False)).K)
    for b in range(2):
        torch.testing.assert_close(both.l[b], alone[b].l[0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(both.K[b], alone[b].K[0], rtol=1e-12, atol=1e-12)
        assert int(both.clamped_u[b]) == int(alone[b].clamped_u[0])


@pytest.mark.outcome
def test_the_swing_up_converges_in_fewer_iterations_with_second_order_terms():
    problem = cartpole_problem(batch=2, num_steps=60)
    first = solve(problem, options=SolverOptions(max_iter=200))
    second = solve(problem, options=SolverOptions(max_iter=200, second_order=True))
    assert all(s.value == "converged" for s in (*first.status, *second.status))
    # Measured: 29 and 37 iterations first-order, 17 and 15 second-order.
    assert bool((second.iterations <= 0.75 * first.iterations).all()), (first.iterations, second.iterations)
    torch.testing.assert_close(second.cost, first.cost, rtol=1e-7, atol=0)  # the same optimum
    change = second.cost_history[:, 1:] - second.cost_history[:, :-1]
    assert bool((change <= 0).all())  # DDP's cost still never rises


def test_second_order_is_refused_where_the_dynamics_are_linearised_to_first_order():
    with pytest.raises(ValueError, match=r"^second_order: True is not available with method='continuous'"):
        solve(_one_knot(False), options=SolverOptions(method="continuous", second_order=True))
    with pytest.raises(ValueError, match=r"^solver: second_order=True is not available in the receding-horizon"):
        MPCOptions(solver=SolverOptions(second_order=True))
    with pytest.raises(ValueError, match=r"^second_order: expected True or False"):
        SolverOptions(second_order=1)


def test_a_member_whose_second_order_step_is_refused_takes_the_first_order_step():
    from torch_gtddp.solver.methods import method_named
    from torch_gtddp.solver.solve import _first_order_retry
    from torch_gtddp.solver.step import take_step

    problem = cartpole_problem(batch=2, num_steps=40)
    options = SolverOptions(second_order=True)
    method = method_named("discrete")
    nominal, cost = initial(problem, options)
    policy = backward(problem, nominal, None, options)
    new, new_cost, gamma = take_step(method, problem, nominal, cost, policy, None, options)
    refused = gamma.clone()
    refused[1] = 0.0  # as if no gamma had made member 1's step acceptable
    _, retried, retried_cost, retried_gamma = _first_order_retry(method, problem, nominal, cost, None, options,
                                                                 policy, new, new_cost, refused)
    first = dataclasses.replace(options, second_order=False)
    one = nominal.select(torch.tensor([1]))
    alone, alone_cost, alone_gamma = take_step(method, problem, one, cost[1:], backward(problem, one, None, first),
                                               None, first)
    assert torch.equal(retried.x[1], alone.x[0]) and float(retried_cost[1]) == float(alone_cost[0])
    assert float(retried_gamma[1]) == float(alone_gamma[0]) > 0
    assert torch.equal(retried.x[0], new.x[0]) and float(retried_gamma[0]) == float(gamma[0])  # member 0 kept
