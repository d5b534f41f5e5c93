"""Benchmark torch_gtddp, and single-player DDP against mpc.pytorch's iLQR, in one run.

    python benchmarks/benchmark.py [--quick] [--out out/benchmark] [--overwrite]
        [--device cpu|cuda] [--dtype float64|float32] [--threads T] [--max-case-s S] [--skip SUITES]
        [--compile] [--rules before,paper,fast] [--tol-expected TOL] [--mpc-starts pi,spread]
        [--quadrotor-jacobians autodiff,analytic] [--quadrotor-sizes 1,16,256] [--sizes 1,16,...]

Suites (each case: warm-up, then timed solves; see `measure`):

Our solver runs the pendulum under each rule of ``--rules``, side by side: ``before``, the
paper's fixed gamma = 0.8 with the tol_cost / tol_control stop and every derivative by
torch.func (what the library did before issue 15); ``paper``, the same steps with the models'
own derivatives (``PendulumDynamics.jacobians``, the quadratic costs' ``expansion``); and
``fast``, backtracking from gamma = 1 with the expected-change stop (``tol_expected``,
default 1e-10) and the models' own derivatives. Default: before,fast.

- ``gtddp_discrete_<rule>``: discrete GT-DDP on the paper's pendulum game, dt = 0.01, members
  spread over theta0 = pi +- 0.25 (`pendulum_problem`'s default; B = 1 is theta0 = pi),
  B = 1, 16, 256, 1024, 4096, 16384.
- ``gtddp_continuous``: the same with ``method="continuous"``, if the library has it, at a
  capped ``max_iter`` (default 10: a timing case; quick mode B = 1, 16 only).
- ``quadrotor_gtddp_<jacobians>``: the quadrotor flip game at B = 1, 16, 256 (quick: 1, 16)
  with the library's defaults and a capped ``max_iter`` (default 10: a timing case, not a
  converged solve), with the dynamics' Jacobians by torch.func (``autodiff``) and in closed
  form (``analytic``, `torch_gtddp.models.quadrotor_jacobians`, attached to the model for the
  run if the model does not supply them itself). "per iter" there is the median of the
  solver's own per-iteration times (``SolveResult.stats["iteration_time_s"]``), without the
  initial rollout and the final backward passes that a solve adds.
- ``ddp_vs_mpc_<starts>``: single-player DDP (m_v = 0) on the pendulum against mpc.pytorch's
  iLQR on the identical problem, from the same float64 tensor of starts: ``pi`` (every
  member at x0 = [pi, 0]) and ``spread`` (theta0 spread over pi +- 0.25). Both solutions'
  costs are recomputed by one independent rollout; at ``pi`` they are checked against
  J* = 3.91763, and the two solvers' costs against each other.

A case whose one solve, extrapolated from the suite's smaller sizes, would exceed
``--max-case-s`` is skipped with a note.

Timing: before each case one warm-up solve of the same size with ``max_iter=2`` (first-call
overheads: thread pools, allocator, lazy initialisation; with ``--compile`` a full solve, which
compiles), then solves until ``--repeats``
solves or ``--min-time`` seconds, whichever first (at least one); the median is reported.
Memory: on CUDA, ``torch.cuda.max_memory_allocated`` above the allocation before the solve;
on the CPU, the process' resident-set high-water mark (VmHWM, reset through
/proc/self/clear_refs before the first timed solve, after glibc's malloc_trim hands memory
freed by earlier cases back) above the RSS before it. The CPU figure counts everything the
process touches (Python objects, allocator slack), and can still miss memory an allocator
kept from earlier cases.

Per case the output gives the time per problem and the peak memory per problem (the peak
increase over B), and per suite the batch size where the CPU saturates: the smallest B whose
time per problem is within 25 % of the suite's best.

Prints a table per suite and writes ``benchmark.json`` (all numbers and machine info) to
``--out``; the JSON is rewritten after every case so an interrupted run keeps its cases.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import datetime
import functools
import gc
import hashlib
import importlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import torch
from torch import Tensor, nn

import torch_gtddp
from torch_gtddp import SolverOptions, solve
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem
from torch_gtddp.models.registry import PROBLEMS
from torch_gtddp.models.starts import evenly_spread
from torch_gtddp.solver.methods import METHODS

J_STAR = 3.91763  # explicit-Euler optimum of the single-player pendulum at dt = 0.01
DT = 0.01
DTYPES = {"float64": torch.float64, "float32": torch.float32}
FULL_SIZES = (1, 16, 256, 1024, 4096, 16384)
QUICK_SIZES = (1, 16, 256)


# ----------------------------------------------------------------------------- measuring


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _proc_status_kib(field: str) -> int | None:
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _malloc_trim() -> None:
    """Hand freed heap memory back to the OS (glibc), so earlier cases' slack is not reused unseen."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class MemoryProbe:
    """Peak memory of one call: CUDA allocator peak, or the process' RSS high-water mark."""

    def __init__(self, device: torch.device):
        self.device = device
        if device.type == "cuda":
            self.method = "torch.cuda.max_memory_allocated above the allocation before the solve"
        elif self._reset_hwm():
            self.method = "process RSS high-water mark (VmHWM, reset via /proc/self/clear_refs) above RSS before"
        else:
            # ru_maxrss only grows over the process' life: a case below an earlier peak reads 0.
            self.method = "resource.getrusage ru_maxrss increase (process-lifetime peak; 0 = below earlier peak)"

    @staticmethod
    def _reset_hwm() -> bool:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            return _proc_status_kib("VmHWM") is not None
        except OSError:
            return False

    def start(self) -> None:
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._before = torch.cuda.memory_allocated(self.device)
        elif self.method.startswith("process RSS"):
            _malloc_trim()
            self._reset_hwm()
            self._before = _proc_status_kib("VmRSS") * 1024
        else:
            import resource

            self._before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def stop(self) -> dict:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            peak = torch.cuda.max_memory_allocated(self.device)
        elif self.method.startswith("process RSS"):
            peak = _proc_status_kib("VmHWM") * 1024
        else:
            import resource

            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return {"peak_mb": peak / 2**20, "peak_increase_mb": max(peak - self._before, 0) / 2**20}


def measure(run: Callable[[bool], dict], device: torch.device, repeats: int, min_time: float) -> dict:
    """Warm up once (``run(True)``), then time ``run(False)`` ``1..repeats`` times; median.

    ``run`` returns a dict of per-solve figures (iterations, costs, ...); those of the first
    timed solve are kept (the solves are deterministic).
    """
    probe = MemoryProbe(device)
    tic = time.perf_counter()
    run(True)
    _sync(device)
    warmup_s = time.perf_counter() - tic
    times, figures = [], None
    while not times or (len(times) < repeats and sum(times) < min_time):
        if not times:
            probe.start()
        _sync(device)
        tic = time.perf_counter()
        out = run(False)
        _sync(device)
        times.append(time.perf_counter() - tic)
        if figures is None:
            figures, memory = out, probe.stop()
    return {
        "wall_s": statistics.median(times),
        "wall_s_all": times,
        "repeats": len(times),
        "warmup_s": warmup_s,
        "memory": {**memory, "method": probe.method},
        **figures,
    }


def _per_case(case: dict, B: int) -> dict:
    """Derived times: per iteration, per problem, per member-iteration."""
    wall, it_max, it_sum = case["wall_s"], case["iterations_max"], case["iterations_sum"]
    case["per_iteration_s"] = wall / it_max if it_max else float("nan")
    case["per_problem_s"] = wall / B
    case["per_problem_iteration_s"] = wall / it_sum if it_sum else float("nan")
    case["memory"]["peak_increase_per_problem_mb"] = case["memory"]["peak_increase_mb"] / B
    return case


def saturation(cases: list[dict], within: float = 1.25) -> int | None:
    """The smallest B whose time per problem is within ``within`` of the best of ``cases``:
    where a larger batch stops buying throughput (the CPU, or device, is saturated)."""
    timed = [c for c in cases if "per_problem_s" in c]
    if not timed:
        return None
    best = min(c["per_problem_s"] for c in timed)
    return min(c["B"] for c in timed if c["per_problem_s"] <= within * best)


def rule_options(rule: str, args) -> dict:
    """`SolverOptions` fields of a step rule of ``--rules``."""
    if rule in ("before", "paper"):  # the paper's fixed gamma, stopping on tol_cost and tol_control
        return dict(step_rule="fixed", gamma=args.gamma, tol_expected=0.0)
    if rule == "fast":  # full steps where the local model agrees, stopping when it predicts no change
        return dict(step_rule="backtracking", gamma=1.0, tol_expected=args.tol_expected)
    raise ValueError(f"--rules: expected 'before', 'paper' or 'fast', got {rule!r}")


def _autodiff(fn: Callable) -> Callable:
    """``fn`` without the derivatives it supplies: torch.func differentiates it."""
    return lambda *args: fn(*args)


def rule_problem(rule: str, problem):
    """``problem`` as a rule runs it: "before" with every derivative by torch.func, as the
    library did before the models supplied theirs; the other rules as it comes."""
    if rule != "before":
        return problem
    return dataclasses.replace(problem, dynamics=_autodiff(problem.dynamics),
                               running_cost=_autodiff(problem.running_cost),
                               terminal_cost=_autodiff(problem.terminal_cost))


def _estimate(previous: list[dict], B: int) -> float | None:
    """Seconds a solve at size B would take, extrapolated from the suite's earlier sizes.

    A power law through the last two sizes, exponent clamped to [0.5, 2] (small batches are
    overhead-bound and would predict no growth), or exponent 0.5 from a single size.
    """
    done = [c for c in previous if "wall_s" in c]
    if not done:
        return None
    last = done[-1]
    exponent = 0.5
    if len(done) >= 2 and last["B"] != done[-2]["B"]:
        exponent = math.log(last["wall_s"] / done[-2]["wall_s"]) / math.log(last["B"] / done[-2]["B"])
        exponent = min(max(exponent, 0.5), 2.0)
    return last["wall_s"] * (B / last["B"]) ** exponent


# ----------------------------------------------------------------------------- our solver


def _ours(problem_at: Callable[[int], object], options: SolverOptions) -> Callable[[int], Callable[[bool], dict]]:
    """A `measure` runner per batch size for `solve` with ``options``."""

    def runner(B: int) -> Callable[[bool], dict]:
        problem = problem_at(B)
        if options.compile:
            # Each case compiles afresh, as one batch size in a new process would; otherwise
            # the earlier sizes leave dynamic-shape kernels, which are slower.
            torch._dynamo.reset()
        # A compiled solve warms up in full, so that every batch size the running subset
        # shrinks through is compiled before the timed solves.
        warm = options if options.compile else dataclasses.replace(options, max_iter=min(2, options.max_iter))

        def run(warmup: bool) -> dict:
            result = solve(problem, options=warm if warmup else options)
            if warmup:
                return {}
            counts: dict[str, int] = {}
            for s in result.status:
                counts[s.value] = counts.get(s.value, 0) + 1
            cost = result.cost.double()
            iterations = result.iterations
            return {
                "iterations_max": int(iterations.max()),
                "iterations_mean": float(iterations.double().mean()),
                "iterations_sum": int(iterations.sum()),
                "cost_mean": float(cost.mean()),
                "cost_min": float(cost.min()),
                "cost_max": float(cost.max()),
                "status_counts": counts,
                "solver_wall_time_s": result.wall_time_s,
                "iteration_time_median_s": statistics.median(result.stats["iteration_time_s"] or [float("nan")]),
                "_u": result.u,
            }

        return run

    return runner


def _flip_problem(flip, jacobians: str, **kwargs):
    """The flip problem with the dynamics' Jacobians by torch.func ("autodiff") or in closed
    form ("analytic"). Until `QuadrotorDynamics` supplies its own ``jacobians``, the closed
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


# ----------------------------------------------------------------------------- mpc.pytorch


class EulerPendulum(nn.Module):
    """mpc.pytorch dynamics: the library's pendulum (u as torque, m_v = 0) under explicit Euler.

    ``forward(x (M, 2), u (M, 1)) -> x_next (M, 2)``; ``grad_input`` gives mpc's
    GradMethods.ANALYTIC Jacobians R = d x_next / d x (M, 2, 2) and S = d x_next / d u
    (M, 2, 1). It counts its calls: mpc linearises once per iteration plus once at the end.
    """

    def __init__(self, dt: float):
        super().__init__()
        self.model = PendulumDynamics()
        self.dt = dt
        self.linearizations = 0

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        empty = u[..., :0]
        return x + self.dt * self.model(x, u, empty, x[..., 0])

    def grad_input(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        self.linearizations += 1
        p, dt = self.model, self.dt
        M = x.shape[0]
        R = torch.zeros(M, 2, 2, dtype=x.dtype, device=x.device)
        R[:, 0, 0] = 1.0
        R[:, 0, 1] = dt
        R[:, 1, 0] = dt * p.mass * p.gravity * p.length * torch.cos(x[:, 0]) / p.inertia
        R[:, 1, 1] = 1.0 - dt * p.damping / p.inertia
        S = torch.zeros(M, 2, 1, dtype=x.dtype, device=x.device)
        S[:, 1, 0] = dt / p.inertia
        return R, S


def _mpc_runner(x0_at: Callable[[int], Tensor], max_iter: int, eps: float, N: int):
    """A `measure` runner per batch size for mpc.pytorch's iLQR on the pendulum.

    mpc's convention: T = N timesteps, cost sum_{t=0}^{T-1} 1/2 tau_t' C tau_t + c' tau_t with
    tau_t = [x_t, u_t] (x_0 included), x_{t+1} = f(x_t, u_t) for t < T-1. With
    C = 2 dt diag(Q, R_u), c = 0 that is ours, sum_{k=0}^{N-1} (x'Qx + u'R u) dt: our
    u_{N-1} only moves the uncosted x_N, mpc's u_{T-1} only its own cost, so both are 0.
    """
    from mpc import mpc as mpc_module
    from mpc.mpc import GradMethods, QuadCost

    def runner(B: int) -> Callable[[bool], dict]:
        x0 = x0_at(B)
        factory = dict(dtype=x0.dtype, device=x0.device)
        C = 2 * DT * torch.diag(torch.tensor([1.0, 0.1, 0.01], **factory))
        c = torch.zeros(3, **factory)

        def run(warmup: bool) -> dict:
            dynamics = EulerPendulum(DT)
            iterations = min(2, max_iter) if warmup else max_iter
            controller = mpc_module.MPC(
                2, 1, N, u_lower=None, u_upper=None, lqr_iter=iterations, exit_unconverged=False,
                eps=eps, grad_method=GradMethods.ANALYTIC, n_batch=B, backprop=False, verbose=-1,
            )
            _, u, costs = controller(x0, QuadCost(C, c), dynamics)
            if warmup:
                return {}
            # mpc iterates the whole batch until max_b ||du_b||_2 < eps (or no improvement).
            it = dynamics.linearizations - 1
            costs = costs.double()
            return {
                "iterations_max": it,
                "iterations_mean": float(it),
                "iterations_sum": it * B,
                "cost_mean": float(costs.mean()),
                "cost_min": float(costs.min()),
                "cost_max": float(costs.max()),
                "status_counts": {"max_iterations" if it >= max_iter else "stopped_before_lqr_iter": B},
                "_u": u.detach().transpose(0, 1),
            }

        return run

    return runner


def independent_cost(x0: Tensor, u: Tensor) -> Tensor:
    """sum_{k=0}^{N-1} (x_k' Q x_k + u_k' R u_k) dt under explicit Euler, in float64, (B,)."""
    dynamics = EulerPendulum(DT).double()
    x, u = x0.double(), u.double()
    total = torch.zeros(x.shape[0], dtype=torch.float64, device=x.device)
    for k in range(u.shape[1]):
        total = total + DT * (x[:, 0] ** 2 + 0.1 * x[:, 1] ** 2 + 0.01 * u[:, k, 0] ** 2)
        x = dynamics(x, u[:, k])
    return total


# ----------------------------------------------------------------------------- suites


def run_suite(name: str, sizes, runner, args, record: dict, save: Callable[[], None], extra: dict) -> list[dict]:
    cases: list[dict] = []
    record["suites"][name] = {"settings": extra, "cases": cases}
    for B in sizes:
        estimate = _estimate(cases, B)
        if estimate is not None and estimate > args.max_case_s:
            note = f"skipped: one solve estimated at {estimate:.0f} s > --max-case-s {args.max_case_s:g}"
            print(f"  {name} B={B}: {note}", flush=True)
            cases.append({"B": B, "skipped": note, "estimated_s": estimate})
            save()
            continue
        print(f"  {name} B={B} ...", end="", flush=True)
        try:
            case = measure(runner(B), args.torch_device, args.repeats, args.min_time)
        except Exception as error:  # a broken case is data; the other suites still run
            print(f" failed: {type(error).__name__}: {error}", flush=True)
            cases.append({"B": B, "error": f"{type(error).__name__}: {error}"})
            save()
            continue
        case = _per_case({"B": B, **case}, B)
        case.pop("_u", None)
        print(f" {_fmt_s(case['wall_s'])} per solve ({case['repeats']} timed)", flush=True)
        cases.append(case)
        save()
    return cases


def run_comparison(sizes, args, record: dict, save: Callable[[], None], starts: str) -> list[dict] | None:
    """Single-player DDP under each of ``args.rules`` against mpc.pytorch, from the same
    float64 starts: ``starts`` "pi" (every member at x0 = [pi, 0]) or "spread" (pi +- 0.25)."""
    try:
        importlib.import_module("mpc.mpc")
        have_mpc = True
    except Exception as error:  # ImportError, or mpc failing on this numpy/torch
        have_mpc = False
        note = (f"mpc.pytorch not available ({type(error).__name__}: {error}); install it with "
                "`pip install --no-deps mpc`. Only our DDP is timed.")
        print(f"  NOTE: {note}")
        record["notes"].append(note)
    factory = dict(dtype=args.torch_dtype, device=args.torch_device)

    def x0_at(B: int) -> Tensor:
        # Both solvers start from this one tensor (a float32 pi would move our optimum by 5e-8).
        theta = torch.full((B,), math.pi, **factory)
        if starts == "spread":
            theta = math.pi + evenly_spread(B, 0.5, **factory)
        return torch.stack([theta, torch.zeros_like(theta)], dim=-1)

    def problem_at(B: int, rule: str):
        return rule_problem(rule, pendulum_problem(dt=DT, batch=B, adversary=False, theta0=x0_at(B)[:, 0], **factory))

    runners = []
    ours_settings = {}
    for rule in args.rules:
        options = SolverOptions(max_iter=args.max_iter, compile=args.compile, compile_chunk=args.compile_chunk,
                                **rule_options(rule, args))
        runners.append((f"ours_{rule}", _ours(functools.partial(problem_at, rule=rule), options), []))
        ours_settings[rule] = {"gamma": options.gamma, "step_rule": options.step_rule,
                               "tol_expected": options.tol_expected, "max_iter": args.max_iter,
                               "tol_cost": options.tol_cost, "tol_control": options.tol_control,
                               "compile": options.compile, "compile_chunk": options.compile_chunk}
    if have_mpc:
        runners.append(("mpc", _mpc_runner(x0_at, args.max_iter, args.mpc_eps, round(1.0 / DT)), []))
    rows: list[dict] = []
    name = f"ddp_vs_mpc_{starts}"
    where = "every member x0 = [pi, 0]" if starts == "pi" else "theta0 spread over pi +- 0.25"
    record["suites"][name] = {
        "settings": {
            "problem": f"pendulum, m_v = 0, dt = 0.01, t_f = 1, {where}, J*(pi) = 3.91763",
            "ours": ours_settings,
            "mpc": {"available": have_mpc, "lqr_iter": args.max_iter, "eps": args.mpc_eps,
                    "grad_method": "ANALYTIC", "u_lower/u_upper": None,
                    "stop": "max over batch of ||full du||_2 < eps, or 5 iterations without improvement"}
            if have_mpc else {"available": False, "note": note},
        },
        "rows": rows,
    }
    for B in sizes:
        row: dict = {"B": B}
        for label, runner, done in runners:
            estimate = _estimate(done, B)
            if estimate is not None and estimate > args.max_case_s:
                row[label] = {"skipped": f"one solve estimated at {estimate:.0f} s > --max-case-s {args.max_case_s:g}"}
                print(f"  {name} {label} B={B}: {row[label]['skipped']}", flush=True)
                continue
            print(f"  {name} {label} B={B} ...", end="", flush=True)
            try:
                case = measure(runner(B), args.torch_device, args.repeats, args.min_time)
            except Exception as error:
                print(f" failed: {type(error).__name__}: {error}", flush=True)
                row[label] = {"error": f"{type(error).__name__}: {error}"}
                continue
            case = _per_case({"B": B, **case}, B)
            J = independent_cost(x0_at(B), case.pop("_u"))
            case["cost_recomputed_mean"] = float(J.mean())
            if starts == "pi":
                case["cost_rel_error_vs_J_star_max"] = float(((J - J_STAR) / J_STAR).abs().max())
            case["_J"] = J
            print(f" {_fmt_s(case['wall_s'])} per solve ({case['repeats']} timed)", flush=True)
            row[label] = case
            done.append(case)
        theirs = row.get("mpc", {})
        for label, _, _ in runners[:len(args.rules)]:
            ours = row.get(label, {})
            if "_J" in ours and "_J" in theirs:
                row[f"ratio_mpc_over_{label}_per_problem"] = theirs["wall_s"] / ours["wall_s"]
                row[f"ratio_mpc_over_{label}_per_iteration"] = theirs["per_iteration_s"] / ours["per_iteration_s"]
                difference = (ours["_J"] - theirs["_J"]) / theirs["_J"]
                row[f"cost_rel_difference_{label}_max"] = float(difference.abs().max())
        for label, _, _ in runners:
            row.get(label, {}).pop("_J", None)
        rows.append(row)
        save()
    for label, _, done in runners:
        record["suites"][name].setdefault("saturation_B", {})[label] = saturation(done)
    return rows


# ----------------------------------------------------------------------------- printing


def _fmt_s(seconds) -> str:
    if seconds is None or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        return "-"
    if seconds >= 1:
        return f"{seconds:.3g} s"
    if seconds >= 1e-3:
        return f"{seconds * 1e3:.3g} ms"
    return f"{seconds * 1e6:.3g} us"


def _table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    return "\n".join([line(headers), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _mem_per_problem(c: dict) -> str:
    per = c["memory"]["peak_increase_per_problem_mb"]
    return f"{per * 1024:.3g} KiB" if per < 1 else f"{per:.3g} MB"


def print_suite(name: str, suite: dict) -> None:
    print(f"\n{name}  {json.dumps(suite['settings'])}")
    headers = ["B", "iters max/mean", "per solve", "per iter", "iter (median)", "per problem", "per prob-iter",
               "cost mean", "status", "peak mem MB (+)", "mem/problem"]
    rows = []
    for c in suite["cases"]:
        if "wall_s" not in c:
            short = f"skipped (est. {c['estimated_s']:.0f} s)" if "skipped" in c else "error (see JSON)"
            rows.append([str(c["B"]), "-", "-", "-", "-", "-", "-", "-", short, "-", "-"])
            continue
        status = ",".join(f"{k}:{v}" for k, v in c["status_counts"].items())
        rows.append([
            str(c["B"]), f"{c['iterations_max']}/{c['iterations_mean']:.3g}", _fmt_s(c["wall_s"]),
            _fmt_s(c["per_iteration_s"]), _fmt_s(c.get("iteration_time_median_s")), _fmt_s(c["per_problem_s"]),
            _fmt_s(c["per_problem_iteration_s"]), f"{c['cost_mean']:.7g}", status,
            f"{c['memory']['peak_mb']:.0f} (+{c['memory']['peak_increase_mb']:.0f})", _mem_per_problem(c),
        ])
    print(_table(headers, rows))
    suite["saturation_B"] = saturation(suite["cases"])
    print(f"saturates at B = {suite['saturation_B']} (smallest B within 25 % of the best time per problem)")


def print_comparison(name: str, suite: dict) -> None:
    print(f"\n{name}  {json.dumps(suite['settings'])}")
    first = suite["rows"][0] if suite["rows"] else {}
    labels = [k for k in first if k != "B" and not k.startswith(("ratio", "cost_rel"))]
    headers = ["B"]
    for label in labels:
        headers += [f"{label} /solve", "it", "/problem", "mem/problem"]
    ours = [label for label in labels if label != "mpc"]
    headers += [f"mpc/{label}" for label in ours] + [f"|{label}-mpc|/J" for label in ours]
    rows = []
    for r in suite["rows"]:
        cells = [str(r["B"])]
        for label in labels:
            c = r.get(label, {})
            if "wall_s" in c:
                cells += [_fmt_s(c["wall_s"]), str(c["iterations_max"]), _fmt_s(c["per_problem_s"]),
                          _mem_per_problem(c)]
            else:
                cells += ["skipped" if "skipped" in c else "error" if "error" in c else "-", "-", "-", "-"]
        for label in ours:
            ratio = r.get(f"ratio_mpc_over_{label}_per_problem")
            cells.append(f"{ratio:.3g}x" if ratio is not None else "-")
        for label in ours:
            diff = r.get(f"cost_rel_difference_{label}_max")
            cells.append(f"{diff:.1e}" if diff is not None else "-")
        rows.append(cells)
    print(_table(headers, rows))
    print("(mpc/ours: mpc's time over ours per solve, the same per problem; both costs are recomputed by one "
          "independent Euler rollout of each solver's controls; mpc's batch runs until its slowest member stops)")


def _case(record: dict, suite: str, B: int, label: str | None = None) -> dict | None:
    data = record["suites"].get(suite, {})
    if label is None:
        found = next((c for c in data.get("cases", []) if c["B"] == B), None)
    else:
        found = next((r.get(label) for r in data.get("rows", []) if r["B"] == B), None)
    return found if found and "wall_s" in found else None


def evaluate_aims(record: dict) -> list[dict]:
    """The project's targets (issue 15), checked against this run's numbers."""
    aims = []

    def aim(text: str, measured, met) -> None:
        aims.append({"aim": text, "measured": measured, "met": None if measured is None else met(measured)})

    for starts in ("pi", "spread"):
        suite = f"ddp_vs_mpc_{starts}"
        row = next((r for r in record["suites"].get(suite, {}).get("rows", []) if r["B"] == 1024), {})
        ratio = row.get("ratio_mpc_over_ours_fast_per_problem")
        aim(f"DDP at B = 1024 >= 10x faster per problem than mpc.pytorch ({starts} starts, fast rule)",
            ratio, lambda v: v >= 10)
    c = _case(record, "gtddp_discrete_fast", 1024)
    aim("GT-DDP at B = 1024 <= 0.3 ms per problem (fast rule)", c and c["per_problem_s"], lambda v: v <= 0.3e-3)
    c = _case(record, "gtddp_discrete_fast", 1)
    aim("the pendulum game at B = 1 <= 50 ms (fast rule)", c and c["wall_s"], lambda v: v <= 0.05)
    c = _case(record, "quadrotor_gtddp_analytic", 1)
    aim("a flip iteration at B = 1 <= 50 ms (analytic Jacobians, median iteration)",
        c and c["iteration_time_median_s"], lambda v: v <= 0.05)
    return aims


# ----------------------------------------------------------------------------- machine


def _source_digest(repo: Path) -> str:
    """sha1 over the library's .py files: names the code measured when the tree is uncommitted."""
    digest = hashlib.sha1()
    for folder in ("torch_gtddp", "models"):
        for file in sorted((repo / folder).rglob("*.py")):
            digest.update(str(file.relative_to(repo)).encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()


def machine_info(device: torch.device) -> dict:
    cpu = None
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    except OSError:
        pass
    repo = Path(__file__).resolve().parents[1]

    def git(*cmd: str) -> str | None:
        try:
            return subprocess.run(["git", *cmd], cwd=repo, capture_output=True, text=True, timeout=10).stdout.strip()
        except Exception:
            return None

    info = {
        "torch": torch.__version__,
        "torch_gtddp": getattr(torch_gtddp, "__version__", None),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_model": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "device": str(device),
        "load_average_at_start": os.getloadavg(),
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": (git("status", "--porcelain") or "").splitlines(),
        "library_source_sha1": _source_digest(repo),
    }
    try:
        import numpy

        info["numpy"] = numpy.__version__
    except ImportError:
        pass
    try:
        from importlib.metadata import version

        info["mpc"] = version("mpc")
    except Exception:
        info["mpc"] = None
    if device.type == "cuda":
        info["cuda_device"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    return info


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/benchmark", help="output folder for benchmark.json")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing benchmark.json")
    parser.add_argument("--quick", action="store_true",
                        help="reduced run: B = 1, 16, 256; continuous B = 1, 16; quadrotor B = 1, 16")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    parser.add_argument("--dtype", default="float64", choices=tuple(DTYPES))
    parser.add_argument("--sizes", type=lambda s: tuple(int(b) for b in s.split(",")),
                        help="pendulum batch sizes, comma separated (default: 1,16,256,1024,4096; quick 1,16,256)")
    parser.add_argument("--max-iter", type=int, default=100, help="pendulum solves' max_iter (ours and mpc)")
    parser.add_argument("--gamma", type=float, default=0.8, help="the paper rule's step multiplier (the paper's 0.8)")
    parser.add_argument("--rules", type=lambda s: tuple(r for r in s.split(",") if r), default=("before", "fast"),
                        help="how our solver runs the pendulum, comma separated: before (the paper's fixed gamma, "
                             "every derivative by torch.func: the library before issue 15), paper (fixed gamma, "
                             "the models' own derivatives), fast (backtracking from gamma = 1 with the "
                             "expected-change stop, the models' own derivatives); default before,fast")
    parser.add_argument("--tol-expected", type=float, default=1e-10, help="the fast rule's tol_expected")
    parser.add_argument("--mpc-starts", type=lambda s: tuple(r for r in s.split(",") if r), default=("pi", "spread"),
                        help="ddp_vs_mpc starts, comma separated: pi, spread (default both)")
    parser.add_argument("--quadrotor-jacobians", type=lambda s: tuple(r for r in s.split(",") if r),
                        default=("autodiff", "analytic"),
                        help="the flip's dynamics Jacobians, comma separated: autodiff (torch.func), analytic")
    parser.add_argument("--continuous-max-iter", type=int, default=10,
                        help="continuous method's max_iter: a timing case by default (one B = 1 solve of 100 "
                             "iterations takes minutes here)")
    parser.add_argument("--quadrotor-sizes", type=lambda s: tuple(int(b) for b in s.split(",")),
                        help="quadrotor batch sizes, comma separated (default 1,16,256; quick 1,16)")
    parser.add_argument("--quadrotor-max-iter", type=int, default=10, help="quadrotor timing solves' max_iter")
    parser.add_argument("--mpc-eps", type=float, default=1e-7, help="mpc.pytorch's eps on ||du||_2")
    parser.add_argument("--repeats", type=int, help="most timed solves per case (default 5; quick 3)")
    parser.add_argument("--min-time", type=float,
                        help="stop repeating once this many seconds are timed (default 2; quick 1)")
    parser.add_argument("--max-case-s", type=float,
                        help="skip a case whose one solve is extrapolated beyond this (default 300; quick 30)")
    parser.add_argument("--threads", type=int,
                        help="torch.set_num_threads (default: torch's, here one per core); on a shared machine "
                             "2 threads on 2 busy cores are many times slower than 1")
    parser.add_argument("--compile", action="store_true",
                        help="SolverOptions(compile=True) for the discrete suites (compile time is in the warm-up, "
                             "reported as warmup_s, not in the timed solves)")
    parser.add_argument("--compile-chunk", type=int, default=1,
                        help="with --compile: knots per compiled call (SolverOptions.compile_chunk; default 1)")
    parser.add_argument("--skip", default="", help="suites to leave out, comma separated: "
                        "gtddp_discrete,gtddp_continuous,quadrotor_gtddp,ddp_vs_mpc (each with all its rules)")
    args = parser.parse_args(argv)

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    q = args.quick
    args.sizes = args.sizes or (QUICK_SIZES if q else FULL_SIZES)
    args.repeats = args.repeats or (3 if q else 5)
    args.min_time = args.min_time if args.min_time is not None else (1.0 if q else 2.0)
    args.max_case_s = args.max_case_s if args.max_case_s is not None else (30.0 if q else 300.0)
    skip = {s for s in args.skip.split(",") if s}
    args.torch_device = torch.device(args.device)
    args.torch_dtype = DTYPES[args.dtype]

    out = Path(args.out)
    path = out / "benchmark.json"
    if path.exists() and not args.overwrite:
        print(f"error: {path} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)

    started = time.perf_counter()
    record: dict = {
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "complete": False,
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        "args": {k: (str(v) if isinstance(v, (torch.device, torch.dtype)) else v) for k, v in vars(args).items()},
        "machine": machine_info(args.torch_device),
        "notes": [],
        "suites": {},
    }

    def save() -> None:
        record["duration_s"] = time.perf_counter() - started
        path.write_text(json.dumps(record, indent=2, default=str) + "\n")

    def note(text: str) -> None:
        print(f"NOTE: {text}")
        record["notes"].append(text)

    m = record["machine"]
    print(f"torch {m['torch']}, {m['torch_threads']} threads, {m['cpu_model']}, device {m['device']}, "
          f"{args.dtype}, load average {m['load_average_at_start'][0]:.2f}")
    busy = m["load_average_at_start"][0]
    if args.torch_device.type == "cpu" and busy > 0.5 and m["torch_threads"] + busy > (m["cpu_count"] or 1) + 0.5:
        note(f"load average {busy:.2f} at start with {m['torch_threads']} torch threads on {m['cpu_count']} cores: "
             "other processes compete for the cores and CPU timings will be inflated"
             + (" (try --threads 1)" if m["torch_threads"] > 1 else ""))
    factory = dict(dtype=args.torch_dtype, device=args.torch_device)
    for rule in args.rules:
        rule_options(rule, args)  # a misspelled rule fails before any timing

    if "gtddp_discrete" not in skip:
        for rule in args.rules:
            options = SolverOptions(max_iter=args.max_iter, compile=args.compile, compile_chunk=args.compile_chunk,
                                    **rule_options(rule, args))
            runner = _ours(lambda B, r=rule: rule_problem(r, pendulum_problem(dt=DT, batch=B, **factory)), options)
            run_suite(f"gtddp_discrete_{rule}", args.sizes, runner, args, record, save,
                      {"problem": "pendulum game, dt = 0.01, theta0 spread over pi +- 0.25", "method": "discrete",
                       "rule": rule, "gamma": options.gamma, "step_rule": options.step_rule,
                       "tol_expected": options.tol_expected, "max_iter": args.max_iter, "compile": args.compile,
                       "compile_chunk": args.compile_chunk})

    if "gtddp_continuous" not in skip:
        if "continuous" in METHODS:
            options = SolverOptions(method="continuous", max_iter=args.continuous_max_iter, gamma=args.gamma)
            sizes = tuple(b for b in args.sizes if b <= 16) if q else args.sizes
            runner = _ours(lambda B: pendulum_problem(dt=DT, batch=B, adversary=True, **factory), options)
            run_suite("gtddp_continuous", sizes, runner, args, record, save,
                      {"problem": "pendulum game, dt = 0.01 grid", "method": "continuous (dopri5)",
                       "gamma": args.gamma, "max_iter": args.continuous_max_iter,
                       "rtol": options.rtol, "atol": options.atol,
                       "note": f"timing case: max_iter {args.continuous_max_iter}, not necessarily converged"})
        else:
            note("torch_gtddp.solver.methods.METHODS has no 'continuous': continuous GT-DDP not benchmarked")

    if "quadrotor_gtddp" not in skip:
        try:
            flip = importlib.import_module("torch_gtddp.models.quadrotor_flip")
            defaults = PROBLEMS["quadrotor"].defaults
            gamma = defaults.get("gamma", args.gamma)
            options = SolverOptions(max_iter=args.quadrotor_max_iter, gamma=gamma, compile=args.compile,
                                    compile_chunk=args.compile_chunk,
                                    step_rule=defaults.get("step_rule", "fixed"),
                                    regularization=defaults.get("regularization", "remark2"))
            sizes = args.quadrotor_sizes or ((1, 16) if q else (1, 16, 256))
            for jacobians in args.quadrotor_jacobians:
                runner = _ours(lambda B, j=jacobians: _flip_problem(flip, j, dt=DT, batch=B, **factory), options)
                run_suite(f"quadrotor_gtddp_{jacobians}", sizes, runner, args, record, save,
                          {"problem": "quadrotor flip game (n = 16, m_u = m_v = 4), dt = 0.01, library defaults",
                           "method": "discrete", "gamma": gamma, "max_iter": args.quadrotor_max_iter,
                           "compile": args.compile, "compile_chunk": args.compile_chunk,
                           "step_rule": options.step_rule,
                           "regularization": options.regularization, "jacobians": jacobians,
                           "note": f"timing case: max_iter capped at {args.quadrotor_max_iter}, not a converged "
                                   "solve; 'iter (median)' is the solver's own median iteration time"})
        except ImportError as error:
            note(f"torch_gtddp.models.quadrotor_flip not importable ({error}): quadrotor not benchmarked")

    if "ddp_vs_mpc" not in skip:
        for starts in args.mpc_starts:
            run_comparison(args.sizes, args, record, save, starts)

    for name, suite in record["suites"].items():
        if name.startswith("ddp_vs_mpc"):
            print_comparison(name, suite)
        else:
            print_suite(name, suite)
    record["aims"] = evaluate_aims(record)
    print("\naims (this run):")
    for aim in record["aims"]:
        verdict = {True: "met", False: "NOT met", None: "not measured"}[aim["met"]]
        measured = aim["measured"]
        shown = f"{measured:.3g}" if isinstance(measured, float) else str(measured)
        print(f"  {aim['aim']}: {verdict} (measured {shown}{', B = ' + str(aim['at_B']) if aim.get('at_B') else ''})")
    record["machine"]["load_average_at_end"] = os.getloadavg()
    record["complete"] = True
    save()
    print(f"\nwrote {path} ({time.perf_counter() - started:.0f} s)")
    for text in record["notes"]:
        print(f"NOTE: {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
