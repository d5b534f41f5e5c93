"""The sweep command's options: --chunk, --resume, --backend ray, and its exit codes for a failed chunk and Ctrl-C."""

from __future__ import annotations

import functools
import math
import os
import textwrap

import numpy as np
import pyarrow.parquet as pq
import pytest

from torch_gtddp.cli import main
from torch_gtddp.sweeps import load_spec
from torch_gtddp.sweeps import run as sweep_run
from torch_gtddp.sweeps.chunk import compute_chunk
from torch_gtddp.sweeps.plan import plan_chunks

DRAWS, SPEC_CHUNK = 5, 2
SPEC = textwrap.dedent(f"""
    name = "cli"
    task = "problem"
    problem = "pendulum"
    draws = {DRAWS}
    seed = 2
    chunk = {SPEC_CHUNK}
    metrics = ["cost", "final_error"]
    [fixed]
    t_f = 0.2
    dt = 0.02
    [solver]
    max_iter = 20
    [axes.R_v]
    values = [1.0, 0.5]
    [axes.dx0_0]
    random = "normal"
    mean = 0.0
    std = 0.3
""")
GROUPS = 2  # the R_v values


@pytest.fixture
def spec_path(tmp_path):
    path = tmp_path / "cli.toml"
    path.write_text(SPEC)
    return path


def sweep(spec_path, out, *options) -> int:
    return main(["sweep", str(spec_path), "--out", str(out), "--quiet", *options])


def chunk_files(out):
    return sorted((out / "chunks").glob("*.parquet"))


def assert_same_table(table, reference):
    """The same points with the same metrics; the solves' last bits may move with the batch a point is in."""
    rows, expected = table.to_pydict(), reference.to_pydict()
    assert rows["point"] == expected["point"] == list(range(GROUPS * DRAWS))
    assert rows["R_v"] == expected["R_v"] and rows["dx0_0"] == expected["dx0_0"]
    for metric in ("cost", "final_error"):
        np.testing.assert_allclose(rows[metric], expected[metric], rtol=1e-8, atol=1e-12)


def with_compute(monkeypatch, compute):
    """Every sweep the command runs from here on computes its chunks with ``compute``."""
    monkeypatch.setattr(sweep_run, "run_sweep", functools.partial(sweep_run.run_sweep, compute=compute))


def test_the_chunk_option_cuts_the_same_sweep_into_chunks_of_that_many_points(spec_path, tmp_path, capsys):
    assert sweep(spec_path, tmp_path / "spec") == 0
    assert sweep(spec_path, tmp_path / "three", "--chunk", "3") == 0
    printed = capsys.readouterr().out
    spec_chunks, three_chunks = (GROUPS * math.ceil(DRAWS / size) for size in (SPEC_CHUNK, 3))
    assert f"in {spec_chunks} chunks" in printed and f"in {three_chunks} chunks" in printed
    sizes = sorted(pq.read_metadata(p).num_rows for p in chunk_files(tmp_path / "three"))
    assert sizes == sorted([3, DRAWS - 3] * GROUPS)
    assert len(chunk_files(tmp_path / "spec")) == spec_chunks
    assert_same_table(pq.read_table(tmp_path / "three" / "results.parquet"),
                      pq.read_table(tmp_path / "spec" / "results.parquet"))
    assert sweep(spec_path, tmp_path / "zero", "--chunk", "0") == 2
    assert "chunk: expected an integer >= 1, got 0" in capsys.readouterr().err


def test_an_interrupted_sweep_exits_130_and_resume_computes_only_the_missing_chunks(spec_path, tmp_path, capsys,
                                                                                  monkeypatch):
    out = tmp_path / "s"
    assert sweep(spec_path, out, "--resume") == 2  # nothing there to resume
    assert f"resume: {str(out)!r} holds no sweep to resume" in capsys.readouterr().err
    started = []

    def interrupted(spec_data, chunk):
        started.append(chunk.key)
        if len(started) == 3:
            raise KeyboardInterrupt  # the user's Ctrl-C, in the middle of the third chunk
        return compute_chunk(spec_data, chunk)

    with monkeypatch.context() as patch:
        with_compute(patch, interrupted)
        assert sweep(spec_path, out) == 130
    assert "interrupted: 2 finished chunks are kept" in capsys.readouterr().err
    finished = {p.stem for p in chunk_files(out)}
    assert finished == set(started[:2])

    resumed = []
    with monkeypatch.context() as patch:
        with_compute(patch, lambda spec_data, chunk: resumed.append(chunk.key) or compute_chunk(spec_data, chunk))
        assert sweep(spec_path, out, "--resume") == 0
    every_key = {c.key for c in plan_chunks(load_spec(spec_path))}
    assert not finished & set(resumed) and finished | set(resumed) == every_key
    assert f"{len(every_key) - 2} computed, 2 found finished" in capsys.readouterr().out

    assert sweep(spec_path, tmp_path / "whole") == 0
    assert_same_table(pq.read_table(out / "results.parquet"), pq.read_table(tmp_path / "whole" / "results.parquet"))


def test_a_chunk_that_keeps_failing_exits_1_naming_it_and_the_next_run_retries_it(spec_path, tmp_path, capsys,
                                                                                monkeypatch):
    out = tmp_path / "s"
    chunks = plan_chunks(load_spec(spec_path))
    broken = chunks[1]
    attempts = []

    def failing(spec_data, chunk):
        if chunk.key == broken.key:
            attempts.append(chunk.key)
            raise RuntimeError("this chunk cannot be computed")
        return compute_chunk(spec_data, chunk)

    with monkeypatch.context() as patch:
        with_compute(patch, failing)
        assert sweep(spec_path, out) == 1
    err = capsys.readouterr().err
    retries = load_spec(spec_path).retries
    assert len(attempts) == retries + 1
    assert f"error: chunk {broken.key} failed {retries + 1} times: RuntimeError: this chunk cannot be computed" in err
    assert pq.read_metadata(out / "results.parquet").num_rows == GROUPS * DRAWS - broken.points
    assert {p.stem for p in chunk_files(out)} == {c.key for c in chunks} - {broken.key}
    assert sweep(spec_path, out) == 0
    assert f"1 computed, {len(chunks) - 1} found finished" in capsys.readouterr().out


def test_the_ray_backend_computes_the_local_table_in_ray_workers(spec_path, tmp_path):
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    # Two chunks (one per R_v) on one Ray worker: Ray's start-up is most of the time.
    assert sweep(spec_path, tmp_path / "local", "--chunk", str(DRAWS)) == 0
    assert sweep(spec_path, tmp_path / "ray", "--chunk", str(DRAWS), "--backend", "ray", "--workers", "1") == 0
    assert not ray.is_initialized()  # the Ray it started is shut down

    def workers(out):
        return {pq.read_schema(p).metadata[b"worker"].decode().rsplit(":", 1)[1] for p in chunk_files(out)}

    assert workers(tmp_path / "local") == {str(os.getpid())}
    assert str(os.getpid()) not in workers(tmp_path / "ray")
    assert len(chunk_files(tmp_path / "ray")) == len(chunk_files(tmp_path / "local"))
    assert_same_table(pq.read_table(tmp_path / "ray" / "results.parquet"),
                      pq.read_table(tmp_path / "local" / "results.parquet"))
