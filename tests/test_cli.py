"""The main command: summary, plots, JSON, and no silent overwrites."""

import json
import subprocess
import sys

import pytest

from torch_gtddp.cli import main


@pytest.mark.outcome
def test_solve_pendulum_writes_plots_and_json(tmp_path, capsys):
    out, report = tmp_path / "plots", tmp_path / "result.json"
    code = main(["solve", "pendulum", "--dt", "0.05", "--batch", "3", "--out", str(out), "--json", str(report)])
    assert code == 0
    printed = capsys.readouterr()
    assert "converged" in printed.out and "wall time" in printed.out
    assert "iter    1" in printed.err  # progress goes to stderr
    for name in ("states.png", "controls.png", "cost.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(report.read_text())
    assert len(data["cost"]) == len(data["iterations"]) == len(data["status"]) == 3
    assert all(s == "converged" for s in data["status"])
    assert all(len(x) == 2 for x in data["final_state"])
    assert data["wall_time_s"] > 0


@pytest.mark.outcome
def test_existing_outputs_are_not_overwritten_without_asking(tmp_path, capsys):
    report = tmp_path / "result.json"
    report.write_text("keep me")
    assert main(["solve", "pendulum", "--dt", "0.05", "--quiet", "--json", str(report)]) == 2
    assert report.read_text() == "keep me"
    assert "--overwrite" in capsys.readouterr().err
    assert main(["solve", "pendulum", "--dt", "0.05", "--quiet", "--json", str(report), "--overwrite"]) == 0
    assert json.loads(report.read_text())["status"] == ["converged"]


def test_no_adversary_is_ddp_and_bad_values_are_reported(tmp_path, capsys):
    assert main(["solve", "pendulum", "--dt", "0.05", "--quiet", "--no-adversary"]) == 0
    assert "DDP discrete" in capsys.readouterr().out
    assert main(["solve", "pendulum", "--dt", "0.03", "--quiet"]) == 2
    assert "t_f" in capsys.readouterr().err


def test_compile_with_the_continuous_method_is_refused_by_name_before_solving(monkeypatch, capsys):
    def never(problem, *, options, progress=None):
        raise AssertionError("solve was called")

    monkeypatch.setattr("torch_gtddp.cli.solve.solve", never)
    assert main(["solve", "pendulum", "--dt", "0.05", "--method", "continuous", "--compile", "--quiet"]) == 2
    assert "compile: True is not available with method='continuous'" in capsys.readouterr().err


@pytest.mark.outcome
def test_module_entry_point_runs():
    done = subprocess.run(
        [sys.executable, "-m", "torch_gtddp", "solve", "pendulum", "--dt", "0.05", "--quiet", "--dtype", "float32"],
        capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "dtype=float32" in done.stdout and "converged" in done.stdout


class _Captured(Exception):
    pass


def _options_of(argv, monkeypatch):
    """The SolverOptions the command line hands to `solve` for ``argv``."""
    seen = {}

    def capture(problem, *, options, progress=None):
        seen["options"] = options
        raise _Captured

    monkeypatch.setattr("torch_gtddp.cli.solve.solve", capture)
    try:
        main(argv)
    except _Captured:
        return seen["options"]
    raise AssertionError("solve was not called")


def test_continuous_integrator_flags_and_problem_defaults_reach_the_solver(monkeypatch, capsys):
    quadrotor = _options_of(["solve", "quadrotor", "--method", "continuous", "--quiet"], monkeypatch)
    # The quadrotor's stiff value ODEs get its own integrator; its step rule and adaptive
    # regularisation apply to the continuous method too.
    assert (quadrotor.ode_solver, quadrotor.rtol, quadrotor.atol) == ("rosenbrock23", 1e-4, 1e-6)
    assert (quadrotor.step_rule, quadrotor.regularization) == ("backtracking", "adaptive")
    # Its continuous-only defaults (the registry's method_defaults), which the command overrides.
    assert (quadrotor.backtracks, quadrotor.max_state, quadrotor.mu_init) == (3, 1e4, 10.0)
    discrete = _options_of(["solve", "quadrotor", "--quiet"], monkeypatch)
    assert (discrete.backtracks, discrete.max_state, discrete.mu_init) == (10, 1e8, 0.0)
    given = _options_of(["solve", "quadrotor", "--method", "continuous", "--backtracks", "5", "--max-state", "1e6",
                         "--mu-init", "0", "--quiet"], monkeypatch)
    assert (given.backtracks, given.max_state, given.mu_init) == (5, 1e6, 0.0)
    pendulum = _options_of(["solve", "pendulum", "--method", "continuous", "--ode-solver", "rosenbrock23",
                            "--rtol", "1e-6"], monkeypatch)
    assert (pendulum.ode_solver, pendulum.rtol, pendulum.atol) == ("rosenbrock23", 1e-6, 1e-10)
    assert main(["solve", "pendulum", "--method", "continuous", "--rtol", "-1", "--quiet"]) == 2
    assert "rtol: expected a finite number > 0" in capsys.readouterr().err


def test_control_bounds_from_the_command_line(tmp_path, capsys):
    from torch_gtddp import SolveResult

    path = tmp_path / "bounded.pt"
    assert main(["solve", "pendulum", "--dt", "0.05", "--u-bounds", "-3", "3", "--v-bounds", "-1", "1",
                 "--quiet", "--save", str(path)]) == 0
    result = SolveResult.load(path)
    assert float(result.u.abs().max()) <= 3.0 + 1e-12 and float(result.v.abs().max()) <= 1.0 + 1e-12
    assert int(result.active_u[0]) > 0  # the swing-up wants more than 3 N m
    assert main(["solve", "pendulum", "--u-bounds", "1", "2", "3", "--quiet"]) == 2
    assert "u_bounds: expected LO HI" in capsys.readouterr().err
    assert main(["solve", "pendulum", "--rotor-limits", "--quiet"]) == 2


@pytest.mark.outcome
def test_main_command_defaults_reach_the_paper_presets_costs(tmp_path, capsys):
    # The README's main command, and the same with the paper's fixed gamma = 0.8 and its rule.
    reports = {}
    for name, extra in (("default", []), ("paper", ["--preset", "paper"])):
        reports[name] = tmp_path / f"{name}.json"
        assert main(["solve", "pendulum", "--batch", "8", "--quiet", "--json", str(reports[name]), *extra]) == 0
    default, paper = (json.loads(reports[name].read_text()) for name in ("default", "paper"))
    assert default["status"] == paper["status"] == ["converged"] * 8
    for mine, theirs in zip(default["cost"], paper["cost"], strict=True):
        assert abs(mine - theirs) <= 1e-8 * abs(theirs), (mine, theirs)
    assert sum(default["iterations"]) < sum(paper["iterations"])
    capsys.readouterr()


def test_second_order_flag_reaches_the_solver_and_is_refused_by_the_continuous_method(monkeypatch, capsys):
    assert _options_of(["solve", "pendulum", "--second-order", "--quiet"], monkeypatch).second_order is True
    assert _options_of(["solve", "pendulum", "--quiet"], monkeypatch).second_order is False
    assert main(["solve", "pendulum", "--method", "continuous", "--second-order", "--quiet"]) == 2
    assert "second_order: True is not available with method='continuous'" in capsys.readouterr().err
