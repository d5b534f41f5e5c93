"""Gradients through the saddle point: their accuracy and what a backward pass costs.

Three tables. (1) Gradients of the pendulum game (x0, R_v, the state weights) and of a random
LQ game (x0) against central differences of the differentiable solve (step 1e-5), and the LQ
game's against its Riccati closed form. (2) The same gradient by autograd unrolled through
the plain solver's iterations (a solve run with autograd on), against the implicit one.
(3) At B = 1024 (the pendulum, N = 100): one forward iteration of the solve, the preparation
`solve(..., differentiable=True)` adds (the Newton polish and the sensitivities' Riccati
factors), and the backward pass of a loss on x and u.

    python benchmarks/differentiable_gradients.py [--batch 1024] [--threads 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import central_jacobian  # noqa: E402
from test_lq_game import N, _game, _riccati_reference, dt, m_u, m_v, n  # noqa: E402

from torch_gtddp import Problem, SolverOptions, solve  # noqa: E402
from torch_gtddp.differentiable.implicit import attach_gradients  # noqa: E402
from torch_gtddp.models.costs import QuadraticRunningCost  # noqa: E402
from torch_gtddp.models.pendulum import pendulum_problem  # noqa: E402

OPTIONS = SolverOptions(max_iter=100)


def pendulum(x0=None, q=None, R_v=None, batch=2):
    base = pendulum_problem(batch=batch, t_f=1.0, dt=0.02)
    cost = base.running_cost
    running = QuadraticRunningCost(cost.Q if q is None else torch.diag(q), cost.R_u,
                                   cost.R_v if R_v is None else R_v.reshape(1, 1), cost.x_goal)
    return dataclasses.replace(base, x0=base.x0 if x0 is None else x0, running_cost=running)


def readout(result):
    return torch.cat([result.x[:, -1].flatten(), result.u[:, ::10].flatten(), result.v[:, ::10].flatten(),
                      result.K_u[:, 0].flatten(), result.cost])


def gradient_error(build, theta) -> float:
    analytic = torch.autograd.functional.jacobian(lambda t: readout(solve(build(t), options=OPTIONS,
                                                                          differentiable=True)), theta)
    with torch.no_grad():
        numeric = central_jacobian(lambda t: readout(solve(build(t.reshape(theta.shape)), options=OPTIONS,
                                                           differentiable=True)), theta.flatten(), 1e-5)
    analytic = analytic.reshape(numeric.shape)
    return float(((analytic - numeric).abs() / numeric.abs().amax(1, keepdim=True).clamp_min(1e-8)).max())


def lq_game(x0):
    A_c, B_u, B_v, Q, Q_f, R_u, R_v, S, C = (torch.tensor(a, dtype=torch.float64) for a in _game())

    def dynamics(x, u, v, t):
        return A_c @ x + B_u @ u + B_v @ v

    def running(x, u, v, t):
        return x @ Q @ x + u @ R_u @ u - v @ R_v @ v + 2 * x @ S @ u + 2 * u @ C @ v

    return Problem(dynamics, running, lambda x: x @ Q_f @ x, n=n, m_u=m_u, m_v=m_v, t_f=N * dt, dt=dt, x0=x0)


def lq_closed_form_error() -> float:
    P_0 = _riccati_reference(*_game())[0]
    x0 = torch.randn(4, n, dtype=torch.float64, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    result = solve(lq_game(x0), options=OPTIONS, differentiable=True)
    (grad,) = torch.autograd.grad(result.cost.sum(), x0)
    closed = x0.detach() @ torch.tensor(P_0)
    return float((grad - closed).abs().max() / closed.abs().max())


def unrolled_error() -> tuple[float, int]:
    R_v = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    result = solve(pendulum(R_v=R_v, batch=1), options=OPTIONS)  # autograd on: unrolled
    unrolled = torch.autograd.grad(result.x[:, -1].sum() + result.u.sum(), R_v)[0]
    implicit_result = solve(pendulum(R_v=R_v, batch=1), options=OPTIONS, differentiable=True)
    implicit = torch.autograd.grad(implicit_result.x[:, -1].sum() + implicit_result.u.sum(), R_v)[0]
    return float((unrolled - implicit).abs() / implicit.abs()), int(result.iterations[0])


def cost_at(batch: int, repeats: int = 3) -> dict:
    base = pendulum_problem(batch=batch)
    prepare, backward, iteration = [], [], []
    for _ in range(repeats):
        x0 = base.x0.clone().requires_grad_(True)
        problem = dataclasses.replace(base, x0=x0)
        with torch.no_grad():
            result = solve(problem, options=OPTIONS)
        iteration.append(statistics.median(result.stats["iteration_time_s"]))
        tic = time.perf_counter()
        differentiable = attach_gradients(problem, result, OPTIONS)
        prepare.append(time.perf_counter() - tic)
        loss = differentiable.x[:, -1].pow(2).sum() + differentiable.u.pow(2).sum()
        tic = time.perf_counter()
        loss.backward()
        backward.append(time.perf_counter() - tic)
    return {"iteration": statistics.median(iteration), "prepare": statistics.median(prepare),
            "backward": statistics.median(backward), "iterations": float(result.iterations.float().mean())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    print("gradient                                   max relative error")
    x0 = pendulum().x0.clone()
    rows = [
        ("pendulum game, x0 (central differences)", gradient_error(lambda t: pendulum(x0=t), x0)),
        ("pendulum game, R_v", gradient_error(lambda t: pendulum(R_v=t), torch.tensor([1.0], dtype=torch.float64))),
        ("pendulum game, Q diagonal", gradient_error(lambda t: pendulum(q=t), torch.tensor([1.0, 0.1],
                                                                                          dtype=torch.float64))),
        ("random LQ game, x0 (central differences)",
         gradient_error(lq_game, torch.randn(2, n, dtype=torch.float64, generator=torch.Generator().manual_seed(2)))),
        ("random LQ game, dJ/dx0 = P_0 x0 (closed form)", lq_closed_form_error()),
    ]
    for name, error in rows:
        print(f"{name:44s} {error:.1e}")
    error, iterations = unrolled_error()
    print(f"{'pendulum, unrolled through ' + str(iterations) + ' iterations':44s} {error:.1e}")

    figures = cost_at(args.batch)
    print(f"\nB = {args.batch}, pendulum, N = 100, {args.threads} threads (medians of 3)")
    print(f"forward iteration {1000 * figures['iteration']:8.1f} ms   (the solve took {figures['iterations']:.1f})")
    print(f"preparation       {1000 * figures['prepare']:8.1f} ms   "
          f"({figures['prepare'] / figures['iteration']:.1f} iterations)")
    print(f"backward          {1000 * figures['backward']:8.1f} ms   "
          f"({figures['backward'] / figures['iteration']:.2f} iterations)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
