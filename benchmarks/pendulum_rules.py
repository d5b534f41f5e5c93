"""The pendulum benchmarks' grid and step rules (before, paper, fast): their flags, options and problems.

Our solver runs the pendulum under each rule of ``--rules``, side by side: ``before``, the
paper's fixed gamma = 0.8 with the tol_cost / tol_control stop and every derivative by
torch.func (none of the models' own); ``paper``, the same steps with the models'
own derivatives (``PendulumDynamics.jacobians``, the quadratic costs' ``expansion``); and
``fast``, backtracking from gamma = 1 with the expected-change stop (``tol_expected``,
default 1e-10) and the models' own derivatives. Default: before,fast.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Callable

DT = 0.01
FULL_SIZES = (1, 16, 256, 1024, 4096, 16384)
QUICK_SIZES = (1, 16, 256)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of the pendulum's solves: batch sizes, max_iter, and the rules with their settings."""
    parser.add_argument("--sizes", type=lambda s: tuple(int(b) for b in s.split(",")),
                        help="pendulum batch sizes, comma separated (default: 1,16,256,1024,4096,16384; "
                             "quick 1,16,256)")
    parser.add_argument("--max-iter", type=int, default=100, help="pendulum solves' max_iter (ours and mpc's)")
    parser.add_argument("--gamma", type=float, default=0.8, help="the paper rule's step multiplier (the paper's 0.8)")
    parser.add_argument("--rules", type=lambda s: tuple(r for r in s.split(",") if r), default=("before", "fast"),
                        help="how our solver runs the pendulum, comma separated: before (the paper's fixed gamma, "
                             "every derivative by torch.func, none of the models' own), paper (fixed gamma, "
                             "the models' own derivatives), fast (backtracking from gamma = 1 with the "
                             "expected-change stop, the models' own derivatives); default before,fast")
    parser.add_argument("--tol-expected", type=float, default=1e-10, help="the fast rule's tol_expected")
    parser.add_argument("--kernel", choices=("auto", "numba", "torch"), default="auto",
                        help="our backward recursion (SolverOptions.kernel): auto (the numba kernel on the CPU), "
                             "numba or torch")


def rule_options(rule: str, args) -> dict:
    """`SolverOptions` fields of a step rule of ``--rules``."""
    if rule in ("before", "paper"):  # the paper's fixed gamma, stopping on tol_cost and tol_control
        return dict(step_rule="fixed", gamma=args.gamma, tol_expected=0.0, kernel=args.kernel)
    if rule == "fast":  # full steps where the local model agrees, stopping when it predicts no change
        return dict(step_rule="backtracking", gamma=1.0, tol_expected=args.tol_expected, kernel=args.kernel)
    raise ValueError(f"--rules: expected 'before', 'paper' or 'fast', got {rule!r}")


def _autodiff(fn: Callable) -> Callable:
    """``fn`` without the derivatives it supplies: torch.func differentiates it."""
    return lambda *args: fn(*args)


def rule_problem(rule: str, problem):
    """``problem`` as a rule runs it: "before" with every derivative by torch.func, none of
    the models' own; the other rules as it comes."""
    if rule != "before":
        return problem
    return dataclasses.replace(problem, dynamics=_autodiff(problem.dynamics),
                               running_cost=_autodiff(problem.running_cost),
                               terminal_cost=_autodiff(problem.terminal_cost))
