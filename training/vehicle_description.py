"""What a user knows about their vehicle, as a small file (TOML or JSON) or command-line flags.

    # my_quad.toml
    mass = 1.2                # kg; leave out when unknown: the thrust map is then in m/s^2
    command = "motors"        # what the log's command is: rotor_speeds | motors | pwm | collective
    pwm_range = [1000, 2000]  # us, for command = "pwm": the pulse widths of zero and full command
    thrust_map = "quadratic"  # quadratic | affine: the form of the command -> thrust map fitted
    vehicle = "rotorpy-hummingbird"   # optional: a preset whose analytic 16-state model to use
    motor_order = [3, 1, 4, 2]  # optional, with a preset: the log's motor for each of its rotors

* ``rotor_speeds``: the log holds rotor speeds and their commands [rad/s]; with a ``vehicle``
  preset the 16-state model is trained, as on our simulator's logs.
* ``motors``: per-motor normalised commands in [0, 1] (PX4 ``actuator_motors``); ``pwm``:
  per-motor PWM pulse widths, normalised by ``pwm_range``; ``collective``: a normalised
  collective thrust command (PX4 ``vehicle_thrust_setpoint``), with body rates or torques
  logged beside it. For these the translational model is trained (`training.translational`):
  the thrust map from command to force is identified from the log (`training.thrust_map`).
  With a ``vehicle`` preset (its inertia, geometry, k_F and motors), per-motor commands train
  the 16-state model instead, on rotor speeds estimated from them (`training.rotor_estimate`,
  ``motor_order`` mapping the log's motors onto the preset's rotors).

``command`` may be left out: the first command the logs hold, in the order above, is taken.
Unknown keys are refused by name.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from torch_gtddp.models.vehicles import VEHICLES

COMMANDS = ("rotor_speeds", "motors", "pwm", "collective")
# The log key each command reads.
COMMAND_KEYS = {"rotor_speeds": "rotor_speeds_cmd", "motors": "motor_cmd", "pwm": "motor_pwm",
                "collective": "thrust_cmd"}  # fmt: skip
THRUST_MAP_FORMS = ("quadratic", "affine")
FILE_KEYS = ("mass", "command", "pwm_range", "thrust_map", "vehicle", "motor_order", "name")


@dataclass(frozen=True)
class VehicleDescription:
    """A vehicle as its user knows it.

    Attributes:
        mass: [kg], or None (the thrust map is identified as a specific force, m/s^2).
        command: one of `COMMANDS`, or None: the first the logs hold.
        pwm_range: (zero, full) pulse widths [us] for ``command = "pwm"``.
        thrust_map: "quadratic" or "affine", the form of the map fitted.
        vehicle: a preset of ``torch_gtddp.models.vehicles.VEHICLES``, or None.
        motor_order: for each of the preset's rotors, the log's motor (1-based), or None (the
            same order); see `training.rotor_estimate`.
        name: a label for reports.
    """

    mass: float | None = None
    command: str | None = None
    pwm_range: tuple[float, float] = (1000.0, 2000.0)
    thrust_map: str = "quadratic"
    vehicle: str | None = None
    motor_order: tuple[int, ...] | None = None
    name: str = ""

    def __post_init__(self) -> None:
        if self.mass is not None and not (
            isinstance(self.mass, (int, float)) and not isinstance(self.mass, bool) and math.isfinite(self.mass)
            and self.mass > 0
        ):  # fmt: skip
            raise ValueError(f"mass: expected a positive number of kilograms or None, got {self.mass!r}")
        if self.command is not None and self.command not in COMMANDS:
            raise ValueError(f"command: expected one of {', '.join(COMMANDS)}, got {self.command!r}")
        pwm = tuple(self.pwm_range)
        if not (len(pwm) == 2 and all(isinstance(v, (int, float)) for v in pwm) and 0 <= pwm[0] < pwm[1]):
            raise ValueError(f"pwm_range: expected (zero, full) pulse widths [us], zero < full, got {self.pwm_range!r}")
        object.__setattr__(self, "pwm_range", (float(pwm[0]), float(pwm[1])))
        if self.thrust_map not in THRUST_MAP_FORMS:
            raise ValueError(f"thrust_map: expected one of {', '.join(THRUST_MAP_FORMS)}, got {self.thrust_map!r}")
        if self.vehicle is not None and self.vehicle not in VEHICLES:
            raise ValueError(f"vehicle: expected one of {', '.join(VEHICLES)} or None, got {self.vehicle!r}")
        if self.motor_order is not None:
            order = tuple(self.motor_order)
            if sorted(order) != [1, 2, 3, 4]:
                raise ValueError(f"motor_order: expected a permutation of 1, 2, 3, 4, got {self.motor_order!r}")
            object.__setattr__(self, "motor_order", order)
        if self.command == "rotor_speeds" and self.vehicle is None:
            raise ValueError("command: 'rotor_speeds' trains the 16-state model, which needs a preset (vehicle=)")

    def to_dict(self) -> dict:
        return {"mass": self.mass, "command": self.command, "pwm_range": list(self.pwm_range),
                "thrust_map": self.thrust_map, "vehicle": self.vehicle,
                "motor_order": None if self.motor_order is None else list(self.motor_order),
                "name": self.name}  # fmt: skip

    @classmethod
    def from_dict(cls, document: dict, source: str = "<vehicle description>") -> "VehicleDescription":
        """Build from a parsed file; unknown keys are a ValueError naming ``source``."""
        if not isinstance(document, dict):
            raise ValueError(f"{source}: expected a table of keys, got {type(document).__name__}")
        unknown = [key for key in document if key not in FILE_KEYS]
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown}; expected {list(FILE_KEYS)}")
        values = dict(document)
        for key in ("pwm_range", "motor_order"):
            if isinstance(values.get(key), list):
                values[key] = tuple(values[key])
        try:
            return cls(**values)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from error

    def command_for(self, available: tuple[str, ...]) -> str:
        """The command to read from logs holding these log keys (`FlightLog.commands`).

        Raises:
            ValueError: the named command is not in the logs, or none is.
        """
        if self.command is not None:
            key = COMMAND_KEYS[self.command]
            if key not in available:
                raise ValueError(f"command: {self.command!r} reads '{key}', which the logs do not hold "
                                 f"(they hold {list(available)})")
            return self.command
        for command in COMMANDS:
            if COMMAND_KEYS[command] in available and (command != "rotor_speeds" or self.vehicle is not None):
                return command
        raise ValueError(f"command: the logs hold none of the commands this description can read ({list(available)})")


def read_vehicle_description(path: str | Path) -> VehicleDescription:
    """Parse a description file (``.toml`` or ``.json``); ValueError naming the file on any problem."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"vehicle description: no file at {path}")
    if path.suffix.lower() == ".toml":
        import tomllib

        try:
            document = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"{path}: not valid TOML ({error})") from error
    elif path.suffix.lower() == ".json":
        try:
            document = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON ({error})") from error
    else:
        raise ValueError(f"vehicle description: expected a .toml or .json file, got {str(path)!r}")
    return VehicleDescription.from_dict(document, str(path))
