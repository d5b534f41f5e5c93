"""GT-DDP on the paper's pendulum game as the batch grows: time and memory per problem, discrete and continuous.

    python benchmarks/batch_scaling.py [--quick] [--out out/benchmark] [--overwrite]
        [--device cpu|cuda] [--dtype float64|float32] [--threads T] [--max-case-s S]
        [--skip gtddp_discrete,gtddp_continuous] [--compile] [--rules before,paper,fast]
        [--tol-expected TOL] [--sizes 1,16,...] [--continuous-max-iter I]

Suites (each case: warm-up, then timed solves; see `timing`):

- ``gtddp_discrete_<rule>``: discrete GT-DDP on the paper's pendulum game, dt = 0.01, members
  spread over theta0 = pi +- 0.25 (`pendulum_problem`'s default; B = 1 is theta0 = pi),
  B = 1, 16, 256, 1024, 4096, 16384, under each rule of ``--rules`` (`pendulum_rules`).
- ``gtddp_continuous``: the same with ``method="continuous"``, if the library has it, at a
  capped ``max_iter`` (default 10: a timing case; quick mode B = 1, 16 only).

Prints a table per suite and the aims it measures, and writes ``batch_scaling.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import sys

import pendulum_rules
import timing
from pendulum_rules import DT, FULL_SIZES, QUICK_SIZES, rule_options, rule_problem

from torch_gtddp import SolverOptions
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.solver.methods import METHODS


def evaluate_aims(record: dict) -> list[dict]:
    """The project's targets for the pendulum game, checked against this run's numbers."""
    c = timing.find_case(record, "gtddp_discrete_fast", 1024)
    aims = [timing.aim("GT-DDP at B = 1024 <= 0.3 ms per problem (fast rule)", c and c["per_problem_s"],
                       lambda v: v <= 0.3e-3)]
    c = timing.find_case(record, "gtddp_discrete_fast", 1)
    aims.append(timing.aim("the pendulum game at B = 1 <= 50 ms (fast rule)", c and c["wall_s"], lambda v: v <= 0.05))
    return aims


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    timing.add_arguments(parser, "batch_scaling.json", "B = 1, 16, 256; continuous B = 1, 16")
    pendulum_rules.add_arguments(parser)
    timing.add_compile_arguments(parser)
    parser.add_argument("--continuous-max-iter", type=int, default=10,
                        help="continuous method's max_iter: a timing case by default (one B = 1 solve of 100 "
                             "iterations takes minutes here)")
    parser.add_argument("--skip", default="", help="suites to leave out, comma separated: "
                        "gtddp_discrete,gtddp_continuous (each with all its rules)")
    args = parser.parse_args(argv)
    timing.apply_defaults(args)
    q = args.quick
    args.sizes = args.sizes or (QUICK_SIZES if q else FULL_SIZES)
    skip = {s for s in args.skip.split(",") if s}

    record = timing.Record.open(args, "batch_scaling.json", argv)
    if record is None:
        return 2
    factory = dict(dtype=args.torch_dtype, device=args.torch_device)
    for rule in args.rules:
        rule_options(rule, args)  # a misspelled rule fails before any timing

    if "gtddp_discrete" not in skip:
        for rule in args.rules:
            options = SolverOptions(max_iter=args.max_iter, compile=args.compile, compile_chunk=args.compile_chunk,
                                    **rule_options(rule, args))
            runner = timing.solve_runner(
                lambda B, r=rule: rule_problem(r, pendulum_problem(dt=DT, batch=B, **factory)), options)
            timing.run_suite(f"gtddp_discrete_{rule}", args.sizes, runner, args, record.data, record.save,
                             {"problem": "pendulum game, dt = 0.01, theta0 spread over pi +- 0.25",
                              "method": "discrete", "rule": rule, "gamma": options.gamma,
                              "step_rule": options.step_rule, "tol_expected": options.tol_expected,
                              "max_iter": args.max_iter, "compile": args.compile,
                              "compile_chunk": args.compile_chunk})

    if "gtddp_continuous" not in skip:
        if "continuous" in METHODS:
            options = SolverOptions(method="continuous", max_iter=args.continuous_max_iter, gamma=args.gamma)
            sizes = tuple(b for b in args.sizes if b <= 16) if q else args.sizes
            runner = timing.solve_runner(lambda B: pendulum_problem(dt=DT, batch=B, adversary=True, **factory),
                                         options)
            timing.run_suite("gtddp_continuous", sizes, runner, args, record.data, record.save,
                             {"problem": "pendulum game, dt = 0.01 grid", "method": "continuous (dopri5)",
                              "gamma": args.gamma, "max_iter": args.continuous_max_iter,
                              "rtol": options.rtol, "atol": options.atol,
                              "note": f"timing case: max_iter {args.continuous_max_iter}, not necessarily converged"})
        else:
            record.note("torch_gtddp.solver.methods.METHODS has no 'continuous': continuous GT-DDP not benchmarked")

    for name, suite in record.data["suites"].items():
        timing.print_suite(name, suite)
    record.data["aims"] = evaluate_aims(record.data)
    timing.print_aims(record.data["aims"])
    record.finish()
    return 0


if __name__ == "__main__":
    sys.exit(main())
