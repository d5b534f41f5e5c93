"""The MPC step's threads and its deadline: the threads it states whatever the caller's, the caller's
setting back after it, and a late solve that flies the last plan's feedback law.

Wall time is not deterministic, so the deadline checks take deadlines no step can meet (1 ns)
or miss (a day): every step late, or none.
"""

from __future__ import annotations

import os

import pytest
import torch

from tests.test_mpc import _double_integrator_task
from torch_gtddp.flight.runner import deadline_summary, fly
from torch_gtddp.flight.truths import TorchTruth
from torch_gtddp.mpc import MPCController, MPCOptions, threads
from torch_gtddp.sweeps.flight_task import CASE_FIELDS, FlightTask

F64 = torch.float64
DT = 0.05
UNMEETABLE_MS = 1e-6  # 1 ns: less than any step takes
UNMISSABLE_MS = 86.4e6  # a day
PUSH = 0.6  # a force the plan does not know [N]: the states leave the plan and the feedback term matters


def _task():
    return _double_integrator_task(None, torch.diag(torch.tensor([5.0, 1.0], dtype=F64)), DT)


def _controller(runs=1, **options) -> MPCController:
    return MPCController(_task(), MPCOptions(horizon=12 * DT, kernel="torch", estimator=None, **options), runs=runs)


@pytest.fixture
def process_threads():
    """Set torch's process-wide intra-op threads for the test; the suite's setting back after it."""
    previous = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(previous)


def _threads_inside_solves(controller: MPCController) -> list[int]:
    """torch's thread count at each of ``controller``'s solves, read by a hook inside the step."""
    seen, solve = [], controller._solve

    def hooked(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return solve(*args, **kwargs)

    controller._solve = hooked
    return seen


# ------------------------------------------------------------------ threads
def test_the_thread_policy_is_one_thread_for_small_batches_and_the_processs_cores_for_large():
    assert threads.step_threads(1) == 1
    assert threads.step_threads(threads.PARALLEL_FROM - 1) == 1
    assert threads.step_threads(threads.PARALLEL_FROM) == len(os.sched_getaffinity(0))
    assert threads.step_threads(1, 3) == 3  # the option wins


@pytest.mark.parametrize("default, option, inside", [(2, None, 1), (1, 2, 2), (3, 1, 1)])
def test_a_step_runs_on_the_threads_it_states_and_gives_the_callers_back(process_threads, default, option, inside):
    process_threads(default)
    controller = _controller(threads=option)
    assert controller.threads == inside
    seen = _threads_inside_solves(controller)
    x = torch.tensor([[1.0, 0.0]], dtype=F64)
    controller.reset(0.0, x)
    assert torch.get_num_threads() == default
    for k in range(3):
        controller.control(k * DT, x)
        assert torch.get_num_threads() == default  # the caller's setting, back after every step
    assert seen == [inside] * 3  # the first solve (at reset) and the solves of steps 1 and 2


def test_a_step_gives_the_callers_setting_back_when_it_raises(process_threads):
    process_threads(2)
    controller = _controller()
    controller.reset(0.0, torch.zeros(1, 2, dtype=F64))
    with pytest.raises(ValueError, match="^t: "):
        controller.control(-1.0, torch.zeros(1, 2, dtype=F64))  # before the plan's start
    assert torch.get_num_threads() == 2


@pytest.mark.parametrize("name, value", [("threads", 0), ("threads", 1.5), ("deadline_ms", 0.0),
                                         ("deadline_ms", float("nan"))])
def test_bad_threads_and_deadlines_are_named(name, value):
    with pytest.raises(ValueError, match=f"^{name}: expected"):
        MPCOptions(**{name: value})


# ------------------------------------------------------------------ the deadline
class _WithOnTimeTwin:
    """Flies the controller under test and, at the same times and measured states, a twin that
    never misses (a day's deadline); keeps the twin's plan (x*, u*, K_u) after each step."""

    def __init__(self, late: MPCController, on_time: MPCController):
        self.late, self.on_time, self.name = late, on_time, "late"
        self.plans: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self.on_time_commands: list[torch.Tensor] = []

    def __getattr__(self, name):  # the flown controller's figures, for the runner's stats
        return getattr(self.__dict__["late"], name)

    def _keep_plan(self):
        c = self.on_time
        self.plans.append((c.nominal.x.clone(), c.nominal.u.clone(), c.gains[..., :c.task.m_u, :].clone()))

    def reset(self, t0, x):
        self.late.reset(t0, x)
        self.on_time.reset(t0, x)
        self._keep_plan()

    def control(self, t, x):
        self.on_time_commands.append(self.on_time.control(t, x))
        self._keep_plan()
        return self.late.control(t, x)


def _fly(deadline_ms: float, steps: int = 6):
    """Two runs of the double integrator in a torch truth that pushes it, the MPC re-solving every
    step under ``deadline_ms``, beside its on-time twin."""
    controller = _WithOnTimeTwin(_controller(runs=2, deadline_ms=deadline_ms),
                                 _controller(runs=2, deadline_ms=UNMISSABLE_MS))
    push = torch.tensor([0.0, PUSH], dtype=F64)
    truth = TorchTruth(lambda s, u, d, t: torch.stack([s[:, 1], u.sum(-1)], dim=-1) + push, substeps=2)
    x0 = torch.tensor([[1.0, 0.0], [-0.5, 0.4]], dtype=F64)
    return fly(controller, truth, x0, duration=steps * DT, rate=1 / DT), controller


def test_a_solve_that_misses_its_deadline_flies_the_last_plans_feedback_law():
    flight, twin = _fly(UNMEETABLE_MS)
    x, command = flight.x, flight.command  # what the truth measured, and what it received
    # Step 0 flies the first plan (solved at reset); each later step's solve is late, so the truth
    # receives the plan of the step before, one knot on: u*_1 + K_1 (x_k - x*_1). That plan, as the
    # twin (which never misses, from the same measurements) solved it, is computed independently.
    for k in range(command.shape[1]):
        plan_x, plan_u, K = twin.plans[k]
        i = 0 if k == 0 else 1
        law = plan_u[:, i] + (K[:, i] @ (x[:, k] - plan_x[:, i]).unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(command[:, k], law, rtol=1e-12, atol=1e-12)
        if k >= 1:
            assert float((x[:, k] - plan_x[:, i]).abs().max()) > 1e-3  # the feedback term matters
            # The twin's own command (the new plan) is another control: the late law is not it.
            assert float((twin.on_time_commands[k] - command[:, k]).abs().max()) > 1e-4
    summary = deadline_summary(flight.stats)
    steps = command.shape[1]
    assert summary["enforced"] and summary["deadline_ms"] == UNMEETABLE_MS
    assert summary["steps"] == steps and summary["missed"] == steps
    assert summary["worst_miss_ms"] == pytest.approx(max(flight.stats["step_ms"]) - UNMEETABLE_MS, rel=1e-12)
    assert flight.stats["deadline_missed"] == [True] * steps


def test_a_solve_within_its_deadline_flies_the_new_plan():
    flight, twin = _fly(UNMISSABLE_MS)
    torch.testing.assert_close(flight.command, torch.stack(twin.on_time_commands, dim=1), rtol=0, atol=0)
    summary = deadline_summary(flight.stats)
    assert summary["missed"] == 0 and summary["worst_miss_ms"] == 0.0 and summary["steps"] == flight.command.shape[1]


def test_without_a_deadline_the_steps_are_timed_against_the_control_period_and_every_plan_flown():
    controller = _controller()
    assert controller.deadline_ms == pytest.approx(1e3 * DT) and not controller.deadline_enforced
    controller.deadline_ms = UNMEETABLE_MS  # as on a machine too slow for any control period
    x = torch.tensor([[1.0, 0.0]], dtype=F64)
    controller.reset(0.0, x)
    for k in range(3):
        u = controller.control(k * DT, x)
        # Late, and still the command is the law of the plan just solved, at its first knot.
        plan, K = controller.nominal, controller.gains[..., :1, :]
        law = plan.u[:, 0] + (K[:, 0] @ (x - plan.x[:, 0]).unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(u, law, rtol=1e-12, atol=1e-12)
        x = x + DT * torch.stack([x[:, 1], u[:, 0] + PUSH], dim=-1)
    assert len(controller.step_ms) == 3 and controller.deadline_missed == [True] * 3


# ------------------------------------------------------------------ the flight sweep
def test_the_flight_sweeps_mpc_steps_run_on_the_specs_threads(monkeypatch):
    flown = []
    monkeypatch.setattr("torch_gtddp.sweeps.flight_task.fly_cases", lambda cases: flown.extend(cases) or [])

    class Spec:
        seed, threads, metrics = 0, 3, ("rmse",)

    FlightTask().run(Spec(), [({"path": "hover"}, {}, [0, 1])])
    assert [case.threads for case in flown] == [3]
    assert "threads" not in CASE_FIELDS  # one knob: the spec's own threads


def test_a_reset_freezes_what_the_process_holds_and_frees_what_an_earlier_controller_left():
    import gc
    import weakref

    class Cycle:  # garbage the collector alone can free: it refers to itself
        def __init__(self):
            self.me = self

    try:
        gc.unfreeze()
        first = _controller()
        first.reset(0.0, torch.tensor([[1.0, 0.0]], dtype=F64))
        assert gc.get_freeze_count() > 1000  # the process's objects, torch's included
        # A cycle dropped after a freeze, and frozen by a reset without a collection, would stay for
        # good; the next reset unfreezes and collects first.
        left = Cycle()
        gone = weakref.ref(left)
        del left
        gc.freeze()
        assert gone() is not None
        _controller().reset(0.0, torch.tensor([[1.0, 0.0]], dtype=F64))
        assert gone() is None
        # freeze_gc=False leaves the collector alone.
        gc.unfreeze()
        _controller(freeze_gc=False).reset(0.0, torch.tensor([[1.0, 0.0]], dtype=F64))
        assert gc.get_freeze_count() == 0
    finally:
        gc.unfreeze()
