"""`python -m torch_gtddp solve PROBLEM`: solve a ready-made game, print a summary, write plots."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import sys
from pathlib import Path

import torch

from torch_gtddp.core.method import require_supported
from torch_gtddp.core.options import (
    FORWARD_PASSES,
    INTEGRATORS,
    ODE_SOLVERS,
    REGULARIZATIONS,
    STEP_RULES,
    SolverOptions,
)
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveResult, Status
from torch_gtddp.models.registry import PROBLEMS, ProblemSpec
from torch_gtddp.solver.methods import METHODS
from torch_gtddp.solver.solve import solve

DTYPES = {"float64": torch.float64, "float32": torch.float32}
# The factory keywords the command sets; each problem's defaults fill those not given.
PROBLEM_SETTINGS = ("dt", "t_f", "R_v", "spread")
# The SolverOptions fields the command sets; None means the problem's default, else the option's.
SOLVER_SETTINGS = ("method", "max_iter", "gamma", "step_rule", "forward_pass", "integrator", "compile",
                   "compile_chunk", "regularization", "ode_solver", "rtol", "atol", "backtracks", "max_state",
                   "mu_init", "tol_control", "tol_expected", "second_order")
# --preset paper: the paper's step rule, regularisation and discretisation (`SolverOptions.paper`)
# over the problem's defaults; flags given on the command line still win.
PAPER_FIELDS = ("gamma", "step_rule", "tol_expected", "regularization", "integrator")


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``solve`` command to the command line's subcommands."""
    s = commands.add_parser("solve", help="solve a ready-made problem", description=__doc__)
    s.add_argument("problem", choices=sorted(PROBLEMS), help="which problem")
    s.add_argument("--method", choices=tuple(METHODS), default="discrete")
    s.add_argument("--forward-pass", choices=FORWARD_PASSES, default=None,
                   help="nonlinear rollout, or Algorithm 1's linearised update")
    s.add_argument("--integrator", choices=INTEGRATORS, default=None, help="discrete step map")
    s.add_argument("--dt", type=float, default=None, help="knot spacing [s]")
    s.add_argument("--tf", dest="t_f", type=float, default=None, help="final time [s]")
    s.add_argument("--Rv", dest="R_v", type=float, default=None, help="maximiser control weight R_v")
    s.add_argument("--gamma", type=float, default=None, help="step multiplier in (0, 1]")
    s.add_argument("--regularization", choices=REGULARIZATIONS, default=None,
                   help="remark2 (the paper's) or adaptive state-space regularisation (discrete); "
                        "default: the problem's")
    s.add_argument("--step-rule", choices=STEP_RULES, default=None,
                   help="fixed gamma (the paper), or backtracking on the local model's prediction; "
                        "default: the problem's")
    s.add_argument("--ode-solver", choices=ODE_SOLVERS, default=None,
                   help="continuous method's integrator (rosenbrock23 for stiff problems)")
    s.add_argument("--rtol", type=float, default=None, help="continuous method's relative tolerance")
    s.add_argument("--atol", type=float, default=None, help="continuous method's absolute tolerance")
    s.add_argument("--max-iter", type=int, default=None)
    s.add_argument("--tol-expected", type=float, default=None,
                   help="the expected-change stop (relative; 0: off); default: the problem's, else 1e-10")
    s.add_argument("--preset", choices=("default", "paper"), default="default",
                   help="paper: the paper's fixed gamma = 0.8, Remark 2 alone and explicit Euler over the "
                        "problem's defaults (SolverOptions.paper); default: the faster settings that reach "
                        "the same optimum")
    s.add_argument("--backtracks", type=int, default=None, help="most halvings of gamma per iteration (backtracking)")
    s.add_argument("--max-state", type=float, default=None, help="a rollout beyond this |x| has escaped (diverged)")
    s.add_argument("--mu-init", type=float, default=None,
                   help="the minimiser's regularisation each member starts with (adaptive)")
    s.add_argument("--batch", type=int, default=1, help="B members with spread-out starts")
    s.add_argument("--spread", type=float, default=None, help="width of the spread of starts")
    s.add_argument("--vehicle", default=None, help="the quadrotor's vehicle preset (quadrotor problems)")
    s.add_argument("--no-adversary", action="store_true", help="drop the maximiser: standard DDP")
    s.add_argument("--model", type=Path, default=None,
                   help="solve on this learned model (a checkpoint of `train`) instead of the analytic one")
    s.add_argument("--adversary", choices=("control", "wind"), default=None,
                   help="where the maximiser acts: control (v adds to u, eq. 44) or wind (v is the wind "
                        "velocity, m_v = 3; a --model trained with wind input); default: the problem's")
    s.add_argument("--u-bounds", type=float, nargs="+", default=None, metavar="LO HI",
                   help="box on the minimiser: LO HI for every component, or m_u LOs then m_u HIs (inf allowed)")
    s.add_argument("--v-bounds", type=float, nargs="+", default=None, metavar="LO HI",
                   help="box on the maximiser, as --u-bounds (the disturbance budget)")
    s.add_argument("--rotor-limits", action="store_true",
                   help="quadrotor: rotor-speed inputs, bounded to the vehicle's limits less a disturbance budget")
    s.add_argument("--compile", action="store_true", default=None,
                   help="torch.compile the discrete method's hot loops (one-off compile, faster large batches)")
    s.add_argument("--compile-chunk", type=int, default=None, metavar="KNOTS",
                   help="with --compile: knots per compiled call (10: fast at small B, longer first compile)")
    s.add_argument("--second-order", action="store_true", default=None,
                   help="discrete method: DDP's second-order terms of the dynamics in the backward pass "
                        "(quadratic convergence near a solution; the step map's second derivatives by torch.func)")
    s.add_argument("--device", default="cpu")
    s.add_argument("--dtype", choices=sorted(DTYPES), default="float64")
    s.add_argument("--out", type=Path, default=None, help="folder for the PNG plots")
    s.add_argument("--json", type=Path, default=None, help="write a JSON summary here")
    s.add_argument("--save", type=Path, default=None,
                   help="save the whole result (trajectories, gains, status) here, for SolveResult.load")
    s.add_argument("--overwrite", action="store_true", help="replace existing plots / JSON / saved result")
    s.add_argument("--quiet", action="store_true", help="no per-iteration progress")
    s.set_defaults(run=run)


def problem_settings(spec: ProblemSpec, args: argparse.Namespace) -> dict:
    """The factory keywords ``args`` ask for: the command's settings, else the problem's defaults."""
    settings = {name: spec.defaults[name] if getattr(args, name) is None else getattr(args, name)
                for name in PROBLEM_SETTINGS}
    parameters = inspect.signature(spec.factory).parameters
    if args.vehicle is not None:
        if "vehicle" not in parameters:
            raise ValueError(f"vehicle: the {args.problem} problem has no vehicle")
        settings["vehicle"] = args.vehicle
    if getattr(args, "adversary", None) is not None:
        if "adversary_kind" not in parameters:
            raise ValueError(f"adversary: the {args.problem} problem has no choice of adversary channel")
        settings["adversary_kind"] = args.adversary
        if args.adversary == "wind" and args.R_v is None:
            settings.pop("R_v")  # the problem's default for a wind in m/s, not the control channel's
    if getattr(args, "model", None) is not None and "model" not in parameters:
        raise ValueError(f"model: the {args.problem} problem takes no learned model")
    if getattr(args, "rotor_limits", False):
        if "rotor_limits" not in parameters:
            raise ValueError(f"rotor_limits: the {args.problem} problem has no rotors to limit")
        settings.update(input="rotor_speeds", rotor_limits=True)
    return settings


def _bounds(name: str, values: list[float] | None, m: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """--u-bounds / --v-bounds as a (lo, hi) pair of (m,) tensors."""
    if values is None:
        return None
    if len(values) == 2:
        values = [values[0]] * m + [values[1]] * m
    if len(values) != 2 * m:
        raise ValueError(f"{name}: expected LO HI, or {m} LOs then {m} HIs, got {len(values)} numbers")
    bounds = torch.tensor(values, dtype=torch.float64)
    return bounds[:m], bounds[m:]


def load_dynamics_model(path: Path):
    """The learned model of a checkpoint (`training.checkpoint.load_model`), as a dynamics module."""
    from torch_gtddp.training.checkpoint import load_model

    return load_model(path)


def build_problem(spec: ProblemSpec, args: argparse.Namespace) -> Problem:
    extra = {}
    if getattr(args, "model", None) is not None:
        extra["model"] = load_dynamics_model(args.model)
    problem = spec.factory(
        **problem_settings(spec, args),
        **extra,
        adversary=not args.no_adversary,
        batch=args.batch,
        dtype=DTYPES[args.dtype],
        device=args.device,
    )
    boxes = {name: _bounds(name, getattr(args, name, None), m)
             for name, m in (("u_bounds", problem.m_u), ("v_bounds", problem.m_v))}
    boxes = {name: box for name, box in boxes.items() if box is not None}
    return dataclasses.replace(problem, **boxes) if boxes else problem


def build_options(spec: ProblemSpec, args: argparse.Namespace) -> SolverOptions:
    """The solver options ``args`` ask for: the command's, else the problem's, else the
    option's own default; the method's fixed settings win over a problem's defaults."""
    method = METHODS[args.method]
    plain = SolverOptions()
    defaults = spec.solver_defaults(args.method, problem_settings(spec, args))
    if getattr(args, "preset", "default") == "paper":
        paper = SolverOptions.paper()
        defaults = {**defaults, **{name: getattr(paper, name) for name in PAPER_FIELDS}}
    chosen = {}
    for name in SOLVER_SETTINGS:
        given = getattr(args, name.replace("-", "_"), None)
        if given is not None:
            chosen[name] = given
        elif name in method.fixed_settings:
            chosen[name] = method.fixed_settings[name]
        else:
            chosen[name] = defaults.get(name, getattr(plain, name))
    options = SolverOptions(**chosen)
    require_supported(method, options)  # refused by name here, before any solving
    return options


def run(args: argparse.Namespace) -> int:
    spec = PROBLEMS[args.problem]
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"error: --device {args.device}: CUDA is not available here", file=sys.stderr)
        return 2
    outputs = _planned_outputs(args)
    clash = [p for p in outputs if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(map(str, clash))}; pass --overwrite", file=sys.stderr)
        return 2
    try:
        problem = build_problem(spec, args)
        options = build_options(spec, args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    result = solve(problem, options=options, progress=None if args.quiet else _print_progress)
    print(summary_table(result, problem, spec, args))
    if args.out is not None:
        for path in _write_plots(result, args.out, spec, problem):
            print(f"wrote {path}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result_to_json(result), indent=2))
        print(f"wrote {args.json}")
    if args.save is not None:
        print(f"wrote {result.save(args.save, overwrite=True)}")
    return 0


def _planned_outputs(args: argparse.Namespace) -> list[Path]:
    plots = [] if args.out is None else [args.out / f for f in ("states.png", "controls.png", "cost.png")]
    return plots + [p for p in (args.json, args.save) if p is not None]


def _write_plots(result: SolveResult, out: Path, spec: ProblemSpec, problem: Problem) -> list[Path]:
    from torch_gtddp.plotting import plot_result

    target = spec.target(problem)
    return plot_result(result, out, spec.state_names, target=None if target is None else target.detach().cpu().numpy(),
                       control_names=spec.control_names)


def _print_progress(iteration: int, cost: torch.Tensor, running: int) -> None:
    print(
        f"iter {iteration:4d}  cost min {float(cost.min()):.6g}  mean {float(cost.mean()):.6g}  "
        f"running {running}/{cost.numel()}",
        file=sys.stderr,
        flush=True,
    )


def summary_table(result: SolveResult, problem: Problem, spec: ProblemSpec, args: argparse.Namespace,
                  max_rows: int = 20) -> str:
    """A per-member table (the first ``max_rows``), status counts and wall time."""
    label = "GT-DDP" if problem.m_v else "DDP"
    lines = [
        f"{label} {result.method} on {args.problem}: B={problem.batch_size}, N={problem.num_steps}, "
        f"dt={problem.dt:g}, t_f={problem.t_f:g}, dtype={args.dtype}, device={args.device}",
        f"{'member':>6}  {'start':<22} {'iters':>5}  {'final cost':>14}  status",
    ]
    B = problem.batch_size
    for b in range(min(B, max_rows)):
        lines.append(
            f"{b:>6}  {spec.describe_member(problem, b):<22} {int(result.iterations[b]):>5}  "
            f"{float(result.cost[b]):>14.8g}  {result.status[b].value}"
        )
    if B > max_rows:
        lines.append(f"{'...':>6}  ({B - max_rows} more members)")
    counts = {s.value: sum(1 for x in result.status if x is s) for s in Status}
    lines.append("status: " + ", ".join(f"{k} {v}" for k, v in counts.items() if v))
    for b, (s, msg) in enumerate(zip(result.status, result.messages)):
        if s is not Status.CONVERGED and b < max_rows:
            lines.append(f"  member {b}: {msg}")
    lines.append(
        f"wall time {result.wall_time_s:.3f} s ({result.wall_time_s / B * 1e3:.3f} ms per problem), "
        f"iterations max {int(result.iterations.max())}"
    )
    return "\n".join(lines)


def result_to_json(result: SolveResult) -> dict:
    """The per-member lists the command's ``--json`` writes."""
    return {
        "method": result.method,
        "cost": result.cost.tolist(),
        "iterations": result.iterations.tolist(),
        "status": [s.value for s in result.status],
        "messages": list(result.messages),
        "final_state": result.x[:, -1].tolist(),
        "cost_history": result.cost_history.tolist(),
        "clamped_u": result.clamped_u.tolist(),
        "clamped_v": result.clamped_v.tolist(),
        "no_saddle_knots": result.no_saddle_knots.tolist(),
        "wall_time_s": result.wall_time_s,
    }
