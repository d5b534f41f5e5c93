"""The formulations `solve` can run, by the name ``SolverOptions.method`` gives."""

from __future__ import annotations

from torch_gtddp.continuous.method import ContinuousMethod
from torch_gtddp.core.method import Method
from torch_gtddp.discrete.method import DiscreteMethod

METHODS: dict[str, Method] = {m.name: m for m in (DiscreteMethod(), ContinuousMethod())}


def method_named(name: str) -> Method:
    """The `Method` called ``name``; a ValueError names ``method`` and the choices otherwise."""
    if name not in METHODS:
        raise ValueError(f"method: expected one of {tuple(METHODS)}, got {name!r}")
    return METHODS[name]
