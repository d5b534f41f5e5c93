"""Bad input is a ValueError that names the argument."""

import dataclasses
import math

import pytest
import torch

from torch_gtddp import SolverOptions
from torch_gtddp.models.pendulum import pendulum_problem

BASE = pendulum_problem()


def _replace(**changes):
    return dataclasses.replace(BASE, **changes)


@pytest.mark.parametrize(
    "changes, argument",
    [
        (dict(x0=torch.zeros(2, 3, dtype=torch.float64)), "x0"),
        (dict(x0=torch.zeros(2, 2, 2, dtype=torch.float64)), "x0"),
        (dict(x0=torch.tensor([[math.pi, float("nan")]], dtype=torch.float64)), "x0"),
        (dict(x0=torch.tensor([[math.inf, 0.0]], dtype=torch.float64)), "x0"),
        (dict(dt=0.0), "dt"),
        (dict(dt=-0.01), "dt"),
        (dict(t_f=1.005), "t_f"),
        (dict(t_f=0.0), "t_f"),
        (dict(u_init=torch.zeros(1, 99, 1, dtype=torch.float64)), "u_init"),
        (dict(n=3), "x0"),
        (dict(dynamics=lambda x, u, v, t: x[:1]), "dynamics"),
        (dict(dynamics=lambda x, u, v, t: undefined_name), "dynamics"),  # noqa: F821 (a function that fails)
        (dict(m_u=0), "m_u"),
        (dict(params=torch.zeros(5, 1)), "params"),
        (dict(params=torch.tensor([[float("nan")]], dtype=torch.float64)), "params"),
        (dict(params=torch.tensor([[1]])), "params"),
    ],
)
def test_bad_problem_input_names_the_argument(changes, argument):
    with pytest.raises(ValueError, match=rf"^{argument}:"):
        _replace(**changes)


def test_running_cost_with_indefinite_L_uu_is_rejected():
    with pytest.raises(ValueError, match=r"^running_cost: expected L_uu positive definite"):
        _replace(running_cost=lambda x, u, v, t: (x**2).sum() - (u**2).sum() - (v**2).sum(), batched=False)


def test_running_cost_with_non_negative_L_vv_is_rejected():
    with pytest.raises(ValueError, match=r"^running_cost: expected L_vv negative definite"):
        _replace(running_cost=lambda x, u, v, t: (x**2).sum() + (u**2).sum() + (v**2).sum(), batched=False)


def test_running_cost_with_wrong_output_shape_is_rejected():
    with pytest.raises(ValueError, match=r"^running_cost: expected a per-sample output of shape \(\)"):
        _replace(running_cost=lambda x, u, v, t: x**2, batched=False)


@pytest.mark.parametrize(
    "changes, argument",
    [
        (dict(method="spectral"), "method"),
        (dict(gamma=0.0), "gamma"),
        (dict(gamma=1.5), "gamma"),
        (dict(max_iter=-1), "max_iter"),
        (dict(xi_u=-1.0), "xi_u"),
        (dict(forward_pass="sideways"), "forward_pass"),
    ],
)
def test_bad_options_name_the_option(changes, argument):
    with pytest.raises(ValueError, match=rf"^{argument}:"):
        SolverOptions(**changes)


def test_misspelled_option_is_an_error():
    with pytest.raises(TypeError, match="gama"):
        SolverOptions(gama=0.5)


def test_single_state_x0_is_taken_as_a_batch_of_one():
    problem = _replace(x0=torch.tensor([math.pi, 0.0], dtype=torch.float64))
    assert problem.batch_size == 1 and problem.x0.shape == (1, 2)


def _per_member_problem(params, batched=False, running_cost=None):
    from torch_gtddp import Problem

    def dynamics(x, u, v, t, p):
        return torch.stack([x[..., 1], p[..., 0] * torch.sin(x[..., 0]) + u[..., 0] + v[..., 0]], dim=-1)

    def cost(x, u, v, t, p):
        return (x**2).sum(-1) + 0.01 * (u**2).sum(-1) - (v**2).sum(-1)

    return Problem(dynamics, running_cost or cost, lambda x, p: (x**2).sum(-1), n=2, m_u=1, m_v=1, t_f=0.1,
                   dt=0.05, x0=torch.zeros(2, 2, dtype=torch.float64), params=params, batched=batched)


def test_params_take_the_problems_dtype():
    problem = _per_member_problem(torch.tensor([[1.0], [2.0]], dtype=torch.float32))
    assert problem.params.dtype == torch.float64


def test_a_batched_running_cost_is_checked_like_the_dynamics():
    # Summing over every axis is right for one sample and wrong for a batch: the rollouts of
    # a batched problem would get one number for all members.
    def per_sample_only(x, u, v, t, p):
        return (x**2).sum() + 0.01 * (u**2).sum() - (v**2).sum()

    _per_member_problem(torch.ones(2, 1, dtype=torch.float64), running_cost=per_sample_only)  # fine per sample
    with pytest.raises(ValueError, match=r"^batched: the running_cost called on the whole batch"):
        _per_member_problem(torch.ones(2, 1, dtype=torch.float64), batched=True, running_cost=per_sample_only)


def test_a_batched_terminal_cost_is_checked_and_called_on_the_whole_batch():
    from torch_gtddp import Problem, SolverOptions, solve

    def dynamics(x, u, v, t):
        return torch.stack([x[..., 1], torch.sin(x[..., 0]) + u[..., 0] + v[..., 0]], dim=-1)

    def cost(x, u, v, t):
        return (x**2).sum(-1) + 0.01 * (u**2).sum(-1) - (v**2).sum(-1)

    shapes = []

    def terminal(x):
        shapes.append(tuple(x.shape))
        return (x**2).sum(-1)

    def build(phi, batched):
        return Problem(dynamics, cost, phi, n=2, m_u=1, m_v=1, t_f=0.1, dt=0.05, batched=batched,
                       x0=torch.tensor([[0.1, 0.0], [0.2, 0.0], [0.3, 0.0]], dtype=torch.float64))

    with pytest.raises(ValueError, match=r"^batched: the terminal_cost called on the whole batch"):
        build(lambda x: (x**2).sum(), batched=True)  # right for one sample, one number for a batch
    problem = build(terminal, True)
    shapes.clear()
    batched = solve(problem, options=SolverOptions(max_iter=3))
    assert shapes.count((3, 2)) >= 2  # the costs of the rollouts (derivatives are vmapped, per sample)
    per_sample = solve(build(lambda x: (x**2).sum(-1), False), options=SolverOptions(max_iter=3))
    torch.testing.assert_close(batched.cost, per_sample.cost, rtol=1e-12, atol=0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ready_made_starts_are_built_in_the_problems_dtype(dtype):
    from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem

    problem = pendulum_problem(dtype=dtype)
    assert problem.x0.dtype == dtype
    assert float(problem.x0[0, 0]) == float(torch.tensor(math.pi, dtype=dtype))
    spread = pendulum_problem(batch=3, spread=0.5, dtype=dtype)
    expected = torch.tensor([math.pi - 0.25, math.pi, math.pi + 0.25], dtype=torch.float64).to(dtype)
    torch.testing.assert_close(spread.x0[:, 0], expected, rtol=0, atol=float(torch.finfo(dtype).eps) * 4)
    flip = quadrotor_flip_problem(dt=0.05, t_f=0.1, batch=3, spread=0.3, dtype=dtype)
    assert flip.x0.dtype == dtype
    torch.testing.assert_close(flip.x0[:, 0], torch.tensor([-0.15, 0.0, 0.15], dtype=torch.float64).to(dtype),
                               rtol=0, atol=float(torch.finfo(dtype).eps))


def test_a_trajectory_is_sane_where_finite_and_within_max_state():
    from torch_gtddp.core.trajectory import Trajectory

    x = torch.zeros(4, 3, 2, dtype=torch.float64)
    u = torch.zeros(4, 2, 1, dtype=torch.float64)
    v = torch.zeros(4, 2, 1, dtype=torch.float64)
    x[1, 2, 0] = 50.0  # beyond max_state 10, within 100
    u[2, 1, 0] = float("nan")
    v[3, 0, 0] = float("-inf")
    traj = Trajectory(x, u, v)
    assert traj.is_sane(10.0).tolist() == [True, False, False, False]
    mask = traj.is_sane(10.0)
    mask[0] = False  # the caller's own tensor: the next answer is unchanged
    assert traj.is_sane(10.0).tolist() == [True, False, False, False]
    assert traj.is_sane(100.0).tolist() == [True, True, False, False]
    x[0, 0, 1] = float("nan")
    assert Trajectory(x, u, v).is_sane(100.0).tolist() == [False, True, False, False]
    assert Trajectory(x[:, :, :], u[:, :, :0], v[:, :, :0]).is_sane(100.0).tolist() == [False, True, True, True]
