"""Argument checks shared by the package: each raises ValueError naming the argument."""

from __future__ import annotations

import math
from typing import Iterable

import torch
from torch import Tensor


def require_positive(name: str, value: object, *, allow_zero: bool = False) -> float:
    """``value`` as a float, if it is a finite real number > 0 (>= 0 with ``allow_zero``)."""
    low = ">= 0" if allow_zero else "> 0"
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name}: expected a finite number {low}, got {value!r}")
    return float(value)


def require_int(name: str, value: object, low: int) -> int:
    """``value``, if it is an integer (not a bool) >= ``low``."""
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    return value


def require_choice(name: str, value: object, choices: Iterable[str]) -> str:
    """``value``, if it is one of ``choices``."""
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name}: expected one of {choices}, got {value!r}")
    return value  # type: ignore[return-value]


def require_finite(name: str, tensor: Tensor) -> None:
    """Raise unless every entry of ``tensor`` (B, ...) is finite, naming the members that are not."""
    if not torch.isfinite(tensor).all():
        bad = (~torch.isfinite(tensor)).reshape(tensor.shape[0], -1).any(dim=1).nonzero().flatten().tolist()
        raise ValueError(f"{name}: expected finite values, members {bad} contain NaN or inf")


def require_definite(
    arg: str,
    block: str,
    kind: str,
    matrix: Tensor,
    times: Tensor,
    members: Tensor | None = None,
    context: str = "",
) -> None:
    """Raise unless every ``matrix`` (B, K, m, m), sampled at ``times`` (K,), is ``kind``
    ("positive" or "negative") definite, for the ``members`` (B,) bool mask (all if None).

    The paper's (38)-(39) ask L_uu > 0 and L_vv < 0 for the local game to have a saddle
    point; the message names the first member and time where it fails.
    """
    sign = 1.0 if kind == "positive" else -1.0
    eigenvalues = sign * torch.linalg.eigvalsh(sign * 0.5 * (matrix + matrix.mT))  # (B, K, m)
    bad = ~(sign * eigenvalues > 0).all(dim=-1)
    if members is not None:
        bad &= members[:, None]
    if bad.any():
        b, k = (int(i) for i in bad.nonzero()[0])
        grid = f" (grid time {k} of {len(times) - 1})" if len(times) > 1 else ""
        raise ValueError(
            f"{arg}: expected {block} {kind} definite{context} (paper eqs. 38-39), got eigenvalues "
            f"{eigenvalues[b, k].tolist()} for batch member {b} at t = {float(times[k]):.6g}{grid}"
        )
