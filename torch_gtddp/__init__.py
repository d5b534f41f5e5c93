"""Batched min-max (game-theoretic) DDP in PyTorch: the public names, `Problem`, `SolverOptions` and `solve`."""

from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveFailed, SolveResult, Status
from torch_gtddp.solver.solve import solve

__all__ = ["Problem", "SolverOptions", "SolveFailed", "SolveResult", "Status", "solve"]
__version__ = "0.1.0"
