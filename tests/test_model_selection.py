"""Model selection by validation: the candidate with the lowest validation loss is kept, on
flights where the answer is known, within a time budget that cuts the networks short.

The flights are the analytic model's plus a known extra body-frame acceleration: rotor drag,
the mean rotor speed times the body airspeed (a sum of the aero products the linear head
reads: the head's family must win), or a square of the thrust input (outside what the head
reads; a network, which reads the input, must win).
"""

from __future__ import annotations

import pytest
import torch

from tests.test_evaluate import VEHICLE
from tests.test_train_cli import PWM_RANGE, csv_logs, train  # noqa: F401  (csv_logs: a fixture)
from torch_gtddp.models.quadrotor import QuadrotorDynamics, rotation_matrix
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.quaternions import quaternion_from_euler_zxy
from torch_gtddp.training.checkpoint import load_checkpoint
from torch_gtddp.training.fit import DEFAULT_MODEL_CONFIG, TrainingOptions, train_model
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.rollout import rollout_held_inputs
from torch_gtddp.training.selection import Candidate, candidate_grid, select_model

THRUST_AMPLITUDE = 0.5  # of the thrust input's sinusoid
FREQUENCY = 1.5  # rad/s: slow inputs, so the central differences hardly see the held steps
# Few cheap epochs, tiny networks: enough to learn a square of one feature, not to fit noise.
OPTIONS = TrainingOptions(epochs=8, steps_per_epoch=6, learning_rate=2e-2, rollout_batch_size=8,
                          window_duration=0.05, window_stride=0.2, validation_fraction=0.25, test_fraction=0.25,
                          progress=False)
TINY = (Candidate("head"), Candidate("network", (16,)), Candidate("head+network", (16,)))


def flights(extra, seeds=range(4), duration: float = 0.8, dt: float = 0.01) -> list[FlightLog]:
    """The analytic model's flights under small sinusoidal inputs, plus ``extra(x, u)`` (..., 3) in the body frame."""
    dynamics = QuadrotorDynamics(vehicle_params(VEHICLE))
    steps = round(duration / dt)
    t = torch.arange(steps + 1, dtype=torch.float64) * dt
    amplitude = torch.tensor([THRUST_AMPLITUDE, 2e-3, 2e-3, 2e-4], dtype=torch.float64)
    phases = [torch.rand(4, generator=torch.Generator().manual_seed(s), dtype=torch.float64) * 6.0 for s in seeds]
    u = torch.stack([amplitude * torch.sin(FREQUENCY * t[:, None] + phase) for phase in phases])

    def truth(x, u_k, wind):
        dx = dynamics(x, u_k, torch.zeros_like(u_k))
        rotation = rotation_matrix(x[..., 3:6])
        body = extra((rotation * x[..., 6:9].unsqueeze(-1)).sum(-2), x[..., 12:16], u_k)  # from R^T v
        world = (rotation * body.unsqueeze(-2)).sum(-1)  # R b
        return torch.cat((dx[..., :6], dx[..., 6:9] + world, dx[..., 9:]), -1)

    x0 = dynamics.hover_state().expand(len(phases), 16)
    x = rollout_held_inputs(truth, x0, u[:, :-1], torch.zeros(len(phases), steps, 3, dtype=torch.float64), dt,
                            substeps=4)  # fmt: skip
    return [FlightLog(t=t, pos=x[f, :, 0:3], vel=x[f, :, 6:9], quat=quaternion_from_euler_zxy(x[f, :, 3:6]),
                      body_rates=x[f, :, 9:12], rotor_speeds=x[f, :, 12:16],
                      rotor_speeds_cmd=dynamics.motor_command_for_input(u[f]),
                      wind=torch.zeros(steps + 1, 3, dtype=torch.float64), source=f"flight_{f}")
            for f in range(len(phases))]  # fmt: skip


ROTOR_DRAG = 0.02  # (m/s^2) per (rad/s of mean rotor speed * m/s of airspeed)


def rotor_drag(v_body, rotor_speeds, u):
    return -ROTOR_DRAG * rotor_speeds.mean(-1, keepdim=True) * v_body


def thrust_squared(v_body, rotor_speeds, u):
    """An extra body-z acceleration of 3 (u_thrust / amplitude)^2 m/s^2, even in the input the head never reads."""
    z = 3.0 * (u[..., 0] / THRUST_AMPLITUDE) ** 2
    return torch.stack((torch.zeros_like(z), torch.zeros_like(z), z), dim=-1)


def select(logs, candidates=TINY, budget=0.0):
    config = DEFAULT_MODEL_CONFIG.__class__(**{**DEFAULT_MODEL_CONFIG.__dict__, "vehicle": VEHICLE})
    return select_model(candidates, lambda c, o: train_model(logs, c, o), config, OPTIONS, budget)


def losses(selection) -> dict:
    return {r.candidate.family: r.validation_loss for r in selection.results}


def ranked_first(selection):
    """The candidate of the lowest (multi-step, one-step) validation losses, computed here from the table."""
    return min(selection.results, key=lambda r: (r.validation_multi_step, r.validation_one_step))


def test_the_head_family_wins_where_the_truth_is_linear_in_its_features():
    model, report, selection = select(flights(rotor_drag))
    loss = losses(selection)
    # The network on top may take up the central differences' own small errors, never the drag.
    assert selection.chosen_candidate.family in ("head", "head+network")
    assert loss["head"] < loss["network"] and loss["head"] <= 1.25 * min(loss.values())
    assert selection.results[selection.chosen] is ranked_first(selection)
    # The head represents the drag: its correction climbing at 0.1 m/s from hover is that drag.
    state, zero = model.analytic.hover_state()[None].clone(), torch.zeros(1, 4, dtype=torch.float64)
    state[0, 8] = 0.1
    correction = model(state, zero, zero)[0, 6:9] - model.analytic(state, zero, zero)[0, 6:9]
    expected = rotor_drag(state[:, 6:9], state[:, 12:16], zero)[0]
    torch.testing.assert_close(correction, expected, rtol=0, atol=0.15 * float(expected.norm()))


def test_a_network_wins_where_the_truth_is_nonlinear_in_what_the_head_cannot_see():
    model, report, selection = select(flights(thrust_squared))
    loss = losses(selection)
    assert selection.chosen_candidate.family != "head"
    assert min(loss["network"], loss["head+network"]) < 0.85 * loss["head"]
    # The kept model is the table's first by multi-step (then one-step) loss, and its report is that candidate's.
    kept = selection.results[selection.chosen]
    assert kept is ranked_first(selection)
    assert report.validation_rollout[report.best_epoch] == kept.validation_multi_step
    assert report.validation_loss[report.best_epoch] == kept.validation_loss


def test_a_time_limit_plans_fewer_epochs_and_says_so():
    logs = flights(rotor_drag, duration=0.5)
    config = DEFAULT_MODEL_CONFIG.__class__(**{**DEFAULT_MODEL_CONFIG.__dict__, "vehicle": VEHICLE,
                                               "hidden_sizes": (8,)})  # fmt: skip
    common = {**OPTIONS.__dict__, "epochs": 40}
    _, cut = train_model(logs, config, TrainingOptions(**{**common, "time_limit_s": 1e-6}))
    assert cut.cut_by_time_limit and cut.epochs_run == cut.epochs_planned == 1
    _, whole = train_model(logs, config, TrainingOptions(**{**common, "epochs": 3, "time_limit_s": 1e6}))
    assert not whole.cut_by_time_limit and whole.epochs_run == whole.epochs_planned == 3


def test_the_grid_and_what_forces_a_family():
    labels = [c.label for c in candidate_grid()]
    assert labels == ["head", "network 32x32", "head+network 32x32", "network 64x64", "head+network 64x64"]
    assert [c.label for c in candidate_grid(hidden_sizes=())] == ["head"]
    assert [c.label for c in candidate_grid(hidden_sizes=(5, 3))] == ["head+network 5x3"]
    assert [c.label for c in candidate_grid("network")] == ["network 32x32", "network 64x64"]
    assert [c.label for c in candidate_grid(head_alone=False)][0] == "network 32x32"
    with pytest.raises(ValueError, match="hidden_sizes"):
        candidate_grid("head", (4,))
    with pytest.raises(ValueError, match="family"):
        candidate_grid("tree")
    with pytest.raises(ValueError, match="budget"):
        select_model(TINY, lambda c, o: None, DEFAULT_MODEL_CONFIG, OPTIONS, budget_s=-1.0)


def test_train_prints_and_records_the_table_and_a_tiny_budget_cuts_the_networks(csv_logs, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "selected.pt"
    assert train(csv_logs, out, "--command", "pwm", "--pwm-range", *map(str, PWM_RANGE), "--budget", "0.3") == 0
    printed = capsys.readouterr().out
    assert "fitting 5 candidate model(s) within a budget of 0.3 s" in printed
    recorded = load_checkpoint(out)[1]["training"]["model_selection"]
    rows = recorded["candidates"]
    assert [r["label"] for r in rows] == [c.label for c in candidate_grid()]
    networks = [r for r in rows if r["hidden_sizes"]]
    # Each network was fitted for its share of what was left, or not at all, and the table says which.
    assert all(r["skipped"] or (r["cut_short"] and r["epochs_run"] < 60) for r in networks)
    for r in networks:
        row = next(line for line in printed.splitlines() if line.lstrip().startswith(r["label"] + " "))
        assert ("not fitted: budget spent" if r["skipped"] else "cut short by the budget") in row
    # Loosely: a network gets at most one epoch beyond its share (a 4 s flight's epoch is ~1 s here).
    assert sum(r["fit_time_s"] for r in networks) < 0.3 + 20.0
    fitted = [r for r in rows if r["validation_loss"] is not None]
    best = min(fitted, key=lambda r: r["validation_loss"])
    assert recorded["chosen_label"] == best["label"] and f"chosen: {best['label']}, the lowest" in printed


def test_hidden_sizes_and_family_force_one_candidate(csv_logs, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "network.pt"
    assert train(csv_logs, out, "--command", "pwm", "--family", "network", "--hidden-sizes", "4", "--epochs",
                 "1") == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "fitting 1 candidate model(s)" in printed and "model: network 4, as asked" in printed
    model, metadata = load_checkpoint(out)
    assert model.linear_head is None
    assert metadata["training"]["family"] == "network 4" and metadata["training"]["model_selection"]["forced"]


def test_candidates_rank_by_their_multi_step_loss_then_their_one_step_loss():
    from types import SimpleNamespace

    # (one-step, multi-step) per candidate: the network fits the accelerations best but rolls
    # out worst; the two heads+networks tie on multi-step and the one-step decides between them.
    terms = {"head": (0.014, 0.0007), "network 16": (0.008, 0.005), "head+network 16": (0.010, 0.0007),
             "head+network 32": (0.009, 0.0007)}
    candidates = (Candidate("head"), Candidate("network", (16,)), Candidate("head+network", (16,)),
                  Candidate("head+network", (32,)))

    def fit(config, options):
        label = next(c.label for c in candidates if c.config(DEFAULT_MODEL_CONFIG) == config)
        one, multi = terms[label]
        report = SimpleNamespace(best_epoch=0, validation_loss=(one + 0.1 * multi,), validation_one_step=(one,),
                                 validation_rollout=(multi,), epochs_run=1, epochs_planned=1, cut_by_time_limit=False)
        return label, report

    model, _, selection = select_model(candidates, fit, DEFAULT_MODEL_CONFIG, OPTIONS, 0.0)
    assert model == "head+network 32" and selection.chosen_candidate.label == "head+network 32"
    assert "multi-step" in selection.choice_line()
    # Without multi-step windows every multi-step term is 0: the one-step loss ranks alone.
    terms.update({label: (one, 0.0) for label, (one, _) in terms.items()})
    assert select_model(candidates, fit, DEFAULT_MODEL_CONFIG, OPTIONS, 0.0)[0] == "network 16"
