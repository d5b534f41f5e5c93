"""The Ray backend on a local Ray of 2 workers: the local table bit for bit; a killed worker's chunk retried."""

from __future__ import annotations

import os

import pytest

from torch_gtddp.sweeps import run_sweep, spec_from_dict
from torch_gtddp.sweeps.chunk import compute_chunk

ray = pytest.importorskip("ray")

SPEC = {
    "name": "ray", "task": "problem", "problem": "pendulum", "fixed": {"t_f": 0.3, "dt": 0.02},
    "axes": {"R_v": {"values": [1.0, 0.2]}, "dx0_0": {"random": "uniform", "low": -0.5, "high": 0.5},
             "dx0_1": {"values": [0.0, 0.5]}},
    "draws": 6, "seed": 1, "metrics": ["cost", "iterations", "status", "final_error"], "chunk": 5,
}


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_two_ray_workers_give_the_local_table_bit_for_bit_and_a_killed_worker_loses_nothing(tmp_path, local_ray):
    spec = spec_from_dict(SPEC)
    local = run_sweep(spec, tmp_path / "local")
    marker = tmp_path / "killed"

    def killing(spec_data, chunk):
        # The first chunk to reach here takes its worker down mid-chunk, once.
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return compute_chunk(spec_data, chunk)
        os.write(fd, chunk.key.encode())
        os.close(fd)
        os._exit(1)

    distributed = run_sweep(spec, tmp_path / "ray", backend="ray", compute=killing)
    assert marker.exists()  # a worker died
    assert not distributed.failed and distributed.computed == distributed.chunks == local.chunks
    assert distributed.table.num_rows == spec.points == 24
    assert distributed.table.equals(local.table)


def test_a_chunk_that_fails_on_every_ray_attempt_is_reported_and_the_others_are_kept(tmp_path, local_ray):
    spec = spec_from_dict({**SPEC, "retries": 1})

    def failing(spec_data, chunk):
        if chunk.segments[0].group == 1 and chunk.segments[0].start == 0:
            raise RuntimeError("this chunk cannot be computed")
        return compute_chunk(spec_data, chunk)

    result = run_sweep(spec, tmp_path / "ray", backend="ray", compute=failing)
    assert len(result.failed) == 1 and "this chunk cannot be computed" in result.failed[0].error
    assert result.table.num_rows == spec.points - 5
