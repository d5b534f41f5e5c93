"""How the package's numba kernels are compiled and which of a kernel's two compilations runs."""

from __future__ import annotations

import os
import types
from typing import Callable

import numba
import torch

# Numba's own thread pool rather than OpenMP's: OpenMP's workers spin after each parallel
# region and starve the PyTorch work between the kernels (a figure-eight step at B = 1 took
# 142 ms with them spinning, 50 ms without, on 2 shared cores).
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"
# error_model="numpy": a division by zero (a singular Theta) gives inf or NaN, which the finite
# flag reports for that member alone, where numba's default would raise for the whole batch.
JIT = {"cache": True, "error_model": "numpy"}


def serial_and_parallel(fn: Callable) -> tuple[Callable, Callable]:
    """``fn`` compiled twice: as it is, and with ``parallel=True`` (its ``prange`` loops over threads).

    The parallel compilation is made from a twin of ``fn`` under another name: numba's on-disk
    cache keys a function's machine code by its name, line and signature, not by its flags, so
    two compilations of one function share a cache entry, and whichever was compiled first was
    loaded for both (the parallel kernels then ran on one thread).
    """
    twin = types.FunctionType(fn.__code__, fn.__globals__, f"{fn.__name__}_parallel", fn.__defaults__,
                              fn.__closure__)
    twin.__qualname__ = f"{fn.__qualname__}_parallel"
    return numba.njit(**JIT)(fn), numba.njit(**JIT, parallel=True)(twin)


def compilation(serial, parallel, large: bool):
    """``parallel``, on torch's thread count (which `torch_gtddp.mpc.MPCController` sets for its
    step, `torch_gtddp.mpc.threads`), where the work is ``large`` and there are threads to share
    it; ``serial`` otherwise (it starts no pool)."""
    threads = min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)
    if not large or threads < 2:
        return serial
    numba.set_num_threads(threads)
    return parallel
