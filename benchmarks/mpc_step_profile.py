"""Where one receding-horizon step's time goes: the figure-eight step of `mpc_latency.py`, part by part.

    python benchmarks/mpc_step_profile.py [--out out/benchmark] [--runs 1] [--steps 300]
        [--paths kernel,torch] [--model analytic|MODEL.pt] [--overwrite]

Each part is timed by wrapping the function the step calls for it (perf_counter around each
call, about a microsecond a call): the step map's value and Jacobians at the horizon's knots,
the cost expansions, the backward pass, the linearised forward step, the disturbance
estimate's update, the steady target and the shift of the last solution; "rest" is the step's
latency less these (Python glue, the saddle test, the damping update, the feedback law).
Figures are the mean per step over ``--steps`` steps after ``--warmup``; the median latency
is printed beside them.

Paths: "kernel" is the default (the step map and its Jacobians in one numba kernel:
models/quadrotor_step.py for the analytic quadrotor, training/learned_step.py for a learned
checkpoint given with ``--model``); "torch" runs the chain rule through RK4's stages in
PyTorch, from the model's closed-form F_x, as every model without such a kernel does.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mpc_latency import DT, VEHICLE  # noqa: E402
from timing import load_average, machine_info, output_path, table, write_json  # noqa: E402

from torch_gtddp.discrete.discretization import rk4_step  # noqa: E402
from torch_gtddp.models.figure8 import figure8_task  # noqa: E402
from torch_gtddp.models.quadrotor import QuadrotorDynamics  # noqa: E402
from torch_gtddp.models.vehicles import vehicle_params  # noqa: E402
from torch_gtddp.mpc import EstimatorOptions, MPCController, MPCOptions, controller, rti  # noqa: E402
from torch_gtddp.mpc.estimator import DisturbanceEstimator  # noqa: E402
from torch_gtddp.mpc.target import SteadyTarget  # noqa: E402
from torch_gtddp.training.checkpoint import load_model  # noqa: E402
from torch_gtddp.training.model import LearnedQuadrotorDynamics  # noqa: E402

PARTS = ("step map", "cost expansions", "backward pass", "forward step", "estimate", "target", "shift", "rest")


@contextmanager
def patched(owner, name: str, replacement):
    before = getattr(owner, name)
    setattr(owner, name, replacement)
    try:
        yield before
    finally:
        setattr(owner, name, before)


def timed(spent: dict, part: str, fn):
    def wrapper(*args, **kwargs):
        tic = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            spent[part] += time.perf_counter() - tic

    return wrapper


def profile(path: str, runs: int, steps: int, warmup: int, model: str = "analytic") -> dict:
    spent: dict[str, float] = defaultdict(float)
    with ExitStack() as stack:
        if path == "torch":
            for owner in (QuadrotorDynamics, LearnedQuadrotorDynamics):
                stack.enter_context(patched(owner, "linearized_step", lambda self, *a, **k: None))
        chain_of = rti.step_jacobians
        stack.enter_context(patched(rti, "step_jacobians",
                                    lambda *a, **k: timed(spent, "step map", chain_of(*a, **k))))
        for owner, name, part in ((rti, "cost_expansion", "cost expansions"),
                                  (rti, "terminal_expansion", "cost expansions"), (rti, "backward", "backward pass"),
                                  (controller, "advance", "forward step"), (DisturbanceEstimator, "update", "estimate"),
                                  (SteadyTarget, "update", "target"), (MPCController, "_shift", "shift")):
            stack.enter_context(patched(owner, name, timed(spent, part, getattr(owner, name))))
        learned = None if model == "analytic" else load_model(model)
        task = figure8_task(duration=(warmup + steps) * DT + 1.1, dt=DT, vehicle=VEHICLE, model=learned)
        mpc = MPCController(task, MPCOptions(horizon=1.0, iterations=1, estimator=EstimatorOptions()), runs=runs)
        plant = rk4_step(QuadrotorDynamics(vehicle_params(VEHICLE)), DT)
        x = task.reference(torch.zeros(1, dtype=torch.float64))[0].expand(runs, 16).clone()
        mpc.reset(0.0, x)
        zero = torch.zeros((), dtype=torch.float64)
        for k in range(warmup + steps):
            if k == warmup:
                spent.clear()
            u = mpc.control(k * DT, x)
            x = plant(x, u, torch.zeros_like(u), zero)
    latency = np.asarray(mpc.latency_ms[warmup:])
    parts = {part: 1e3 * spent[part] / steps for part in PARTS[:-1]}
    parts["rest"] = float(latency.mean()) - sum(parts.values())
    return {"path": path, "model": model, "runs": runs, "steps": steps, "mean_ms": float(latency.mean()),
            "median_ms": float(np.median(latency)), "parts_ms": parts}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="out/benchmark", help="output folder for mpc_step_profile.json")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing mpc_step_profile.json")
    parser.add_argument("--runs", type=int, default=1, help="runs B of the batched step")
    parser.add_argument("--steps", type=int, default=300, help="timed steps")
    parser.add_argument("--warmup", type=int, default=10, help="untimed steps first")
    parser.add_argument("--paths", default="kernel,torch", help="kernel and/or torch")
    parser.add_argument("--model", default="analytic", help="plan on the analytic model or a learned checkpoint")
    args = parser.parse_args(argv)
    paths = args.paths.split(",")
    for path in paths:
        if path not in ("kernel", "torch"):
            parser.error(f"--paths: expected kernel and/or torch, got {path!r}")
    if args.runs < 1 or args.steps < 1 or args.warmup < 0:
        parser.error("--runs and --steps: expected >= 1, --warmup >= 0")
    out = output_path(args.out, "mpc_step_profile.json", args.overwrite)
    if out is None:
        return 2
    record = {"machine": machine_info(torch.device("cpu")), "load_average_start": load_average(), "cases": [],
              "settings": vars(args)}
    for path in paths:
        record["cases"].append(profile(path, args.runs, args.steps, args.warmup, args.model))
        write_json(out, record)
    record["load_average_end"] = load_average()
    write_json(out, record)
    header = ["part"] + [f"{case['path']} ms" for case in record["cases"]]
    rows = [[part] + [f"{case['parts_ms'][part]:.3f}" for case in record["cases"]] for part in PARTS]
    rows.append(["step, mean"] + [f"{case['mean_ms']:.3f}" for case in record["cases"]])
    rows.append(["step, median"] + [f"{case['median_ms']:.3f}" for case in record["cases"]])
    print(f"{Path(args.model).name}, B = {args.runs}, H = 1 s (100 knots), one iteration, {args.steps} steps")
    print(table(header, rows))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
