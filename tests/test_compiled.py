"""``SolverOptions(compile=True)`` computes what the plain path computes; its algebra is exact."""

import dataclasses

import pytest
import torch
from test_batching import _exploding_pendulum

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.core import smallmat
from torch_gtddp.models.pendulum import pendulum_problem

FIELDS = ("x", "u", "v", "l_u", "K_u", "l_v", "K_v", "cost", "cost_history")


def _random_quasidefinite(B, m_u, m_v):
    def definite(m):
        a = torch.randn(B, m, m, dtype=torch.float64)
        return a @ a.mT + 0.1 * torch.eye(m, dtype=torch.float64)

    cross = torch.randn(B, m_u, m_v, dtype=torch.float64)
    top = torch.cat([definite(m_u), cross], dim=-1)
    bottom = torch.cat([cross.mT, -definite(m_v)], dim=-1)
    return torch.cat([top, bottom], dim=-2)


@pytest.mark.parametrize("m_u, m_v", [(1, 0), (1, 1), (3, 2), (4, 4)])
def test_unpivoted_quasidefinite_solve_matches_lapack(m_u, m_v):
    H = _random_quasidefinite(64, m_u, m_v)
    rhs = torch.randn(64, m_u + m_v, 5, dtype=torch.float64)
    torch.testing.assert_close(smallmat.solve_quasidefinite(H, rhs), torch.linalg.solve(H, rhs), rtol=1e-10, atol=1e-10)


def test_broadcast_matmul_matches_matmul():
    a, b = torch.randn(7, 3, 5, dtype=torch.float64), torch.randn(7, 5, 2, dtype=torch.float64)
    torch.testing.assert_close(smallmat.matmul(a, b), a @ b, rtol=1e-13, atol=1e-13)


def _assert_same_solve(plain, fused):
    assert plain.status == fused.status
    assert torch.equal(plain.iterations, fused.iterations)
    for name in FIELDS:
        torch.testing.assert_close(getattr(fused, name), getattr(plain, name), rtol=1e-10, atol=1e-10)


@pytest.mark.outcome
def test_compiled_game_equals_the_plain_path_while_members_converge_apart_and_one_diverges():
    # A per-sample model with parameters; starts spread over +-0.6 rad converge after
    # different numbers of iterations, so the running batch shrinks and the compiled
    # functions see several batch sizes; member 3's dynamics escape in finite time.
    problem = _exploding_pendulum(blow_up=True)
    options = SolverOptions(max_iter=30)
    plain = solve(problem, options=options)
    fused = solve(problem, options=dataclasses.replace(options, compile=True))
    others = [b for b in range(8) if b != 3]
    assert fused.status[3] is Status.DIVERGED
    assert all(fused.status[b] is Status.CONVERGED for b in others)
    assert len(set(plain.iterations[others].tolist())) > 1
    assert plain.status == fused.status and torch.equal(plain.iterations, fused.iterations)
    for name in FIELDS:
        torch.testing.assert_close(getattr(fused, name)[others], getattr(plain, name)[others], rtol=1e-10, atol=1e-10)


@pytest.mark.outcome
def test_compiled_chunks_of_knots_equal_the_plain_path():
    # Chunks of 8 knots over 20 (two of 8, one of 4, so both chunk shapes are exercised) at
    # B = 1, with the full-step rule and the expected-change stop of the low-latency path.
    problem = pendulum_problem(dt=0.05, t_f=1.0)
    options = SolverOptions(max_iter=20, gamma=1.0, step_rule="backtracking", tol_expected=1e-10)
    plain = solve(problem, options=options)
    fused = solve(problem, options=dataclasses.replace(options, compile=True, compile_chunk=8))
    assert plain.status[0] is Status.CONVERGED
    _assert_same_solve(plain, fused)
    with pytest.raises(ValueError, match="compile_chunk"):
        SolverOptions(compile=True, compile_chunk=0)


def test_compile_is_refused_with_the_continuous_method():
    options = SolverOptions(method="continuous", compile=True)
    with pytest.raises(ValueError, match="compile"):
        solve(pendulum_problem(dt=0.05), options=options)


def test_compiled_adaptive_regularisation_equals_the_plain_path():
    # dt = 0.05, R_v = 0.0082 has no discrete saddle point, so mu_v is raised and applied.
    problem = pendulum_problem(dt=0.05, R_v=0.0082, batch=3)
    options = SolverOptions(max_iter=20, step_rule="backtracking", regularization="adaptive")
    plain = solve(problem, options=options)
    fused = solve(problem, options=dataclasses.replace(options, compile=True))
    assert max(plain.stats["mu_v"]) > 0
    assert fused.stats["mu_v"] == pytest.approx(plain.stats["mu_v"], rel=1e-12)
    _assert_same_solve(plain, fused)
