"""`python -m torch_gtddp robustness pendulum|quadrotor`: GT-DDP against DDP, Monte Carlo."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from torch_gtddp.robustness.pendulum import PendulumRobustnessSettings, format_table, run_pendulum_experiment
from torch_gtddp.robustness.plots import plot_pendulum_report

OUTPUTS = {"pendulum": ("robustness.json", "noise.png", "bias.png")}


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``robustness`` command to the command line's subcommands."""
    r = commands.add_parser("robustness", help="GT-DDP against DDP under disturbances, Monte Carlo",
                            description=__doc__)
    r.add_argument("experiment", choices=sorted(OUTPUTS), help="which experiment")
    r.add_argument("--out", type=Path, required=True, help="folder for the JSON table and the PNGs")
    r.add_argument("--runs", type=int, default=None, help="runs per case (default: the experiment's)")
    r.add_argument("--seed", type=int, default=0, help="seed of the disturbance draws")
    r.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    r.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    planned = [args.out / name for name in OUTPUTS[args.experiment]]
    clash = [p for p in planned if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(map(str, clash))}; pass --overwrite", file=sys.stderr)
        return 2
    settings = PendulumRobustnessSettings(seed=args.seed)
    try:
        if args.runs is not None:
            if args.runs < 2:
                raise ValueError(f"runs: expected an integer >= 2, got {args.runs}")
            settings = dataclasses.replace(settings, runs=args.runs)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    report = run_pendulum_experiment(settings, progress=True)
    report["wall_time_s"] = time.perf_counter() - started
    print(format_table(report, "final_error"))
    print()
    print(format_table(report, "cost"))
    print(f"\n{settings.runs} runs per case, {report['wall_time_s']:.1f} s")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "robustness.json").write_text(json.dumps(report, indent=2))
    for path in [args.out / "robustness.json", *plot_pendulum_report(report, args.out)]:
        print(f"wrote {path}")
    return 0
