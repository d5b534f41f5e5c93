"""Projected gradient ascent on a differentiable closed-loop cost: the cheap worst-case search.

For a truth written in torch and a controller that is a torch function of the state (an
offline feedback policy), the flight's cost is differentiable in the disturbance's pieces z.
Adam steps on z, each followed by the projection onto the box [-1, 1] (Madry et al.'s
projected gradient attack, with Adam's per-entry scaling), from several random starts at once
(the cost has many local maxima); the best z seen at any step of any restart is returned.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor
from tqdm import tqdm

from torch_gtddp.attack.search import SearchResult
from torch_gtddp.core.checks import require_int, require_positive


def gradient_search(cost: Callable[[Tensor], Tensor], shape: tuple[int, int], *, restarts: int = 8, steps: int = 100,
                    step_size: float = 0.1, seed: int = 0, start: Tensor | None = None, progress: bool = False,
                    dtype=torch.float64) -> SearchResult:
    """Maximise ``cost(z) -> (R,)`` (differentiable) over z (R, P, k) in [-1, 1], R = ``restarts``.

    Args:
        shape: (P, k), one candidate's pieces.
        restarts: random starts, uniform in the box (the first ones replaced by ``start``
            (M, P, k), if given), ascended together.
        steps: Adam steps; step_size: its learning rate, in box units, decayed by a cosine to a
            tenth.
    """
    require_int("restarts", restarts, 1)
    require_int("steps", steps, 1)
    require_positive("step_size", step_size)
    generator = torch.Generator().manual_seed(seed)
    z0 = 2 * torch.rand(restarts, *shape, generator=generator, dtype=dtype) - 1
    if start is not None:
        z0[: start.shape[0]] = start.to(dtype).clamp(-1, 1)[:restarts]
    z = z0.clone().requires_grad_(True)
    optimizer = torch.optim.Adam([z], lr=step_size)
    best_z, best_cost = z0[0].clone(), -math.inf
    per_restart = torch.full((restarts,), -math.inf, dtype=dtype)
    history, means = [], []
    for step in tqdm(range(steps + 1), desc="attack (gradient)", unit="step", disable=not progress):
        value = cost(z)
        finite = torch.isfinite(value)
        with torch.no_grad():
            scored = torch.where(finite, value, torch.full_like(value, -math.inf))
            per_restart = torch.maximum(per_restart, scored)
            k = int(torch.argmax(scored))
            if float(scored[k]) > best_cost:
                best_z, best_cost = z[k].detach().clone(), float(scored[k])
        history.append(best_cost)
        means.append(float(value.detach()[finite].mean()) if bool(finite.any()) else math.nan)
        if step == steps:
            break
        for group in optimizer.param_groups:
            group["lr"] = step_size * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / steps)))
        optimizer.zero_grad()
        (-torch.where(finite, value, torch.zeros_like(value)).sum()).backward()
        optimizer.step()
        with torch.no_grad():
            z.clamp_(-1, 1)
    return SearchResult(best_z, best_cost, history, means, restarts * (steps + 1), "gradient",
                        {"restarts": per_restart.tolist()})
