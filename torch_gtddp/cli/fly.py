"""``python -m torch_gtddp fly PATH``: fly a controller in closed loop on a tracking path, R runs, and report."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from torch_gtddp.flight.cases import (
    CONTROLLERS,
    ESTIMATORS,
    TRUTHS,
    FlightCase,
    case_settings,
    check_planning_model,
    fly_case,
    reference_positions,
)
from torch_gtddp.flight.runner import deadline_summary
from torch_gtddp.flight.wind_figures import (
    plot_wind_estimate,
    plot_worst_case_wind,
    wind_estimate_error,
    wind_estimate_lag,
    worst_case_summary,
)
from torch_gtddp.models.figure8 import PATHS
from torch_gtddp.models.paths import Path as ReferencePath
from torch_gtddp.models.paths import csv_path
from torch_gtddp.reports import json_ready
from torch_gtddp.simulator.wind import WIND_KINDS, Wind
from torch_gtddp.statistics import mean_confidence_interval

OUTPUTS = ("paths.png", "tracking_error.png", "rotor_speeds.png", "latency.png")
WIND_OUTPUTS = ("wind_estimate.png",)  # with a wind estimate
GAME_OUTPUTS = ("worst_wind.png",)  # with the budgeted wind game


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``fly`` command to the command line's subcommands."""
    f = commands.add_parser("fly", help="fly a controller (MPC, an offline policy, or rotorpy's SE3) in closed loop",
                            description=__doc__)
    f.add_argument("path", nargs="?", default=None,
                   help=f"a registered path to track: {', '.join(PATHS)}; leave it out with --trajectory")
    f.add_argument("--trajectory", type=Path, default=None, metavar="FILE",
                   help="track your own path instead of a registered one: a CSV of timed waypoints (a header "
                        "t, x, y, z, optionally yaw, which must be 0; t [s] strictly increasing from >= 0), flown "
                        "along the minimum-snap spline through them, at rest at the first and the last; the "
                        "default --duration is the last waypoint's time")
    f.add_argument("--controller", default="mpc", help=f"one of {', '.join(CONTROLLERS)} (default mpc)")
    f.add_argument("--no-adversary", action="store_true", help="DDP instead of GT-DDP")
    f.add_argument("--Rv", type=float, default=None,
                   help="the game's R_v: in units of R_u (default: the path's, 20); with --wind-budget on the wind "
                        "[(m/s)^-2] (default 1)")
    f.add_argument("--horizon", type=float, default=1.0, help="MPC horizon [s] (a multiple of --dt)")
    f.add_argument("--resolve-every", type=int, default=1, help="control steps between MPC solves")
    f.add_argument("--iterations", type=int, default=1, help="MPC iterations per solve (0: to convergence)")
    f.add_argument("--estimator", choices=("on",) + ESTIMATORS, default="generic",
                   help="the MPC's disturbance estimate: generic (on: on the accelerations), wind (the wind through "
                        "the planning model's wind input: the --model's, or without --model the analytic model with "
                        "rotorpy's drag), known-wind (the truth's wind, a reference) or off")
    f.add_argument("--bandwidth", type=float, default=None,
                   help="the generic estimate's corner [rad/s] (default 4; 1 on a translational model)")
    f.add_argument("--wind-process-noise", type=float, default=FlightCase.wind_process_noise,
                   help="the wind estimate's random walk [m/s per sqrt(s)]")
    f.add_argument("--wind-measurement-noise", type=float, default=FlightCase.wind_measurement_noise,
                   help="the wind estimate's acceleration noise density [m/s^2 per sqrt(Hz)]")
    f.add_argument("--wind-budget", type=float, default=None, metavar="B",
                   help="GT-DDP against the wind: the maximiser is the wind's deviation from the estimate, in a "
                        "box of B m/s per axis (needs --estimator wind or known-wind; without --model it plans on "
                        "the analytic model with rotorpy's drag)")
    f.add_argument("--control-budget", type=float, nargs=2, default=None, metavar=("F", "M"),
                   help="GT-DDP in the control channel with the maximiser in a box: F N of thrust and M N m of "
                        "each moment (--controller mpc or policy)")
    f.add_argument("--model", default=None,
                   help="plan on a learned model (a train checkpoint): a 16-state one, or a translational one "
                        "(trained on logs without rotor speeds), which flies with --controller mpc and the generic "
                        "estimate, sending rotorpy collective thrust and attitude commands (cmd_ctatt)")
    f.add_argument("--threads", type=int, default=None,
                   help="the MPC step's torch (and numba) threads, the process's own restored after each step "
                        "(default: the step's choice, 1 below 16 runs)")
    f.add_argument("--deadline-ms", type=float, default=None, metavar="MS",
                   help="enforce an MPC step deadline of MS ms: a solve that ends later is not flown at that step, "
                        "which flies the last plan's feedback law (the flight then depends on the machine's speed); "
                        "default: steps timed against the control period, every plan flown")
    f.add_argument("--compile", action="store_true",
                   help="the MPC's derivatives through torch.compile (a one-off compile, then faster steps)")
    f.add_argument("--truth", default="rotorpy-batched", help=f"one of {', '.join(TRUTHS)} (default rotorpy-batched)")
    f.add_argument("--wind", default="none", help=f"one of {', '.join(WIND_KINDS)}")
    f.add_argument("--wind-vector", type=float, nargs="+", default=None, metavar="V",
                   help="X Y Z: the constant wind, or the mean of the gusts or the sinusoid [m/s]")
    f.add_argument("--gust-intensity", type=float, nargs="+", default=None, metavar="S",
                   help="X Y Z: the Dryden gusts' standard deviation, or the sinusoid's amplitude [m/s]")
    f.add_argument("--gust-frequency", type=float, nargs="+", default=None, metavar="F",
                   help="X Y Z: the sinusoid's frequency [Hz] (default 0.2 each)")
    f.add_argument("--mass-scale", type=float, default=1.0, help="the flown vehicle's mass over the model's")
    f.add_argument("--sling", action="store_true", help="21 %% of the mass on a 0.57 m cable (our own model)")
    f.add_argument("--runs", type=int, default=1, help="runs (different start errors and gusts)")
    f.add_argument("--seed", type=int, default=0, help="seed of the start errors and gusts")
    f.add_argument("--start-error", type=float, default=0.05, help="start position error per axis, std [m]")
    f.add_argument("--duration", type=float, default=None,
                   help="flight time [s] (default: one period, or up to the --trajectory's last waypoint)")
    f.add_argument("--dt", type=float, default=0.01, help="control step [s]")
    f.add_argument("--out", type=Path, default=None, help="folder for the PNGs")
    f.add_argument("--json", type=Path, default=None, help="write the figures of the runs to this JSON file")
    f.add_argument("--overwrite", action="store_true", help="replace existing PNGs / JSON")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.set_defaults(run=run)


def _three(name: str, values: list[float] | None, default=(0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    if values is None:
        return default
    if len(values) != 3:
        raise ValueError(f"--{name}: expected 3 components X Y Z, got {len(values)}")
    return tuple(values)


def tracked_path(args: argparse.Namespace) -> str | ReferencePath:
    """The path to fly: the positional registered name, or the minimum-snap path through the
    ``--trajectory`` CSV's waypoints (one of the two); a ValueError names the argument."""
    trajectory = getattr(args, "trajectory", None)
    if trajectory is None:
        if args.path is None:
            raise ValueError(f"path: expected one of {tuple(PATHS)}, or --trajectory FILE")
        if args.path not in PATHS:
            raise ValueError(f"path: expected one of {tuple(PATHS)}, got {args.path!r}")
        return args.path
    if args.path is not None:
        raise ValueError(f"--trajectory: flies the file's own path; leave out the registered path {args.path!r}")
    try:
        return csv_path(trajectory)
    except ValueError as error:  # csv_path names its argument `file`: here it is the flag
        raise ValueError(f"--trajectory: {str(error).removeprefix('file: ')}") from None


def build_case(args: argparse.Namespace) -> FlightCase:
    """The `FlightCase` of the command line's flags; a ValueError names the bad one."""
    if args.wind not in WIND_KINDS:
        raise ValueError(f"--wind: expected one of {WIND_KINDS}, got {args.wind!r}")
    vector = _three("wind-vector", args.wind_vector)
    intensity = _three("gust-intensity", args.gust_intensity)
    frequency = _three("gust-frequency", args.gust_frequency, (0.2, 0.2, 0.2))
    if args.wind in ("none",) and (args.wind_vector or args.gust_intensity):
        raise ValueError("--wind-vector, --gust-intensity: given with --wind none")
    wind = Wind(kind=args.wind, vector=vector, intensity=intensity, frequency=frequency)
    if args.runs < 1:
        raise ValueError(f"--runs: expected an integer >= 1, got {args.runs}")
    if args.iterations < 0:
        raise ValueError(f"--iterations: expected an integer >= 0 (0: to convergence), got {args.iterations}")
    path = tracked_path(args)
    if args.controller not in CONTROLLERS:
        raise ValueError(f"--controller: expected one of {CONTROLLERS}, got {args.controller!r}")
    try:
        return FlightCase(path=path, controller=args.controller, adversary=not args.no_adversary, R_v=args.Rv,
                          horizon=args.horizon, resolve_every=args.resolve_every,
                          iterations=None if args.iterations == 0 else args.iterations,
                          estimator="generic" if args.estimator == "on" else args.estimator,
                          bandwidth=args.bandwidth, wind_process_noise=args.wind_process_noise,
                          wind_measurement_noise=args.wind_measurement_noise, wind_budget=args.wind_budget,
                          control_budget=None if args.control_budget is None else tuple(args.control_budget),
                          compile=args.compile, model=args.model,
                          truth=args.truth, wind=wind, mass_scale=args.mass_scale, sling=args.sling, runs=args.runs,
                          seed=args.seed, start_error=args.start_error, duration=args.duration, dt=args.dt,
                          threads=args.threads, deadline_ms=args.deadline_ms)
    except ValueError as error:  # FlightCase names its field; say which flag that is
        raise ValueError(f"--{str(error).split(':')[0].replace('_', '-')}: {str(error).split(':', 1)[1].strip()}"
                         if ":" in str(error) else str(error)) from error


def flight_report(flight, case: FlightCase) -> dict:
    """The JSON figures of a flight: per-run RMSE, its mean and 95 % CI, crashes, latency, deadline misses."""
    rmse = flight.rmse
    finite = rmse[~flight.crashed]
    report = {
        "controller": case.label,
        "truth": flight.truth,
        "runs": flight.runs,
        "rmse_m": [None if not math.isfinite(v) else v for v in rmse.tolist()],
        "rmse_mean_m": float(finite.mean()) if finite.numel() else None,
        "rmse_ci95_m": None,
        "crashed": int(flight.crashed.sum()),
        "crashed_runs": flight.crashed.nonzero().flatten().tolist(),
        "wall_time_s": flight.wall_time_s,
        "case": case_settings(case),
    }
    if finite.numel() >= 2:
        ci = mean_confidence_interval(finite)
        report["rmse_ci95_m"] = [ci.low, ci.high]
    latency = flight.stats.get("latency_ms")
    if latency:
        values = np.asarray(latency)
        report["latency_ms"] = {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
                                "max": float(values.max()), "solves": int(values.size),
                                "per_run_p50": float(np.percentile(values, 50)) / flight.runs}
    deadline = deadline_summary(flight.stats)
    if deadline is not None:
        report["deadline"] = deadline
    if "threads" in flight.stats:
        report["step_threads"] = flight.stats["threads"]
    if "failures" in flight.stats:
        report["solve_failures"] = flight.stats["failures"]
    if "fallbacks" in flight.stats:  # solves that flew the DDP step: the horizon game had no saddle point
        report["fallbacks"] = flight.stats["fallbacks"]
    if case.controller == "mpc" and case.estimator in ("wind", "known-wind") and "estimates" in flight.stats:
        report["wind_estimate"] = {**wind_estimate_error(flight), "lag_s": wind_estimate_lag(flight)}
        if case.wind_budget is not None:
            report["worst_case_wind"] = worst_case_summary(flight, case.wind_budget)
    if case.control_budget is not None and "planned_v" in flight.stats:
        report["worst_case_control"] = control_worst_case(flight, case.control_budget)
    return report


def control_worst_case(flight, budget: tuple[float, float]) -> dict:
    """The control-channel game's planned worst case over the runs that did not crash: the largest
    |v| in thrust [N] and in the moments [N m], and the fraction of steps with a component on the box."""
    planned = flight.stats["planned_v"].numpy()[~flight.crashed.numpy()]
    force, moment = np.abs(planned[..., 0]), np.abs(planned[..., 1:]).max(-1, initial=0.0)
    box = np.asarray((budget[0],) + (budget[1],) * 3)
    on_box = (np.abs(planned) >= box * (1 - 1e-9)) & (box > 0)
    return {"budget_N": budget[0], "budget_N_m": budget[1],
            "max_force_N": float(force.max()) if force.size else None,
            "max_moment_N_m": float(moment.max()) if moment.size else None,
            "on_box_fraction": float(on_box.any(-1).mean()) if on_box.size else None}


def planned_outputs(case: FlightCase) -> tuple[str, ...]:
    """The PNGs ``fly --out`` writes for the case."""
    names = OUTPUTS
    if case.controller == "mpc" and case.estimator in ("wind", "known-wind"):
        names += WIND_OUTPUTS + (GAME_OUTPUTS if case.wind_budget is not None else ())
    return names


def shown(value: float | None, spec: str) -> str:
    """A figure of the summary, or "-" where the flight has none (every run crashed)."""
    return "-" if value is None or not math.isfinite(value) else format(value, spec)


def run(args: argparse.Namespace) -> int:
    try:
        case = build_case(args)
        check_planning_model(case)  # a model the path's task cannot take, named before any flight
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    planned = [args.out / name for name in planned_outputs(case)] if args.out else []
    planned += [args.json] if args.json else []
    clash = [p for p in planned if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(map(str, clash))}; pass --overwrite", file=sys.stderr)
        return 2
    flight = fly_case(case, progress=not args.quiet)
    report = flight_report(flight, case)
    ci = report["rmse_ci95_m"]
    mean = report["rmse_mean_m"]
    print(f"{case.label} on {case.path} in {flight.truth}, wind {case.wind.kind}: {flight.runs} runs, "
          f"{report['crashed']} crashed, {flight.wall_time_s:.1f} s")
    print("position RMSE [m]: " + ("-" if mean is None else f"{mean:.4f}")
          + ("" if ci is None else f" [{ci[0]:.4f}, {ci[1]:.4f}] (95 % CI)"))
    if "latency_ms" in report:
        lat = report["latency_ms"]
        print(f"solve step: median {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms for "
              f"{flight.runs} runs" + (f" on {report['step_threads']} threads" if "step_threads" in report else ""))
    if "deadline" in report:
        late = report["deadline"]
        print(f"deadline {late['deadline_ms']:g} ms ({'enforced' if late['enforced'] else 'timed'}): "
              f"{late['missed']} of {late['steps']} steps missed it"
              + (f", the worst by {late['worst_miss_ms']:.2f} ms" if late["missed"] else "")
              + f"; slowest step {late['slowest_step_ms']:.2f} ms")
    if "fallbacks" in report:
        fallbacks, failures = report["fallbacks"], report.get("solve_failures", [])
        print(f"solves: {sum(fallbacks)} flew the DDP step where the game had no saddle point "
              f"(in {sum(f > 0 for f in fallbacks)} of {flight.runs} runs), {sum(failures)} kept the last plan")
    if "wind_estimate" in report:
        est = report["wind_estimate"]
        lags = ", ".join(f"{axis} {lag:.2f} s" for axis, lag in est["lag_s"].items() if lag is not None)
        print(f"wind estimate: RMS error after {est['after_s']:g} s {shown(est['rms_mean_m_s'], '.3f')} m/s"
              + (f", lag {lags}" if lags else ""))
    if "worst_case_wind" in report:
        worst = report["worst_case_wind"]
        on_box = None if worst["on_box_fraction"] is None else 100 * worst["on_box_fraction"]
        print(f"worst-case wind: up to {shown(worst['max_m_s'], '.2f')} m/s from the estimate "
              f"(mean {shown(worst['mean_m_s'], '.2f')}), on the {worst['budget_m_s']:g} m/s box at "
              f"{shown(on_box, '.0f')} % of the steps")
    if report.get("worst_case_control", {}).get("max_force_N") is not None:
        worst = report["worst_case_control"]
        print(f"worst-case input: up to {worst['max_force_N']:.3g} N of the {worst['budget_N']:g} N thrust budget and "
              f"{worst['max_moment_N_m']:.3g} N m of the {worst['budget_N_m']:g} N m moment budget, on the box at "
              f"{100 * worst['on_box_fraction']:.0f} % of the steps")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(json_ready(report), indent=2, allow_nan=False))
        print(f"wrote {args.json}")
    if args.out:
        from torch_gtddp.flight.plots import plot_flight

        target = reference_positions(case, flight.t).numpy()
        title = f"{case.label} on {case.path}"
        written = plot_flight(flight, target, args.out, title)
        if "wind_estimate" in report:
            written.append(plot_wind_estimate(flight, args.out, f"wind estimate: {title}"))
        if "worst_case_wind" in report:
            written.append(plot_worst_case_wind(flight, case.wind_budget, args.out, f"worst-case wind: {title}"))
        for path in written:
            print(f"wrote {path}")
    return 0
