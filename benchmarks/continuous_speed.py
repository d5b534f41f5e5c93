"""Continuous against discrete GT-DDP per iteration on the pendulum, and the continuous answer's accuracy.

    python benchmarks/continuous_speed.py [--sizes 1,16] [--repeats 3] [--rtols 1e-8,1e-7,1e-6]
        [--threads 1] [--out DIR] [--overwrite]

For the paper's pendulum game at dt = 0.01 (B members spread over pi +- 0.25; B = 1: pi):

1. Time per iteration (``wall_time_s / iterations``) of `solve` with the default options,
   ``method="discrete"`` and ``method="continuous"``, run alternately ``--repeats`` times
   (the machine's load changes; alternating keeps the ratio fair): best and median, and
   their ratio; and the best process CPU time per iteration, steadier on a shared machine.
   Right-hand-side evaluations per iteration of the continuous method
   (``stats["nfe_backward"]``, ``["nfe_forward"]``).
2. The continuous answer at each ``--rtols`` (atol = rtol / 100, the default's ratio)
   against a tight solve (rtol 1e-10, atol 1e-12): J relative to the tight J, the feedback
   gains K_u at the grid times relative to the tight gains' largest entry, and J against
   `TODAY`, the default options' J with one torchdiffeq dopri5 call per grid interval and
   the term-by-term value rates (commits 973a964 to 5ab86ab).

Prints a table and the load average before and after; ``--out`` also writes
continuous_speed.json there (an existing one is kept unless ``--overwrite``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import timing
import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.models.pendulum import pendulum_problem

# J of each member at the default options (rtol 1e-8, atol 1e-10), commits 973a964 to 5ab86ab.
TODAY = {
    1: [3.828979143547887],
    16: [
        3.2929473871543946, 3.3620357037641737, 3.431843627185555, 3.5023783712045042,
        3.573647290521415, 3.6456578668651005, 3.71841769538857, 3.7919344713740215,
        3.8662159772794458, 3.941270070150716, 4.017104669425034, 4.093727745144284,
        4.1711473065991065, 4.249371391413988, 4.32840805509089, 4.4082653610187075,
    ],
}
TIGHT = dict(rtol=1e-10, atol=1e-12)


def _per_iteration(result) -> float:
    return result.wall_time_s / int(result.iterations.max())


def _mean(values) -> float:
    return sum(values) / len(values)


def timings(problem, repeats: int) -> dict:
    """Discrete and continuous solves, alternately: per-iteration seconds and the last results.

    Wall time (`SolveResult.wall_time_s`) and this process's CPU time: with one thread on
    a shared machine the CPU time is the steadier of the two (another job's share of the
    cores does not count in it).
    """
    times = {"discrete": [], "continuous": []}
    cpu = {"discrete": [], "continuous": []}
    last = {}
    for _ in range(repeats):
        for method in times:
            started = time.process_time()
            result = solve(problem, options=SolverOptions(method=method))
            cpu[method].append((time.process_time() - started) / int(result.iterations.max()))
            times[method].append(_per_iteration(result))
            last[method] = result
    continuous = last["continuous"]
    return {
        "discrete_cpu_s": min(cpu["discrete"]),
        "continuous_cpu_s": min(cpu["continuous"]),
        "ratio_cpu": min(cpu["continuous"]) / min(cpu["discrete"]),
        "discrete_s": min(times["discrete"]),
        "continuous_s": min(times["continuous"]),
        "discrete_median_s": statistics.median(times["discrete"]),
        "continuous_median_s": statistics.median(times["continuous"]),
        "ratio_best": min(times["continuous"]) / min(times["discrete"]),
        "ratio_median": statistics.median(times["continuous"]) / statistics.median(times["discrete"]),
        "iterations": {m: int(r.iterations.max()) for m, r in last.items()},
        "nfe_backward": _mean(continuous.stats["nfe_backward"]),
        "nfe_forward": _mean(continuous.stats["nfe_forward"]),
        "J_continuous": continuous.cost.tolist(),
    }


def accuracy(problem, rtols: list[float], today: list[float] | None) -> dict:
    """J and K_u at each rtol against the tight solve, and J against today's default."""
    tight = solve(problem, options=SolverOptions(method="continuous", **TIGHT))
    J_tight, K_tight = tight.cost, tight.K_u
    rows = []
    for rtol in rtols:
        result = solve(problem, options=SolverOptions(method="continuous", rtol=rtol, atol=rtol / 100))
        row = {
            "rtol": rtol,
            "per_iteration_s": _per_iteration(result),
            "iterations": int(result.iterations.max()),
            "nfe_backward": _mean(result.stats["nfe_backward"]),
            "nfe_forward": _mean(result.stats["nfe_forward"]),
            "J_vs_tight_rel": float(((result.cost - J_tight) / J_tight).abs().max()),
            "K_u_vs_tight_rel": float((result.K_u - K_tight).abs().max() / K_tight.abs().max()),
            "J_vs_today_rel": None,
        }
        if today is not None:
            J_today = torch.tensor(today, dtype=result.cost.dtype)
            row["J_vs_today_rel"] = float(((result.cost - J_today) / J_today).abs().max())
        rows.append(row)
    return {"J_tight": J_tight.tolist(), "rows": rows}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=lambda s: [int(b) for b in s.split(",")], default=[1, 16])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rtols", type=lambda s: [float(r) for r in s.split(",")], default=[1e-8, 1e-7, 1e-6])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (and OMP_NUM_THREADS)")
    parser.add_argument("--out", default=None, help="folder for continuous_speed.json")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing continuous_speed.json")
    args = parser.parse_args()
    path = None if args.out is None else timing.output_path(args.out, "continuous_speed.json", args.overwrite)
    if args.out is not None and path is None:
        return 2
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    torch.set_num_threads(args.threads)

    report = {"load_before": timing.load_average(), "sizes": {}}
    print(f"load average before: {report['load_before']}")
    solve(pendulum_problem(dt=0.01), options=SolverOptions(method="continuous", max_iter=1))  # warm up
    for B in args.sizes:
        problem = pendulum_problem(dt=0.01, batch=B, spread=0.5)
        speed = timings(problem, args.repeats)
        report["sizes"][B] = {"speed": speed, "accuracy": accuracy(problem, args.rtols, TODAY.get(B))}
    report["load_after"] = timing.load_average()

    print("\npendulum dt = 0.01, default options, time per iteration (best / median of "
          f"{args.repeats}, alternating)")
    print("| B | discrete | continuous | ratio best | ratio median | CPU d / c | ratio CPU | iterations d/c "
          "| nfe backward | nfe forward |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for B, entry in report["sizes"].items():
        s = entry["speed"]
        print(f"| {B} | {1e3 * s['discrete_s']:.1f} / {1e3 * s['discrete_median_s']:.1f} ms "
              f"| {1e3 * s['continuous_s']:.1f} / {1e3 * s['continuous_median_s']:.1f} ms "
              f"| {s['ratio_best']:.2f} | {s['ratio_median']:.2f} "
              f"| {1e3 * s['discrete_cpu_s']:.1f} / {1e3 * s['continuous_cpu_s']:.1f} ms | {s['ratio_cpu']:.2f} "
              f"| {s['iterations']['discrete']} / {s['iterations']['continuous']} "
              f"| {s['nfe_backward']:.0f} | {s['nfe_forward']:.0f} |")
    print(f"\ncontinuous accuracy against rtol {TIGHT['rtol']:g}, atol {TIGHT['atol']:g} (max over members)")
    print("| B | rtol | per iteration | nfe b / f | J rel. vs tight | K_u rel. vs tight | J rel. vs today |")
    print("|---|---|---|---|---|---|---|")
    for B, entry in report["sizes"].items():
        for row in entry["accuracy"]["rows"]:
            today = "n/a" if row["J_vs_today_rel"] is None else f"{row['J_vs_today_rel']:.1e}"
            print(f"| {B} | {row['rtol']:g} | {1e3 * row['per_iteration_s']:.1f} ms "
                  f"| {row['nfe_backward']:.0f} / {row['nfe_forward']:.0f} "
                  f"| {row['J_vs_tight_rel']:.1e} | {row['K_u_vs_tight_rel']:.1e} | {today} |")
    print(f"\nload average after: {report['load_after']}")
    if path is not None:
        timing.write_json(path, report)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
