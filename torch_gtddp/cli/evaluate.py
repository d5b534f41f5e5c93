"""``python -m torch_gtddp evaluate``: analytic against learned model on held-out flight logs.

The logs may be of any format ``train`` reads; they are read with the options the model was
trained with (its checkpoint keeps them), each overridden by the flags given here, and put on
the clock the model trained on. The JSON written is strict: a figure no rollout could give (all
diverged) is null, and the diverged start points are counted per flight.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from torch_gtddp.cli.train import add_log_arguments, log_options
from torch_gtddp.reports import write_json

FIGURES = ("accelerations.png", "error_histograms.png")


def register(commands) -> None:
    """Add the ``evaluate`` command to an argparse subparsers object."""
    p = commands.add_parser(
        "evaluate",
        help="compare the analytic and a learned model on held-out flight logs",
        description="One-step acceleration RMSE against central differences and open-loop position error "
        "after 0.5 s and 1.0 s under the logged commands, analytic against learned, with the cut in percent.",
    )
    p.add_argument("--logs", required=True, nargs="+", help="held-out flight logs: folders or files (.npz, .csv, .ulg)")
    p.add_argument("--model", required=True, help="checkpoint written by `train`")
    add_log_arguments(p)
    p.add_argument("--json", default=None, help="write the results as JSON to this file")
    p.add_argument("--out", default=None, help="folder for the PNGs (accelerations over one flight, error histograms)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate and print the table; 0 on success, 2 on bad input (message on stderr)."""
    from torch_gtddp.training.checkpoint import load_checkpoint
    from torch_gtddp.training.evaluate import acceleration_figure, error_histogram_figure, evaluate_models, format_table

    outputs = ([Path(args.json)] if args.json else []) + ([Path(args.out) / f for f in FIGURES] if args.out else [])
    clash = [str(p) for p in outputs if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(clash)}; pass --overwrite", file=sys.stderr)
        return 2
    if args.json and not Path(args.json).parent.is_dir():
        print(f"error: --json: folder {Path(args.json).parent} does not exist", file=sys.stderr)
        return 2
    try:
        model, metadata = load_checkpoint(args.model)
        training = metadata.get("training", {})
        reading = log_options(args, training.get("log_options"))
        files = reading.paths(args.logs)
        # On the clock the model trained on, so that every horizon is a whole number of steps of every flight.
        logs, clock_note = reading.load_on_one_clock(files, args.rate or training.get("clock_rate_hz"))
        for line in [line for log in logs for line in log.provenance] + ([clock_note] if clock_note else []):
            print(line)
        estimate = metadata.get("training", {}).get("rotor_estimate")
        if estimate is not None:
            # The model trained on rotor speeds estimated from the commands: estimate them here too.
            from torch_gtddp.models.vehicles import vehicle_params
            from torch_gtddp.training.rotor_estimate import estimated_rotor_log
            from torch_gtddp.training.thrust_map import ThrustMap

            thrust_map, params = ThrustMap.from_dict(estimate["thrust_map"]), vehicle_params(model.config.vehicle)
            logs = [log if log.has_rotor_speeds else estimated_rotor_log(log, thrust_map, params,
                                                                          estimate["motor_order"]) for log in logs]
        results = evaluate_models(logs, model)
    except (ValueError, FileNotFoundError, ImportError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    seen = set(metadata.get("training_files", {}).values())
    overlap = [p for p in files if hashlib.sha256(p.read_bytes()).hexdigest() in seen]
    if overlap:
        print(
            f"warning: {len(overlap)} of these {len(files)} files were used in training: the figures are not held-out",
            file=sys.stderr,
        )
    results["trained_on_overlap"] = len(overlap)
    print(format_table(results))
    if args.json:
        write_json(args.json, results, indent=2, sort_keys=True)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        acceleration_figure(logs[0], model).savefig(Path(args.out) / FIGURES[0], dpi=110)
        error_histogram_figure(logs, model).savefig(Path(args.out) / FIGURES[1], dpi=110)
    return 0
