"""Continuous against discrete GT-DDP per iteration on the quadrotor flip (the aim: under 3x).

    python benchmarks/flip_iteration.py [--iterations 8] [--dt 0.01] [--batch 1] [--threads 1] [--out DIR] [--overwrite]

Both methods solve the flip from hover with the registry's settings for the quadrotor
(`torch_gtddp.models.registry.PROBLEMS["quadrotor"]`: backtracking, adaptive regularisation,
and for the continuous method rosenbrock23 at rtol 1e-4 with its `method_defaults`), at
B = 1 (``--batch B``: B starts spread as the registry spreads them, 0.5), for
``--iterations`` iterations each. Prints each method's seconds per iteration
(all, and the median after the first two, where the continuous method's mu still climbs),
the worst member's distance from the loop's goal (pitch 2 pi, the origin), their ratio,
the continuous method's right-hand-side evaluations per iteration, and the load average
before and after; ``--out`` also writes flip_iteration.json there (an existing one is kept
unless ``--overwrite``).
"""

from __future__ import annotations

import argparse
import collections
import math
import statistics
from pathlib import Path

import timing
import torch

from torch_gtddp import solve
from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem
from torch_gtddp.models.registry import PROBLEMS


def _span(values: torch.Tensor) -> str:
    low, high = float(values.min()), float(values.max())
    return f"{low:.4e}" if low == high else f"{low:.4e} to {high:.4e}"


def _statuses(status: list) -> str:
    counts = collections.Counter(s.value for s in status)
    return ", ".join(f"{name} x{count}" if len(status) > 1 else name for name, count in counts.items())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--dt", type=float, default=0.01)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing flip_iteration.json")
    args = parser.parse_args(argv)
    path = None if args.out is None else timing.output_path(args.out, "flip_iteration.json", args.overwrite)
    if args.out is not None and path is None:
        return 2
    torch.set_num_threads(args.threads)
    spread = PROBLEMS["quadrotor"].defaults["spread"]
    problem = quadrotor_flip_problem(dt=args.dt, batch=args.batch, spread=spread)
    figures = {"load_before": timing.load_average(), "dt": args.dt, "iterations": args.iterations, "batch": args.batch,
               "threads": args.threads}
    for method in ("discrete", "continuous"):
        options = PROBLEMS["quadrotor"].solver_options(method, {"dt": args.dt}, max_iter=args.iterations)
        result = solve(problem, options=options)
        times = result.stats["iteration_time_s"]
        steady = times[2:] or times
        figures[method] = {
            "iteration_s": times,
            "median_after_two_s": statistics.median(steady),
            "cost": result.cost.tolist(),
            # The loop's goal: pitch 2 pi, back over the origin (`quadrotor_flip`'s Q_f).
            "worst_pitch_error_rad": float((result.x[:, -1, 4] - 2 * math.pi).abs().max()),
            "worst_position_error_m": float(result.x[:, -1, :3].norm(dim=-1).max()),
            "status": [status.value for status in result.status],
            "nfe_per_iteration": [b + f for b, f in zip(result.stats.get("nfe_backward", []),
                                                        result.stats.get("nfe_forward", []))],
        }
        print(f"{method:<10}: {len(times)} iterations, median {figures[method]['median_after_two_s']:.3f} s "
              f"after the first two (all: {', '.join(f'{t:.2f}' for t in times)}); J = {_span(result.cost)}, "
              f"{_statuses(result.status)}; worst |pitch - 2 pi| {figures[method]['worst_pitch_error_rad']:.3f} rad, "
              f"worst position error {figures[method]['worst_position_error_m'] * 1e3:.0f} mm", flush=True)
    ratio = figures["continuous"]["median_after_two_s"] / figures["discrete"]["median_after_two_s"]
    figures["ratio"], figures["load_after"] = ratio, timing.load_average()
    print(f"continuous / discrete per iteration: {ratio:.1f}x (aim: under 3x); right-hand-side evaluations per "
          f"continuous iteration: {figures['continuous']['nfe_per_iteration']}")
    print(f"load average before {figures['load_before']}, after {figures['load_after']}")
    if path is not None:
        timing.write_json(path, figures)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
