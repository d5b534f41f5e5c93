"""Reports as JSON: a figure that could not be measured is null, never NaN."""

from __future__ import annotations

import math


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
