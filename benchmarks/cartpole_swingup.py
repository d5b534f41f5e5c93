"""A cart-pole swing-up written as a new user would: per-sample functions, the solver's defaults.

    python benchmarks/cartpole_swingup.py [--batch 16] [--max-iter 500] [--cases unbounded,box15,box8,game]
        [--step-rule armijo|backtracking|fixed] [--second-order] [--threads T] [--out out/benchmark] [--overwrite]

The problem: a cart of 1 kg with a pole of 0.3 kg and 0.5 m (a point mass at its tip), the
force on the cart, explicit Euler at dt = 0.02 over 2.5 s, the cost
dt [(x - x_goal)' diag(1, 1, 0.1, 0.1) (x - x_goal) + 0.1 u^2] + 100 |x_N - x_goal|^2 with
x = [cart position, pole angle from hanging, their rates], x_goal = [0, pi, 0, 0] (upright);
the batch's starts hang with the pole at 0 +- 0.3 rad, at rest. Cases:

- ``unbounded``: DDP (m_v = 0), the defaults and ``max_iter``;
- ``box15``, ``box8``: the same with the cart force boxed at +-15 N, +-8 N (``u_bounds``);
- ``game``: a maximiser v on the cart force too (force u + v), with -R_v v^2, R_v = 20, in L.

Prints a table per case (members converged, iterations min/median/max, the iterations where
the cost rose and the largest rise, the end error |x_N - x_goal|) and writes
``cartpole_swingup.json`` to ``--out``. For the game a rise is no fault (the maximiser's step
raises J): the count matters only where m_v = 0.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import Tensor

from torch_gtddp import Problem, SolverOptions, solve
from torch_gtddp.core.options import STEP_RULES
from torch_gtddp.models.starts import evenly_spread

CART_MASS, POLE_MASS, POLE_LENGTH, GRAVITY = 1.0, 0.3, 0.5, 9.81
DT, T_F = 0.02, 2.5
STATE_WEIGHTS = (1.0, 1.0, 0.1, 0.1)
R_U, R_V, TERMINAL_WEIGHT = 0.1, 20.0, 100.0
START_SPREAD = 0.6  # the pole 0 +- 0.3 rad from hanging
CASES = ("unbounded", "box15", "box8", "game")


def cartpole_dynamics(x: Tensor, force: Tensor) -> Tensor:
    """dx/dt (4,) of the cart-pole at x = [p, theta, p_dot, theta_dot] (theta = 0 hanging)
    under a horizontal force on the cart (a scalar tensor); the pole's mass sits at its tip."""
    _, theta, _, omega = x
    s, c = torch.sin(theta), torch.cos(theta)
    denominator = CART_MASS + POLE_MASS * s**2
    p_ddot = (force + POLE_MASS * s * (POLE_LENGTH * omega**2 + GRAVITY * c)) / denominator
    theta_ddot = (-force * c - POLE_MASS * POLE_LENGTH * omega**2 * c * s
                  - (CART_MASS + POLE_MASS) * GRAVITY * s) / (POLE_LENGTH * denominator)
    return torch.stack([x[2], omega, p_ddot, theta_ddot])


def cartpole_problem(batch: int = 16, *, game: bool = False, force_bound: float | None = None,
                     num_steps: int | None = None, dtype: torch.dtype = torch.float64) -> Problem:
    """The swing-up of ``batch`` starts (the pole spread over 0 +- 0.3 rad): DDP, or with
    ``game`` a maximiser on the cart force too; ``force_bound`` boxes the minimiser's force
    to +-that; ``num_steps`` shortens the horizon (default 2.5 s / 0.02 s = 125 knots)."""
    goal = torch.tensor([0.0, math.pi, 0.0, 0.0], dtype=dtype)
    weights = torch.tensor(STATE_WEIGHTS, dtype=dtype)

    def dynamics(x, u, v, t):
        return cartpole_dynamics(x, u[0] + (v[0] if game else 0.0))

    def running_cost(x, u, v, t):
        e = x - goal
        adversary = -R_V * (v**2).sum() if game else 0.0
        return (weights * e**2).sum() + R_U * (u**2).sum() + adversary

    def terminal_cost(x):
        return TERMINAL_WEIGHT * ((x - goal) ** 2).sum()

    theta0 = evenly_spread(batch, START_SPREAD, dtype=dtype)
    x0 = torch.stack([torch.zeros_like(theta0), theta0, torch.zeros_like(theta0), torch.zeros_like(theta0)], -1)
    steps = round(T_F / DT) if num_steps is None else num_steps
    bounds = None if force_bound is None else (-force_bound, force_bound)
    return Problem(dynamics, running_cost, terminal_cost, n=4, m_u=1, m_v=1 if game else 0, t_f=steps * DT,
                   dt=DT, x0=x0, u_bounds=bounds)


def case_problem(case: str, batch: int) -> Problem:
    """The problem of one of `CASES`."""
    if case == "unbounded":
        return cartpole_problem(batch)
    if case == "box15":
        return cartpole_problem(batch, force_bound=15.0)
    if case == "box8":
        return cartpole_problem(batch, force_bound=8.0)
    if case == "game":
        return cartpole_problem(batch, game=True)
    raise ValueError(f"--cases: expected some of {', '.join(CASES)}, got {case!r}")


def cost_rises(history: Tensor, iterations: Tensor) -> tuple[Tensor, Tensor]:
    """Per member (B,): how many of its own iterations raised its cost, and the largest rise (0: none)."""
    rise = history[:, 1:] - history[:, :-1]
    taken = torch.arange(rise.shape[1])[None] < iterations[:, None]
    rise = torch.where(taken, rise, torch.zeros_like(rise))
    return (rise > 0).sum(1), rise.clamp_min(0).amax(1) if rise.shape[1] else torch.zeros(rise.shape[0])


def run_case(case: str, batch: int, options: SolverOptions) -> dict:
    """Solve one case and summarise it."""
    problem = case_problem(case, batch)
    tic = time.perf_counter()
    result = solve(problem, options=options)
    wall = time.perf_counter() - tic
    goal = torch.tensor([0.0, math.pi, 0.0, 0.0], dtype=problem.dtype)
    end_error = (result.x[:, -1] - goal).norm(dim=-1)
    rises, largest = cost_rises(result.cost_history, result.iterations)
    iterations = [int(i) for i in result.iterations]
    converged = [s.value == "converged" for s in result.status]
    return {
        "case": case, "B": batch, "converged": sum(converged),
        "iterations": iterations, "status": [s.value for s in result.status],
        "iterations_min": min(iterations), "iterations_median": statistics.median(iterations),
        "iterations_max": max(iterations),
        "rising_iterations": int(rises.sum()), "members_with_a_rise": int((rises > 0).sum()),
        "largest_rise": float(largest.max()),
        "end_error_max": float(end_error.max()), "end_error": end_error.tolist(),
        "cost": result.cost.tolist(), "wall_s": wall,
    }


def print_row(row: dict) -> None:
    print(f"{row['case']:>10} {row['converged']:>3}/{row['B']:<3} "
          f"{row['iterations_min']:>5} {row['iterations_median']:>7g} {row['iterations_max']:>5} "
          f"{row['rising_iterations']:>6} {row['largest_rise']:>10.3g} {row['end_error_max']:>9.2e} "
          f"{row['wall_s']:>7.1f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=16, help="starts (default 16)")
    parser.add_argument("--max-iter", type=int, default=500, help="max_iter (default 500)")
    parser.add_argument("--cases", type=lambda s: tuple(c for c in s.split(",") if c), default=CASES,
                        help=f"comma separated, some of {', '.join(CASES)} (default all)")
    parser.add_argument("--step-rule", choices=STEP_RULES, default=None,
                        help="SolverOptions.step_rule (default: the default, armijo)")
    parser.add_argument("--second-order", action="store_true",
                        help="SolverOptions.second_order: DDP's second-order terms of the dynamics")
    parser.add_argument("--threads", type=int, default=None, help="torch's intra-op threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=Path("out/benchmark"), help="folder for the JSON")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing JSON")
    args = parser.parse_args(argv)
    for case in args.cases:
        if case not in CASES:
            parser.error(f"--cases: expected some of {', '.join(CASES)}, got {case!r}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    path = args.out / "cartpole_swingup.json"
    if path.exists() and not args.overwrite:
        parser.error(f"--out: {path} exists; pass --overwrite to replace it")
    options = SolverOptions(max_iter=args.max_iter, second_order=args.second_order,
                            **({} if args.step_rule is None else {"step_rule": args.step_rule}))
    print(f"cart-pole swing-up, B = {args.batch}, defaults with max_iter = {args.max_iter}, "
          f"step_rule = {options.step_rule}, second_order = {options.second_order}")
    print(f"{'case':>10} {'conv':>7} {'it min':>5} {'median':>7} {'max':>5} {'rises':>6} {'largest':>10} "
          f"{'end err':>9} {'wall s':>7}")
    rows = []
    for case in args.cases:
        row = run_case(case, args.batch, options)
        print_row(row)
        rows.append(row)
    args.out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"options": repr(options), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
