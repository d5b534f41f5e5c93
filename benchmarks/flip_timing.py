"""Discrete GT-DDP on the quadrotor flip as the batch grows, its Jacobians by autodiff and in closed form.

    python benchmarks/flip_timing.py [--quick] [--out out/benchmark] [--overwrite]
        [--device cpu|cuda] [--dtype float64|float32] [--threads T] [--max-case-s S] [--compile]
        [--quadrotor-jacobians autodiff,analytic] [--quadrotor-sizes 1,16,256] [--quadrotor-max-iter I]

Suite (each case: warm-up, then timed solves; see `timing`):

- ``quadrotor_gtddp_<jacobians>``: the quadrotor flip game at B = 1, 16, 256 (quick: 1, 16)
  with the library's defaults and a capped ``max_iter`` (default 10: a timing case, not a
  converged solve), with the dynamics' Jacobians by torch.func (``autodiff``) and in closed
  form (``analytic``, `torch_gtddp.models.quadrotor_jacobians`, attached to the model for the
  run if the model does not supply them itself). "per iter" there is the median of the
  solver's own per-iteration times (``SolveResult.stats["iteration_time_s"]``), without the
  initial rollout and the final backward passes that a solve adds.

Prints a table per suite and the aim it measures, and writes ``flip_timing.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import sys

import timing

from torch_gtddp import SolverOptions
from torch_gtddp.models.registry import PROBLEMS

DT = 0.01


def _flip_problem(flip, jacobians: str, **kwargs):
    """The flip problem with the dynamics' Jacobians by torch.func ("autodiff") or in closed
    form ("analytic"). Where `QuadrotorDynamics` supplies no ``jacobians`` of its own, the closed
    form of `torch_gtddp.models.quadrotor_jacobians` is attached to this problem's model."""
    from torch_gtddp.models.quadrotor_jacobians import quadrotor_jacobians

    problem = flip.quadrotor_flip_problem(**kwargs)
    model = problem.dynamics
    if jacobians == "analytic" and not callable(getattr(model, "jacobians", None)):
        model.jacobians = functools.partial(quadrotor_jacobians, model)
    elif jacobians == "autodiff" and callable(getattr(model, "jacobians", None)):
        # A plain function of the same model has no ``jacobians``: torch.func differentiates it.
        problem = dataclasses.replace(problem, dynamics=lambda x, u, v, t: model(x, u, v, t))
    elif jacobians not in ("analytic", "autodiff"):
        raise ValueError(f"--quadrotor-jacobians: expected 'autodiff' or 'analytic', got {jacobians!r}")
    return problem


def evaluate_aims(record: dict) -> list[dict]:
    """The project's target for the flip, checked against this run's numbers."""
    c = timing.find_case(record, "quadrotor_gtddp_analytic", 1)
    return [timing.aim("a flip iteration at B = 1 <= 50 ms (analytic Jacobians, median iteration)",
                       c and c["iteration_time_median_s"], lambda v: v <= 0.05)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    timing.add_arguments(parser, "flip_timing.json", "quadrotor B = 1, 16")
    timing.add_compile_arguments(parser)
    parser.add_argument("--gamma", type=float, default=0.8,
                        help="step multiplier where the registry's quadrotor defaults give none")
    parser.add_argument("--quadrotor-jacobians", type=lambda s: tuple(r for r in s.split(",") if r),
                        default=("autodiff", "analytic"),
                        help="the flip's dynamics Jacobians, comma separated: autodiff (torch.func), analytic")
    parser.add_argument("--quadrotor-sizes", type=lambda s: tuple(int(b) for b in s.split(",")),
                        help="quadrotor batch sizes, comma separated (default 1,16,256; quick 1,16)")
    parser.add_argument("--quadrotor-max-iter", type=int, default=10, help="quadrotor timing solves' max_iter")
    args = parser.parse_args(argv)
    timing.apply_defaults(args)

    record = timing.Record.open(args, "flip_timing.json", argv)
    if record is None:
        return 2
    factory = dict(dtype=args.torch_dtype, device=args.torch_device)
    try:
        flip = importlib.import_module("torch_gtddp.models.quadrotor_flip")
        defaults = PROBLEMS["quadrotor"].defaults
        gamma = defaults.get("gamma", args.gamma)
        options = SolverOptions(max_iter=args.quadrotor_max_iter, gamma=gamma, compile=args.compile,
                                compile_chunk=args.compile_chunk,
                                step_rule=defaults.get("step_rule", "fixed"),
                                regularization=defaults.get("regularization", "remark2"))
        sizes = args.quadrotor_sizes or ((1, 16) if args.quick else (1, 16, 256))
        for jacobians in args.quadrotor_jacobians:
            runner = timing.solve_runner(lambda B, j=jacobians: _flip_problem(flip, j, dt=DT, batch=B, **factory),
                                         options)
            timing.run_suite(f"quadrotor_gtddp_{jacobians}", sizes, runner, args, record.data, record.save,
                             {"problem": "quadrotor flip game (n = 16, m_u = m_v = 4), dt = 0.01, library defaults",
                              "method": "discrete", "gamma": gamma, "max_iter": args.quadrotor_max_iter,
                              "compile": args.compile, "compile_chunk": args.compile_chunk,
                              "step_rule": options.step_rule,
                              "regularization": options.regularization, "jacobians": jacobians,
                              "note": f"timing case: max_iter capped at {args.quadrotor_max_iter}, not a converged "
                                      "solve; 'iter (median)' is the solver's own median iteration time"})
    except ImportError as error:
        record.note(f"torch_gtddp.models.quadrotor_flip not importable ({error}): quadrotor not benchmarked")

    for name, suite in record.data["suites"].items():
        timing.print_suite(name, suite)
    record.data["aims"] = evaluate_aims(record.data)
    timing.print_aims(record.data["aims"])
    record.finish()
    return 0


if __name__ == "__main__":
    sys.exit(main())
