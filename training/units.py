"""Units of a log's columns: a unit's name to the factor that turns it into our SI unit.

Each log field has one physical quantity (`FIELD_QUANTITIES`), and a column's values are
multiplied by the factor of its unit (`UNITS`) on the way in. A unit that is not listed for
the quantity is an error that names the field, the unit and the ones accepted, so a typo
never reads as a silent factor of 1.

Degrees Celsius and other units with an offset do not occur in flight logs, so every
conversion here is a pure factor.
"""

from __future__ import annotations

import math

# quantity -> unit name -> factor to the SI unit of the quantity (first entry: the SI one).
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "min": 60.0},
    "length": {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "km": 1e3, "ft": 0.3048, "in": 0.0254},
    "speed": {"m/s": 1.0, "cm/s": 1e-2, "mm/s": 1e-3, "km/h": 1.0 / 3.6, "ft/s": 0.3048, "kn": 0.514444,
              "mph": 0.44704},
    "angular_rate": {"rad/s": 1.0, "deg/s": math.pi / 180.0, "rpm": 2.0 * math.pi / 60.0, "rev/s": 2.0 * math.pi},
    "rotor_speed": {"rad/s": 1.0, "rpm": 2.0 * math.pi / 60.0, "rev/s": 2.0 * math.pi, "hz": 2.0 * math.pi,
                    "deg/s": math.pi / 180.0},
    "normalised": {"1": 1.0, "normalised": 1.0, "normalized": 1.0, "percent": 1e-2, "%": 1e-2},
    "pulse_width": {"us": 1.0, "ms": 1e3},
    "quaternion": {"1": 1.0},
}

# What each log field measures, so that its unit can be checked.
FIELD_QUANTITIES = {
    "t": "time",
    "pos": "length",
    "vel": "speed",
    "quat": "quaternion",
    "body_rates": "angular_rate",
    "rotor_speeds": "rotor_speed",
    "rotor_speeds_cmd": "rotor_speed",
    "motor_cmd": "normalised",
    "motor_pwm": "pulse_width",
    "thrust_cmd": "normalised",
    "torque_cmd": "normalised",
    "hover_thrust": "normalised",
    "wind": "speed",
}


def unit_factor(field: str, unit: str | None, where: str) -> float:
    """The factor that turns ``field``'s values in ``unit`` into our unit.

    Args:
        field: a log key (`FIELD_QUANTITIES`).
        unit: the unit's name, case-insensitive, spaces ignored; None means our own unit.
        where: quoted in the message (the mapping file and field).

    Raises:
        ValueError: a unit that does not parse for this field's quantity, naming it and the
            units accepted.
    """
    quantity = FIELD_QUANTITIES[field]
    if unit is None:
        return 1.0
    if not isinstance(unit, str):
        raise ValueError(f"{where}: unit of '{field}' must be a string, got {unit!r}")
    key = unit.replace(" ", "").lower()
    choices = UNITS[quantity]
    if key not in {name.lower(): name for name in choices}:
        raise ValueError(
            f"{where}: unit {unit!r} of '{field}' is not a unit of {quantity.replace('_', ' ')}; "
            f"expected one of {', '.join(choices)}"
        )
    lowered = {name.lower(): factor for name, factor in choices.items()}
    return lowered[key]
