"""The Monte Carlo runner and its statistics against independent references."""

from __future__ import annotations

import math

import pytest
import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.controllers import PolicyController
from torch_gtddp.flight.runner import fly
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.robustness.pendulum import PendulumRobustnessSettings, pendulum_truth, run_pendulum_experiment
from torch_gtddp.statistics import mean_confidence_interval, student_t_quantile

F64 = torch.float64


def _fly(policy: FeedbackPolicy, x0, d, substeps: int = 1, integrator: str = "rk4", rate_factor: int = 1):
    """The pendulum flown by ``policy`` with the disturbance torques d (R, N, 1) held per knot;
    ``rate_factor`` control steps a knot, the feedback read at the knots."""
    d = d.repeat_interleave(rate_factor, dim=1)
    return fly(PolicyController(policy, feedback_at_knots=rate_factor > 1), pendulum_truth(substeps, integrator), x0,
               duration=policy.t_f, rate=rate_factor / policy.dt, exogenous=torch.cat([d, d[:, -1:]], dim=1))


@pytest.fixture(scope="module")
def pendulum_policies():
    options = SolverOptions(max_iter=60)
    game = solve(pendulum_problem(dt=0.05, batch=2), options=options)
    ddp = pendulum_problem(dt=0.1, adversary=False)
    continuous = solve(ddp, options=SolverOptions(method="continuous", max_iter=30))
    return game, continuous


def test_t_quantiles_match_scipy():
    stats = pytest.importorskip("scipy.stats")
    for dof in (10, 30, 99, 999):
        for p in (0.9, 0.975, 0.995):
            assert student_t_quantile(p, dof) == pytest.approx(stats.t.ppf(p, dof), abs=1e-4)


def test_the_interval_covers_a_known_mean_95_percent_of_the_time():
    generator = torch.Generator().manual_seed(1)
    samples = 3.0 + 2.0 * torch.randn(2000, 30, generator=generator, dtype=F64)  # 2000 experiments of 30
    covered = 0
    for row in samples:
        ci = mean_confidence_interval(row)
        covered += ci.low <= 3.0 <= ci.high
    # Binomial(2000, 0.95): standard deviation 0.49 %; 4 of them either side.
    assert abs(covered / 2000 - 0.95) < 0.02
    with pytest.raises(ValueError, match="^samples: expected finite"):
        mean_confidence_interval(torch.tensor([1.0, float("nan")]))


def test_an_undisturbed_run_in_the_solved_model_reproduces_the_nominal(pendulum_policies):
    game, continuous = pendulum_policies
    policy = FeedbackPolicy.from_result(game)
    # The nominal is the saddle point: the maximiser played v*. Played back as the
    # disturbance, with the discrete game's own step (explicit Euler, one step a knot):
    runs = _fly(policy, game.x[:, 0], game.v, integrator="euler")
    torch.testing.assert_close(runs.x, game.x, rtol=0, atol=1e-12)
    torch.testing.assert_close(runs.command, game.u, rtol=0, atol=1e-12)
    # A continuous solution (DDP's: the continuous maximiser's v* is piecewise linear and the
    # runner holds a disturbance per step) flown by a sampled controller f times the knot
    # rate, each control step one RK4 step, its feedback read at the knots: holding the
    # piecewise-linear feed-forward over each step errs by O(dt / f), so the error halves as
    # f doubles, and its first-order extrapolation lands on the solution up to the solver's own
    # gap (its forward pass feeds back on a Hermite-interpolated nominal between grid times;
    # measured 4.9e-3 at dt = 0.1).
    errors = []
    for factor in (20, 40, 80):
        runs = _fly(FeedbackPolicy.from_result(continuous), continuous.x[:, 0], torch.zeros(1, 10, 1, dtype=F64),
                    rate_factor=factor)
        errors.append(float((runs.x[:, ::factor] - continuous.x).abs().max()))
    assert 0.4 < errors[1] / errors[0] < 0.6 and 0.4 < errors[2] / errors[1] < 0.6, errors
    assert abs(2 * errors[2] - errors[1]) < 1e-2, errors


def test_a_batch_of_runs_equals_the_runs_one_by_one(pendulum_policies):
    game, _ = pendulum_policies
    generator = torch.Generator().manual_seed(3)
    d = torch.randn(5, 20, 1, generator=generator, dtype=F64)
    x0 = game.x[:1, 0].expand(5, 2) + 0.05 * torch.randn(5, 2, generator=generator, dtype=F64)
    policy = FeedbackPolicy.from_result(game).take(torch.tensor([0, 1, 0, 1, 1]))
    batch = _fly(policy, x0, d, substeps=4)
    for r in range(5):
        one = _fly(policy.take(torch.tensor([r])), x0[r:r + 1], d[r:r + 1], substeps=4)
        assert torch.equal(batch.x[r], one.x[0]), r


def test_feedback_rejects_a_disturbance_better_than_open_loop(pendulum_policies):
    game, _ = pendulum_policies
    d = torch.full((1, 20, 1), 0.5, dtype=F64)
    policy = FeedbackPolicy.from_result(game).take(torch.tensor([0]))
    open_loop = FeedbackPolicy(policy.times, policy.x, policy.u, torch.zeros_like(policy.K))
    closed = _fly(policy, game.x[:1, 0], d)
    opened = _fly(open_loop, game.x[:1, 0], d)
    drift = lambda runs: float((runs.x[0] - game.x[0]).norm(dim=-1).max())  # noqa: E731
    assert drift(closed) < 0.5 * drift(opened)


def test_the_experiment_is_deterministic_for_a_seed():
    settings = PendulumRobustnessSettings(dt=0.05, R_v_values=(1.0,), noise_std=(1.0,), biases=(0.5,), runs=50,
                                          substeps=2, seed=7)
    first, again = run_pendulum_experiment(settings), run_pendulum_experiment(settings)
    assert first["table"] == again["table"]
    other = run_pendulum_experiment(PendulumRobustnessSettings(**{**settings.__dict__, "seed": 8}))
    assert other["table"]["noise 1"] != first["table"]["noise 1"]
    assert other["table"]["bias +0.5"] == first["table"]["bias +0.5"]  # no randomness in a bias
    cell = first["table"]["noise 1"]["GT-DDP R_v=1"]
    assert cell["final_error"]["n"] == 50 and math.isfinite(cell["cost"]["mean"])
    # Undisturbed, every run is the same run: a zero-width interval.
    none = first["table"]["none"]["DDP"]["final_error"]
    assert none["ci_low"] == pytest.approx(none["ci_high"], abs=1e-12)


def test_the_quadrotor_experiment_runs_both_policies_and_its_sweep_meets_ddp():
    pytest.importorskip("rotorpy")
    from torch_gtddp.robustness.quadrotor import QuadrotorRobustnessSettings, run_quadrotor_experiment

    settings = QuadrotorRobustnessSettings(paths=("figure8",), cases=("wind 4.4 m/s", "sling load"), runs=2,
                                           horizon=0.3, max_iter=2, rv_sweep=(20.0, 1e6))
    # Flights are deterministic per seed (tests/test_flight.py); one run of the experiment.
    first = run_quadrotor_experiment(settings)
    # At R_v = 1e6 R_u the maximiser can do nothing: the sweep's end meets DDP (R_v -> infinity),
    # run by run, to 1e-6 of the RMSE.
    default, far = first["rv_sweep"]["points"]
    # At the default R_v = 20 R_u the sweep's point is the main table's GT-DDP policy and runs.
    table = first["table"]["figure8"]["wind 4.4 m/s"]["GT-DDP"]
    assert (default["rmse"], default["vs_ddp"]) == (table["rmse"], table["vs_ddp"])
    assert abs(far["vs_ddp"]["mean"]) < 1e-6 * first["rv_sweep"]["DDP"]["rmse"]["mean"]
    assert first["rv_sweep"]["DDP"] == first["table"]["figure8"]["wind 4.4 m/s"]["DDP"]
    assert len(first["flown"]["figure8"]["sling load"]["GT-DDP"]) == 7  # 31 samples, every fifth
    for case in settings.cases:
        row = first["table"]["figure8"][case]
        for policy in ("DDP", "GT-DDP"):
            assert row[policy]["crashed"] == 0 and row[policy]["rmse"]["n"] == 2
            # Started 5 cm off on average and flown for 0.3 s: the error stays that size.
            assert 0.0 < row[policy]["rmse"]["mean"] < 0.3
    with pytest.raises(ValueError, match="^paths:"):
        QuadrotorRobustnessSettings(paths=("square",))
