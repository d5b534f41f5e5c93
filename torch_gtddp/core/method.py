"""The interface of a formulation: the four steps `solve` iterates and the settings it supports."""

from __future__ import annotations

from typing import Mapping, Protocol

from torch import Tensor

from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.trajectory import Policy, Trajectory


class Method(Protocol):
    """A GT-DDP formulation (discrete or continuous time) as `solve` uses it.

    Every tensor is batch-first over the members being worked on; ``params`` are theirs
    ((B, P) or None). Costs are (B,).

    Attributes:
        name: the ``SolverOptions.method`` that selects it.
        fixed_settings: `SolverOptions` fields this formulation does not take, with the
            only value it runs with (`require_supported` refuses any other).
        squashed (optional): for a formulation that takes control bounds as a smooth change
            of inputs, a function of a bounded problem returning an object with ``problem``
            (the unbounded problem it solves), ``warm_start(result)`` and ``result(inner)``
            (results mapped in and out of those inputs); `solve` then solves that problem.
    """

    name: str
    fixed_settings: Mapping[str, object]

    def control_samples(self, num_steps: int) -> int:
        """How many control samples a nominal of N = ``num_steps`` intervals keeps."""
        ...

    def cost_accuracy(self, options: SolverOptions) -> float:
        """The relative error of the costs it returns beyond rounding, 0 for exact ones: the
        step rule cannot ask the actual change of J to agree with the model more closely."""
        ...

    def initial(self, problem: Problem, options: SolverOptions) -> tuple[Trajectory, Tensor]:
        """The first nominal, from ``problem.u_init`` / ``v_init``, and its cost."""
        ...

    def initial_from(
        self, problem: Problem, warm: Trajectory, K: Tensor, options: SolverOptions
    ) -> tuple[Trajectory, Tensor]:
        """The first nominal from a warm start: ``warm`` tracked by c = c_w + K (x - x_w)."""
        ...

    def backward(
        self,
        problem: Problem,
        nominal: Trajectory,
        params: Tensor | None,
        options: SolverOptions,
        damping: tuple[Tensor, Tensor] | None = None,
    ) -> Policy:
        """The policy of the local game along ``nominal``; ``damping`` = (mu_u, mu_v), each (B,)."""
        ...

    def forward(
        self, problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
    ) -> tuple[Trajectory, Tensor]:
        """The next nominal under ``policy`` at step ``options.gamma``, and its cost."""
        ...


def require_supported(method: Method, options: SolverOptions) -> None:
    """Raise a ValueError naming the first option ``method`` does not take."""
    for name, only in method.fixed_settings.items():
        if getattr(options, name) != only:
            raise ValueError(
                f"{name}: {getattr(options, name)!r} is not available with method={method.name!r}, "
                f"which runs with {name}={only!r}"
            )
