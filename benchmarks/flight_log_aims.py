"""Simulator logs converted to what real vehicles record, then identified, trained on and scored.

    python benchmarks/flight_log_aims.py --train out/data/A_train --test out/data/A_test --out out/aims/A \
        [--forms ulog csv_pwm csv_collective] [--rate 50] [--wind-input] [--overwrite]

Each rotorpy log (rotor speeds, their commands, wind; 100 Hz) is converted, without its rotor
speeds, to:

* ``ulog``: PX4 topics written as a ULog at ``--rate`` (vehicle_local_position,
  vehicle_attitude, vehicle_angular_velocity in NED/FRD with w-first quaternions;
  actuator_motors = w_cmd / w_max, as an ESC whose command sets the rotor speed;
  vehicle_thrust_setpoint = mean_i (w_cmd,i / w_max)^2; the wind as PX4's horizontal
  estimate), every topic sampled at the rate (the logger keeps every other 100 Hz command at
  50 Hz), with ground and disarmed spans around the flight; read back by `train`'s reader;
* ``csv_pwm`` and ``csv_collective``: one CSV per flight in NED/FRD with w-first quaternions,
  cm, km/h and deg/s, PWM = 1000 + 1000 w_cmd / w_max per motor in one list cell and the
  normalised collective thrust in percent, read through a mapping file; trained on the PWM
  (quadratic map) or on the collective command (affine map).

For each form: the thrust map identified from the training flights (against rotorpy's true
``4 k_eta (x w_max)^2 / m`` over the commands flown), the translational model trained with
`TrainingOptions`' defaults, and the evaluation on the test flights. Writes
``<out>/<form>.json`` and prints the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the ULog writer lives with the tests

from scipy.spatial.transform import Rotation  # noqa: E402
from ulog_writer import D, FlightSignals, P, write_flight_ulog  # noqa: E402

from torch_gtddp.models.vehicles import vehicle_params  # noqa: E402
from torch_gtddp.training.evaluate import evaluate_models, format_table  # noqa: E402
from torch_gtddp.training.fit import TrainingOptions  # noqa: E402
from torch_gtddp.training.logs import FlightLog, load_log, load_logs  # noqa: E402
from torch_gtddp.training.thrust_map import identify_thrust_map  # noqa: E402
from torch_gtddp.training.translational_fit import DEFAULT_CONFIG, train_translational  # noqa: E402
from torch_gtddp.training.vehicle_description import VehicleDescription  # noqa: E402

FORMS = ("ulog", "csv_pwm", "csv_collective")
MAPPING = """time = { column = "time_us", unit = "us" }
frames = { world = "NED", body = "FRD", quaternion = "wxyz" }
rate = RATE

[fields]
pos = { columns = ["n_cm", "e_cm", "d_cm"], unit = "cm" }
vel = { columns = ["vn", "ve", "vd"], unit = "km/h" }
quat = { columns = ["qw", "qx", "qy", "qz"] }
body_rates = { columns = ["p", "q", "r"], unit = "deg/s" }
motor_pwm = { column = "pwm" }
thrust_cmd = { column = "thrust_percent", unit = "percent" }
wind = { columns = ["wind_n", "wind_e", "wind_d"] }
"""


def signals(log: FlightLog, w_max: float) -> FlightSignals:
    x = (log.rotor_speeds_cmd / w_max).numpy()
    return FlightSignals(log.t.numpy(), log.pos.numpy(), log.vel.numpy(), log.quat.numpy(), log.body_rates.numpy(),
                         {"motor_cmd": x, "thrust_cmd": (x**2).mean(-1), "wind": log.wind.numpy()})  # fmt: skip


def write_ulogs(logs, folder: Path, rate: float, w_max: float) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    step = round(1.0 / (rate * logs[0].dt))
    paths = []
    for i, log in enumerate(logs):
        flight = signals(log, w_max)
        keep = slice(None, None, step)
        wind = flight.commands["wind"][keep].copy()
        wind[:, 2] = 0.0  # PX4's estimate is horizontal
        sampled = FlightSignals(flight.t[keep], flight.pos[keep], flight.vel[keep], flight.quat[keep],
                                flight.body_rates[keep], {"motor_cmd": flight.commands["motor_cmd"][keep],
                                                          "thrust_cmd": flight.commands["thrust_cmd"][keep],
                                                          "wind": wind})  # fmt: skip
        paths.append(write_flight_ulog(folder / f"flight_{i:03d}.ulg", sampled))
    return paths


def write_csvs(logs, folder: Path, w_max: float) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, log in enumerate(logs):
        flight = signals(log, w_max)
        q = Rotation.from_matrix(P @ Rotation.from_quat(flight.quat).as_matrix() @ D).as_quat()
        pos, vel, rates = flight.pos @ P.T, flight.vel @ P.T, flight.body_rates @ D.T
        wind = flight.commands["wind"] @ P.T
        pwm = 1000.0 + 1000.0 * flight.commands["motor_cmd"]
        lines = ["time_us,n_cm,e_cm,d_cm,vn,ve,vd,qw,qx,qy,qz,p,q,r,pwm,thrust_percent,wind_n,wind_e,wind_d"]
        for k in range(flight.t.size):
            cells = [str(round(flight.t[k] * 1e6)), *(repr(float(100 * v)) for v in pos[k]),
                     *(repr(float(3.6 * v)) for v in vel[k]), repr(float(q[k, 3])), *(repr(float(v)) for v in q[k, :3]),
                     *(repr(float(np.degrees(v))) for v in rates[k]),
                     '"[' + ", ".join(repr(float(v)) for v in pwm[k]) + ']"',
                     repr(float(100 * flight.commands["thrust_cmd"][k])),
                     *(repr(float(v)) for v in wind[k])]  # fmt: skip
            lines.append(",".join(cells))
        path = folder / f"flight_{i:03d}.csv"
        path.write_text("\n".join(lines) + "\n")
        paths.append(path)
    return paths


def true_thrust_error(fit, params, w_max: float) -> dict:
    """Max and RMS relative error of the identified map against rotorpy's 4 k_eta (x w_max)^2 / m,
    equal motors, over the collective-equivalent commands flown (1st-99th percentile)."""
    low, high = fit.command_range
    grid = torch.linspace(low, high, 200, dtype=torch.float64)
    if fit.map.command == "collective":
        # x = mean_i (w_cmd,i / w_max)^2: the true specific thrust is 4 k_eta w_max^2 x / m.
        true = 4 * params.thrust_coefficient * w_max**2 * grid / params.mass
        mapped = fit.map.specific_thrust(grid.unsqueeze(-1))
    else:
        true = 4 * params.thrust_coefficient * (grid * w_max) ** 2 / params.mass
        # PWM is normalised by its range, so x is the same number for both per-motor commands.
        mapped = fit.map.specific_thrust(grid.unsqueeze(-1).expand(-1, 4))
    relative = mapped / true - 1
    return {"max_percent": 100 * float(relative.abs().max()), "rms_percent": 100 * float(relative.pow(2).mean().sqrt()),
            "range": [low, high]}  # fmt: skip


def _tuples(config: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", required=True)
    parser.add_argument("--test", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--forms", nargs="+", default=list(FORMS), choices=FORMS)
    parser.add_argument("--rate", type=float, default=50.0, help="ULog topics' rate and the CSVs' clock [Hz]")
    parser.add_argument("--config", default="{}",
                        help="JSON overrides of the translational model's default config (train's)")
    parser.add_argument("--options", default="{}", help="JSON overrides of TrainingOptions")
    parser.add_argument("--no-wind-input", action="store_true", help="train without the wind as an input")
    parser.add_argument("--vehicle", default="rotorpy-hummingbird")
    parser.add_argument("--horizontal-wind", action="store_true",
                        help="log only the horizontal wind in the CSV forms too, as PX4's estimate (the ULog) does")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    params = vehicle_params(args.vehicle)
    w_max = params.rotor_speed_max
    sets = {"train": load_logs(args.train), "test": load_logs(args.test)}
    for form in args.forms:
        target = out / f"{form}.json"
        if target.exists() and not args.overwrite:
            print(f"{target} exists; skipping (--overwrite to redo)")
            continue
        converted, timing = {}, {}
        for name, logs in sets.items():
            folder = out / f"{form}_{name}"
            start = time.perf_counter()
            if form == "ulog":
                paths = write_ulogs(logs, folder, args.rate, w_max)
                converted[name] = [load_log(p, rate=args.rate) for p in paths]
            else:
                if args.horizontal_wind:
                    logs = [dataclasses.replace(log, wind=log.wind * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64))
                            for log in logs]  # fmt: skip
                paths = write_csvs(logs, folder, w_max)
                (folder / "map.toml").write_text(MAPPING.replace("RATE", repr(float(args.rate))))
                converted[name] = [load_log(p, mapping=folder / "map.toml") for p in paths]
            timing[f"convert_and_load_{name}_s"] = time.perf_counter() - start
        command, form_map = {"ulog": ("motors", "quadratic"), "csv_pwm": ("pwm", "quadratic"),
                             "csv_collective": ("collective", "affine")}[form]  # fmt: skip
        description = VehicleDescription(command=command, thrust_map=form_map)
        train = converted["train"]
        options = TrainingOptions(**{"progress": False, **json.loads(args.options)})
        config = dataclasses.replace(DEFAULT_CONFIG, **{"wind_input": not args.no_wind_input,
                                                        **_tuples(json.loads(args.config))})  # fmt: skip
        # The thrust map from the flights training may see (the default split's train and validation).
        from torch_gtddp.training.dataset import split_flights

        split = split_flights(len(train), validation=options.validation_fraction, test=options.test_fraction,
                              seed=options.seed)  # fmt: skip
        start = time.perf_counter()
        fit = identify_thrust_map([train[i] for i in split.train + split.validation], description)
        model, report = train_translational(train, fit.map, config, options)
        timing["identify_and_train_s"] = time.perf_counter() - start
        results = evaluate_models(converted["test"], model)
        document = {"form": form, "thrust_map_fit": fit.to_dict(), "thrust_map_error": true_thrust_error(fit, params,
                    w_max), "evaluation": results, "best_epoch": report.best_epoch, "timing": timing,
                    "config": config.to_dict(), "options": report.options}  # fmt: skip
        target.write_text(json.dumps(document, indent=2))
        print(f"== {form} ({args.train} -> {args.test})")
        print("\n".join(fit.lines()))
        error = document["thrust_map_error"]
        print(f"  against rotorpy's true thrust over the commands flown: max {error['max_percent']:.2f} %, "
              f"RMS {error['rms_percent']:.2f} %")
        print(format_table(results))
        print(f"  {timing}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
