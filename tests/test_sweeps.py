"""Sweeps: the spec's checks, the chunks' keys, rows against direct solves, resume, retries, and the local backend."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from torch_gtddp.cli import main
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.solver.solve import solve
from torch_gtddp.sweeps import load_spec, read_results, run_sweep, spec_from_dict
from torch_gtddp.sweeps.chunk import compute_chunk
from torch_gtddp.sweeps.plan import plan_chunks

PENDULUM = {
    "name": "tiny", "task": "problem", "problem": "pendulum", "fixed": {"t_f": 0.2, "dt": 0.02},
    "solver": {"max_iter": 20},
    "axes": {"R_v": {"values": [1.0, 0.5]}, "dx0_0": {"random": "normal", "mean": 0.0, "std": 0.3}},
    "draws": 7, "seed": 3, "metrics": ["cost", "iterations", "status", "converged", "final_error"], "chunk": 3,
}


def spec(**changes):
    return spec_from_dict({**PENDULUM, **changes})


def assert_same_rows(table: pa.Table, expected: pa.Table) -> None:
    """The same columns and rows: floats to rounding (a batch of another size may reduce in
    another order), everything else exactly."""
    assert table.column_names == expected.column_names
    for name in expected.column_names:
        got, want = table.column(name).to_pylist(), expected.column(name).to_pylist()
        if pa.types.is_floating(expected.schema.field(name).type):
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=0, err_msg=name)
        else:
            assert got == want, name


@pytest.mark.parametrize("changes, field", [
    ({"axes": {"theta": {"values": [1.0]}}}, "axes.theta"),
    ({"axes": {"R_v": {"values": []}}}, "axes.R_v.values"),
    ({"axes": {"R_v": {"values": ["big"]}}}, "axes.R_v.values"),
    ({"axes": {"R_v": {"values": [1.0, 1.0]}}}, "axes.R_v.values"),
    ({"axes": {"R_v": {"random": "uniform", "low": 0.1, "high": 1.0}}}, "axes.R_v"),
    ({"axes": {"dx0_0": {"random": "uniform", "low": 1.0, "high": 0.0}}}, "axes.dx0_0"),
    ({"axes": {"dx0_0": {"random": "cauchy"}}}, "axes.dx0_0.random"),
    ({"axes": {"dx0_5": {"values": [0.0]}}}, "axes.dx0_5"),
    ({"axes": {"R_v": {"value": [1.0]}}}, "axes.R_v.value"),
    ({"metrics": ["cost", "rmse"]}, "metrics"),
    ({"metrics": []}, "metrics"),
    ({"fixed": {"t_f": "long"}}, "fixed.t_f"),
    ({"fixed": {"gamma": 0.5}}, "fixed.gamma"),
    ({"solver": {"gama": 0.5}}, "solver.gama"),
    ({"solver": {"gamma": 2.0}}, "solver: gamma"),
    ({"draws": 0}, "draws"),
    ({"chunk": 0}, "chunk"),
    ({"task": "train"}, "task"),
    ({"problem": "cartpole"}, "problem"),
    ({"drawz": 5}, "drawz"),
])
def test_a_malformed_spec_is_refused_naming_the_field(changes, field):
    with pytest.raises(ValueError) as error:
        spec(**changes)
    assert str(error.value).startswith(field), str(error.value)


def test_a_flight_spec_is_refused_naming_the_field():
    base = {"name": "f", "task": "flight", "draws": 2, "metrics": ["rmse"]}
    for changes, field in [({"fixed": {"wing": 1}}, "fixed.wing"),
                           ({"axes": {"case": {"bundles": {"gust": {"wind": {"speed": 3.0}}}}}}, "axes case = 'gust'"),
                           ({"axes": {"controller": {"values": ["pid"]}}}, "axes controller = 'pid'"),
                           ({"axes": {"mass_scale": {"random": "uniform", "low": 1.0, "high": 1.2}}},
                            "axes.mass_scale"),
                           ({"metrics": ["cost"]}, "metrics"), ({"solver": {"max_iter": 3}}, "solver")]:
        with pytest.raises(ValueError) as error:
            spec_from_dict({**base, **changes})
        assert str(error.value).startswith(field), str(error.value)


def test_a_toml_spec_names_the_file_and_its_bad_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\ntask = "problem"\nproblem = "pendulum"\nmetrics = ["cost"]\n'
                    '[axes.R_v]\nvalues = []\n')
    with pytest.raises(ValueError, match=r"bad.toml: axes.R_v.values"):
        load_spec(path)
    path.write_text("name = \n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_spec(path)


def test_the_example_specs_load_and_cut_into_batched_chunks():
    examples = Path(__file__).resolve().parents[1] / "examples" / "sweeps"
    rv = load_spec(examples / "rv_pendulum.toml")
    # 7 R_v x 3 formulations x 200 draws: one batched solve per grid point.
    assert rv.points == 4200 and [c.points for c in plan_chunks(rv)] == [200] * 21
    robustness = load_spec(examples / "robustness_quadrotor.toml")
    chunks = plan_chunks(robustness)
    assert robustness.points == 3200 and sum(c.points for c in chunks) == 3200
    # Per path: the offline policies' three rotorpy cases for both players fly as one flight
    # of 600 runs, the sling loads (another truth) as one of 200; the MPC's per player.
    assert sorted(c.points for c in chunks) == sorted([600, 200, 300, 100, 300, 100] * 2)


def test_chunks_cover_every_point_once_and_keep_their_keys_when_the_grid_grows():
    small = spec()
    chunks = plan_chunks(small)
    # 2 groups (R_v) of 7 draws in chunks of 3: 3 + 3 + 1 each.
    assert [c.points for c in chunks] == [3, 3, 1, 3, 3, 1]
    covered = sorted((s.group, p) for c in chunks for s in c.segments for p in range(s.start, s.stop))
    assert covered == [(g, p) for g in range(2) for p in range(7)]
    assert len({c.key for c in chunks}) == len(chunks)
    # A third R_v value adds chunks; the others keep their keys (their part of the spec is unchanged).
    grown = plan_chunks(spec(axes={**PENDULUM["axes"], "R_v": {"values": [1.0, 0.5, 0.25]}}))
    assert {c.key for c in chunks} < {c.key for c in grown}
    # A different seed changes the draws, so every key.
    assert not {c.key for c in chunks} & {c.key for c in plan_chunks(spec(seed=4))}


@pytest.mark.outcome  # iterations and status, solved in chunks of 3, 3, 1 against one batch of 7
def test_the_rows_are_the_solves_of_their_starts(tmp_path):
    result = run_sweep(spec(), tmp_path / "s")
    rows = result.table.to_pydict()
    assert rows["point"] == list(range(14)) and result.computed == result.chunks == 6 and not result.failed
    # The same draws for both R_v (paired): the axis's draws for the spec's seed.
    (axis,) = spec().random_axes
    assert rows["dx0_0"][:7] == rows["dx0_0"][7:] == axis.draw(7, PENDULUM["seed"]).tolist()
    assert rows["draw"] == list(range(7)) * 2
    # Drawn N(0, 0.3^2): a larger sample's mean and std within 5 standard errors, 0.3 / sqrt(n)
    # and 0.3 / sqrt(2 n) (0.011 and 0.0075).
    sample = axis.draw(20_000, PENDULUM["seed"])
    assert abs(sample.mean()) < 5 * 0.3 / math.sqrt(sample.size)
    assert abs(sample.std() - 0.3) < 5 * 0.3 / math.sqrt(2 * sample.size)
    for R_v, members in ((1.0, slice(0, 7)), (0.5, slice(7, 14))):
        theta0 = math.pi + torch.tensor(rows["dx0_0"][members], dtype=torch.float64)
        reference = solve(pendulum_problem(dt=0.02, t_f=0.2, R_v=R_v, theta0=theta0),
                          options=SolverOptions(max_iter=20, step_rule="backtracking"))
        np.testing.assert_allclose(rows["cost"][members], reference.cost.numpy(), rtol=1e-9)
        assert rows["iterations"][members] == reference.iterations.tolist()
        assert rows["status"][members] == [s.value for s in reference.status]
        np.testing.assert_allclose(rows["final_error"][members], reference.x[:, -1].norm(dim=-1).numpy(), rtol=1e-9)


def test_a_stopped_sweep_resumes_without_recomputing_a_finished_chunk(tmp_path):
    calls = []

    def stopping(spec_data, chunk):
        calls.append(chunk.key)
        if len(calls) == 3:
            raise KeyboardInterrupt  # the user's Ctrl-C, mid-chunk
        return compute_chunk(spec_data, chunk)

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec(), tmp_path / "s", compute=stopping)
    finished = calls[:2]
    assert sorted(p.stem for p in (tmp_path / "s" / "chunks").glob("*.parquet")) == sorted(finished)
    assert not list((tmp_path / "s" / "chunks").glob(".*"))  # no half-written file left

    again = []
    resumed = run_sweep(spec(), tmp_path / "s", resume=True,
                        compute=lambda d, c: again.append(c.key) or compute_chunk(d, c))
    assert resumed.reused == 2 and resumed.computed == 4 and not set(again) & set(finished)
    whole = run_sweep(spec(), tmp_path / "whole")
    assert resumed.table.equals(whole.table)
    assert read_results(tmp_path / "s").equals(whole.table)
    # A re-run of the same spec computes nothing.
    assert run_sweep(spec(), tmp_path / "s", compute=lambda d, c: pytest.fail("recomputed")).computed == 0


def test_a_failing_chunk_is_retried_and_one_that_keeps_failing_is_reported(tmp_path):
    chunks = plan_chunks(spec())
    flaky, broken = chunks[1].key, chunks[4].key
    attempts = {}

    def faulty(spec_data, chunk):
        attempts[chunk.key] = attempts.get(chunk.key, 0) + 1
        if chunk.key == broken or (chunk.key == flaky and attempts[flaky] == 1):
            raise RuntimeError(f"worker lost on {chunk.key}")
        return compute_chunk(spec_data, chunk)

    result = run_sweep(spec(retries=2), tmp_path / "s", compute=faulty)
    assert attempts[flaky] == 2 and attempts[broken] == 3
    assert [f.key for f in result.failed] == [broken] and result.failed[0].attempts == 3
    assert result.table.num_rows == 14 - chunks[4].points
    with pytest.raises(RuntimeError, match=broken):
        result.raise_if_failed()
    # The next run retries only what is missing.
    assert run_sweep(spec(retries=2), tmp_path / "s").computed == 1


@pytest.mark.outcome  # iterations and status, solved in chunks of 3, 3, 1 against chunks of 7
def test_another_spec_is_not_written_over_an_existing_sweep(tmp_path):
    first = run_sweep(spec(), tmp_path / "s")
    with pytest.raises(ValueError, match="^out: .* holds another sweep"):
        run_sweep(spec(seed=9), tmp_path / "s")
    with pytest.raises(ValueError, match="^resume: "):
        run_sweep(spec(), tmp_path / "new", resume=True)
    # A different chunk size is the same sweep, cut otherwise: its own solves, the same rows.
    recut = run_sweep(spec(chunk=7), tmp_path / "s")
    assert recut.computed == recut.chunks == 2
    assert_same_rows(recut.table, first.table)
    assert recut.table.equals(read_results(tmp_path / "s"))


def test_a_spec_built_in_python_is_the_same_sweep_on_a_re_run(tmp_path):
    from torch_gtddp.sweeps import Axis, SweepSpec

    def built():
        return SweepSpec(name="py", task="problem", problem="pendulum", fixed={"t_f": 0.2, "dt": 0.02},
                         axes=(Axis("R_v", values=(1.0, 0.5)), Axis("dx0_1", values=(0.0, 0.1))),
                         metrics=("cost",))

    assert run_sweep(built(), tmp_path / "s").computed == 2
    assert run_sweep(built(), tmp_path / "s").computed == 0
    with pytest.raises(ValueError, match="^fixed: expected plain values"):
        SweepSpec(name="py", task="problem", problem="pendulum", fixed={"t_f": torch.tensor(0.2)}, metrics=("cost",))


def test_the_sweep_command_writes_a_table_pandas_reads_a_summary_and_plots(tmp_path, capsys):
    path = tmp_path / "rv.toml"
    path.write_text(textwrap.dedent("""
        name = "rv"
        task = "problem"
        problem = "pendulum"
        draws = 4
        metrics = ["cost", "converged", "status"]
        [fixed]
        t_f = 0.2
        dt = 0.02
        [axes.R_v]
        values = [1.0, 0.3]
        [axes.formulation.bundles.discrete]
        method = "discrete"
        [axes.formulation.bundles."discrete fixed gamma"]
        method = "discrete"
        step_rule = "fixed"
        gamma = 0.8
        [axes.dx0_0]
        random = "uniform"
        low = -0.1
        high = 0.1
    """))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "16 of 16 points in 4 chunks: 4 computed" in printed
    frame = pq.read_table(out / "results.parquet").to_pandas()
    assert list(frame.columns) == ["point", "R_v", "formulation", "dx0_0", "draw", "cost", "converged", "status"]
    assert set(frame["formulation"]) == {"discrete", "discrete fixed gamma"}
    # The summary's mean is the mean of the rows.
    rows = frame[(frame["R_v"] == 0.3) & (frame["formulation"] == "discrete")]
    assert f"{rows['cost'].mean():.6g}" in (out / "summary.txt").read_text()
    for png in ("cost_vs_R_v.png", "cost_vs_formulation.png", "converged_vs_R_v.png"):
        assert (out / "plots" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 0
    assert "0 computed, 4 found finished" in capsys.readouterr().out
    path.write_text(path.read_text().replace("draws = 4", "draws = 0"))
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 2
    assert "draws: expected an integer >= 1" in capsys.readouterr().err


def test_the_local_backend_works_without_ray(tmp_path):
    # Ray made unimportable: the local backend never asks for it; the ray backend says what to install.
    script = textwrap.dedent(f"""
        import sys
        sys.modules["ray"] = None
        from torch_gtddp.sweeps import run_sweep, spec_from_dict
        spec = spec_from_dict({PENDULUM!r})
        result = run_sweep(spec, {str(tmp_path / "s")!r})
        assert result.table.num_rows == 14 and not result.failed
        try:
            run_sweep(spec, {str(tmp_path / "r")!r}, backend="ray")
        except ImportError as error:
            print("refused:", error)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "refused: backend: the ray backend needs Ray: pip install 'torch-gtddp[ray]'" in done.stdout
