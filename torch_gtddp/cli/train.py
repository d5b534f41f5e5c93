"""``python -m torch_gtddp train``: fit a learned quadrotor model to a folder of flight logs."""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from torch_gtddp.models.vehicles import VEHICLES


def register(commands) -> None:
    """Add the ``train`` command to an argparse subparsers object."""
    p = commands.add_parser(
        "train",
        help="train a learned (residual or full) quadrotor model on flight logs",
        description="Split the logs by flight into train / validation / test, fit the model (one-step plus "
        "multi-step loss, AdamW, early stopping), write the checkpoint and a loss-curve PNG beside it.",
    )
    p.add_argument("--logs", required=True, help="folder of flight logs (.npz / .csv)")
    p.add_argument("--out", required=True, help="checkpoint file to write, e.g. model.pt")
    p.add_argument("--vehicle", required=True, help=f"one of {', '.join(VEHICLES)}")
    form = p.add_mutually_exclusive_group()
    form.add_argument(
        "--residual",
        dest="form",
        action="store_const",
        const="residual",
        help="analytic model plus a learned correction (default)",
    )
    form.add_argument("--full", dest="form", action="store_const", const="full", help="learned accelerations")
    p.set_defaults(form="residual")
    p.add_argument("--wind-input", action="store_true", help="the model sees the logged wind (airspeed features)")
    p.add_argument("--adversary", default="control", help="where v acts: control (default) | wind (needs --wind-input)")
    p.add_argument("--epochs", type=int, default=None, help="most epochs (default: TrainingOptions' default)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, the weights and the batches")
    p.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint and loss curve")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def loss_curve_path(checkpoint: Path) -> Path:
    """Where the loss curve goes: beside the checkpoint, ``<stem>_loss.png``."""
    return checkpoint.with_name(checkpoint.stem + "_loss.png")


def run(args: argparse.Namespace) -> int:
    """Train and write; 0 on success, 2 on bad input (message on stderr)."""
    from torch_gtddp.training.checkpoint import fingerprint_files, save_model
    from torch_gtddp.training.fit import TrainingOptions, save_loss_curve, train_model
    from torch_gtddp.training.logs import load_logs
    from torch_gtddp.training.model import LearnedModelConfig

    out = Path(args.out)
    curve = loss_curve_path(out)
    clash = [str(p) for p in (out, curve) if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(clash)}; pass --overwrite", file=sys.stderr)
        return 2
    if not out.parent.is_dir():
        print(f"error: --out: folder {out.parent} does not exist", file=sys.stderr)
        return 2
    try:
        config = LearnedModelConfig(
            vehicle=args.vehicle, form=args.form, wind_input=args.wind_input, adversary=args.adversary
        )
        extra = {} if args.epochs is None else {"epochs": args.epochs}
        options = TrainingOptions(device=args.device, seed=args.seed, progress=not args.quiet, **extra)
        logs = load_logs(args.logs)
        if len(logs) < 3:
            raise ValueError(
                f"--logs: {args.logs} holds {len(logs)} flights, need at least 3 (train, validation, test)"
            )
        model, report = train_model(logs, config, options)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    sources = [Path(log.source) for log in logs]
    used = [sources[i] for i in report.split["train"] + report.split["validation"]]
    metadata = {
        "training": {
            "options": report.options,
            "split": {k: [sources[i].name for i in v] for k, v in report.split.items()},
            "best_epoch": report.best_epoch,
            "epochs_run": report.epochs_run,
            "stopped_early": report.stopped_early,
            "wall_time_s": report.wall_time_s,
            "final_validation_loss": report.validation_loss[report.best_epoch],
            "rollout_scales": report.rollout_scales,
            "logs_folder": str(args.logs),
        },
        "fingerprint": fingerprint_files(sources),
        # Per-file hashes of the flights the model saw, so evaluate can warn about overlap.
        "training_files": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in used},
    }
    save_model(model, out, metadata, overwrite=args.overwrite)
    save_loss_curve(report, curve, overwrite=args.overwrite)
    split = report.split
    print(
        f"trained {config.form} model ({'with' if config.wind_input else 'without'} wind input) on "
        f"{len(split['train'])} flights, validated on {len(split['validation'])}, held out {len(split['test'])} "
        f"({', '.join(sources[i].name for i in split['test'])})"
    )
    best = report.best_epoch
    print(
        f"{report.epochs_run} epochs in {report.wall_time_s:.1f} s, best epoch {best + 1}, "
        f"validation loss {report.validation_loss[best]:.4g} "
        f"(one-step {report.validation_one_step[best]:.4g}, multi-step {report.validation_rollout[best]:.4g})"
    )
    print(f"wrote {out} and {curve}")
    return 0
