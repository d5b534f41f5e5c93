"""``python -m torch_gtddp train``: fit a learned model to flight logs, ours or a user's own.

Logs with rotor speeds and their commands, of a vehicle preset (``--vehicle``): the 16-state
residual model, as on our simulator's logs; per-motor commands of a preset: the same model on
rotor speeds estimated from them (`training.rotor_estimate`). Logs without either (a PX4 ULog, a CSV with PWM or
a normalised thrust command): the translational model, on top of a thrust map identified
from the logs (`training.thrust_map`); ``--vehicle-description`` or the flags ``--mass``,
``--command``, ``--pwm-range``, ``--thrust-map`` say what the command is. The model is chosen
by validation (`training.selection`): the closed-form linear head, a network, and the head with
a network on top, in two sizes, fitted within ``--budget`` seconds, the lowest validation
multi-step (rollout) loss kept; ``--family`` or ``--hidden-sizes`` fit one family only. What is learned is
printed as soon as it is known (the clock, the thrust map and its candidate forms); the model
is saved as soon as it is trained, and the held-out flights are scored after, as ``evaluate``
would, so a failing evaluation never loses it.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

from torch_gtddp.models.vehicles import VEHICLES
from torch_gtddp.reports import json_ready
from torch_gtddp.training.selection import DEFAULT_BUDGET_S, FAMILIES, GRID_SIZES

COMMANDS = ("rotor_speeds", "motors", "pwm", "collective")


def register(commands) -> None:
    """Add the ``train`` command to an argparse subparsers object."""
    p = commands.add_parser(
        "train",
        help="train a learned quadrotor model on flight logs (ours, PX4 ULog, or any CSV through a mapping)",
        description="Split the logs by flight into train / validation / test, fit the candidate models (the "
        "linear head in closed form, networks by one-step plus multi-step loss and AdamW) within a time budget, "
        "keep the one with the lowest validation multi-step loss, write the checkpoint and a loss-curve PNG beside it, "
        "and print the candidate table and the held-out flights' evaluation table.",
    )
    p.add_argument("--logs", required=True, nargs="+", help="flight logs: folders or files (.npz, .csv, .ulg)")
    p.add_argument("--out", required=True, help="checkpoint file to write, e.g. model.pt")
    p.add_argument("--vehicle", default=None,
                   help=f"a vehicle preset ({', '.join(VEHICLES)}): the 16-state model on logs with rotor speeds")
    add_log_arguments(p)
    d = p.add_argument_group("vehicle description (logs without rotor speeds)")
    d.add_argument("--vehicle-description", default=None, help="TOML or JSON file (see docs/flight_logs.md)")
    d.add_argument("--mass", type=float, default=None, help="mass [kg]; without it the thrust map is in m/s^2")
    d.add_argument("--command", choices=COMMANDS, default=None,
                   help="what the log's command is (default: the first the logs hold, in this order)")
    d.add_argument("--pwm-range", type=float, nargs=2, default=None, metavar=("ZERO", "FULL"),
                   help="pulse widths [us] of zero and full command (default 1000 2000)")
    d.add_argument("--thrust-map", choices=("quadratic", "affine"), default=None,
                   help="form of the command -> thrust map (default quadratic)")
    d.add_argument("--motor-order", type=int, nargs=4, default=None, metavar="M",
                   help="with --vehicle and per-motor commands: the log's motor (1-based) for each of the "
                   "preset's rotors (PX4 quad X on rotorpy-hummingbird: 3 1 4 2)")
    d.add_argument("--segment", type=float, default=None, metavar="SECONDS",
                   help="cut every log into segments of this length for the split (default: only when there "
                   "are fewer than 3 logs, into 20 s segments)")
    form = p.add_mutually_exclusive_group()
    form.add_argument("--residual", dest="form", action="store_const", const="residual",
                      help="analytic model plus a learned correction (default)")
    form.add_argument("--full", dest="form", action="store_const", const="full",
                      help="learned accelerations (16-state model only)")
    p.set_defaults(form="residual")
    p.add_argument("--wind-input", action="store_true", help="the model sees the logged wind (airspeed features)")
    p.add_argument("--adversary", default="control", help="where v acts: control (default) | wind (needs --wind-input)")
    p.add_argument("--family", choices=FAMILIES, default=None,
                   help="fit this family only: the linear head alone (closed form), a network alone, or the head "
                   "with a network on top (default: every family, the lowest validation multi-step loss kept)")
    p.add_argument("--hidden-sizes", type=int, nargs="+", default=None, metavar="N",
                   help="fit this width only: the network's hidden layers (on top of the linear head unless "
                   f"--family network); 0 for the head alone (default: {' and '.join(map(grid_label, GRID_SIZES))})")
    p.add_argument("--budget", type=float, default=DEFAULT_BUDGET_S, metavar="SECONDS",
                   help=f"wall time for the model fits together (default {DEFAULT_BUDGET_S:g}, which trains a "
                   "10-minute log in about a minute on 2 cores; 0: no limit): the head first, then each network "
                   "an equal share of what is left, its epochs planned to fit it; a run the budget limits "
                   "depends on the machine's speed")
    p.add_argument("--epochs", type=int, default=None, help="most epochs (default: TrainingOptions' default)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, the weights and the batches")
    p.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint and loss curve")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def grid_label(sizes: tuple[int, ...]) -> str:
    return "x".join(map(str, sizes))


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """The options that say how to read logs, shared with ``evaluate``."""
    g = p.add_argument_group("reading logs")
    g.add_argument("--mapping", default=None, help="mapping file (TOML/JSON) for CSV logs in another layout")
    g.add_argument("--rate", type=float, default=None,
                   help="resample ULogs and mapped CSVs onto this clock [Hz] (ULog default 50)")
    g.add_argument("--height-threshold", type=float, default=None,
                   help="ULog: airborne above this height over the ground at arming [m] (default 0.3)")
    g.add_argument("--max-gap", type=float, default=None,
                   help="ULog: the longest gap or NaN span the resampling bridges [s] (default 0.2)")


def log_options(args: argparse.Namespace, saved: dict | None = None):
    """`LogOptions` from the command line, over ``saved`` ones (a checkpoint's) where given."""
    from torch_gtddp.training.log_options import LogOptions

    base = LogOptions.from_dict(saved) if saved else LogOptions()
    ulog = base.ulog
    for name in ("height_threshold", "max_gap"):
        if getattr(args, name) is not None:
            ulog = dataclasses.replace(ulog, **{name: getattr(args, name)})
    rate = args.rate if args.rate is not None else base.rate
    if rate is not None:
        ulog = dataclasses.replace(ulog, rate=rate)
    return LogOptions(mapping=args.mapping if args.mapping is not None else base.mapping, rate=rate, ulog=ulog)


def loss_curve_path(checkpoint: Path) -> Path:
    """Where the loss curve goes: beside the checkpoint, ``<stem>_loss.png``."""
    return checkpoint.with_name(checkpoint.stem + "_loss.png")


def vehicle_description(args: argparse.Namespace):
    """The description file, with the flags over it."""
    from torch_gtddp.training.vehicle_description import VehicleDescription, read_vehicle_description

    description = read_vehicle_description(args.vehicle_description) if args.vehicle_description else \
        VehicleDescription()
    changes = {name: getattr(args, name) for name in ("mass", "command", "thrust_map") if getattr(args, name)}
    if args.pwm_range is not None:
        changes["pwm_range"] = tuple(args.pwm_range)
    if args.motor_order is not None:
        changes["motor_order"] = tuple(args.motor_order)
    if args.vehicle is not None and description.vehicle is None and changes.get("command") == "rotor_speeds":
        changes["vehicle"] = args.vehicle
    return dataclasses.replace(description, **changes) if changes else description


def run(args: argparse.Namespace) -> int:
    """Train and write; 0 on success, 2 on bad input (message on stderr), 1 where the model was
    trained and saved but its held-out evaluation failed (the message says why)."""
    from tqdm.auto import tqdm

    from torch_gtddp.models.vehicles import vehicle_params
    from torch_gtddp.training.checkpoint import fingerprint_files, save_model
    from torch_gtddp.training.dataset import split_flights
    from torch_gtddp.training.evaluate import evaluate_models, format_table
    from torch_gtddp.training.fit import DEFAULT_MODEL_CONFIG, TrainingOptions, save_loss_curve, train_model
    from torch_gtddp.training.log_options import model_kind, segments_for_split
    from torch_gtddp.training.model import LearnedModelConfig
    from torch_gtddp.training.rotor_estimate import estimated_rotor_log
    from torch_gtddp.training.selection import candidate_grid, select_model
    from torch_gtddp.training.thrust_map import identify_thrust_map
    from torch_gtddp.training.translational_fit import DEFAULT_CONFIG as DEFAULT_TRANSLATIONAL_CONFIG
    from torch_gtddp.training.translational_fit import train_translational

    out = Path(args.out)
    curve = loss_curve_path(out)
    clash = [str(p) for p in (out, curve) if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(clash)}; pass --overwrite", file=sys.stderr)
        return 2
    if not out.parent.is_dir():
        print(f"error: --out: folder {out.parent} does not exist", file=sys.stderr)
        return 2
    # The fits in order: the thrust map (logs without rotor speeds), each candidate model, the held-out scores.
    stages = tqdm(total=2 + len(FAMILIES) * len(GRID_SIZES), desc="train", unit="fit", disable=args.quiet,
                  leave=False)  # fmt: skip

    def say(line: str) -> None:
        """Print as soon as known, above the progress bar."""
        if args.quiet:
            print(line, flush=True)
        else:
            stages.write(line)

    try:
        if args.vehicle is not None and args.vehicle not in VEHICLES:
            raise ValueError(f"vehicle: expected one of {', '.join(VEHICLES)}, got {args.vehicle!r}")
        description = vehicle_description(args)
        reading = log_options(args)
        files = reading.paths(args.logs)
        logs, clock_note = reading.load_on_one_clock(files)
        for log in logs:
            for line in log.provenance:
                say(line)
        if clock_note:
            say(clock_note)
        kind = model_kind(logs, description, args.vehicle)
        pieces, segment_note = segments_for_split(logs, args.segment)
        if segment_note:
            say(segment_note)
        extra = {} if args.epochs is None else {"epochs": args.epochs}
        options = TrainingOptions(device=args.device, seed=args.seed, progress=not args.quiet, **extra)
        fit_report = None
        sizes = None if args.hidden_sizes is None else tuple(n for n in args.hidden_sizes if n)
        candidates = candidate_grid(args.family, sizes, head_alone=args.form == "residual")
        stages.total = 2 + len(candidates)
        stages.refresh()
        if kind == "estimated":
            # The thrust map from the flights training may see, then rotor speeds from it for every piece.
            split = split_flights(len(pieces), validation=options.validation_fraction, test=options.test_fraction,
                                  seed=options.seed)  # fmt: skip
            per_motor = description if description.command else dataclasses.replace(
                description, command="motors" if all(p.motor_cmd is not None for p in pieces) else "pwm")
            fit_report = identify_thrust_map([pieces[i] for i in split.train + split.validation], per_motor)
            say("\n".join(fit_report.lines()))
            params = vehicle_params(args.vehicle or description.vehicle)
            pieces = [estimated_rotor_log(p, fit_report.map, params, description.motor_order) for p in pieces]
            say(pieces[0].provenance[-1])
            kind_label = "16-state model on estimated rotor speeds"
        stages.update()

        def candidate_done(result) -> None:
            say(result.row())
            stages.update()

        if kind in ("quadrotor", "estimated"):
            # The candidates differ from these configs in the head and the network only; the full
            # form's network gives the accelerations themselves, so it starts from the config's defaults.
            base = DEFAULT_MODEL_CONFIG if args.form == "residual" else LearnedModelConfig()
            config = dataclasses.replace(base, vehicle=args.vehicle or description.vehicle, form=args.form,
                                         wind_input=args.wind_input, adversary=args.adversary)  # fmt: skip
            say(selection_header(pieces, candidates, options, args.budget))
            model, report, selection = select_model(candidates, lambda c, o: train_model(pieces, c, o), config,
                                                    options, args.budget, candidate_done)  # fmt: skip
            if kind == "quadrotor":
                kind_label = f"{config.form} 16-state model"
        else:
            if args.form == "full" or args.adversary != "control":
                raise ValueError("--full and --adversary wind apply to the 16-state model; these logs train the "
                                 "translational model (no rotor speeds, or no --vehicle)")
            # The thrust map from the flights training may see, never from the held-out ones.
            split = split_flights(len(pieces), validation=options.validation_fraction, test=options.test_fraction,
                                  seed=options.seed)  # fmt: skip
            fit_report = identify_thrust_map([pieces[i] for i in split.train + split.validation], description)
            say("\n".join(fit_report.lines()))
            config = dataclasses.replace(DEFAULT_TRANSLATIONAL_CONFIG, wind_input=args.wind_input)
            say(selection_header(pieces, candidates, options, args.budget))
            thrust_map = fit_report.map
            model, report, selection = select_model(
                candidates, lambda c, o: train_translational(pieces, thrust_map, c, o), config, options, args.budget,
                candidate_done)  # fmt: skip
            kind_label = "translational model"
    except (ValueError, FileNotFoundError, ImportError) as error:
        stages.close()
        print(f"error: {error}", file=sys.stderr)
        return 2
    say(selection.choice_line())
    names = [log.source for log in pieces]
    used_files = {Path(pieces[i].source.split(" [")[0]) for i in report.split["train"] + report.split["validation"]}
    metadata = {
        "training": {
            "kind": kind,
            "options": report.options,
            "split": {k: [names[i] for i in v] for k, v in report.split.items()},
            "best_epoch": report.best_epoch,
            "epochs_run": report.epochs_run,
            "stopped_early": report.stopped_early,
            "wall_time_s": report.wall_time_s,
            "final_validation_loss": report.validation_loss[report.best_epoch],
            "family": selection.chosen_candidate.label,
            "model_selection": selection.to_dict(),
            "rollout_scales": report.rollout_scales,
            "logs": [str(p) for p in files],
            "log_options": reading.to_dict(),
            # The clock the model trained on, which `evaluate` puts new flights on.
            "clock_rate_hz": 1.0 / pieces[0].dt,
            "clock": clock_note,
            "segments": segment_note,
            "provenance": {log.source: list(log.provenance) for log in logs if log.provenance},
            "vehicle_description": description.to_dict(),
            "thrust_map_fit": None if fit_report is None else fit_report.to_dict(),
            # What `evaluate` needs to estimate rotor speeds in new logs as training did.
            "rotor_estimate": None if kind != "estimated" else {
                "thrust_map": fit_report.map.to_dict(), "motor_order": description.to_dict()["motor_order"]},
            "held_out_evaluation": None,
        },
        "fingerprint": fingerprint_files(files),
        # Per-file hashes of the files the model saw, so evaluate can warn about overlap.
        "training_files": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(used_files)},
    }
    # Saved before anything is scored, so a failing evaluation never loses the trained model.
    save_model(model, out, strict_metadata(metadata), overwrite=args.overwrite)
    save_loss_curve(report, curve, overwrite=args.overwrite)
    split = report.split
    say(
        f"trained {kind_label} ({'with' if args.wind_input else 'without'} wind input) on {len(split['train'])} "
        f"flights, validated on {len(split['validation'])}, held out {len(split['test'])} "
        f"({', '.join(Path(names[i]).name for i in split['test'])})"
    )
    best = report.best_epoch
    losses = (f"validation loss {report.validation_loss[best]:.4g} (one-step {report.validation_one_step[best]:.4g}, "
              f"multi-step {report.validation_rollout[best]:.4g})")  # fmt: skip
    if not any(True for _ in model.network.parameters()):
        say(f"no network: the linear head on the aero products fitted in closed form (robust least squares) in "
            f"{report.wall_time_s:.1f} s, {losses}")  # fmt: skip
    else:
        say(f"{report.epochs_run} epochs in {report.wall_time_s:.1f} s, best epoch {best + 1}, {losses}")
    say(f"wrote {out} and {curve}")
    try:
        evaluation = evaluate_models([pieces[i] for i in split["test"]], model)
    except (ValueError, RuntimeError) as error:
        stages.close()
        print(f"error: the held-out evaluation failed ({error}); the trained model is kept in {out}", file=sys.stderr)
        return 1
    stages.update()
    stages.close()
    metadata["training"]["held_out_evaluation"] = evaluation
    save_model(model, out, strict_metadata(metadata), overwrite=True)
    print("held-out flights:")
    print(format_table(evaluation))
    return 0


def strict_metadata(metadata: dict) -> dict:
    """Metadata as strict JSON holds it: anything JSON lacks as its string, a figure that could
    not be computed (a diverged rollout) as null."""
    return json_ready(json.loads(json.dumps(metadata, default=str)))


def selection_header(pieces, candidates, options, budget: float) -> str:
    """The line above the candidate table: which flights validate, and the budget."""
    from torch_gtddp.training.dataset import split_flights

    split = split_flights(len(pieces), validation=options.validation_fraction, test=options.test_fraction,
                          seed=options.seed)  # fmt: skip
    names = ", ".join(Path(pieces[i].source).name for i in split.validation)
    limit = f"within a budget of {budget:g} s" if budget else "without a time budget"
    return (f"fitting {len(candidates)} candidate model(s) {limit}, ranked by the validation multi-step loss on "
            f"{len(split.validation)} held-out flight(s) ({names}):")
