"""Flight logs with what real logs have, written by the tests themselves.

Each flight is a smooth simulator-like flight of `tests.test_train_cli.synthetic_flight`
(its attitude points the thrust along the acceleration, and its commands come from a known
thrust map), written as a CSV the way other people's data sets write them: an unnamed index
column, the quaternion and the four PWM values each in one list-valued cell, a jittered clock
at the flight's own rate; and then one artifact per flight where asked (`Artifacts`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import numpy as np

import tests.test_train_cli as flights
from tests.test_train_cli import COLLECTIVE_AFFINE, PER_MOTOR_QUADRATIC, collective_command, per_motor_commands

# PWM of zero and full command as the logs' ESCs take it: below the assumed 1000-2000 us.
LOGGED_PWM_RANGE = (550.0, 1000.0)
SATURATED_THROTTLE = 1.04  # a collective setpoint beyond what the mixer gives
JITTER = 0.02  # of a step, uniform: a clock that stamps each row a little late or early

MAPPING = """
time = { column = "time_s", unit = "s" }
frames = { world = "ENU", body = "FLU", quaternion = "xyzw" }

[fields]
pos = { columns = ["x", "y", "z"] }
vel = { columns = ["vx", "vy", "vz"] }
quat = { column = "quaternion" }
body_rates = { columns = ["p", "q", "r"] }
motor_pwm = { column = "pwm" }
thrust_cmd = { column = "throttle" }
"""


@dataclass(frozen=True)
class Artifacts:
    """What one flight's CSV carries beyond the common artifacts (index column, list cells, jitter).

    Attributes:
        rate: the flight's own clock [Hz].
        saturated_rows: rows whose throttle is set to `SATURATED_THROTTLE`.
        dropped_rows: rows left out of the file.
        sign_flip_from: the row from which the quaternion is written as -q (None: never).
        throttle_scale: a factor on the throttle (100: percent written as normalised, a unit mistake).
        pwm_scale: a factor on the PWM (1e-3: milliseconds written as microseconds).
        seed: the flight's path.
    """

    rate: float = 50.0
    saturated_rows: tuple[int, ...] = ()
    dropped_rows: tuple[int, ...] = ()
    sign_flip_from: int | None = None
    throttle_scale: float = 1.0
    pwm_scale: float = 1.0
    seed: int = 0


def clean_flight(seed: int, rate: float, duration: float) -> dict:
    """The flight of `synthetic_flight` on a clock of ``rate`` Hz, with its PWM and throttle."""
    with mock.patch.object(flights, "RATE", rate):
        flight = flights.synthetic_flight(seed, duration=duration)
    x = per_motor_commands(flight["s"], flight["t"], "quadratic", PER_MOTOR_QUADRATIC)
    flight["pwm"] = LOGGED_PWM_RANGE[0] + (LOGGED_PWM_RANGE[1] - LOGGED_PWM_RANGE[0]) * x
    flight["throttle"] = collective_command(flight["s"], "affine", COLLECTIVE_AFFINE)
    return flight


def write_artifact_csv(path: Path, artifacts: Artifacts, duration: float = 4.0) -> dict:
    """Write one flight with its artifacts; returns the clean flight and the values as written."""
    flight = clean_flight(artifacts.seed, artifacts.rate, duration)
    rng = np.random.default_rng(100 + artifacts.seed)
    step = 1.0 / artifacts.rate
    t = flight["t"] + JITTER * step * rng.uniform(-1.0, 1.0, flight["t"].size)
    t[0], t[-1] = flight["t"][0], flight["t"][-1]  # the span, and so the mean rate, stays the flight's
    quat = flight["quat"].copy()
    if artifacts.sign_flip_from is not None:
        quat[artifacts.sign_flip_from:] *= -1.0
    throttle = flight["throttle"].copy()
    throttle[list(artifacts.saturated_rows)] = SATURATED_THROTTLE
    throttle = throttle * artifacts.throttle_scale
    pwm = flight["pwm"] * artifacts.pwm_scale
    keep = [k for k in range(t.size) if k not in set(artifacts.dropped_rows)]
    lines = [",time_s,x,y,z,vx,vy,vz,quaternion,p,q,r,pwm,throttle"]  # the index column has no name
    for index, k in enumerate(keep):
        cells = [str(index), repr(float(t[k]))] + [repr(float(v)) for v in (*flight["pos"][k], *flight["vel"][k])]
        cells.append('"[' + ", ".join(repr(float(v)) for v in quat[k]) + ']"')
        cells += [repr(float(v)) for v in flight["body_rates"][k]]
        cells.append('"[' + " ".join(repr(float(v)) for v in pwm[k]) + ']"')
        cells.append(repr(float(throttle[k])))
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n")
    return {"flight": flight, "pwm": pwm[keep], "throttle": throttle[keep], "t": t[keep]}


# The artifact-laden data set: five flights, each with its own clock, one artifact apiece.
ARTIFACT_FLIGHTS = {
    "a_saturated.csv": Artifacts(rate=50.0, saturated_rows=tuple(range(60, 72)), seed=0),
    "b_dropped.csv": Artifacts(rate=50.01, dropped_rows=(30, 31, 90, 140, 141), seed=1),
    "c_sign_flip.csv": Artifacts(rate=49.995, sign_flip_from=100, seed=2),
    "d_fast_clock.csv": Artifacts(rate=100.0, seed=3),
    "e_plain.csv": Artifacts(rate=50.004, seed=4),
}


def write_artifact_logs(folder: Path, duration: float = 4.0) -> dict:
    """Write `ARTIFACT_FLIGHTS` and the mapping into ``folder``; returns name -> what was written,
    and "mapping" -> the mapping file."""
    folder.mkdir(parents=True, exist_ok=True)
    written = {name: write_artifact_csv(folder / name, spec, duration) for name, spec in ARTIFACT_FLIGHTS.items()}
    mapping = folder.parent / f"{folder.name}_map.toml"
    mapping.write_text(MAPPING)
    written["mapping"] = mapping
    return written
