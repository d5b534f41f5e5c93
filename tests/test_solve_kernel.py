"""`solve`'s backward recursion as the numba kernel (SolverOptions.kernel) gives the PyTorch recursion's iterates."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from tests.test_batching import _exploding_pendulum
from tests.test_lq_game import _game
from tests.test_lq_game import dt as LQ_DT
from tests.test_lq_game import m_u as LQ_M_U
from tests.test_lq_game import m_v as LQ_M_V
from tests.test_lq_game import n as LQ_N
from torch_gtddp import Problem, SolverOptions, Status, solve
from torch_gtddp.discrete import method
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem
from torch_gtddp.mpc import kernels

F64 = torch.float64
FIELDS = ("x", "u", "v", "l_u", "K_u", "l_v", "K_v", "cost")


def _both(problem: Problem, options: SolverOptions, monkeypatch):
    """The solve with kernel="numba" and with "torch", and how often the kernel ran."""
    calls = []
    policy = kernels.backward_policy
    monkeypatch.setattr(kernels, "backward_policy", lambda *a: calls.append(1) or policy(*a))
    numba = solve(problem, options=dataclasses.replace(options, kernel="numba"))
    ran = len(calls)
    torch_path = solve(problem, options=dataclasses.replace(options, kernel="torch"))
    assert len(calls) == ran  # the torch path does not call it
    return numba, torch_path, ran


def _same(a, b, members=None, rtol=1e-12):
    members = list(range(a.cost.shape[0])) if members is None else members
    assert [a.status[i] for i in members] == [b.status[i] for i in members]
    assert a.iterations[members].tolist() == b.iterations[members].tolist()
    for name in FIELDS:
        # The feed-forward vanishes at the solution: its rounding is that of the controls it moves.
        of = {"l_u": "u", "l_v": "v"}.get(name, name)
        values = getattr(b, of)[members]
        scale = float(values.abs().max()) if values.numel() else 1.0  # DDP: no v
        torch.testing.assert_close(getattr(a, name)[members], getattr(b, name)[members], rtol=rtol,
                                   atol=rtol * scale, msg=name)


@pytest.mark.parametrize("regularization", [dict(), dict(regularization="adaptive", mu_init=0.1)])
def test_the_pendulum_game_takes_the_same_iterates(regularization, monkeypatch):
    problem = pendulum_problem(theta0=math.pi + torch.linspace(-0.6, 0.6, 4, dtype=F64))
    numba, reference, ran = _both(problem, SolverOptions(max_iter=30, **regularization), monkeypatch)
    assert ran >= int(reference.iterations.max()) + 1  # every backward pass of the solve (adaptive: some twice)
    assert all(s is Status.CONVERGED for s in reference.status)
    _same(numba, reference)


def test_a_random_lq_game_takes_the_same_iterates(monkeypatch):
    A_c, B_u, B_v, Q, Q_f, R_u, R_v, S, C = (torch.tensor(a, dtype=F64) for a in _game())
    problem = Problem(lambda x, u, v, t: A_c @ x + B_u @ u + B_v @ v,
                      lambda x, u, v, t: x @ Q @ x + u @ R_u @ u - v @ R_v @ v + 2 * x @ S @ u + 2 * u @ C @ v,
                      lambda x: x @ Q_f @ x, n=LQ_N, m_u=LQ_M_U, m_v=LQ_M_V, t_f=30 * LQ_DT, dt=LQ_DT,
                      x0=torch.randn(3, LQ_N, generator=torch.Generator().manual_seed(0), dtype=F64))
    numba, reference, ran = _both(problem, SolverOptions(max_iter=3), monkeypatch)
    assert ran >= 1
    _same(numba, reference)


def test_the_flip_takes_the_same_iterates(monkeypatch):
    problem = quadrotor_flip_problem(dt=0.05, batch=2, spread=0.4, adversary=False)
    numba, reference, ran = _both(problem, SolverOptions(max_iter=2), monkeypatch)
    assert ran == 3
    # The flip's weights span 1e-4 (the inputs) to 1e7 (the end pose): one pass's rounding,
    # summed in another order, moves its gains by 4e-10 of their size (measured), not 1e-16.
    _same(numba, reference, rtol=1e-8)


def test_a_diverging_member_is_isolated_on_the_kernel(monkeypatch):
    options = SolverOptions(max_iter=30)
    numba, reference, _ = _both(_exploding_pendulum(blow_up=True), options, monkeypatch)
    assert numba.status[3] is Status.DIVERGED and reference.status[3] is Status.DIVERGED
    calm = solve(_exploding_pendulum(blow_up=False), options=dataclasses.replace(options, kernel="numba"))
    others = [b for b in range(8) if b != 3]
    _same(numba, calm, others, rtol=0)  # the others end exactly as without the diverging member
    _same(numba, reference, others)


def test_auto_takes_the_kernel_where_it_applies_and_torch_elsewhere():
    problem = pendulum_problem()
    tensors = (torch.zeros(1, 2),)
    assert method._on_numba(problem, SolverOptions(), *tensors)
    assert not method._on_numba(problem, SolverOptions(kernel="torch"), *tensors)
    assert not method._on_numba(problem, SolverOptions(compile=True), *tensors)
    assert not method._on_numba(problem, SolverOptions(), torch.zeros(1, 2, requires_grad=True))
    boxed = dataclasses.replace(problem, u_bounds=(-1.0, 1.0))
    assert not method._on_numba(boxed, SolverOptions(), *tensors)
    with pytest.raises(ValueError, match="kernel"):
        method._on_numba(boxed, SolverOptions(kernel="numba"), *tensors)
    with pytest.raises(ValueError, match="kernel"):
        method._on_numba(problem, SolverOptions(kernel="numba"), torch.zeros(1, 2, requires_grad=True))
    with pytest.raises(ValueError, match="kernel"):
        SolverOptions(kernel="fast")
