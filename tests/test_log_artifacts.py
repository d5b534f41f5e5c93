"""`train` and `evaluate` on logs with what real logs have (`tests.log_artifacts`): each artifact
is loaded, clipped or refused, and reported by count."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math

import numpy as np
import pytest
import torch

from tests.log_artifacts import (
    ARTIFACT_FLIGHTS,
    LOGGED_PWM_RANGE,
    MAPPING,
    Artifacts,
    write_artifact_csv,
    write_artifact_logs,
)
from torch_gtddp.cli import main
from torch_gtddp.training.checkpoint import load_checkpoint
from torch_gtddp.training.evaluate import EvaluationOptions, evaluate_models
from torch_gtddp.training.logs import load_log
from torch_gtddp.training.thrust_map import CANDIDATE_FORMS


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The artifact-laden flights, trained on once with the defaults and the mapping only."""
    folder = tmp_path_factory.mktemp("artifacts")
    written = write_artifact_logs(folder / "logs")
    out = folder / "model.pt"
    argv = ["train", "--logs", str(folder / "logs"), "--mapping", str(written["mapping"]), "--out", str(out), "--quiet",
            "--budget", "1"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(argv)
    return {"code": code, "printed": printed.getvalue(), "out": out, "written": written, "folder": folder}


def test_train_loads_every_artifact_and_reports_it_by_count(trained):
    assert trained["code"] == 0
    printed = trained["printed"]
    saturated = ARTIFACT_FLIGHTS["a_saturated.csv"].saturated_rows
    assert f"column 'throttle': {len(saturated)} sample(s) outside [0, 1] (saturation, 1.04 to 1.04) clipped" in printed
    dropped = ARTIFACT_FLIGHTS["b_dropped.csv"].dropped_rows
    assert f"b_dropped.csv: uneven rows ({len(dropped)} dropped sample(s) bridged" in printed
    # One flight at 100 Hz, the others within 0.1 % of 50 Hz: that one is resampled onto 50 Hz.
    off_clock = [n for n, a in ARTIFACT_FLIGHTS.items() if abs(a.rate - 50.0) > 0.05]
    assert f"{len(off_clock)} of {len(ARTIFACT_FLIGHTS)} resampled onto one 50 Hz clock" in printed
    model, metadata = load_checkpoint(trained["out"])
    assert metadata["training"]["clock_rate_hz"] == pytest.approx(50.0, rel=1e-12)
    # The PWM lies below the assumed 1000-2000 us: the range is the one logged.
    pwm = np.concatenate([w["pwm"] for name, w in trained["written"].items() if name != "mapping"])
    zero, full = model.thrust_map.pwm_range
    assert LOGGED_PWM_RANGE[0] < pwm.min() <= zero <= pwm.min() + 5.0 and pwm.max() - 5.0 <= full <= pwm.max()
    assert "PWM range identified from the logs" in printed
    # Every candidate form on the same samples, and the one taken said.
    fit = metadata["training"]["thrust_map_fit"]
    assert [c["name"] for c in fit["candidates"]] == list(CANDIDATE_FORMS)
    for name in CANDIDATE_FORMS:
        assert name in printed
    assert "<- taken" in printed and fit["r2"] > 0.99
    # The flights' commands come from a known per-motor quadratic map on the logged PWM range:
    # the map taken gives its thrust back over the commands flown.
    from tests.test_train_cli import PER_MOTOR_QUADRATIC

    x_true = torch.linspace(0.2, 0.35, 10, dtype=torch.float64).unsqueeze(-1).expand(10, 4)
    pwm_grid = LOGGED_PWM_RANGE[0] + (LOGGED_PWM_RANGE[1] - LOGGED_PWM_RANGE[0]) * x_true
    c = PER_MOTOR_QUADRATIC
    truth = (c[0] * x_true**2 + c[1] * x_true + c[2]).sum(-1)
    mapped = model.thrust_map.specific_thrust((pwm_grid - zero) / (full - zero))
    torch.testing.assert_close(mapped, truth, rtol=5e-3, atol=0.0)
    # Scored, with finite figures, and strict JSON in the checkpoint.
    evaluation = metadata["training"]["held_out_evaluation"]
    assert all(math.isfinite(v) for v in evaluation["learned"].values())
    assert "held-out flights:" in printed


def test_evaluate_scores_the_artifact_flights_and_writes_strict_json(trained, tmp_path, capsys):
    folder = trained["folder"]
    argv = ["evaluate", "--logs", str(folder / "logs"), "--model", str(trained["out"]), "--mapping",
            str(trained["written"]["mapping"]), "--json", str(tmp_path / "r.json")]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "clipped to it" in printed and "resampled onto one 50 Hz clock" in printed

    def refuse(token):
        raise ValueError(f"not strict JSON: {token}")

    results = json.loads((tmp_path / "r.json").read_text(), parse_constant=refuse)
    assert len(results["flights"]) == len(ARTIFACT_FLIGHTS) and results["diverged"]["learned"]["starts"] == 0


def test_the_quaternion_sign_flip_and_jitter_load_as_the_clean_flight(tmp_path):
    (tmp_path / "map.toml").write_text(MAPPING)
    spec = ARTIFACT_FLIGHTS["c_sign_flip.csv"]
    written = write_artifact_csv(tmp_path / "flip.csv", spec)
    log = load_log(tmp_path / "flip.csv", mapping=tmp_path / "map.toml")
    clean = written["flight"]
    # Onto the flight's own 50 Hz clock from the jittered rows: interpolation error only.
    np.testing.assert_allclose(log.t.numpy(), np.arange(log.num_samples) / 50.0, atol=1e-12)
    np.testing.assert_allclose(log.pos.numpy(), clean["pos"][: log.num_samples], atol=2e-3)
    dots = np.abs(np.einsum("ij,ij->i", log.quat.numpy(), clean["quat"][: log.num_samples]))
    assert dots.min() > 1 - 1e-4  # the same attitude, whichever sign
    # Onto a clock between the rows, where the flip is blended: the attitude of the flight unflipped.
    write_artifact_csv(tmp_path / "unflipped.csv", dataclasses.replace(spec, sign_flip_from=None))
    between = [load_log(tmp_path / name, mapping=tmp_path / "map.toml", rate=30.0) for name in ("flip.csv",
                                                                                                 "unflipped.csv")]
    dots = np.abs(np.einsum("ij,ij->i", between[0].quat.numpy(), between[1].quat.numpy()))
    assert dots.min() > 1 - 1e-12


@pytest.mark.parametrize("artifacts, expected", [
    (Artifacts(throttle_scale=100.0), 'outside [0, 1] (normalised), more than the saturation margin 0.5 beyond it'),
    (Artifacts(pwm_scale=1e-3), 'a mapping\'s unit = "ms" reads milliseconds'),
])
def test_a_unit_mistake_is_refused_naming_the_key_that_fixes_it(tmp_path, artifacts, expected):
    (tmp_path / "map.toml").write_text(MAPPING)
    write_artifact_csv(tmp_path / "bad.csv", artifacts, duration=1.0)
    with pytest.raises(ValueError) as error:
        load_log(tmp_path / "bad.csv", mapping=tmp_path / "map.toml")
    assert expected in str(error.value) and "bad.csv" in str(error.value)


def test_rollouts_that_diverge_are_counted_per_flight_and_left_out_of_the_medians(trained, tmp_path):
    model, _ = load_checkpoint(trained["out"])
    (tmp_path / "map.toml").write_text(MAPPING)
    logs = []
    for seed in (5, 6):
        write_artifact_csv(tmp_path / f"f{seed}.csv", Artifacts(seed=seed), duration=2.0)
        logs.append(load_log(tmp_path / f"f{seed}.csv", mapping=tmp_path / "map.toml"))
    # A flight far from the others (500 m east) where the model blows up, as a network does off its data.
    far = dataclasses.replace(logs[1], pos=logs[1].pos + torch.tensor([500.0, 0.0, 0.0], dtype=torch.float64),
                              source="far")
    original = model.rollout_derivative

    def blows_up(x, u, wind):
        dx = original(x, u, wind)
        return torch.where((x[..., :1] > 250.0), torch.full_like(dx, math.nan), dx)

    model.rollout_derivative = blows_up
    options = EvaluationOptions()
    both = evaluate_models([logs[0], far], model, options)
    alone = evaluate_models([logs[0]], model, options)
    longest, hop = round(max(options.horizons) / far.dt), round(options.start_stride / far.dt)
    starts_far = len(range(0, far.num_samples - longest, hop))
    assert both["diverged"]["learned"] == {"starts": starts_far, "per_flight": {"far": starts_far}}
    assert both["diverged"]["analytic"]["starts"] == 0
    for key in ("position_error_0.5s", "position_error_1.0s"):
        assert both["learned"][key] == pytest.approx(alone["learned"][key], rel=1e-12)
    from torch_gtddp.training.evaluate import format_table

    assert f"learned: {starts_far} of {both['num_starts']} start points diverged" in format_table(both)
