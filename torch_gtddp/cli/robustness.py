"""`python -m torch_gtddp robustness pendulum|quadrotor`: GT-DDP against DDP, Monte Carlo."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from torch_gtddp.robustness import pendulum, quadrotor
from torch_gtddp.robustness.plots import plot_pendulum_report, plot_quadrotor_report

OUTPUTS = {"pendulum": ("robustness.json", "noise.png", "bias.png"),
           "quadrotor": ("robustness.json", "rmse.png", "paths.png", "rv_sweep.png")}


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``robustness`` command to the command line's subcommands."""
    r = commands.add_parser("robustness", help="GT-DDP against DDP under disturbances, Monte Carlo",
                            description=__doc__)
    r.add_argument("experiment", choices=sorted(OUTPUTS), help="which experiment")
    r.add_argument("--out", type=Path, required=True, help="folder for the JSON table and the PNGs")
    r.add_argument("--runs", type=int, default=None, help="runs per case (default: the experiment's)")
    r.add_argument("--seed", type=int, default=0, help="seed of the disturbance draws")
    r.add_argument("--paths", nargs="+", default=None, help="quadrotor: figure8 and/or inclined_circle")
    r.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="quadrotor: where its flight sweeps run (`sweep --backend`)")
    r.add_argument("--address", default=None, help="quadrotor, ray: the cluster to join; default: a local Ray")
    r.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    r.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    planned = [args.out / name for name in OUTPUTS[args.experiment]]
    clash = [p for p in planned if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(map(str, clash))}; pass --overwrite", file=sys.stderr)
        return 2
    experiment = pendulum if args.experiment == "pendulum" else quadrotor
    Settings = (pendulum.PendulumRobustnessSettings if args.experiment == "pendulum"
                else quadrotor.QuadrotorRobustnessSettings)
    try:
        settings = Settings(seed=args.seed)
        if args.runs is not None:
            settings = dataclasses.replace(settings, runs=args.runs)
        if args.experiment == "quadrotor" and args.paths is not None:
            settings = dataclasses.replace(settings, paths=tuple(args.paths))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    if args.experiment == "pendulum":
        report = pendulum.run_pendulum_experiment(settings, progress=True)
        text = pendulum.format_table(report, "final_error") + "\n\n" + pendulum.format_table(report, "cost")
    else:
        # The flight sweeps' chunks stay in DIR/sweeps: an interrupted study resumes there.
        report = quadrotor.run_quadrotor_experiment(settings, args.out / "sweeps", progress=True,
                                                    backend=args.backend, address=args.address)
        text = quadrotor.format_table(report)
    report["wall_time_s"] = time.perf_counter() - started
    print(text)
    print(f"\n{settings.runs} runs per case, {report['wall_time_s']:.1f} s")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "robustness.json").write_text(json.dumps(report, indent=2))
    plot = plot_pendulum_report if experiment is pendulum else plot_quadrotor_report
    for path in [args.out / "robustness.json", *plot(report, args.out)]:
        print(f"wrote {path}")
    return 0
