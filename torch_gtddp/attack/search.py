"""Derivative-free worst-case search: the cross-entropy method over pieces in a box, and random draws.

Both maximise ``evaluate(z) -> cost`` over candidates z (R, P, k) in [-1, 1] (`DisturbanceBox`
units), calling it on a whole generation at once (one batched flight in a truth). The
cross-entropy method (Rubinstein 1999; de Boer et al. 2005) samples a generation from an
independent Gaussian per entry, clipped to the box (worst cases of a convex cost sit on its
vertices, which clipping reaches), keeps the elite fraction, refits mean and spread to it with
smoothing, and always carries the best candidate seen into the next generation, so that the
best cost never falls. It stops after ``generations`` or when the best has not improved by
``tolerance`` (relative) for ``patience`` generations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor
from tqdm import tqdm

from torch_gtddp.core.checks import require_int, require_positive

Evaluate = Callable[[Tensor], Tensor]  # z (R, P, k) in [-1, 1] -> cost (R,); NaN for a run that failed


@dataclass(frozen=True)
class SearchOptions:
    """How the cross-entropy search runs.

    Attributes:
        population: candidates a generation (one batched evaluation).
        generations: most generations.
        elite_fraction: the share of a generation the distribution is refitted to.
        initial_std: the first generation's spread per entry (in box units; 1 covers the box).
        smoothing: the weight of the new fit in the mean and spread (1: no memory).
        min_std: the spread never falls below this (keeps the search from collapsing early).
        patience, tolerance: stop after ``patience`` generations whose best did not beat the
            best so far by ``tolerance`` times its size.
        seed: of the sampling.
        failed: what a run that returns NaN (a crash) counts for: "max" (+inf: a crash is the
            worst outcome, and the search keeps it) or "min" (-inf: ignored).
    """

    population: int = 64
    generations: int = 20
    elite_fraction: float = 0.125
    initial_std: float = 1.0
    smoothing: float = 0.7
    min_std: float = 0.05
    patience: int = 8
    tolerance: float = 1e-4
    seed: int = 0
    failed: str = "max"

    def __post_init__(self) -> None:
        require_int("population", self.population, 2)
        require_int("generations", self.generations, 1)
        require_int("patience", self.patience, 1)
        require_int("seed", self.seed, 0)
        for name in ("initial_std", "min_std"):
            require_positive(name, getattr(self, name))
        require_positive("tolerance", self.tolerance, allow_zero=True)
        if not 0 < self.elite_fraction <= 0.5:
            raise ValueError(f"elite_fraction: expected a number in (0, 0.5], got {self.elite_fraction!r}")
        if not 0 < self.smoothing <= 1:
            raise ValueError(f"smoothing: expected a number in (0, 1], got {self.smoothing!r}")
        if self.failed not in ("max", "min"):
            raise ValueError(f"failed: expected 'max' or 'min', got {self.failed!r}")

    @property
    def elites(self) -> int:
        return max(2, int(math.ceil(self.elite_fraction * self.population)))


@dataclass(frozen=True)
class SearchResult:
    """The worst candidate a search found.

    Attributes:
        z: (P, k) its pieces in [-1, 1].
        cost: its cost.
        best: (G,) the best cost so far after each generation (or batch of draws).
        mean: (G,) each generation's mean cost (its finite runs).
        evaluations: candidates evaluated in all.
        method: "cross-entropy", "random" or "gradient".
        extra: the method's own figures (the spread per generation, the restarts' costs).
    """

    z: Tensor
    cost: float
    best: list[float]
    mean: list[float]
    evaluations: int
    method: str
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"method": self.method, "cost": self.cost, "evaluations": self.evaluations, "best": self.best,
                "mean": self.mean, "z": self.z.tolist(), **self.extra}


def _scored(cost: Tensor, failed: str) -> Tensor:
    """NaN costs (failed runs) as +inf (``failed="max"``: a crash is the worst outcome, and the
    search keeps it) or -inf (``"min"``: ignored)."""
    return torch.where(torch.isfinite(cost), cost, torch.full_like(cost, math.inf if failed == "max" else -math.inf))


def cross_entropy_search(evaluate: Evaluate, shape: tuple[int, int], options: SearchOptions = SearchOptions(), *,
                         start: Tensor | None = None, progress: bool = False, dtype=torch.float64) -> SearchResult:
    """Maximise ``evaluate`` over z (P, k) = ``shape`` in [-1, 1] (see the module docstring).

    ``start``: (M, P, k) candidates put into the first generation (e.g. a gradient search's
    answer, or the vertices a user suspects).
    """
    generator = torch.Generator().manual_seed(options.seed)
    mean = torch.zeros(shape, dtype=dtype)
    std = torch.full(shape, options.initial_std, dtype=dtype)
    best_z, best_cost = None, -math.inf
    best_history, mean_history, spread = [], [], []
    stale, evaluations = 0, 0
    bar = tqdm(range(options.generations), desc="attack (cross-entropy)", unit="gen", disable=not progress)
    for g in bar:
        z = (mean + std * torch.randn(options.population, *shape, generator=generator, dtype=dtype)).clamp(-1, 1)
        if g == 0 and start is not None:
            z[: start.shape[0]] = start.to(dtype).clamp(-1, 1)[: options.population]
        if best_z is not None:
            z[-1] = best_z  # elitism: the best so far is re-flown, so the best never falls
        cost = evaluate(z).to(dtype)
        evaluations += z.shape[0]
        scored = _scored(cost, options.failed)
        order = torch.argsort(scored, descending=True)
        elite = z[order[: options.elites]]
        top = float(scored[order[0]])
        improved = top > best_cost + options.tolerance * max(abs(best_cost), 1e-12) if math.isfinite(best_cost) \
            else True
        if top > best_cost:
            best_z, best_cost = z[order[0]].clone(), top
        stale = 0 if improved else stale + 1
        mean = options.smoothing * elite.mean(0) + (1 - options.smoothing) * mean
        std = (options.smoothing * elite.std(0) + (1 - options.smoothing) * std).clamp_min(options.min_std)
        finite = cost[torch.isfinite(cost)]
        best_history.append(best_cost)
        mean_history.append(float(finite.mean()) if finite.numel() else math.nan)
        spread.append(float(std.mean()))
        bar.set_postfix(best=f"{best_cost:.4g}")
        if stale >= options.patience:
            break
    return SearchResult(best_z, best_cost, best_history, mean_history, evaluations, "cross-entropy",
                        {"std": spread, "failed_runs_count_as": options.failed})


def random_search(evaluate: Evaluate, shape: tuple[int, int], draws: int, *, batch: int = 256, seed: int = 0,
                  vertices: bool = False, progress: bool = False, dtype=torch.float64) -> SearchResult:
    """The worst of ``draws`` candidates drawn uniformly in the box (``vertices``: uniformly among
    its vertices, every entry -1 or 1), evaluated ``batch`` at a time: the baseline every
    search must beat."""
    require_int("draws", draws, 1)
    require_int("batch", batch, 1)
    generator = torch.Generator().manual_seed(seed)
    best_z, best_cost, best_history, mean_history, done = None, -math.inf, [], [], 0
    costs = []
    with tqdm(total=draws, desc="attack (random draws)", unit="draw", disable=not progress) as bar:
        while done < draws:
            count = min(batch, draws - done)
            if vertices:
                z = torch.randint(0, 2, (count, *shape), generator=generator).to(dtype) * 2 - 1
            else:
                z = 2 * torch.rand(count, *shape, generator=generator, dtype=dtype) - 1
            cost = evaluate(z).to(dtype)
            scored = _scored(cost, "max")
            k = int(torch.argmax(scored))
            if float(scored[k]) > best_cost:
                best_z, best_cost = z[k].clone(), float(scored[k])
            costs.append(cost)
            done += count
            finite = cost[torch.isfinite(cost)]
            best_history.append(best_cost)
            mean_history.append(float(finite.mean()) if finite.numel() else math.nan)
            bar.update(count)
    every = torch.cat(costs)
    finite = every[torch.isfinite(every)]
    return SearchResult(best_z, best_cost, best_history, mean_history, done, "vertices" if vertices else "random",
                        {"crashed": int((~torch.isfinite(every)).sum()),
                         "mean_cost": float(finite.mean()) if finite.numel() else math.nan,
                         "std_cost": float(finite.std()) if finite.numel() > 1 else math.nan,
                         "costs": [float(c) if math.isfinite(float(c)) else None for c in every]})
