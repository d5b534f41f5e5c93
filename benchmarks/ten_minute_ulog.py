"""Time to load and to train on one long ULog: a rotorpy flight written as PX4 would log it.

    python benchmarks/ten_minute_ulog.py --out out/ten_minute [--duration 600] [--rate 50] [--seed 5]

Flies one rotorpy flight of ``--duration`` seconds in constant wind along a smooth path that
sums three sinusoids per axis (periods 8-60 s, speeds up to about 2.5 m/s, climbs and
descents between 1.5 and 3.5 m): a steady figure-eight would vary its commands too little to
identify a thrust map, and a minimum-snap tour through many waypoints overshoots to the
ground. It writes it as a ULog with every topic at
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

import numpy as np
from flight_log_aims import write_ulogs

from torch_gtddp.simulator.vehicle import rotorpy_quad_params
from torch_gtddp.training import simulate
from torch_gtddp.training.logs import load_log
from torch_gtddp.training.simulate import draw_wind, fly


class SumOfSines:
    """A rotorpy flat-output trajectory: per axis ``c + sum_j a_j sin(w_j t + p_j)``, yaw 0."""

    def __init__(self, rng: np.random.Generator):
        self.centre = np.array([0.0, 0.0, 2.5])
        self.w = rng.uniform(2 * np.pi / 60, 2 * np.pi / 8, (3, 3))
        self.a = rng.uniform(0.3, 1.0, (3, 3)) / self.w * np.array([[0.9], [0.9], [0.25]])
        self.p = rng.uniform(0, 2 * np.pi, (3, 3))

    def update(self, t: float) -> dict:
        phase = self.w * t + self.p
        out = {"x": self.centre + (self.a * np.sin(phase)).sum(1)}
        for name, order in (("x_dot", 1), ("x_ddot", 2), ("x_dddot", 3), ("x_ddddot", 4)):
            out[name] = (self.a * self.w**order * np.sin(phase + order * np.pi / 2)).sum(1)
        out.update(yaw=0.0, yaw_dot=0.0, yaw_ddot=0.0)
        return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True)
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    trajectory = SumOfSines(rng)
    wind = draw_wind(rng, "constant")
    path = {"kind": "hover", "x0": trajectory.update(0.0)["x"].tolist(), "start_offset": [0.0, 0.0, 0.0],
            "start_velocity": trajectory.update(0.0)["x_dot"].tolist()}  # fmt: skip
    start = time.perf_counter()
    # fly() builds its trajectory from the path settings; this flight's path is the sum of sines.
    original = simulate.build_trajectory
    simulate.build_trajectory = lambda settings: trajectory
    try:
        log = fly(path, wind, quad_params=rotorpy_quad_params("rotorpy-hummingbird"), duration=args.duration,
                  rate=100.0, source="long flight")  # fmt: skip
    finally:
        simulate.build_trajectory = original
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
