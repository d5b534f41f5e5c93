"""Sweep training settings by their cross-distribution error: train on one generator's flights,
score on another's.

    python benchmarks/training_sweep.py --train out/data/A_train --score out/data/B_select \
        [--score out/data/A_select] --out out/sweep [--only NAME ...] [--overwrite]

Each setting (`SETTINGS`, or the JSON file given with --settings) names overrides of
`LearnedModelConfig` ("config") and `TrainingOptions` ("options") over `BASE_CONFIG` and
`BASE_OPTIONS`, the defaults before this sweep (so "defaults" is that starting point, whatever
the library's defaults are now); every run takes the 16-state residual model on
rotorpy-hummingbird with wind input. The script trains each,
evaluates on every --score folder, writes ``<out>/<name>.json`` (options, training time, the
evaluation tables) and prints one line per setting and folder:

    name  folder  translational cut %  rotational cut %  position 1.0 s ratio analytic/learned

Settings already written are skipped unless --overwrite, so an interrupted sweep resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from torch_gtddp.training.evaluate import evaluate_models
from torch_gtddp.training.fit import TrainingOptions, train_model
from torch_gtddp.training.logs import load_logs
from torch_gtddp.training.model import LearnedModelConfig

BASIC = ["airspeed_body", "gravity_body", "body_rates", "rotor_speeds", "input"]
NO_INPUT = ["airspeed_body", "gravity_body", "body_rates", "rotor_speeds"]
AERO = BASIC + ["aero_products"]
AERO_NO_INPUT = NO_INPUT + ["aero_products"]
HUBER = {"one_step_loss": "huber"}
FIT = {"linear_fit": "huber"}
SETTINGS = {
    "defaults": {},
    "no_input": {"config": {"features": NO_INPUT}},
    "aero": {"config": {"features": AERO}},
    "no_input_huber": {"config": {"features": NO_INPUT}, "options": HUBER},
    "aero_huber": {"config": {"features": AERO}, "options": HUBER},
    "aero_linear": {"config": {"features": AERO, "linear_head": True}},
    "aero_linear_huber": {"config": {"features": AERO, "linear_head": True}, "options": HUBER},
    "aero_linear_no_input_huber": {"config": {"features": AERO_NO_INPUT, "linear_head": True}, "options": HUBER},
    "aero_linear_huber_128": {"config": {"features": AERO, "linear_head": True, "hidden_sizes": [128, 128]},
                              "options": HUBER},
    "aero_linear_huber_one_step": {"config": {"features": AERO, "linear_head": True},
                                   "options": {**HUBER, "rollout_weight": 0.0}},
    "aero_linear_huber_rollout03": {"config": {"features": AERO, "linear_head": True},
                                    "options": {**HUBER, "rollout_weight": 0.3}},
    "aero_linear_huber_wd01": {"config": {"features": AERO, "linear_head": True},
                               "options": {**HUBER, "weight_decay": 0.1}},
    "aero_linear_huber_120": {"config": {"features": AERO, "linear_head": True}, "options": {**HUBER, "epochs": 120}},
    "aero_linear_huber_select_one_step": {"config": {"features": AERO, "linear_head": True},
                                          "options": {**HUBER, "selection": "one_step"}},
    "aero_linear_huber_delta03": {"config": {"features": AERO, "linear_head": True},
                                  "options": {**HUBER, "huber_delta": 0.3}},
    # The linear head fitted in closed form (robust least squares) before the network trains.
    "fit_frozen_huber": {"config": {"features": AERO, "linear_head": True},
                         "options": {**FIT, "train_linear_head": False, **HUBER}},
    "fit_trained_huber": {"config": {"features": AERO, "linear_head": True}, "options": {**FIT, **HUBER}},
    "fit_frozen_mse": {"config": {"features": AERO, "linear_head": True},
                       "options": {**FIT, "train_linear_head": False}},
    "fit_frozen_huber_no_input": {"config": {"features": AERO_NO_INPUT, "linear_head": True},
                                  "options": {**FIT, "train_linear_head": False, **HUBER}},
    "fit_frozen_huber_wd2": {"config": {"features": AERO, "linear_head": True},
                             "options": {**FIT, "train_linear_head": False, **HUBER, "weight_decay": 2.0}},
    "fit_frozen_huber_lr3e-4": {"config": {"features": AERO, "linear_head": True},
                                "options": {**FIT, "train_linear_head": False, **HUBER, "learning_rate": 3e-4}},
    "fit_frozen_huber_one_step": {"config": {"features": AERO, "linear_head": True},
                                  "options": {**FIT, "train_linear_head": False, **HUBER, "rollout_weight": 0.0}},
    "fit_frozen_huber_128": {"config": {"features": AERO, "linear_head": True, "hidden_sizes": [128, 128]},
                             "options": {**FIT, "train_linear_head": False, **HUBER}},
    "fit_frozen_huber_16": {"config": {"features": AERO, "linear_head": True, "hidden_sizes": [16, 16]},
                            "options": {**FIT, "train_linear_head": False, **HUBER}},
    # No network: the closed-form robust linear head on the aero products is the learned part.
    "linear_only": {"config": {"features": AERO, "linear_head": True, "hidden_sizes": []},
                    "options": {**FIT, "train_linear_head": False}},
    "linear_only_ridge1e-5": {"config": {"features": AERO, "linear_head": True, "hidden_sizes": []},
                              "options": {**FIT, "train_linear_head": False, "linear_ridge": 1e-5}},
    "linear_only_ridge3e-5": {"config": {"features": AERO, "linear_head": True, "hidden_sizes": []},
                              "options": {**FIT, "train_linear_head": False, "linear_ridge": 3e-5}},
    "linear_only_ridge1e-4": {"config": {"features": AERO, "linear_head": True, "hidden_sizes": []},
                              "options": {**FIT, "train_linear_head": False, "linear_ridge": 1e-4}},
    "linear_only_ridge1e-3": {"config": {"features": AERO, "linear_head": True, "hidden_sizes": []},
                              "options": {**FIT, "train_linear_head": False, "linear_ridge": 1e-3}},
    "fit_frozen_huber_epochs20": {"config": {"features": AERO, "linear_head": True},
                                  "options": {**FIT, "train_linear_head": False, **HUBER, "epochs": 20}},
}  # fmt: skip


# Every setting starts from these, the defaults before the sweep, whatever today's defaults are:
# the basic features, a 64 x 64 network, squared errors, no linear head.
BASE_CONFIG = {"features": BASIC, "hidden_sizes": [64, 64], "linear_head": False}
BASE_OPTIONS = {"one_step_loss": "mse", "linear_fit": "zero", "train_linear_head": True}


def run_setting(name: str, setting: dict, train_logs, scores: dict, seed: int) -> dict:
    config = LearnedModelConfig(**{"vehicle": "rotorpy-hummingbird", "wind_input": True,
                                   **_tuples({**BASE_CONFIG, **setting.get("config", {})})})  # fmt: skip
    options = TrainingOptions(**{"progress": False, "seed": seed, **BASE_OPTIONS, **setting.get("options", {})})
    start = time.perf_counter()
    model, report = train_model(train_logs, config, options)
    row = {"name": name, "setting": setting, "config": config.to_dict(), "options": report.options,
           "train_time_s": time.perf_counter() - start,
           "best_epoch": report.best_epoch, "epochs_run": report.epochs_run, "scores": {}}  # fmt: skip
    for folder, logs in scores.items():
        row["scores"][folder] = evaluate_models(logs, model)
    return row


def _tuples(config: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}


def summary_line(row: dict, folder: str) -> str:
    result = row["scores"][folder]
    cut = result["cut_percent"]
    ratio = result["analytic"]["position_error_1.0s"] / result["learned"]["position_error_1.0s"]
    return (f"{row['name']:32s} {Path(folder).name:10s} {cut['accel_rmse']:6.1f} {cut['angular_accel_rmse']:6.1f} "
            f"{ratio:7.1f}x  ({row['train_time_s']:.0f} s, best epoch {row['best_epoch'] + 1})")  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", required=True, help="folder of training flights")
    parser.add_argument("--score", action="append", required=True, help="folder of flights to score on (repeat)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--settings", default=None, help="JSON file {name: {config: {...}, options: {...}}}")
    parser.add_argument("--only", nargs="+", default=None, help="run only these settings")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    settings = json.loads(Path(args.settings).read_text()) if args.settings else SETTINGS
    if args.only:
        unknown = [n for n in args.only if n not in settings]
        if unknown:
            print(f"error: --only: unknown setting(s) {unknown}", file=sys.stderr)
            return 2
        settings = {n: settings[n] for n in args.only}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train_logs = load_logs(args.train)
    scores = {folder: load_logs(folder) for folder in args.score}
    for name, setting in settings.items():
        path = out / f"{name}.json"
        if path.exists() and not args.overwrite:
            row = json.loads(path.read_text())
        else:
            row = run_setting(name, setting, train_logs, scores, args.seed)
            row["train_folder"] = args.train
            path.write_text(json.dumps(row, indent=2))
        for folder in args.score:
            if folder in row["scores"]:
                print(summary_line(row, folder), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
