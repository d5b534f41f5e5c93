"""How `train` and `evaluate` read a user's logs: one set of options for every format, and the model they allow.

* `LogOptions`: a mapping file for CSVs in another layout, the clock to resample onto, and
  the ULog cut's settings; saved in the checkpoint so that `evaluate` reads new logs as
  training read its own. Flights at different rates are put on one clock
  (`LogOptions.load_on_one_clock`).
* `model_kind`: the 16-state model where the logs hold rotor speeds and their commands and
  the vehicle is a known preset; the translational model otherwise.
* `segments_for_split`: a single long log (a 10-minute ULog) cut into consecutive segments,
  so that it can still be split into train, validation and test.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from torch_gtddp.training.logs import FlightLog, load_logs, log_paths, split_into_segments
from torch_gtddp.training.resample import on_common_clock
from torch_gtddp.training.ulog import ULogOptions
from torch_gtddp.training.vehicle_description import VehicleDescription

KINDS = ("quadrotor", "estimated", "translational")
MIN_FLIGHTS = 3  # train, validation and test: one each at least
DEFAULT_SEGMENT = 20.0  # s, a single long log's pieces


@dataclass(frozen=True)
class LogOptions:
    """How to read logs of any format.

    Attributes:
        mapping: a mapping file for CSVs not in our own layout (`training.csv_logs`), or None.
        rate: the clock [Hz] ULogs and mapped CSVs are resampled onto; None: ULogs at
            `ULogOptions`' default rate, mapped CSVs at their mapping's rate (or as sampled).
        ulog: the ULog cut's settings (height threshold, largest gap bridged, ...).
    """

    mapping: str | None = None
    rate: float | None = None
    ulog: ULogOptions = ULogOptions()

    def load(self, paths) -> list[FlightLog]:
        """Every log of these folders or files, in order (`training.logs.load_logs`)."""
        return load_logs(self.paths(paths), mapping=self.mapping, rate=self.rate, ulog=self.ulog)

    def load_on_one_clock(self, paths, clock: float | None = None) -> tuple[list[FlightLog], str]:
        """`load`, then the flights on one clock (`training.resample.on_common_clock`): ``clock``
        [Hz] where given (a trained model's), else ``rate``, else the lowest of their mean rates.

        Returns:
            (the logs, a note saying which were resampled; empty where none was).
        """
        logs = self.load(paths)
        target = clock if clock is not None else self.rate
        return on_common_clock(logs, target, max_gap=self.ulog.max_gap)

    @staticmethod
    def paths(paths) -> list[Path]:
        """The files of these folders or files, in order."""
        if isinstance(paths, (str, Path)):
            paths = [paths]
        return [p for place in paths for p in log_paths(place)]

    def to_dict(self) -> dict:
        return {"mapping": self.mapping, "rate": self.rate, "ulog": dataclasses.asdict(self.ulog)}

    @classmethod
    def from_dict(cls, d: dict) -> "LogOptions":
        return cls(mapping=d.get("mapping"), rate=d.get("rate"), ulog=ULogOptions(**d.get("ulog", {})))


def model_kind(logs: list[FlightLog], description: VehicleDescription, vehicle: str | None) -> str:
    """"quadrotor" (the 16-state model on logged rotor speeds), "estimated" (the 16-state model on
    rotor speeds estimated from per-motor commands, `training.rotor_estimate`) or
    "translational", for these logs.

    Both 16-state kinds need a vehicle preset (``vehicle``, or the description's); "quadrotor"
    needs rotor speeds and their commands in every log and a description that does not ask
    for another command, "estimated" per-motor commands (motors or PWM) in every log.

    Raises:
        ValueError: the description asks for rotor speeds that the logs lack.
    """
    preset = vehicle or description.vehicle
    rotors = all(log.has_rotor_speeds for log in logs)
    if description.command == "rotor_speeds":
        if not rotors:
            missing = [log.source for log in logs if not log.has_rotor_speeds][:3]
            raise ValueError(f"command: 'rotor_speeds' needs rotor speeds and their commands in every log, "
                             f"missing in {missing}")
        return "quadrotor"
    if description.command is None and rotors and preset is not None:
        return "quadrotor"
    per_motor = {"motors": "motor_cmd", "pwm": "motor_pwm"}
    if preset is not None and description.command in (None, *per_motor):
        wanted = [per_motor[description.command]] if description.command else list(per_motor.values())
        if any(all(getattr(log, key) is not None for log in logs) for key in wanted):
            return "estimated"
    return "translational"


def segments_for_split(logs: list[FlightLog], seconds: float | None) -> tuple[list[FlightLog], str]:
    """The logs as training pieces, and a note saying what was done.

    With ``seconds``, every log is cut into segments of that length. Without it, logs are cut
    into `DEFAULT_SEGMENT` s segments only when there are fewer than `MIN_FLIGHTS` of them.

    Raises:
        ValueError: still fewer than `MIN_FLIGHTS` pieces.
    """
    if seconds is None and len(logs) >= MIN_FLIGHTS:
        return logs, ""
    length = DEFAULT_SEGMENT if seconds is None else seconds
    pieces = [segment for log in logs for segment in split_into_segments(log, length)]
    if len(pieces) < MIN_FLIGHTS:
        total = sum(log.duration for log in logs)
        raise ValueError(
            f"logs: {len(logs)} flight(s), {total:.1f} s in all, give {len(pieces)} piece(s) of {length:g} s; "
            f"training needs at least {MIN_FLIGHTS} (train, validation, test): log more, or pass a shorter --segment"
        )
    note = (f"cut {len(logs)} log(s) into {len(pieces)} segments of {length:g} s, split by segment "
            "(neighbouring segments share one boundary sample)")  # fmt: skip
    return pieces, note
