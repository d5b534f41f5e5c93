"""The threads a receding-horizon step runs with: chosen from its batch size, held for the step alone.

A step at B = 1 is a chain of small operations, each far below the size from which torch's
intra-op pool splits work, so a second thread gives it nothing; on cores that other processes
share it costs a great deal, since a parallel region waits for every worker it woke and a
worker parked behind another process holds the region for a scheduler time slice (a B = 1
step beside other jobs on 2 cores: p99 986 ms with torch's default of 2 threads, 22 ms with
1). Below `PARALLEL_FROM` runs a step therefore runs on one thread and starts no pool: torch
runs a region on the calling thread when it has one thread, and the serial numba kernels need
none. From `PARALLEL_FROM` runs on, the members' independent work fills the cores the process
may run on.

The pools when idle: torch's is OpenMP (GNU libgomp in the PyTorch wheels), whose workers
spin after each parallel region before they sleep (about 8 ms of a core each time, measured on
the 2-core machine) unless ``OMP_WAIT_POLICY=PASSIVE`` is set before torch is imported; numba's
workqueue layer (`torch_gtddp.mpc.kernels`) waits on condition variables and does not spin.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

import torch

# Below this many members a thread pool costs more than it saves (3.5 ms against 0.18 ms for
# a pendulum pass at B = 2 on 2 busy cores): the serial numba compilation runs them, on one thread.
PARALLEL_FROM = 16


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity call on this platform
        return os.cpu_count() or 1


def step_threads(runs: int, threads: int | None = None) -> int:
    """The threads a step of ``runs`` members runs with: ``threads`` where given; otherwise 1
    below `PARALLEL_FROM` members and `available_cores` from there."""
    if threads is not None:
        return threads
    return 1 if runs < PARALLEL_FROM else available_cores()


@contextmanager
def held_threads(threads: int, numba_pool: bool = False) -> Iterator[None]:
    """Run the block with ``threads`` torch intra-op threads, and the caller's setting back after
    it; with ``numba_pool`` numba's thread count is restored as well (the parallel kernels set it
    from torch's). Without it numba is not touched: asking numba for its count starts its pool."""
    before = torch.get_num_threads()
    numba_before = None
    if numba_pool:
        import numba

        numba_before = numba.get_num_threads()
    if before != threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
        if numba_before is not None:
            numba.set_num_threads(numba_before)
