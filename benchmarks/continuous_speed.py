"""Continuous against discrete GT-DDP per iteration on the pendulum, and the continuous answer's accuracy.

    python benchmarks/continuous_speed.py [--sizes 1,16] [--repeats 3] [--rtols 1e-8,1e-7,1e-6]
        [--ode-solvers dopri5,exponential] [--flip] [--threads 1] [--out DIR] [--overwrite]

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

With ``--ode-solvers`` naming more than dopri5 (e.g. ``dopri5,exponential``), 1. also times
the continuous method with each further backward integrator (``ode_solver``), and 2. gives
their accuracy rows too. Each continuous integrator also gets its backward / forward split:
the CPU time of one backward pass and one forward pass along the pendulum's first iterate
(best of ``--repeats``), with the forward pass dopri5 in every case.

``--flip`` adds the reduced quadrotor flip (tests/test_quadrotor_flip.py: dt = 0.02,
t_f = 1.5, the registry's continuous settings, rtol 1e-3; B = 1), ``--flip-iterations``
iterations: discrete against continuous with the registry's rosenbrock23 and with each
``--ode-solvers`` entry beyond dopri5, and the same split along its hover start.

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
from torch_gtddp.continuous.method import ContinuousMethod
from torch_gtddp.core.trajectory import Trajectory
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem
from torch_gtddp.models.registry import PROBLEMS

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


def timings(problem, repeats: int, variants: dict[str, SolverOptions] | None = None) -> dict:
    """Discrete and continuous solves, alternately: per-iteration seconds and the last results.

    ``variants``: the solves by name, "discrete" and "continuous" among them (default: the
    default options of each method). Further names (``continuous_exponential``) get their
    own ``<name>_s``, ``<name>_cpu_s``, ratios to "discrete" and counts.

    Wall time (`SolveResult.wall_time_s`) and this process's CPU time: with one thread on
    a shared machine the CPU time is the steadier of the two (another job's share of the
    cores does not count in it).
    """
    if variants is None:
        variants = {method: SolverOptions(method=method) for method in ("discrete", "continuous")}
    times = {name: [] for name in variants}
    cpu = {name: [] for name in variants}
    last = {}
    for _ in range(repeats):
        for name, options in variants.items():
            started = time.process_time()
            result = solve(problem, options=options)
            cpu[name].append((time.process_time() - started) / int(result.iterations.max()))
            times[name].append(_per_iteration(result))
            last[name] = result
    continuous = last["continuous"]
    report = {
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
    for name in variants:
        if name in ("discrete", "continuous"):
            continue
        result = last[name]
        report.update({
            f"{name}_cpu_s": min(cpu[name]),
            f"{name}_s": min(times[name]),
            f"{name}_median_s": statistics.median(times[name]),
            f"ratio_cpu_{name}": min(cpu[name]) / min(cpu["discrete"]),
            f"ratio_best_{name}": min(times[name]) / min(times["discrete"]),
            f"nfe_backward_{name}": _mean(result.stats.get("nfe_backward", [0])),
            f"nfe_forward_{name}": _mean(result.stats.get("nfe_forward", [0])),
            f"J_{name}": result.cost.tolist(),
        })
    return report


def pass_split(problem, nominal: Trajectory, options: SolverOptions, repeats: int) -> dict:
    """CPU seconds of one backward pass and one forward pass (gamma = 1) along ``nominal``,
    each the best of ``repeats``, and the backward pass's stats. Under adaptive
    regularisation the backward pass has the damping a solve starts with (``mu_init``)."""
    damping = None
    if options.regularization == "adaptive" and options.mu_init > 0:
        mu = torch.full((nominal.x.shape[0],), options.mu_init, dtype=nominal.x.dtype)
        damping = (mu, torch.zeros_like(mu))
    backward_s, forward_s = [], []
    for _ in range(repeats):
        started = time.process_time()
        policy = ContinuousMethod.backward(problem, nominal, problem.params, options, damping)
        backward_s.append(time.process_time() - started)
        started = time.process_time()
        ContinuousMethod.forward(problem, nominal, policy, problem.params, options)
        forward_s.append(time.process_time() - started)
    stats = {k: v for k, v in policy.stats.items() if k != "nfe_forward"}
    return {"backward_cpu_s": min(backward_s), "forward_cpu_s": min(forward_s),
            "nfe_forward": policy.stats["nfe_forward"] / repeats, **stats}


def splits(problem, nominal: Trajectory, variants: dict[str, SolverOptions], repeats: int) -> dict:
    """`pass_split` for each continuous variant."""
    return {name: pass_split(problem, nominal, options, repeats) for name, options in variants.items()
            if options.method == "continuous"}


def first_iterate(problem) -> Trajectory:
    """The nominal after one default continuous iteration: coefficients that vary, unlike the start's."""
    result = solve(problem, options=SolverOptions(method="continuous", max_iter=1))
    return Trajectory(result.x, result.u, result.v)


def flip_report(ode_solvers: list[str], iterations: int, repeats: int) -> dict:
    """The reduced flip, B = 1: per-iteration times of discrete and continuous solves, the
    continuous J after ``iterations``, and the backward / forward split at the hover start."""
    problem = quadrotor_flip_problem(dt=0.02, t_f=1.5)
    spec = PROBLEMS["quadrotor"]
    settings = dict(rtol=1e-3, max_iter=iterations)
    variants = {"discrete": spec.solver_options("discrete", {"dt": problem.dt}, max_iter=iterations),
                "continuous": spec.solver_options("continuous", {"dt": problem.dt}, **settings)}
    for solver in ode_solvers:
        if solver != "dopri5":
            variants[f"continuous_{solver}"] = spec.solver_options("continuous", {"dt": problem.dt}, ode_solver=solver,
                                                                   **settings)
    report = {"speed": timings(problem, repeats, variants)}
    nominal, _ = ContinuousMethod.initial(problem, variants["continuous"])
    report["split"] = splits(problem, nominal, variants, repeats)
    report["ode_solver_continuous"] = variants["continuous"].ode_solver
    return report


def accuracy(
    problem, rtols: list[float], today: list[float] | None, ode_solvers: tuple[str, ...] = ("dopri5",)
) -> dict:
    """J and K_u at each rtol and backward integrator against the tight dopri5 solve, and J
    against today's default."""
    tight = solve(problem, options=SolverOptions(method="continuous", **TIGHT))
    J_tight, K_tight = tight.cost, tight.K_u
    rows = []
    for ode_solver, rtol in [(solver, rtol) for solver in ode_solvers for rtol in rtols]:
        result = solve(problem, options=SolverOptions(method="continuous", rtol=rtol, atol=rtol / 100,
                                                      ode_solver=ode_solver))
        row = {
            "ode_solver": ode_solver,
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
    parser.add_argument("--ode-solvers", type=lambda s: s.split(","), default=["dopri5"],
                        help="backward integrators of the continuous method to time (dopri5 always)")
    parser.add_argument("--flip", action="store_true", help="also the reduced quadrotor flip, B = 1")
    parser.add_argument("--flip-iterations", type=int, default=3)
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
    solvers = ["dopri5"] + [solver for solver in args.ode_solvers if solver != "dopri5"]
    for B in args.sizes:
        problem = pendulum_problem(dt=0.01, batch=B, spread=0.5)
        variants = {"discrete": SolverOptions(method="discrete"), "continuous": SolverOptions(method="continuous")}
        variants.update({f"continuous_{solver}": SolverOptions(method="continuous", ode_solver=solver)
                         for solver in solvers[1:]})
        speed = timings(problem, args.repeats, variants)
        entry = {"speed": speed, "accuracy": accuracy(problem, args.rtols, TODAY.get(B), tuple(solvers))}
        if len(solvers) > 1:
            entry["split"] = splits(problem, first_iterate(problem), variants, args.repeats)
        report["sizes"][B] = entry
    if args.flip:
        report["flip"] = flip_report(solvers, args.flip_iterations, args.repeats)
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
    _print_variants(report, solvers)
    print(f"\ncontinuous accuracy against dopri5 at rtol {TIGHT['rtol']:g}, atol {TIGHT['atol']:g} "
          "(max over members)")
    print("| B | backward | rtol | per iteration | nfe b / f | J rel. vs tight | K_u rel. vs tight | J rel. vs today |")
    print("|---|---|---|---|---|---|---|---|")
    for B, entry in report["sizes"].items():
        for row in entry["accuracy"]["rows"]:
            today = "n/a" if row["J_vs_today_rel"] is None else f"{row['J_vs_today_rel']:.1e}"
            print(f"| {B} | {row['ode_solver']} | {row['rtol']:g} | {1e3 * row['per_iteration_s']:.1f} ms "
                  f"| {row['nfe_backward']:.0f} / {row['nfe_forward']:.0f} "
                  f"| {row['J_vs_tight_rel']:.1e} | {row['K_u_vs_tight_rel']:.1e} | {today} |")
    print(f"\nload average after: {report['load_after']}")
    if path is not None:
        timing.write_json(path, report)
        print(f"wrote {path}")
    return 0


def _print_variants(report: dict, solvers: list[str]) -> None:
    """The per-iteration CPU times of every variant against discrete, and the pass splits."""
    cases = [(f"pendulum B = {B}", entry) for B, entry in report["sizes"].items()]
    if "flip" in report:
        cases.append(("reduced flip B = 1", report["flip"]))
    if len(solvers) == 1 and "flip" not in report:
        return
    print("\nCPU time per iteration (best of the repeats), against the discrete method on the same grid")
    print("| case | variant | per iteration | ratio to discrete | iterations |")
    print("|---|---|---|---|---|")
    for case, entry in cases:
        s = entry["speed"]
        for name in s["iterations"]:
            cpu = s[f"{name}_cpu_s"]
            print(f"| {case} | {name} | {1e3 * cpu:.1f} ms | {cpu / s['discrete_cpu_s']:.2f} "
                  f"| {s['iterations'][name]} |")
    print("\none backward and one forward pass (CPU, best of the repeats; the forward pass integrates by dopri5, "
          "or rosenbrock23 where that is the ode_solver)")
    print("| case | variant | backward | forward | nfe backward | backward intervals | error estimate |")
    print("|---|---|---|---|---|---|---|")
    for case, entry in cases:
        for name, split in entry.get("split", {}).items():
            intervals = split.get("backward_intervals", "")
            estimate = f"{split['backward_error_estimate']:.2g}" if "backward_error_estimate" in split else ""
            print(f"| {case} | {name} | {1e3 * split['backward_cpu_s']:.1f} ms | {1e3 * split['forward_cpu_s']:.1f} ms "
                  f"| {split['nfe_backward']} | {intervals} | {estimate} |")


if __name__ == "__main__":
    raise SystemExit(main())
