"""`GTDDPLayer`: GT-DDP as an nn.Module, from starts (and parameters) to a differentiable saddle."""

from __future__ import annotations

from typing import Callable

from torch import Tensor, nn

from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveResult
from torch_gtddp.solver.solve import solve


class GTDDPLayer(nn.Module):
    """A game's dynamics and costs as a layer: ``layer(x0)`` solves the B games from x0 (B, n)
    and returns a `SolveResult` whose x, u, v, gains and cost carry gradients to x0, to
    ``params`` and to the weights of the dynamics and costs (registered as submodules when
    they are nn.Modules, so ``layer.parameters()`` holds them).

    Args: as `Problem` (per-sample functions, sizes, horizon), plus the solver's ``options``
    (discrete method) and ``on_unconverged`` ("raise" or "detach", as `solve`).
    """

    def __init__(
        self,
        dynamics: Callable,
        running_cost: Callable,
        terminal_cost: Callable,
        *,
        n: int,
        m_u: int,
        m_v: int,
        t_f: float,
        dt: float,
        options: SolverOptions = SolverOptions(),
        on_unconverged: str = "raise",
        batched: bool = False,
    ):
        super().__init__()
        self.dynamics, self.running_cost, self.terminal_cost = dynamics, running_cost, terminal_cost
        self.sizes = dict(n=n, m_u=m_u, m_v=m_v, t_f=t_f, dt=dt, batched=batched)
        self.options, self.on_unconverged = options, on_unconverged

    def problem(self, x0: Tensor, params: Tensor | None = None, u_init: Tensor | None = None,
                v_init: Tensor | None = None) -> Problem:
        """The layer's games from x0 (B, n), with optional ``params`` (B, P) and initial controls."""
        return Problem(dynamics=self.dynamics, running_cost=self.running_cost, terminal_cost=self.terminal_cost,
                       x0=x0, params=params, u_init=u_init, v_init=v_init, **self.sizes)

    def forward(self, x0: Tensor, params: Tensor | None = None, u_init: Tensor | None = None,
                v_init: Tensor | None = None, warm_start: SolveResult | None = None) -> SolveResult:
        return solve(self.problem(x0, params, u_init, v_init), options=self.options, warm_start=warm_start,
                     differentiable=True, on_unconverged=self.on_unconverged)
