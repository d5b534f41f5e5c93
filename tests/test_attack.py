"""Worst-case search: the box parametrisation, the searches against enumeration on a linear
system, and the best response against a Riccati saddle point."""

import itertools
import math

import numpy as np
import pytest
import torch

from torch_gtddp import Problem, SolverOptions
from torch_gtddp.attack import (
    DisturbanceBox,
    PolicyRolloutTarget,
    SearchOptions,
    best_response,
    cross_entropy_search,
    gradient_search,
    random_search,
)
from torch_gtddp.attack.run import AttackOptions, run_attack
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.truths import TorchTruth

DT = torch.float64


def test_the_box_holds_each_piece_over_its_share_of_the_samples():
    box = DisturbanceBox((1.0, -2.0), (0.5, 0.0), pieces=3, samples=7)
    z = torch.tensor([[[1.0, 0.3], [-1.0, 1.0], [0.2, -1.0]]], dtype=DT)
    series = box.series(z)
    assert series.shape == (1, 7, 2)
    pieces = [int(j) for j in box.piece_of_sample()]
    assert pieces == [0, 0, 0, 1, 1, 2, 2]  # floor(k P / T)
    for k, j in enumerate(pieces):
        assert series[0, k, 0] == pytest.approx(1.0 + 0.5 * float(z[0, j, 0]))
        assert series[0, k, 1] == -2.0  # no budget on that axis
    back = box.pieces_of(series)
    assert torch.allclose(back[:, :, 0], z[:, :, 0]) and torch.equal(back[:, :, 1], torch.zeros(1, 3, dtype=DT))


@pytest.mark.parametrize("kwargs, match", [
    (dict(center=(0.0,), half_width=(1.0, 1.0), pieces=2, samples=4), "half_width"),
    (dict(center=(0.0,), half_width=(-1.0,), pieces=2, samples=4), "half_width"),
    (dict(center=(0.0,), half_width=(1.0,), pieces=5, samples=4), "pieces"),
    (dict(center=(math.nan,), half_width=(1.0,), pieces=1, samples=4), "center"),
])
def test_a_bad_box_is_refused_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DisturbanceBox(**kwargs)


# A linear plant x' = A x + B u + E d under a linear policy u = -K x (Euler steps): the
# flight's quadratic cost is convex in the pieces, so its maximum over the box sits on a vertex.
A = torch.tensor([[0.0, 1.0], [2.0, -0.3]], dtype=DT)
B = torch.tensor([[0.0], [1.0]], dtype=DT)
E = torch.tensor([[0.3, 0.0], [1.0, -0.5]], dtype=DT)
K_GAIN = torch.tensor([[6.0, 3.0]], dtype=DT)
STEPS, RATE = 12, 10.0


def _linear_target(pieces: int = 3) -> PolicyRolloutTarget:
    truth = TorchTruth(lambda s, u, d, t: s @ A.T + u @ B.T + d @ E.T, integrator="euler")
    times = torch.arange(STEPS + 1, dtype=DT) / RATE
    policy = FeedbackPolicy(times, torch.zeros(1, STEPS + 1, 2, dtype=DT), torch.zeros(1, STEPS, 1, dtype=DT),
                            -K_GAIN.expand(1, STEPS, 1, 2).clone())
    box = DisturbanceBox((0.2, -0.1), (1.0, 0.5), pieces=pieces, samples=STEPS)

    def cost(x, u):
        return (x[:, 1:] ** 2).sum((1, 2)) / RATE + 0.1 * (u ** 2).sum((1, 2)) / RATE

    return PolicyRolloutTarget(truth, policy, torch.tensor([0.5, 0.0], dtype=DT), box, RATE, cost)


def _enumerated_worst(target) -> float:
    P, k = target.box.shape
    vertices = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=P * k)), dtype=DT).reshape(-1, P, k)
    return float(target.evaluate(vertices).max())


def test_the_searches_find_the_worst_vertex_of_a_convex_cost():
    target = _linear_target()
    worst = _enumerated_worst(target)  # 64 vertices
    inside = float(target.evaluate(2 * torch.rand(500, 3, 2, dtype=DT, generator=torch.Generator().manual_seed(1))
                                   - 1).max())
    assert inside < worst  # convexity: no interior point beats the vertices
    ce = cross_entropy_search(target.evaluate, target.box.shape, SearchOptions(population=32, generations=30))
    assert ce.cost == pytest.approx(worst, rel=1e-9)
    assert all(b2 >= b1 for b1, b2 in zip(ce.best, ce.best[1:]))  # the elite is kept
    ascent = gradient_search(target.differentiable_cost, target.box.shape, restarts=4, steps=60)
    assert ascent.cost == pytest.approx(worst, rel=1e-6)
    assert torch.equal(ascent.z.abs().round(), torch.ones(3, 2, dtype=DT))  # on a vertex
    draws = random_search(target.evaluate, target.box.shape, 200, batch=64)
    assert draws.cost < worst and draws.evaluations == 200


def test_the_differentiable_rollout_is_the_runners_flight():
    target = _linear_target(pieces=4)
    z = 2 * torch.rand(5, 4, 2, dtype=DT, generator=torch.Generator().manual_seed(2)) - 1
    assert torch.allclose(target.differentiable_cost(z), target.evaluate(z), rtol=1e-13, atol=0)
    # and its gradient is the cost's: central differences in one entry
    z = z[:1].clone().requires_grad_(True)
    target.differentiable_cost(z).sum().backward()
    h, e = 1e-6, torch.zeros_like(z)
    e[0, 1, 0] = h
    numeric = (target.evaluate(z.detach() + e) - target.evaluate(z.detach() - e)) / (2 * h)
    assert float(z.grad[0, 1, 0]) == pytest.approx(float(numeric), rel=1e-6)


def test_run_attack_reports_a_worst_case_at_least_as_bad_as_its_random_draws():
    target = _linear_target()
    report = run_attack(target, AttackOptions(search=SearchOptions(population=16, generations=20), draws=100,
                                              restarts=2, steps=40))
    assert report["worst_cost"] == pytest.approx(_enumerated_worst(target), rel=1e-6)
    assert report["worst_cost"] >= report["random"]["worst_cost"] > report["nominal_cost"]
    assert report["random"]["mean_cost"] < report["random"]["worst_cost"]
    assert not report["crashed"]


# ------------------------------------------------------------------ the best response on the model
n, m_u, m_v, N, dt = 2, 1, 1, 25, 0.05
A_c = np.array([[0.0, 1.0], [1.5, -0.2]])
B_u, B_v = np.array([[0.0], [1.0]]), np.array([[0.2], [0.7]])
Q, Q_f, R_u, R_v = np.diag([1.0, 0.2]), np.diag([2.0, 1.0]), np.array([[0.1]]), np.array([[0.8]])


def _riccati(with_v: bool, K_fixed=None):
    """Value matrices of V_k(x) = x'P_k x / 2 for the Euler LQ game (numpy): the saddle point
    (with_v, K_fixed None), the LQR (not with_v), or the maximiser against fixed gains K_fixed."""
    A = np.eye(n) + A_c * dt
    P, gains = 2 * Q_f, []
    for k in reversed(range(N)):
        if K_fixed is not None:
            A_cl = A + B_u * dt @ K_fixed[k]
            H_xx = 2 * (Q + K_fixed[k].T @ R_u @ K_fixed[k]) * dt + A_cl.T @ P @ A_cl
            H_vx = (B_v * dt).T @ P @ A_cl
            H_vv = -2 * R_v * dt + (B_v * dt).T @ P @ (B_v * dt)
            assert np.linalg.eigvalsh(H_vv).max() < 0
            P = H_xx - H_vx.T @ np.linalg.solve(H_vv, H_vx)
            continue
        Bc = np.hstack([B_u, B_v]) * dt if with_v else B_u * dt
        L_cc = 2 * (np.block([[R_u, np.zeros((1, 1))], [np.zeros((1, 1)), -R_v]]) if with_v else R_u) * dt
        H_xx = 2 * Q * dt + A.T @ P @ A
        H_cx = Bc.T @ P @ A
        H_cc = L_cc + Bc.T @ P @ Bc
        K = -np.linalg.solve(H_cc, H_cx)
        P = H_xx + H_cx.T @ K
        gains.append(K[:m_u])
    return 0.5 * (P + P.T), gains[::-1]


def _lq_problem(x0):
    A_t, Bu, Bv = (torch.tensor(a, dtype=DT) for a in (A_c, B_u, B_v))
    Q_t, Qf, Ru, Rv = (torch.tensor(a, dtype=DT) for a in (Q, Q_f, R_u, R_v))
    return Problem(lambda x, u, v, t: A_t @ x + Bu @ u + Bv @ v,
                   lambda x, u, v, t: x @ Q_t @ x + u @ Ru @ u - v @ Rv @ v, lambda x: x @ Qf @ x,
                   n=n, m_u=m_u, m_v=m_v, t_f=N * dt, dt=dt, x0=x0)


def _linear_policy(gains, batch):
    K = torch.tensor(np.stack(gains), dtype=DT)[None].expand(batch, N, m_u, n).clone()
    times = torch.arange(N + 1, dtype=DT) * dt
    return FeedbackPolicy(times, torch.zeros(batch, N + 1, n, dtype=DT), torch.zeros(batch, N, m_u, dtype=DT), K)


def test_the_best_response_to_the_saddle_policy_gives_back_the_saddle_value_and_beats_lqr():
    x0 = torch.tensor([[1.0, 0.0], [-0.4, 0.8]], dtype=DT)
    P_game, game_gains = _riccati(with_v=True)
    _, lqr_gains = _riccati(with_v=False)
    P_exploit, _ = _riccati(with_v=False, K_fixed=lqr_gains)
    saddle = 0.5 * np.einsum("bi,ij,bj->b", x0.numpy(), P_game, x0.numpy())
    exploited = 0.5 * np.einsum("bi,ij,bj->b", x0.numpy(), P_exploit, x0.numpy())
    options = SolverOptions(max_iter=50)
    problem = _lq_problem(x0)
    against_game = best_response(problem, _linear_policy(game_gains, 2), options=options)
    against_lqr = best_response(problem, _linear_policy(lqr_gains, 2), options=options)
    assert against_game.cost.numpy() == pytest.approx(saddle, rel=1e-9)
    assert against_lqr.cost.numpy() == pytest.approx(exploited, rel=1e-9)
    assert (exploited > saddle * (1 + 1e-3)).all()  # the LQR policy is exploitable
    # No perturbation of the best response does better against the saddle policy.
    policy = _linear_policy(game_gains, 2)
    for seed in range(3):
        delta = 0.05 * torch.randn(2, N, m_v, dtype=DT, generator=torch.Generator().manual_seed(seed))
        other = best_response(problem, policy, options=SolverOptions(max_iter=0), v_init=against_game.v + delta)
        assert (other.cost < against_game.cost).all()


def test_the_best_response_keeps_its_box_and_refuses_a_policy_of_another_grid():
    x0 = torch.tensor([[1.0, 0.0]], dtype=DT)
    _, lqr_gains = _riccati(with_v=False)
    free = best_response(_lq_problem(x0), _linear_policy(lqr_gains, 1))
    boxed = best_response(_lq_problem(x0), _linear_policy(lqr_gains, 1), v_bounds=(-0.1, 0.1))
    assert float(boxed.v.abs().max()) <= 0.1 + 1e-12 < float(free.v.abs().max())
    assert float(boxed.cost) < float(free.cost)
    short = FeedbackPolicy(torch.arange(N, dtype=DT) * dt, torch.zeros(1, N, n, dtype=DT),
                           torch.zeros(1, N - 1, m_u, dtype=DT), torch.zeros(1, N - 1, m_u, n, dtype=DT))
    with pytest.raises(ValueError, match="policy"):
        best_response(_lq_problem(x0), short)
