"""Reports as JSON: a figure that could not be measured is null, never NaN."""

from __future__ import annotations

import json
import math
from pathlib import Path


def json_ready(value):
    """``value`` (nested dicts, lists, tuples, numbers) with every non-finite float as None.

    JSON has no NaN; and a figure that a crashed run or a diverged rollout could not give is
    missing, not a number.
    """
    if isinstance(value, dict):
        return {key: json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def strict_json(value, **dump_options) -> str:
    """``value`` as strict JSON text (no NaN or Infinity tokens): `json_ready` first, then dumped
    with ``allow_nan=False``, so anything left that JSON cannot hold raises instead of writing it."""
    return json.dumps(json_ready(value), allow_nan=False, **dump_options)


def write_json(path: str | Path, value, **dump_options) -> Path:
    """Write ``value`` as strict JSON (`strict_json`) to ``path``; returns the path."""
    path = Path(path)
    path.write_text(strict_json(value, **dump_options))
    return path
