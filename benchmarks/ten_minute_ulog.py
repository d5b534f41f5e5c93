"""Time to load and to train on one long ULog: a rotorpy flight written as PX4 would log it.

    python benchmarks/ten_minute_ulog.py --out out/ten_minute [--duration 600] [--rate 50] [--seed 5]

Flies one rotorpy flight of ``--duration`` seconds in constant wind: a minimum-snap path
through 60 random waypoints in a 6 x 6 x 2 m box, timed to end 60 s before the log does, then
a hover (a steady figure-eight would vary its commands too little to identify a thrust map,
and no real ten-minute flight is one manoeuvre). It writes it as a ULog with every topic at
``--rate`` (`flight_log_aims`' conversion: no rotor speeds; motor outputs, thrust setpoint,
wind estimate) and ground spans around it, then times `load_log` on it and the ``train``
command on it as a user would run it (one log: cut into 20 s segments for the split). Writes ``timing.json`` to --out.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from flight_log_aims import write_ulogs

from torch_gtddp.training.logs import load_log
from torch_gtddp.training.simulate import build_trajectory, draw_wind, fly, rotorpy_quad_params


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True)
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import numpy as np

    rng = np.random.default_rng(args.seed)
    points = np.column_stack((rng.uniform(-3, 3, 60), rng.uniform(-3, 3, 60), rng.uniform(1.0, 3.0, 60)))
    length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
    path = {"kind": "minsnap", "points": points.tolist(), "v_avg": length / max(args.duration - 60.0, 1.0)}
    build_trajectory(path)  # checks the settings before the long flight
    wind = draw_wind(rng, "constant")
    start = time.perf_counter()
    log = fly(path, wind, quad_params=rotorpy_quad_params("rotorpy-hummingbird"), duration=args.duration, rate=100.0,
              source="long flight")  # fmt: skip
    simulate_s = time.perf_counter() - start
    if log is None:
        print("error: the long flight crashed", file=sys.stderr)
        return 2
    ulog = write_ulogs([log], out / "ulog", args.rate, 1500.0)[0]
    start = time.perf_counter()
    loaded = load_log(ulog, rate=args.rate)
    load_s = time.perf_counter() - start
    command = [sys.executable, "-m", "torch_gtddp", "train", "--logs", str(ulog), "--out", str(out / "model.pt"),
               "--command", "motors", "--wind-input", "--rate", str(args.rate), "--quiet", "--overwrite"]  # fmt: skip
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    train_s = time.perf_counter() - start
    print(result.stdout)
    if result.returncode:
        print(result.stderr, file=sys.stderr)
        return result.returncode
    timing = {"duration_s": args.duration, "rate_hz": args.rate, "samples": loaded.num_samples,
              "file_bytes": ulog.stat().st_size, "simulate_s": simulate_s, "load_s": load_s,
              "train_command_s": train_s, "command": " ".join(command[1:])}  # fmt: skip
    (out / "timing.json").write_text(json.dumps(timing, indent=2))
    print(json.dumps(timing, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
