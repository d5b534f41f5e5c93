"""One controller's worst case by random draws, cross-entropy and gradient searches, as a report.

The draws, the cross-entropy search and (where the target is differentiable) the gradient
search run against one target; the report is JSON-ready.

The order is fixed: the random draws first (the baseline, and the mean cost under random
disturbances of the budget's size), then the gradient search where available, then the
cross-entropy search, started from the draws' best only (it stays a derivative-free search,
to be compared with the gradient one), and the caller's own candidates (a best response on the
model), flown once. The worst case is the largest cost any of them found, re-flown once from
its pieces, so the reported worst case is a flight, not a search's bookkeeping.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch

from torch_gtddp.attack.gradient import gradient_search
from torch_gtddp.attack.search import SearchOptions, SearchResult, cross_entropy_search, random_search
from torch_gtddp.core.checks import require_int


@dataclass(frozen=True)
class AttackOptions:
    """How hard an attack searches.

    Attributes:
        search: the cross-entropy search's options (population, generations, seed, ...).
        draws: random draws inside the box (the baseline); 0: none.
        draw_batch: draws per batched evaluation.
        restarts, steps, step_size: the gradient search's (where the target is differentiable);
            restarts = 0 turns it off.
    """

    search: SearchOptions = SearchOptions()
    draws: int = 1000
    draw_batch: int = 250
    restarts: int = 8
    steps: int = 100
    step_size: float = 0.1

    def __post_init__(self) -> None:
        require_int("draws", self.draws, 0)
        require_int("draw_batch", self.draw_batch, 1)
        require_int("restarts", self.restarts, 0)
        require_int("steps", self.steps, 1)


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def run_attack(target, options: AttackOptions = AttackOptions(), *, start: torch.Tensor | None = None,
               progress: bool = False) -> dict:
    """Attack ``target`` (an object with ``box``, ``evaluate(z)`` and optionally
    ``differentiable_cost(z)``); see the module docstring. ``start``: (M, P, k) candidates of
    the caller's (a best response on the model), flown and counted as the search "given".

    Returns a JSON-ready dict: ``nominal_cost`` (z = 0: the box's centre held), ``random``
    (the draws' mean, worst and crashes), ``gradient`` and ``cross_entropy`` (each search's
    result and progress), ``worst_cost`` with ``worst_method`` and ``worst_z`` (P, k), ``crashed``
    (the worst case crashed the flight), and the searches' wall times.
    """
    box, shape = target.box, target.box.shape
    started = time.perf_counter()
    nominal = float(target.evaluate(torch.zeros(1, *shape, dtype=torch.float64))[0])
    report: dict = {"box": asdict(box), "nominal_cost": _finite(nominal), "options": asdict(options)}
    found = []
    if options.draws:
        tic = time.perf_counter()
        draws = random_search(target.evaluate, shape, options.draws, batch=options.draw_batch,
                              seed=options.search.seed + 1, progress=progress)
        report["random"] = {"worst_cost": _finite(draws.cost), "mean_cost": _finite(draws.extra["mean_cost"]),
                            "std_cost": _finite(draws.extra["std_cost"]),
                            "crashed": draws.extra["crashed"], "draws": draws.evaluations,
                            "costs": draws.extra["costs"], "wall_time_s": time.perf_counter() - tic}
        found.append(draws)
    if options.restarts and hasattr(target, "differentiable_cost"):
        tic = time.perf_counter()
        ascent = gradient_search(target.differentiable_cost, shape, restarts=options.restarts, steps=options.steps,
                                 step_size=options.step_size, seed=options.search.seed + 2, progress=progress)
        report["gradient"] = {**ascent.as_dict(), "wall_time_s": time.perf_counter() - tic}
        found.append(ascent)
    tic = time.perf_counter()
    seed = found[0].z[None] if options.draws else None
    ce = cross_entropy_search(target.evaluate, shape, options.search, start=seed, progress=progress)
    report["cross_entropy"] = {**ce.as_dict(), "wall_time_s": time.perf_counter() - tic}
    found.append(ce)
    if start is not None:
        costs = target.evaluate(start.to(torch.float64))
        scored = torch.where(torch.isfinite(costs), costs, torch.full_like(costs, math.inf))
        k = int(torch.argmax(scored))
        given = SearchResult(start[k].to(torch.float64), float(scored[k]), [float(scored[k])], [], start.shape[0],
                             "given")
        report["given"] = {"cost": _finite(given.cost), "candidates": start.shape[0]}
        found.append(given)
    worst = max(found, key=lambda r: r.cost)
    # Re-fly the worst pieces once: the figure reported is that flight's.
    confirmed = float(target.evaluate(worst.z[None].to(torch.float64))[0])
    report.update(worst_cost=_finite(confirmed), worst_method=worst.method, worst_z=worst.z.tolist(),
                  crashed=not math.isfinite(confirmed), wall_time_s=time.perf_counter() - started)
    return report
