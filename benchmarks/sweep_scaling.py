"""Sweeps against one batched solve: 10^5 pendulum GT-DDP draws, local and on a local Ray of 1 and 2 workers.

    python benchmarks/sweep_scaling.py [--draws 100000] [--chunk 4096] [--workers 1,2] [--skip-ray]
        [--out out/benchmark] [--overwrite]

The sweep: the paper's pendulum game (R_v = 1, dt = 0.01, discrete GT-DDP, the registry's
settings) from ``--draws`` starts theta0 = pi + N(0, 0.2^2), recording cost, iterations and
convergence. Cases, each timed once (one torch thread per chunk, as a sweep runs them):

- ``one solve``: all draws as the members of one `solve` call (the reference);
- ``local``: `run_sweep` into a fresh folder, chunks of ``--chunk`` points, in this process;
- ``ray, W workers``: the same on a local Ray of W CPUs; Ray's start-up (``ray.init``) is
  timed apart and not counted in the sweep's time; the table is compared with the local one.

Prints the table and the aims, and writes ``sweep_scaling.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import timing
import torch

from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.models.registry import PROBLEMS
from torch_gtddp.solver.solve import solve
from torch_gtddp.sweeps import run_sweep, spec_from_dict
from torch_gtddp.sweeps.backends import start_ray


def sweep_spec(draws: int, chunk: int):
    return spec_from_dict({
        "name": "pendulum draws", "task": "problem", "problem": "pendulum", "draws": draws, "seed": 0,
        "chunk": chunk, "axes": {"dx0_0": {"random": "normal", "mean": 0.0, "std": 0.2}},
        "metrics": ["cost", "iterations", "converged"],
    })


def one_solve(spec) -> tuple[float, object]:
    """The same points as one batched solve: (seconds, costs)."""
    theta0 = math.pi + torch.from_numpy(spec.axes[0].draw(spec.draws, spec.seed))
    options = PROBLEMS["pendulum"].solver_options("discrete", {"dt": 0.01})
    started = time.perf_counter()
    result = solve(pendulum_problem(theta0=theta0), options=options)
    return time.perf_counter() - started, result.cost


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--draws", type=int, default=100_000)
    parser.add_argument("--chunk", type=int, default=4096)
    parser.add_argument("--workers", default="1,2", help="Ray worker counts, comma-separated")
    parser.add_argument("--skip-ray", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("out/benchmark"))
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    path = args.out / "sweep_scaling.json"
    if path.exists() and not args.overwrite:
        print(f"error: would overwrite {path}; pass --overwrite", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    spec = sweep_spec(args.draws, args.chunk)
    cases = []
    seconds, reference = one_solve(spec)
    cases.append({"case": "one solve", "wall_s": seconds, "start_s": 0.0})
    print(f"one solve of {spec.draws} members: {seconds:.1f} s", flush=True)
    with tempfile.TemporaryDirectory() as scratch:
        local = run_sweep(spec, Path(scratch) / "local")
        cases.append({"case": "local", "wall_s": local.timings["wall_s"], "start_s": 0.0, "chunks": local.chunks})
        same_costs = bool(torch.equal(torch.tensor(local.table.column("cost").to_pylist(), dtype=torch.float64),
                                      reference))
        print(f"local: {local.timings['wall_s']:.1f} s in {local.chunks} chunks; costs equal to the one solve's: "
              f"{same_costs}", flush=True)
        if not args.skip_ray:
            import ray

            for workers in (int(w) for w in args.workers.split(",")):
                _, start_s = start_ray(None, workers)
                try:
                    run = run_sweep(spec, Path(scratch) / f"ray{workers}", backend="ray")
                finally:
                    ray.shutdown()
                identical = run.table.equals(local.table)
                cases.append({"case": f"ray, {workers} workers", "wall_s": run.timings["wall_s"], "start_s": start_s,
                              "chunks": run.chunks, "identical_to_local": identical})
                print(f"ray, {workers} workers: {run.timings['wall_s']:.1f} s (+ {start_s:.1f} s start-up); "
                      f"table identical to local: {identical}", flush=True)
    for case in cases:
        case["per_point_ms"] = 1e3 * case["wall_s"] / spec.draws
    by = {c["case"]: c for c in cases}
    aims = [timing.aim("local sweep within 1.5x of one batched solve (time per point)",
                       by["local"]["wall_s"] / by["one solve"]["wall_s"], lambda r: r <= 1.5)]
    if "ray, 2 workers" in by:
        aims.append(timing.aim("Ray with 2 workers within 1.3x of local (start-up apart)",
                               by["ray, 2 workers"]["wall_s"] / by["local"]["wall_s"], lambda r: r <= 1.3))
    print(f"\n{'case':<18}{'wall [s]':>10}{'start-up [s]':>14}{'per point [ms]':>16}")
    for c in cases:
        print(f"{c['case']:<18}{c['wall_s']:>10.1f}{c['start_s']:>14.1f}{c['per_point_ms']:>16.3f}")
    timing.print_aims(aims)
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"machine": timing.machine_info(torch.device("cpu")), "draws": spec.draws, "chunk": args.chunk,
              "cases": cases, "aims": aims, "local_costs_equal_one_solve": same_costs}
    path.write_text(json.dumps(record, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
