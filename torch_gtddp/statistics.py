"""Means with confidence intervals for Monte Carlo results."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class MeanCI:
    """The sample mean of ``n`` runs and its two-sided confidence interval [low, high]."""

    mean: float
    low: float
    high: float
    std: float
    n: int
    level: float

    def as_dict(self) -> dict:
        return {"mean": self.mean, "ci_low": self.low, "ci_high": self.high, "std": self.std, "n": self.n,
                "level": self.level}


def student_t_quantile(p: float, dof: int) -> float:
    """The Student t quantile t_{p, dof}, exact (scipy's): the fly command and the studies
    average a handful of runs, where a series in 1/dof is off (by 11 % at dof = 1)."""
    if dof < 1:
        raise ValueError(f"dof: expected an integer >= 1, got {dof!r}")
    from scipy.stats import t

    return float(t.ppf(p, dof))


def mean_confidence_interval(samples: Tensor, level: float = 0.95) -> MeanCI:
    """The mean of ``samples`` (R,) with its Student-t confidence interval at ``level``.

    Raises a ValueError naming ``samples`` for fewer than 2 values or non-finite ones: a
    run that diverged must be counted and reported, not averaged in as NaN.
    """
    samples = samples.detach().reshape(-1).to(torch.float64)
    if samples.numel() < 2:
        raise ValueError(f"samples: expected at least 2 values, got {samples.numel()}")
    if not torch.isfinite(samples).all():
        raise ValueError(f"samples: expected finite values, got {int((~torch.isfinite(samples)).sum())} NaN/inf")
    if not 0 < level < 1:
        raise ValueError(f"level: expected a number in (0, 1), got {level!r}")
    n = samples.numel()
    mean, std = float(samples.mean()), float(samples.std(correction=1))
    half = student_t_quantile(0.5 + level / 2, n - 1) * std / math.sqrt(n)
    return MeanCI(mean, mean - half, mean + half, std, n, level)
