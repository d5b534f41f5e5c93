"""Single-player DDP on the pendulum against mpc.pytorch's iLQR on the identical problem, as the batch grows.

    python benchmarks/ddp_vs_mpc_pytorch.py [--quick] [--out out/benchmark] [--overwrite]
        [--device cpu|cuda] [--dtype float64|float32] [--threads T] [--max-case-s S] [--compile]
        [--rules before,paper,fast] [--tol-expected TOL] [--mpc-starts pi,spread] [--sizes 1,16,...]

Suites (each case: warm-up, then timed solves; see `timing`):

- ``ddp_vs_mpc_<starts>``: single-player DDP (m_v = 0) on the pendulum, under each rule of
  ``--rules`` (`pendulum_rules`), against mpc.pytorch's iLQR on the identical problem, from
  the same float64 tensor of starts: ``pi`` (every member at x0 = [pi, 0]) and ``spread``
  (theta0 spread over pi +- 0.25). Both solutions' costs are recomputed by one independent
  rollout; at ``pi`` they are checked against J* = 3.91763, and the two solvers' costs against
  each other. Without mpc.pytorch (``pip install --no-deps mpc``) only our DDP is timed.

Prints a table per suite and the aims it measures, and writes ``ddp_vs_mpc_pytorch.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import math
import sys
from typing import Callable

import pendulum_rules
import timing
import torch
from pendulum_rules import DT, FULL_SIZES, QUICK_SIZES, rule_options, rule_problem
from torch import Tensor, nn

from torch_gtddp import SolverOptions
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem
from torch_gtddp.models.starts import evenly_spread

J_STAR = 3.91763  # explicit-Euler optimum of the single-player pendulum at dt = 0.01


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
    """A `timing.measure` runner per batch size for mpc.pytorch's iLQR on the pendulum.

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
        runners.append((f"ours_{rule}", timing.solve_runner(functools.partial(problem_at, rule=rule), options), []))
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
            estimated = timing.estimate(done, B)
            if estimated is not None and estimated > args.max_case_s:
                row[label] = {"skipped": f"one solve estimated at {estimated:.0f} s > --max-case-s {args.max_case_s:g}"}
                print(f"  {name} {label} B={B}: {row[label]['skipped']}", flush=True)
                continue
            print(f"  {name} {label} B={B} ...", end="", flush=True)
            try:
                case = timing.measure(runner(B), args.torch_device, args.repeats, args.min_time)
            except Exception as error:
                print(f" failed: {type(error).__name__}: {error}", flush=True)
                row[label] = {"error": f"{type(error).__name__}: {error}"}
                continue
            case = timing.per_case({"B": B, **case}, B)
            J = independent_cost(x0_at(B), case.pop("_u"))
            case["cost_recomputed_mean"] = float(J.mean())
            if starts == "pi":
                case["cost_rel_error_vs_J_star_max"] = float(((J - J_STAR) / J_STAR).abs().max())
            case["_J"] = J
            print(f" {timing.fmt_s(case['wall_s'])} per solve ({case['repeats']} timed)", flush=True)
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
        record["suites"][name].setdefault("saturation_B", {})[label] = timing.saturation(done)
    return rows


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
                cells += [timing.fmt_s(c["wall_s"]), str(c["iterations_max"]), timing.fmt_s(c["per_problem_s"]),
                          timing.mem_per_problem(c)]
            else:
                cells += ["skipped" if "skipped" in c else "error" if "error" in c else "-", "-", "-", "-"]
        for label in ours:
            ratio = r.get(f"ratio_mpc_over_{label}_per_problem")
            cells.append(f"{ratio:.3g}x" if ratio is not None else "-")
        for label in ours:
            diff = r.get(f"cost_rel_difference_{label}_max")
            cells.append(f"{diff:.1e}" if diff is not None else "-")
        rows.append(cells)
    print(timing.table(headers, rows))
    print("(mpc/ours: mpc's time over ours per solve, the same per problem; both costs are recomputed by one "
          "independent Euler rollout of each solver's controls; mpc's batch runs until its slowest member stops)")


def evaluate_aims(record: dict) -> list[dict]:
    """The project's targets against mpc.pytorch, checked against this run's numbers."""
    aims = []
    for starts in ("pi", "spread"):
        suite = f"ddp_vs_mpc_{starts}"
        row = next((r for r in record["suites"].get(suite, {}).get("rows", []) if r["B"] == 1024), {})
        ratio = row.get("ratio_mpc_over_ours_fast_per_problem")
        aims.append(timing.aim(f"DDP at B = 1024 >= 10x faster per problem than mpc.pytorch ({starts} starts, "
                               "fast rule)", ratio, lambda v: v >= 10))
    return aims


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    timing.add_arguments(parser, "ddp_vs_mpc_pytorch.json", "B = 1, 16, 256")
    pendulum_rules.add_arguments(parser)
    timing.add_compile_arguments(parser)
    parser.add_argument("--mpc-starts", type=lambda s: tuple(r for r in s.split(",") if r), default=("pi", "spread"),
                        help="ddp_vs_mpc starts, comma separated: pi, spread (default both)")
    parser.add_argument("--mpc-eps", type=float, default=1e-7, help="mpc.pytorch's eps on ||du||_2")
    args = parser.parse_args(argv)
    timing.apply_defaults(args)
    args.sizes = args.sizes or (QUICK_SIZES if args.quick else FULL_SIZES)

    record = timing.Record.open(args, "ddp_vs_mpc_pytorch.json", argv)
    if record is None:
        return 2
    for rule in args.rules:
        rule_options(rule, args)  # a misspelled rule fails before any timing

    for starts in args.mpc_starts:
        run_comparison(args.sizes, args, record.data, record.save, starts)

    for name, suite in record.data["suites"].items():
        print_comparison(name, suite)
    record.data["aims"] = evaluate_aims(record.data)
    timing.print_aims(record.data["aims"])
    record.finish()
    return 0


if __name__ == "__main__":
    sys.exit(main())
