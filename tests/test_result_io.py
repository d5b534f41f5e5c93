"""`SolveResult.save` / `load`: a round trip of everything a user flies or warm-starts from."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torch_gtddp import SolveResult, SolverOptions, solve
from torch_gtddp.cli import main
from torch_gtddp.models.pendulum import pendulum_problem

TENSORS = ("x", "u", "v", "l_u", "K_u", "l_v", "K_v", "times", "cost", "cost_history", "iterations",
           "clamped_u", "clamped_v", "no_saddle_knots")


@pytest.fixture(scope="module")
def solved():
    problem = pendulum_problem(dt=0.05, batch=3)
    options = SolverOptions(max_iter=30, step_rule="backtracking")
    return problem, solve(problem, options=options)


@pytest.mark.outcome
def test_a_saved_result_loads_equal(solved, tmp_path):
    problem, result = solved
    path = result.save(tmp_path / "result.pt")
    back = SolveResult.load(path)
    for name in TENSORS:
        assert torch.equal(getattr(back, name), getattr(result, name)), name
    assert back.status == result.status and back.messages == result.messages
    assert back.options == result.options and back.options.step_rule == "backtracking"
    assert back.problem_sizes == dict(n=2, m_u=1, m_v=1, num_steps=20, dt=0.05, t_f=1.0)
    assert back.method == "discrete" and back.wall_time_s == result.wall_time_s
    assert back.stats["iteration_time_s"] == result.stats["iteration_time_s"]
    # What it is for: a warm start from the loaded result is converged at once.
    again = solve(problem, options=dataclasses.replace(result.options, max_iter=5), warm_start=back)
    torch.testing.assert_close(again.cost, result.cost, rtol=1e-12, atol=0)


def test_a_file_is_not_overwritten_without_asking(solved, tmp_path):
    _, result = solved
    path = tmp_path / "result.pt"
    path.write_text("keep me")
    with pytest.raises(FileExistsError, match="overwrite"):
        result.save(path)
    assert path.read_text() == "keep me"
    result.save(path, overwrite=True)
    assert SolveResult.load(path).cost.shape == (3,)


def test_files_that_are_not_results_are_refused(solved, tmp_path):
    _, result = solved
    text = tmp_path / "notes.pt"
    text.write_text("not a result")
    with pytest.raises(ValueError, match="notes.pt is not a saved SolveResult"):
        SolveResult.load(text)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="other.pt is not a saved SolveResult"):
        SolveResult.load(other)
    truncated = tmp_path / "truncated.pt"
    whole = result.save(tmp_path / "whole.pt").read_bytes()
    truncated.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ValueError, match="truncated.pt is not a saved SolveResult"):
        SolveResult.load(truncated)


@pytest.mark.outcome
def test_solve_save_writes_a_result_the_command_refuses_to_replace(tmp_path, capsys):
    path = tmp_path / "pendulum.pt"
    assert main(["solve", "pendulum", "--dt", "0.05", "--quiet", "--save", str(path)]) == 0
    loaded = SolveResult.load(path)
    assert loaded.x.shape == (1, 21, 2) and loaded.status[0].value == "converged"
    assert main(["solve", "pendulum", "--dt", "0.05", "--quiet", "--save", str(path)]) == 2
    assert "--overwrite" in capsys.readouterr().err
