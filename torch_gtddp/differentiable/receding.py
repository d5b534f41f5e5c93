"""Receding-horizon GT-DDP whose control is differentiable in the measured state and the model.

Each step solves the horizon's game from the measured state (warm-started from the last
step's solution, shifted by one knot) with `solve(..., differentiable=True)` and applies its
first control, so that a loss on a closed-loop flight in a truth written in torch
backpropagates through every step to the measured states and to the model's parameters.
It solves each horizon to its saddle (the implicit gradient needs a stationary point); the
real-time controller that stops after one iteration is `torch_gtddp.mpc.MPCController`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import torch
from torch import Tensor

from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveResult
from torch_gtddp.solver.solve import solve

_SHIFTED = ("x", "u", "v", "l_u", "K_u", "l_v", "K_v")


def shifted(result: SolveResult) -> SolveResult:
    """``result`` one knot later, detached: every trajectory and gain drops its first knot and
    repeats its last (the warm start of the next receding-horizon step)."""
    def shift(a: Tensor) -> Tensor:
        a = a.detach()
        return torch.cat([a[:, 1:], a[:, -1:]], dim=1)

    return dataclasses.replace(result, **{name: shift(getattr(result, name)) for name in _SHIFTED},
                               cost=result.cost.detach())


class DifferentiableMPC:
    """``mpc(x, t)``: the first minimiser control (B, m_u) of the horizon game from x (B, n)
    at time t, with gradients to x and to whatever ``horizon_problem`` builds the game from.

    Args:
        horizon_problem: ``(x, t) -> Problem``, the horizon's game from the measured state
            (its x0 must be ``x``, so that the gradient reaches it).
        options: the solver's options (discrete method, no control bounds).
        on_unconverged: as `solve`.
    """

    def __init__(self, horizon_problem: Callable[[Tensor, float], Problem], options: SolverOptions = SolverOptions(),
                 on_unconverged: str = "raise"):
        self.horizon_problem, self.options, self.on_unconverged = horizon_problem, options, on_unconverged
        self.last_result: SolveResult | None = None

    def reset(self) -> None:
        """Forget the last solution: the next step starts cold."""
        self.last_result = None

    def __call__(self, x: Tensor, t: float) -> Tensor:
        problem = self.horizon_problem(x, t)
        warm = None if self.last_result is None else shifted(self.last_result)
        self.last_result = solve(problem, options=self.options, warm_start=warm, differentiable=True,
                                 on_unconverged=self.on_unconverged)
        return self.last_result.u[:, 0]
