"""`run_sweep`: a spec's chunks planned, finished ones kept, the rest run on a backend and stored, the table merged."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
from tqdm import tqdm

from torch_gtddp.sweeps.backends import BACKENDS, Compute, Failure, run_local, run_ray, start_ray
from torch_gtddp.sweeps.chunk import compute_chunk, table_schema
from torch_gtddp.sweeps.plan import Chunk, plan_chunks
from torch_gtddp.sweeps.spec import SweepSpec, load_spec
from torch_gtddp.sweeps.store import SweepStore

# Spec fields that change how the work is cut or retried, not what a point's results are.
SCHEDULING_FIELDS = ("chunk", "retries")


@dataclass(frozen=True)
class SweepResult:
    """A sweep's outcome.

    Attributes:
        spec: the sweep.
        folder: where its chunks, table, summary and plots are.
        table: every finished point, one row each (``table.to_pandas()`` for a DataFrame).
        chunks: the sweep's chunks; computed: those computed by this call; reused: those found
            finished in the folder.
        failed: chunks that failed every attempt (their points are not in ``table``).
        timings: ``wall_s`` (the call), ``backend_start_s`` (Ray's start-up, 0 for local),
            ``compute_s`` (the computed chunks' own times, summed over workers) and
            ``points_per_s`` (points computed per second of wall time after start-up).
    """

    spec: SweepSpec
    folder: Path
    table: pa.Table
    chunks: int
    computed: int
    reused: int
    failed: tuple[Failure, ...]
    timings: dict = field(default_factory=dict)

    def raise_if_failed(self) -> SweepResult:
        """Raise a RuntimeError naming the chunks that failed; ``self`` otherwise."""
        if self.failed:
            lines = [f"  chunk {f.key}: {f.attempts} attempts, last error: {f.error.strip().splitlines()[-1]}"
                     for f in self.failed]
            raise RuntimeError(f"{len(self.failed)} of {self.chunks} chunks failed:\n" + "\n".join(lines))
        return self


def _same_results(recorded: dict, spec_data: dict) -> bool:
    strip = lambda d: {k: v for k, v in d.items() if k not in SCHEDULING_FIELDS}  # noqa: E731
    return strip(recorded) == strip(spec_data)


def run_sweep(
    spec: SweepSpec | str | Path,
    out: str | Path,
    *,
    backend: str = "local",
    address: str | None = None,
    workers: int | None = None,
    chunk: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = False,
    compute: Compute = compute_chunk,
) -> SweepResult:
    """Run a sweep into the folder ``out``; a chunk already finished there is not computed again.

    Args:
        spec: a `SweepSpec`, or the path of a TOML spec.
        out: the sweep's folder (`torch_gtddp.sweeps.store`). A re-run of the same spec into it
            computes only what is missing; a different spec is refused unless ``overwrite``
            (its finished chunks of the same points are reused all the same).
        backend: "local" (this process, chunk after chunk) or "ray".
        address: the Ray cluster to join ("auto", "ray://host:10001"); None: a local Ray.
        workers: CPUs of the local Ray (None: all of this machine's).
        chunk: points per batched call (None: the spec's, else the task's default).
        resume: insist that ``out`` already holds this sweep (a ValueError otherwise).
        progress: one progress bar over the points (chunks done, points per second, time left).
        compute: the function computing one chunk (a wrapper of `compute_chunk` can log, or
            inject faults in tests).
    """
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if chunk is not None and (not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1):
        raise ValueError(f"chunk: expected an integer >= 1, got {chunk!r}")
    started = time.perf_counter()
    store = SweepStore(out)
    spec_data = json.loads(json.dumps(spec.as_dict()))  # as the folder records it: tuples as lists
    recorded = store.recorded_spec()
    if resume and recorded is None:
        raise ValueError(f"resume: {str(out)!r} holds no sweep to resume")
    if recorded is not None and not _same_results(recorded, spec_data):
        if resume or not overwrite:
            raise ValueError(f"out: {str(out)!r} holds another sweep ({recorded.get('name')!r}, different settings); "
                             "choose another folder, or pass overwrite=True (--overwrite) to replace its spec, table "
                             "and plots (its finished chunks of the same points are reused)")
    store.record_spec(spec_data)
    chunks = plan_chunks(spec, chunk)
    todo = [c for c in chunks if not store.finished(c.key)]
    reused = len(chunks) - len(todo)
    bar = tqdm(total=spec.points, initial=sum(c.points for c in chunks) - sum(c.points for c in todo), unit="point",
               desc=spec.name, disable=not progress, dynamic_ncols=True)
    done = {"chunks": reused, "compute_s": 0.0}

    def on_done(finished: Chunk, table: pa.Table) -> None:
        store.write_chunk(finished.key, table)
        done["chunks"] += 1
        done["compute_s"] += float((table.schema.metadata or {}).get(b"wall_s", 0.0))
        bar.update(finished.points)
        bar.set_postfix_str(f"chunks {done['chunks']}/{len(chunks)}")

    backend_start_s, started_ray = 0.0, False
    try:
        if backend == "local" or not todo:
            failed = run_local(spec_data, todo, compute, on_done, spec.retries)
        else:
            started_ray, backend_start_s = start_ray(address, workers)
            gpus = 1.0 if str(spec.fixed.get("device", "cpu")).startswith("cuda") else 0.0
            failed = run_ray(spec_data, todo, compute, on_done, spec.retries, cpus=spec.threads, gpus=gpus)
    finally:
        bar.close()
        if started_ray:
            import ray

            ray.shutdown()
    table = store.merge([c.key for c in chunks], table_schema(spec))
    wall = time.perf_counter() - started
    failed_keys = {f.key for f in failed}
    computed_points = sum(c.points for c in todo if c.key not in failed_keys)
    timings = {"wall_s": wall, "backend_start_s": backend_start_s, "compute_s": done["compute_s"],
               "points_per_s": computed_points / max(wall - backend_start_s, 1e-9)}
    return SweepResult(spec=spec, folder=Path(out), table=table, chunks=len(chunks), computed=len(todo) - len(failed),
                       reused=reused, failed=tuple(failed), timings=timings)
