"""One receding-horizon control step on the figure-eight: its wall time at B = 1 and B = 100, per horizon and budget.

    python benchmarks/mpc_latency.py [--out out/benchmark] [--sizes 1,100] [--horizons 0.5,1,2]
        [--iterations 1,2] [--modes plain,compiled] [--steps 200] [--threads T] [--step-threads T]
        [--load N] [--overwrite] [--models analytic,model.pt] [--estimators generic,wind]

A step is what `MPCController.control` does at a solve: the estimate's update, the shift of
the last solution, the iterations and the first control (its ``latency_ms``). The plant is
our own analytic model (RK4), outside the timing; the controller is GT-DDP-MPC on rotorpy's
hummingbird at dt = 0.01 with the estimate and its steady target. Each case first flies
``--warmup`` steps (numba's first call loads its cached machine code; ``compiled`` runs the
derivatives through torch.compile, whose first call compiles), then times ``--steps``.
``--models`` plans on the analytic model and/or learned checkpoints (the same plant), with the
generic estimate and/or, for a wind-input model, the wind estimate (``--estimators``).
"plain" is the default path: PyTorch derivatives and the numba kernels. Writes
``mpc_latency.json`` and prints median, p99 and max per step, per run and step, and the steps
over the control period (10 ms).

Threads: ``--threads`` is the process's torch setting (a user's script: torch's default, one
per core), ``--step-threads`` the controller's ``MPCOptions.threads`` (default: its own choice,
`torch_gtddp.mpc.threads`). ``--load N`` times every case twice: alone, and with N CPU-bound
processes (a Python ``while True: pass``, ending with the benchmark) running beside it, as other work on a companion
computer would; both in one table.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import load_average, machine_info, output_path, table, write_json  # noqa: E402

from torch_gtddp.discrete.discretization import rk4_step  # noqa: E402
from torch_gtddp.models.figure8 import figure8_task  # noqa: E402
from torch_gtddp.models.quadrotor import QuadrotorDynamics  # noqa: E402
from torch_gtddp.models.vehicles import vehicle_params  # noqa: E402
from torch_gtddp.mpc import EstimatorOptions, MPCController, MPCOptions, WindEstimatorOptions  # noqa: E402
from torch_gtddp.training.checkpoint import load_model  # noqa: E402

VEHICLE = "rotorpy-hummingbird"
DT = 0.01
HEADER = ["model", "estimate", "mode", "B", "horizon", "iterations", "load", "median ms", "p99 ms", "max ms",
          "> 10 ms", "per run ms", "feedback ms", "first solve"]
# A CPU-bound loop, as `python -c "while True: pass"`, that looks up every million turns (tens of
# ms) whether the benchmark that started it is still its parent: killed, it leaves no spinner behind.
SPIN = "import os\nwhile os.getppid() == {parent}:\n    for _ in range(1_000_000):\n        pass"
SPIN_START_S = 0.5  # for the spinning processes to start before the timing


@contextmanager
def cpu_load(processes: int):
    """``processes`` CPU-bound Python processes running for the block (none for 0)."""
    spinning = [subprocess.Popen([sys.executable, "-c", SPIN.format(parent=os.getpid())]) for _ in range(processes)]
    try:
        if spinning:
            time.sleep(SPIN_START_S)
        yield
    finally:
        for process in spinning:
            process.kill()
        for process in spinning:
            process.wait()


def time_case(B: int, horizon: float, iterations: int, mode: str, steps: int, warmup: int,
              model: str = "analytic", estimator: str = "generic", step_threads: int | None = None) -> dict:
    learned = None if model == "analytic" else load_model(model)
    task = figure8_task(duration=(warmup + steps) * DT + horizon + 0.1, dt=DT, vehicle=VEHICLE, model=learned)
    base = MPCOptions()
    options = MPCOptions(horizon=horizon, iterations=iterations,
                         estimator=WindEstimatorOptions() if estimator == "wind" else EstimatorOptions(),
                         threads=step_threads, solver=dataclasses.replace(base.solver, compile=mode == "compiled"))
    controller = MPCController(task, options, runs=B)
    plant = rk4_step(QuadrotorDynamics(vehicle_params(VEHICLE)), DT)
    x = task.reference(torch.zeros(1, dtype=torch.float64))[0].expand(B, 16).clone()
    x[:, :3] += 0.02 * torch.randn(B, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    started = time.perf_counter()
    controller.reset(0.0, x)
    first = time.perf_counter() - started
    zero = torch.zeros((), dtype=torch.float64)
    for k in range(warmup + steps):
        u = controller.control(k * DT, x)
        x = plant(x, u, torch.zeros_like(u), zero)
    latency = np.asarray(controller.latency_ms[warmup:])
    feedback = np.asarray(controller.feedback_ms[warmup:])
    return {"model": model, "estimator": estimator, "B": B, "horizon_s": horizon, "knots": int(round(horizon / DT)),
            "iterations": iterations, "mode": mode,
            "median_ms": float(np.median(latency)), "p99_ms": float(np.percentile(latency, 99)),
            "max_ms": float(latency.max()), "per_run_median_ms": float(np.median(latency)) / B,
            "over_period": int((latency > 1e3 * DT).sum()), "step_threads": controller.threads,
            "feedback_median_ms": float(np.median(feedback)), "first_solve_s": first, "steps": int(latency.size),
            "failures": int(controller.failures.sum())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="out/benchmark", help="output folder for mpc_latency.json")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing mpc_latency.json")
    parser.add_argument("--sizes", default="1,100", help="runs B per batched step")
    parser.add_argument("--horizons", default="0.5,1,2", help="horizons [s]")
    parser.add_argument("--iterations", default="1,2", help="real-time iterations per step")
    parser.add_argument("--modes", default="plain,compiled", help="plain and/or compiled")
    parser.add_argument("--steps", type=int, default=200, help="timed steps at B = 1 (a tenth of it, at least "
                                                              "20, at larger B)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed steps first")
    parser.add_argument("--threads", type=int, default=None,
                        help="the process's torch.set_num_threads (default: torch's, one per core)")
    parser.add_argument("--step-threads", type=int, default=None,
                        help="the controller's MPCOptions.threads (default: its own choice from B)")
    parser.add_argument("--load", type=int, default=0, metavar="N",
                        help="time each case alone and beside N CPU-bound processes")
    parser.add_argument("--models", default="analytic", help="analytic and/or learned checkpoints to plan on")
    parser.add_argument("--estimators", default="generic", help="generic and/or wind (wind-input models only)")
    args = parser.parse_args(argv)
    path = output_path(args.out, "mpc_latency.json", args.overwrite)
    if path is None:
        return 2
    if args.load < 0:
        parser.error(f"--load: expected a number of processes >= 0, got {args.load}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    record = {"machine": machine_info(torch.device("cpu")), "load_average_start": load_average(), "cases": [],
              "settings": vars(args)}
    rows = []
    plans = [(m, e) for m in args.models.split(",") for e in args.estimators.split(",")
             if not (m == "analytic" and e == "wind")]
    for (model, estimator), mode in ((plan, mode) for plan in plans for mode in args.modes.split(",")):
        for B in (int(b) for b in args.sizes.split(",")):
            for horizon in (float(h) for h in args.horizons.split(",")):
                for iterations in (int(i) for i in args.iterations.split(",")):
                    steps = args.steps if B == 1 else max(20, args.steps // 10)
                    for load in sorted({0, args.load}):
                        with cpu_load(load):
                            case = time_case(B, horizon, iterations, mode, steps, args.warmup, model, estimator,
                                             args.step_threads)
                        case.update(load=load, process_threads=torch.get_num_threads())
                        record["cases"].append(case)
                        rows.append([Path(model).name, estimator, mode, str(B), f"{horizon:g} s ({case['knots']})",
                                     str(iterations), str(load),
                                     f"{case['median_ms']:.2f}", f"{case['p99_ms']:.2f}", f"{case['max_ms']:.2f}",
                                     str(case["over_period"]), f"{case['per_run_median_ms']:.3f}",
                                     f"{case['feedback_median_ms']:.3f}", f"{case['first_solve_s']:.1f} s"])
                        print(table(HEADER, rows[-1:]), flush=True)
                        write_json(path, record)
    record["load_average_end"] = load_average()
    write_json(path, record)
    print()
    print(table(HEADER, rows))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
