"""Where chunks run: in this process one after another ("local"), or as Ray tasks ("ray").

Both take the chunks still to do and a function computing one (`compute_chunk`, or a wrapper
of it), hand each finished chunk's table to ``on_done`` as soon as it exists, retry a chunk
that fails up to ``retries`` times and return the ones that still failed. Nothing of Ray is
imported unless the "ray" backend is asked for.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from typing import Callable

from torch_gtddp.sweeps.plan import Chunk

BACKENDS = ("local", "ray")
Compute = Callable[[dict, Chunk], object]  # (spec data, chunk) -> pyarrow.Table
OnDone = Callable[[Chunk, object], None]


@dataclass(frozen=True)
class Failure:
    """A chunk that failed ``attempts`` times, and the last error."""

    key: str
    attempts: int
    error: str


def run_local(spec_data: dict, chunks: list[Chunk], compute: Compute, on_done: OnDone, retries: int) -> list[Failure]:
    """Each chunk in turn in this process; an exception is retried, a KeyboardInterrupt is not."""
    failures = []
    for chunk in chunks:
        for attempt in range(1, retries + 2):
            try:
                table = compute(spec_data, chunk)
            except Exception:  # noqa: BLE001 (a chunk's failure is data: retried, then reported)
                if attempt == retries + 1:
                    failures.append(Failure(chunk.key, attempt, traceback.format_exc(limit=4)))
                continue
            on_done(chunk, table)
            break
    return failures


def start_ray(address: str | None, workers: int | None) -> tuple[bool, float]:
    """Join the Ray cluster at ``address``, or start a local one with ``workers`` CPUs (None:
    all); nothing if Ray is running already. Returns (whether it was started here, seconds)."""
    try:
        import ray
    except ImportError as error:
        raise ImportError("backend: the ray backend needs Ray: pip install 'torch-gtddp[ray]'") from error
    started = time.perf_counter()
    if ray.is_initialized():
        return False, 0.0
    if address is not None:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        # Start every worker and import the package there (seconds: torch), so that the
        # start-up is counted here and not in the first chunks.
        warm = ray.remote(num_cpus=1)(_import_package)
        ray.get([warm.remote() for _ in range(int(ray.cluster_resources().get("CPU", 1)))])
    return True, time.perf_counter() - started


def _import_package() -> None:
    import torch_gtddp.sweeps.chunk  # noqa: F401

    time.sleep(0.5)  # held, so that each warm-up task lands on its own worker


def run_ray(spec_data: dict, chunks: list[Chunk], compute: Compute, on_done: OnDone, retries: int,
            cpus: int, gpus: float) -> list[Failure]:
    """Every chunk as a Ray task declaring ``cpus`` CPUs and ``gpus`` GPUs; a task whose worker
    dies or raises is retried by Ray up to ``retries`` times. Results are written as they come."""
    import ray

    remote = ray.remote(compute).options(num_cpus=cpus, num_gpus=gpus, max_retries=retries, retry_exceptions=True)
    spec_ref = ray.put(spec_data)
    pending = {remote.remote(spec_ref, chunk): chunk for chunk in chunks}
    failures = []
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            chunk = pending.pop(ref)
            try:
                table = ray.get(ref)
            except ray.exceptions.RayError as error:
                failures.append(Failure(chunk.key, retries + 1, str(error)))
                continue
            on_done(chunk, table)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
    return failures
