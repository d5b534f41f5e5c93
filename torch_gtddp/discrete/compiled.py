"""``SolverOptions(compile=True)``: the discrete method's hot functions under torch.compile.

One compiled wrapper per function, made on first use and kept for the process, so later
solves of problems with the same model classes and sizes reuse inductor's kernels. The
first solve compiles for 5-40 s. A new batch size (the running batch shrinks as members
converge) compiles once more and makes that dimension dynamic, whose kernels are somewhat
slower; after ``torch._dynamo.config.recompile_limit`` (8) recompilations a function runs
eagerly again, with a warning. Figures: the README, from ``benchmarks/benchmark.py --compile``.
"""

from __future__ import annotations

from typing import Callable

import torch

_COMPILED: dict[Callable, Callable] = {}


def compiled(fn: Callable) -> Callable:
    """The process-wide torch.compile wrapper of ``fn`` (created on first call)."""
    if fn not in _COMPILED:
        _COMPILED[fn] = torch.compile(fn)
    return _COMPILED[fn]
