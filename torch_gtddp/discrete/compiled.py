"""``SolverOptions(compile=True)``: the discrete method's hot functions under torch.compile.

One compiled wrapper per function, made on first use and kept for the process, so later
solves of problems with the same model classes and sizes reuse inductor's kernels. A new
batch size (the running batch shrinks as members converge) compiles once more and makes
that dimension dynamic, whose kernels are somewhat slower; after
``torch._dynamo.config.recompile_limit`` (8) recompilations a function runs eagerly again,
with a warning. Figures: docs/results.md, from ``benchmarks/batch_scaling.py --compile``.

The knot recursion and the policy rollout are compiled ``SolverOptions.compile_chunk``
knots at a time (`compiled_chunk`): a compiled call has a fixed cost of tens of
microseconds, which at small B is most of a knot's time; for chunks of more than one knot
inductor's C++ wrapper (``cpp_wrapper``, on the CPU) also cuts the per-kernel cost inside a
call. Measured on the pendulum game (n = 2, m = 2, N = 100, B = 1, 1 thread, load about 2):
the recursion takes 2.3 ms in chunks of 10 knots against 16 ms plain, for a compile of
about 20 s; 20 knots per call compiled for 56 s, and one call for all 100 knots would
compile for minutes. Marking the batch dynamic from the start (``dynamic=True``) made the
chunk's compile several times slower, so shapes are left to torch's default.
"""

from __future__ import annotations

from typing import Callable

import torch

_COMPILED: dict[tuple, Callable] = {}


def compiled(fn: Callable) -> Callable:
    """The process-wide torch.compile wrapper of ``fn`` (created on first call)."""
    key = (fn, "plain")
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(fn)
    return _COMPILED[key]


def compiled_chunk(fn: Callable, device: torch.device, size: int) -> Callable:
    """The process-wide torch.compile wrapper of a function over a chunk of ``size`` knots;
    with more than one knot on the CPU, with inductor's C++ wrapper (its Python wrapper's
    per-kernel cost dominates there)."""
    wrapper = size > 1 and device.type == "cpu"
    key = (fn, wrapper)
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(fn, options={"cpp_wrapper": True} if wrapper else None)
    return _COMPILED[key]


def chunks(num_steps: int, size: int, reverse: bool = False) -> list[tuple[int, int]]:
    """The knot ranges [start, end) of ``size`` knots covering 0 .. num_steps - 1; the last
    one (the first, with ``reverse``: the recursion starts at t_N) holds what is left."""
    if reverse:
        return [(max(end - size, 0), end) for end in range(num_steps, 0, -size)]
    return [(start, min(start + size, num_steps)) for start in range(0, num_steps, size)]
