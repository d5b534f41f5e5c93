"""Any tabular flight log through a small mapping file (TOML or JSON): columns, units, frames, time.

A mapping names, for each of our log fields (`training.logs`), the CSV column(s) that hold
it and their unit, and once for the file the time column, the world and body frames and
the quaternion's component order:

    # flight_map.toml
    time = { column = "timestamp", unit = "us" }
    frames = { world = "NED", body = "FRD", quaternion = "wxyz" }
    rate = 100                # optional: resample onto an even 100 Hz clock
    max_gap = 0.2             # optional: the longest gap or empty span bridged [s]

    [fields]
    pos = { columns = ["x", "y", "z"], unit = "m" }
    vel = { columns = ["vx", "vy", "vz"], unit = "m/s" }
    quat = { columns = ["qw", "qx", "qy", "qz"] }     # in the order frames.quaternion names
    body_rates = { columns = ["p", "q", "r"], unit = "deg/s" }
    motor_pwm = { column = "pwm", unit = "us" }      # one cell holds all four, "[1500, 1510, ...]"
    thrust_cmd = { column = "throttle", unit = "percent" }

* ``columns`` lists one column per entry; ``column`` names one column that holds the whole
  vector in each cell, as some data sets write them (``[1, 2, 3]``, ``(1 2 3)``, ``1;2;3``).
* Units per quantity are those of `training.units`; a field's unit defaults to ours (m, m/s,
  rad/s, normalised, us). World vectors (pos, vel, wind) follow ``frames.world``, body vectors
  (body_rates, torque_cmd) ``frames.body``; a field may override with its own ``frame``.
* Without a ``rate``, rows evenly sampled (as checked for our own logs) are taken as they are;
  rows on one clock but for jitter and dropped rows (every step within a quarter step of a
  whole number of median steps, none longer than ``max_gap``) are resampled onto their mean
  rate with a note; any other clock is refused, naming ``rate`` and ``--rate``. With a
  ``rate``, every column is resampled (`training.resample`: states interpolated, commands
  averaged over each sample interval) and empty cells up to ``max_gap`` are bridged.
* Normalised commands up to 0.5 outside their range are saturation, clipped to it and counted
  (`training.logs.clip_saturated`); farther out is refused as a unit mistake.

Every problem is a `ValueError` naming the file, the column and the row (0-based data row,
and its line in the file): a missing column, a cell that is not a number, non-monotonic
time, a gap or empty span too long to bridge, a quaternion that is not unit, a unit that
does not parse, a value beyond the sanity ranges (often a unit mistake). Unknown keys in the
mapping are refused by name, so a misspelled option never passes silently.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torch_gtddp.training.frames import (
    BODY_FRAMES,
    QUATERNION_ORDERS,
    WORLD_FRAMES,
    attitude_to_enu_flu,
    body_to_flu,
    quaternion_to_xyzw,
    world_to_enu,
)
from torch_gtddp.training.logs import (
    DT_TOLERANCE,
    KEY_WIDTHS,
    QUATERNION_NORM_TOLERANCE,
    REQUIRED_KEYS,
    FlightLog,
    clip_saturated,
    log_from_arrays,
)
from torch_gtddp.training.resample import HELD_KEYS, check_increasing, even_clock, resample_arrays, uneven_rows_rate
from torch_gtddp.training.units import unit_factor

WORLD_FIELDS = ("pos", "vel", "wind")
BODY_FIELDS = ("body_rates", "torque_cmd")
HELD_FIELDS = HELD_KEYS
MAPPABLE = tuple(key for key in KEY_WIDTHS if key != "t")
TOP_KEYS = ("time", "frames", "fields", "rate", "max_gap", "delimiter")
FIELD_KEYS = ("columns", "column", "unit", "frame")
_CELL_SEPARATORS = re.compile(r"[\s,;]+")


@dataclass(frozen=True)
class FieldColumns:
    """Where one log field lives in the CSV.

    Attributes:
        field: the log key ("pos", "motor_pwm", ...).
        columns: one column per entry, or one column whose cells hold the whole vector.
        listed: True for the one-column-per-cell-vector form.
        unit: the columns' unit (None: ours).
        frame: world or body frame override (None: the mapping's).
    """

    field: str
    columns: tuple[str, ...]
    listed: bool
    unit: str | None
    frame: str | None


@dataclass(frozen=True)
class CsvMapping:
    """A parsed mapping file; see the module docstring.

    Attributes:
        time_column, time_unit: the time column and its unit.
        world_frame, body_frame, quaternion_order: the log's conventions.
        fields: where each mapped field lives.
        rate: resample onto this clock [Hz], or None (rows already even).
        max_gap: longest gap bridged by the resampling [s].
        delimiter: the CSV's field separator.
        source: the mapping file, quoted in messages.
    """

    time_column: str
    fields: tuple[FieldColumns, ...]
    time_unit: str = "s"
    world_frame: str = "ENU"
    body_frame: str = "FLU"
    quaternion_order: str = "xyzw"
    rate: float | None = None
    max_gap: float = 0.2
    delimiter: str = ","
    source: str = "<mapping>"


def read_mapping(path: str | Path) -> CsvMapping:
    """Parse a mapping file, ``.toml`` or ``.json``; ValueError naming the file and key on any problem."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"mapping: no mapping file at {path}")
    text = path.read_text()
    if path.suffix.lower() == ".toml":
        import tomllib

        try:
            document = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"{path}: not valid TOML ({error})") from error
    elif path.suffix.lower() == ".json":
        try:
            document = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON ({error})") from error
    else:
        raise ValueError(f"mapping: expected a .toml or .json file, got {str(path)!r}")
    return mapping_from_dict(document, str(path))


def mapping_from_dict(document: dict, source: str = "<mapping>") -> CsvMapping:
    """A `CsvMapping` from the mapping's parsed document (as `read_mapping` reads it)."""
    if not isinstance(document, dict):
        raise ValueError(f"{source}: expected a table of keys, got {type(document).__name__}")
    _unknown(document, TOP_KEYS, source, "")
    time = document.get("time")
    if isinstance(time, str):
        time = {"column": time}
    if not isinstance(time, dict) or not isinstance(time.get("column"), str):
        raise ValueError(f"{source}: 'time' must name the time column, e.g. time = {{ column = \"t\", unit = \"s\" }}")
    _unknown(time, ("column", "unit"), source, "time.")
    time_unit = time.get("unit", "s")
    unit_factor("t", time_unit, f"{source}: time")
    frames = document.get("frames", {})
    if not isinstance(frames, dict):
        raise ValueError(f"{source}: 'frames' must be a table with world, body, quaternion")
    _unknown(frames, ("world", "body", "quaternion"), source, "frames.")
    world = frames.get("world", "ENU")
    body = frames.get("body", "FLU")
    order = frames.get("quaternion", "xyzw")
    for name, value, choices in (("world", world, WORLD_FRAMES), ("body", body, BODY_FRAMES),
                                 ("quaternion", order, QUATERNION_ORDERS)):  # fmt: skip
        if value not in choices:
            raise ValueError(f"{source}: frames.{name} must be one of {', '.join(choices)}, got {value!r}")

    table = document.get("fields")
    if not isinstance(table, dict) or not table:
        raise ValueError(f"{source}: 'fields' must map log fields to columns, e.g. pos = {{ columns = [...] }}")
    fields = []
    for key, spec in table.items():
        if key not in MAPPABLE:
            raise ValueError(f"{source}: fields.{key}: not a log field; expected one of {', '.join(MAPPABLE)}")
        if isinstance(spec, (str, list)):
            spec = {"columns": spec} if isinstance(spec, list) else {"column": spec}
        if not isinstance(spec, dict):
            raise ValueError(f"{source}: fields.{key}: expected a table with columns (or column) and unit")
        _unknown(spec, FIELD_KEYS, source, f"fields.{key}.")
        width = max(KEY_WIDTHS[key], 1)
        if ("columns" in spec) == ("column" in spec):
            raise ValueError(
                f"{source}: fields.{key}: give either 'columns' (one per entry) or 'column' (a list per cell)"
            )
        if "columns" in spec:
            columns = spec["columns"]
            if isinstance(columns, str):
                columns = [columns]
            if not (isinstance(columns, list) and all(isinstance(c, str) for c in columns)) or len(columns) != width:
                raise ValueError(f"{source}: fields.{key}.columns: expected {width} column name(s), got {columns!r}")
            listed = False
        else:
            if not isinstance(spec["column"], str):
                raise ValueError(f"{source}: fields.{key}.column: expected a column name, got {spec['column']!r}")
            columns, listed = [spec["column"]], width > 1
        unit = spec.get("unit")
        unit_factor(key, unit, f"{source}: fields.{key}")
        frame = spec.get("frame")
        if frame is not None:
            allowed = WORLD_FRAMES if key in WORLD_FIELDS else BODY_FRAMES if key in BODY_FIELDS else ()
            if frame not in allowed:
                raise ValueError(f"{source}: fields.{key}.frame: expected one of {', '.join(allowed) or '(none)'}, "
                                 f"got {frame!r}")
        fields.append(FieldColumns(key, tuple(columns), listed, unit, frame))
    mapped = {f.field for f in fields}
    missing = [key for key in REQUIRED_KEYS if key != "t" and key not in mapped]
    if missing:
        raise ValueError(f"{source}: fields: missing {missing}; a log needs {list(REQUIRED_KEYS[1:])} and a command")
    rate = document.get("rate")
    if rate is not None and not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ValueError(f"{source}: rate: expected a positive number of samples per second, got {rate!r}")
    max_gap = document.get("max_gap", 0.2)
    if not (isinstance(max_gap, (int, float)) and max_gap > 0):
        raise ValueError(f"{source}: max_gap: expected a positive number of seconds, got {max_gap!r}")
    delimiter = document.get("delimiter", ",")
    if not (isinstance(delimiter, str) and len(delimiter) == 1):
        raise ValueError(f"{source}: delimiter: expected one character, got {delimiter!r}")
    return CsvMapping(
        time_column=time["column"], time_unit=time_unit, world_frame=world, body_frame=body, quaternion_order=order,
        fields=tuple(fields), rate=None if rate is None else float(rate), max_gap=float(max_gap), delimiter=delimiter,
        source=source,
    )  # fmt: skip


def _unknown(table: dict, allowed: tuple[str, ...], source: str, prefix: str) -> None:
    unknown = [key for key in table if key not in allowed]
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {[prefix + k for k in unknown]}; expected {list(allowed)}")


# ------------------------------------------------------------------ reading the table
def _parse_cell(text: str, width: int, where: str) -> list[float]:
    """A cell's numbers: one, or ``width`` of a listed vector; an empty cell gives NaNs."""
    text = text.strip()
    if text.startswith(("[", "(", "{")) and text.endswith(("]", ")", "}")):
        text = text[1:-1]
    if not text.strip():
        return [math.nan] * width
    parts = [p for p in _CELL_SEPARATORS.split(text.strip()) if p]
    if len(parts) != width:
        raise ValueError(f"{where}: expected {width} number(s) in the cell, got {len(parts)} ({text!r})")
    try:
        return [float(p) for p in parts]
    except ValueError as error:
        raise ValueError(f"{where}: not a number ({text!r})") from error


def read_columns(path: Path, mapping: CsvMapping) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The time column (N,) and each mapped field (N, width) as read, in the file's units and frames."""
    with open(path, newline="") as handle:
        reader = csv.reader(handle, delimiter=mapping.delimiter)
        header = [name.strip() for name in next(reader, [])]
        if not header:
            raise ValueError(f"{path}: empty CSV file; expected a header row")
        position = {name: j for j, name in enumerate(header)}
        needed = [(None, mapping.time_column)] + [(f.field, c) for f in mapping.fields for c in f.columns]
        for field, column in needed:
            if column not in position:
                what = "the time column" if field is None else f"column {column!r} of field '{field}'"
                shown = ", ".join(header[:20]) + (", ..." if len(header) > 20 else "")
                raise ValueError(f"{path}: missing {what} (mapping {mapping.source}); the file has: {shown}")
        times, values = [], {f.field: [] for f in mapping.fields}
        for index, row in enumerate(reader):
            if not row or all(not cell.strip() for cell in row):
                continue
            line = f"{path}: column {mapping.time_column!r}: row {len(times)} (line {index + 2})"
            if len(row) != len(header):
                raise ValueError(f"{path}: row {len(times)} (line {index + 2}): {len(row)} values for "
                                 f"{len(header)} header columns")
            times.append(_parse_cell(row[position[mapping.time_column]], 1, line)[0])
            for f in mapping.fields:
                width = max(KEY_WIDTHS[f.field], 1)
                entries = []
                for column in f.columns:
                    where = f"{path}: column {column!r}: row {len(times) - 1} (line {index + 2})"
                    entries += _parse_cell(row[position[column]], width if f.listed else 1, where)
                values[f.field].append(entries)
    if len(times) < 2:
        raise ValueError(f"{path}: {len(times)} data row(s); a flight needs at least 2")
    return np.array(times, dtype=np.float64), {k: np.array(v, dtype=np.float64) for k, v in values.items()}


def _labels(mapping: CsvMapping) -> dict[str, str]:
    return {f.field: ("column " if len(f.columns) == 1 else "columns ") + ", ".join(repr(c) for c in f.columns)
            for f in mapping.fields}  # fmt: skip


def load_mapped_csv(
    path: str | Path,
    mapping: CsvMapping | str | Path,
    *,
    rate: float | None = None,
    dt_tolerance: float = DT_TOLERANCE,
    quat_tolerance: float = QUATERNION_NORM_TOLERANCE,
) -> FlightLog:
    """Read a CSV through its mapping, convert units and frames, resample if asked, and check it.

    Args:
        path: the CSV.
        mapping: a `CsvMapping` or its file.
        rate: resample onto this clock [Hz], over the mapping's own ``rate``.
        dt_tolerance, quat_tolerance: as `training.logs.check_log_arrays`.

    Returns:
        the `FlightLog` in our frames and units, ``source = str(path)``.
    """
    path = Path(path)
    if not isinstance(mapping, CsvMapping):
        mapping = read_mapping(mapping)
    raw_t, raw = read_columns(path, mapping)
    labels = _labels(mapping)
    t = raw_t * unit_factor("t", mapping.time_unit, mapping.source)
    check_increasing(t, str(path), f"column {mapping.time_column!r}")

    converted = {}
    for f in mapping.fields:
        values = raw[f.field] * unit_factor(f.field, f.unit, f"{mapping.source}: fields.{f.field}")
        if f.field == "quat":
            norms = np.linalg.norm(values, axis=1)
            bad = np.isfinite(norms) & (np.abs(norms - 1.0) > quat_tolerance)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{path}: row {row}: quaternion ({labels['quat']}) {values[row]} has norm "
                                 f"{float(norms[row])!r}, not 1 within {quat_tolerance}")
            values = quaternion_to_xyzw(torch.from_numpy(values), mapping.quaternion_order).numpy()
        converted[f.field] = values

    target = rate if rate is not None else mapping.rate
    provenance = [f"CSV {path.name} through {Path(mapping.source).name}: {t.shape[0]} rows, "
                  f"frames {mapping.world_frame}/{mapping.body_frame}, quaternion {mapping.quaternion_order}"]
    # Saturation is counted on the rows as logged, before resampling blends neighbours.
    converted, saturation = clip_saturated(converted, str(path), labels)
    provenance += saturation
    if target is None:
        # Rows on one clock but for jitter and dropped rows are taken at their mean rate.
        target, dropped, jitter = uneven_rows_rate(t, dt_tolerance, mapping.max_gap)
        if target is not None:
            provenance.append(f"{path.name}: uneven rows ({dropped} dropped sample(s) bridged, steps off by up to "
                              f"{100 * jitter:.2g} % of a step), taken at their mean rate")
    if target is not None:
        clock = even_clock(float(t[0]), float(t[-1]), target)
        converted = resample_arrays(t, converted, clock, max_gap=mapping.max_gap, source=str(path), labels=labels)
        del converted["t"]
        t = clock
        provenance.append(f"resampled at {target:.6g} Hz: {clock.shape[0]} samples")
        labels = {key: f"{label} (resampled at {target:g} Hz)" for key, label in labels.items()}

    arrays = {"t": t}
    frame_of = {f.field: f.frame for f in mapping.fields}
    for key, values in converted.items():
        tensor = torch.from_numpy(np.ascontiguousarray(values))
        if key in WORLD_FIELDS:
            tensor = world_to_enu(tensor, frame_of[key] or mapping.world_frame)
        elif key in BODY_FIELDS:
            tensor = body_to_flu(tensor, frame_of[key] or mapping.body_frame)
        elif key == "quat":
            tensor = attitude_to_enu_flu(tensor, mapping.world_frame, mapping.body_frame)
        arrays[key] = tensor.numpy() if KEY_WIDTHS[key] else tensor.numpy()[:, 0]
    labels["t"] = f"column {mapping.time_column!r}"
    return log_from_arrays(arrays, str(path), provenance=provenance, labels=labels,
                           dt_tolerance=dt_tolerance, quat_tolerance=quat_tolerance)  # fmt: skip
