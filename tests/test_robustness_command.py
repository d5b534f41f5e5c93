"""``python -m torch_gtddp robustness pendulum``: the table it writes, and no silent overwrite."""

from __future__ import annotations

import json

import pytest

from torch_gtddp.cli import main
from torch_gtddp.robustness.pendulum import PendulumRobustnessSettings


@pytest.mark.outcome
def test_pendulum_robustness_command_writes_a_consistent_table(tmp_path, capsys):
    out = tmp_path / "robustness"
    assert main(["robustness", "pendulum", "--runs", "4", "--out", str(out)]) == 0
    report = json.loads((out / "robustness.json").read_text())
    settings = PendulumRobustnessSettings(runs=4)
    labels = [label for label, _, _ in settings.cases()]
    assert list(report["table"]) == labels
    names = list(report["policies"])
    assert names[0] == "DDP" and len(names) == 1 + len(settings.R_v_values)
    assert all(p["status"] == "converged" for p in report["policies"].values())
    for label in labels:
        row = report["table"][label]
        assert list(row) == names
        for name in names[1:]:
            # Paired over the same draws: the mean difference is the difference of the means.
            paired = row[name]["final_error_vs_ddp"]["mean"]
            assert paired == pytest.approx(row[name]["final_error"]["mean"] - row["DDP"]["final_error"]["mean"],
                                           rel=1e-9, abs=1e-12)
    # Without a disturbance every run of a policy flies the same flight: a zero-width interval.
    for name in names:
        interval = report["table"]["none"][name]["final_error"]
        assert interval["ci_low"] == pytest.approx(interval["mean"], abs=1e-12)
        assert interval["ci_high"] == pytest.approx(interval["mean"], abs=1e-12)
    for name in ("noise.png", "bias.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "4 runs per case" in capsys.readouterr().out
    assert main(["robustness", "pendulum", "--runs", "4", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["robustness", "pendulum", "--runs", "0", "--out", str(tmp_path / "other")]) == 2
    assert "runs" in capsys.readouterr().err
