"""What `solve` returns: trajectories, gains, costs and a status per batch member."""

from __future__ import annotations

import dataclasses
import enum
import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from torch_gtddp.core.options import SolverOptions

_FORMAT = "torch_gtddp.SolveResult"
_VERSION = 1
_TENSORS = ("x", "u", "v", "l_u", "K_u", "l_v", "K_v", "times", "cost", "cost_history", "iterations",
            "clamped_u", "clamped_v", "no_saddle_knots")
# Present only in results of problems with control bounds (and files written since).
_OPTIONAL_TENSORS = ("active_u", "active_v")


class Status(enum.Enum):
    """How a batch member's solve ended; each member also gets a message in `SolveResult`."""

    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    DIVERGED = "diverged"
    NO_SADDLE_POINT = "no_saddle_point"
    STALLED = "stalled"  # "backtracking" found no step the local model predicts


class SolveFailed(RuntimeError):
    """Raised by `SolveResult.raise_if_failed` when some member did not converge."""


@dataclass(frozen=True, eq=False)
class SolveResult:
    """A batch of B solves. Gains come from a backward pass at the returned trajectory.

    Attributes:
        x: (B, N+1, n) states at ``times``.
        u: (B, N, m_u) minimiser controls (continuous method: (B, N+1, m_u) samples).
        v: (B, N, m_v) maximiser controls, likewise.
        l_u, K_u: (B, K, m_u), (B, K, m_u, n) minimiser feed-forward and feedback gains.
        l_v, K_v: (B, K, m_v), (B, K, m_v, n) maximiser gains.
        times: (N+1,) knot times.
        cost: (B,) final cost J.
        cost_history: (B, I+1) cost before the first and after each iteration; a member that
            stopped earlier keeps its last cost.
        iterations: (B,) iterations each member took.
        status: B `Status` values; messages: B human-readable explanations.
        clamped_u, clamped_v: (B,) knot-iterations where Remark 2 clamped Theta_uu / Theta_vv.
        no_saddle_knots: (B,) knots of the returned trajectory where the local game has no
            saddle point: Theta_vv is not negative definite (with a maximiser's box: its block on
            the components the box leaves free).
        wall_time_s: seconds for the whole batch.
        method: "discrete" or "continuous".
        stats: per-iteration figures: ``iteration_time_s`` and method-specific ones such
            as the continuous method's ``function_evaluations``.
        options: the `SolverOptions` of the solve.
        problem_sizes: the problem's n, m_u, m_v, num_steps, dt and t_f.
        active_u, active_v: (B,) knots of the returned trajectory where some bound of u / of
            v is active in the box-constrained local game; None for a problem without
            ``u_bounds`` / ``v_bounds``.
    """

    x: Tensor
    u: Tensor
    v: Tensor
    l_u: Tensor
    K_u: Tensor
    l_v: Tensor
    K_v: Tensor
    times: Tensor
    cost: Tensor
    cost_history: Tensor
    iterations: Tensor
    status: tuple[Status, ...]
    messages: tuple[str, ...]
    clamped_u: Tensor
    clamped_v: Tensor
    no_saddle_knots: Tensor
    wall_time_s: float
    method: str
    stats: dict = field(default_factory=dict)
    options: SolverOptions | None = None
    problem_sizes: dict = field(default_factory=dict)
    active_u: Tensor | None = None
    active_v: Tensor | None = None

    @property
    def converged(self) -> Tensor:
        """(B,) True where the member converged to a saddle point."""
        return torch.tensor([s is Status.CONVERGED for s in self.status], device=self.cost.device)

    def raise_if_failed(self) -> "SolveResult":
        """Raise `SolveFailed` listing every member that did not converge; else return self."""
        failed = [f"member {b}: {msg}" for b, (s, msg) in enumerate(zip(self.status, self.messages))
                  if s is not Status.CONVERGED]
        if failed:
            raise SolveFailed(f"{len(failed)} of {len(self.status)} members failed:\n" + "\n".join(failed))
        return self

    def save(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write the whole result (trajectories, gains, status, options, problem sizes) to
        ``path``, for `SolveResult.load`. Refuses to replace a file unless ``overwrite``."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"path: {path} exists; pass overwrite=True to replace it")
        record = {name: getattr(self, name).detach().cpu() for name in _TENSORS}
        record.update({name: getattr(self, name).detach().cpu() for name in _OPTIONAL_TENSORS
                       if getattr(self, name) is not None})
        record.update(
            format=_FORMAT,
            version=_VERSION,
            status=[s.value for s in self.status],
            messages=list(self.messages),
            wall_time_s=float(self.wall_time_s),
            method=self.method,
            # JSON keeps the loader on torch.load's weights_only path: plain strings only.
            stats=json.dumps(self.stats, default=float),
            options=json.dumps(None if self.options is None else dataclasses.asdict(self.options)),
            problem_sizes=json.dumps(self.problem_sizes),
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(record, path)
        return path

    @staticmethod
    def load(path: str | Path, map_location: str | torch.device = "cpu") -> "SolveResult":
        """A result written by `SolveResult.save`; a ValueError names ``path`` if it is not one."""
        path = Path(path)
        try:
            record = torch.load(path, map_location=map_location, weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as error:  # truncated, corrupt, or not a torch file at all
            raise ValueError(f"path: {path} is not a saved SolveResult ({error})") from error
        if not isinstance(record, dict) or record.get("format") != _FORMAT:
            raise ValueError(f"path: {path} is not a saved SolveResult (no {_FORMAT!r} marker)")
        if record.get("version") != _VERSION:
            raise ValueError(f"path: {path} has SolveResult format version {record.get('version')!r}, "
                             f"expected {_VERSION}")
        missing = [name for name in _TENSORS if not isinstance(record.get(name), Tensor)]
        if missing:
            raise ValueError(f"path: {path} is a damaged SolveResult: missing {missing}")
        options = json.loads(record["options"])
        return SolveResult(
            **{name: record[name] for name in _TENSORS},
            **{name: record[name] for name in _OPTIONAL_TENSORS if isinstance(record.get(name), Tensor)},
            status=tuple(Status(s) for s in record["status"]),
            messages=tuple(record["messages"]),
            wall_time_s=record["wall_time_s"],
            method=record["method"],
            stats=json.loads(record["stats"]),
            options=None if options is None else SolverOptions(**options),
            problem_sizes=json.loads(record["problem_sizes"]),
        )
