"""Training that succeeds: the `train` command end to end, and early stopping's best-epoch restore."""

from __future__ import annotations

import json

import pytest
import torch

from tests.test_evaluate import BODY_ACCEL, VEHICLE, make_synthetic_logs
from torch_gtddp.cli import main
from torch_gtddp.training.checkpoint import load_model
from torch_gtddp.training.fit import TrainingOptions, train_model
from torch_gtddp.training.logs import save_log
from torch_gtddp.training.model import LearnedModelConfig

SEEDS = (0, 1, 2, 3, 4)


def trained(tmp_path):
    """Five synthetic flights written as logs and `train` run on them: (logs folder, model path)."""
    logs = tmp_path / "logs"
    logs.mkdir()
    for seed, log in zip(SEEDS, make_synthetic_logs(SEEDS), strict=True):
        save_log(log, logs / f"flight_{seed}.npz")
    model_path = tmp_path / "model.pt"
    assert main(["train", "--logs", str(logs), "--out", str(model_path), "--vehicle", VEHICLE, "--quiet",
                 "--family", "head"]) == 0
    return logs, model_path


def test_train_writes_a_model_that_evaluate_and_solve_reload(tmp_path, capsys):
    logs, model_path = trained(tmp_path)
    assert model_path.is_file() and (tmp_path / "model_loss.png").is_file()
    model = load_model(model_path)
    # The logs' truth is the analytic model plus a constant body-frame acceleration: the
    # learned correction at hover is that acceleration.
    hover = model.analytic.hover_state()[None]
    u_hover = torch.zeros(1, 4, dtype=torch.float64)
    correction = model(hover, u_hover, torch.zeros(1, 4, dtype=torch.float64))[0, 6:9] \
        - model.analytic(hover, u_hover, torch.zeros(1, 4, dtype=torch.float64))[0, 6:9]
    torch.testing.assert_close(correction, BODY_ACCEL, rtol=0, atol=0.05)

    report = tmp_path / "evaluation.json"
    assert main(["evaluate", "--logs", str(logs), "--model", str(model_path), "--json", str(report)]) == 0
    scores = json.loads(report.read_text())
    assert scores["learned"]["accel_rmse"] < 0.2 * scores["analytic"]["accel_rmse"]

    solved = tmp_path / "solve.json"
    argv = ["solve", "figure8", "--model", str(model_path), "--tf", "0.1", "--max-iter", "2", "--quiet",
            "--json", str(solved)]
    assert main(argv) == 0
    result = json.loads(solved.read_text())
    assert all(c == c and abs(c) < float("inf") for c in result["cost"])
    capsys.readouterr()


@pytest.mark.outcome
def test_the_best_epoch_is_restored_when_patience_runs_out():
    logs = make_synthetic_logs(SEEDS, duration=1.0)
    config = LearnedModelConfig(vehicle=VEHICLE, hidden_sizes=(8,))
    # A constant learning rate, so a shorter run follows the same path epoch for epoch.
    common = dict(steps_per_epoch=4, rollout_steps_per_epoch=1, rollout_batch_size=4, window_duration=0.1,
                  learning_rate=3e-2, final_learning_rate_ratio=1.0, validation_fraction=0.2, test_fraction=0.2,
                  progress=False)
    stopped_model, stopped = train_model(logs, config, TrainingOptions(epochs=60, patience=1, **common))
    best = stopped.best_epoch
    assert stopped.stopped_early and stopped.epochs_run == best + 2
    assert stopped.validation_loss[best] == min(stopped.validation_loss)
    # The same run ended at the best epoch and keeping its last weights: the restored weights.
    last_model, last = train_model(logs, config, TrainingOptions(epochs=best + 1, selection="last", **common))
    assert last.validation_loss == stopped.validation_loss[: best + 1]
    for name, value in stopped_model.state_dict().items():
        torch.testing.assert_close(value, last_model.state_dict()[name], rtol=0, atol=0, msg=name)


def test_a_held_out_figure_that_is_not_finite_is_saved_as_missing_and_the_model_is_kept(tmp_path, capsys,
                                                                                        monkeypatch):
    # A rollout that diverges on a held-out flight unlike the training ones gives a NaN figure;
    # the trained model must still be written, with that figure null in its metadata.
    import torch_gtddp.training.evaluate as evaluate_module
    from torch_gtddp.training.checkpoint import load_checkpoint

    evaluate_models = evaluate_module.evaluate_models

    def with_a_diverged_rollout(logs, model, *args, **kwargs):
        scores = evaluate_models(logs, model, *args, **kwargs)
        key = next(k for k in scores["learned"] if k.startswith("position_error_"))
        scores["learned"][key] = float("nan")
        return scores

    monkeypatch.setattr(evaluate_module, "evaluate_models", with_a_diverged_rollout)
    _, model_path = trained(tmp_path)
    held_out = load_checkpoint(model_path)[1]["training"]["held_out_evaluation"]["learned"]
    missing = [k for k, v in held_out.items() if v is None]
    assert len(missing) == 1 and missing[0].startswith("position_error_")
    assert all(isinstance(v, (int, float)) for k, v in held_out.items() if k not in missing)
    capsys.readouterr()
