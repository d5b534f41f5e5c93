"""A quadrotor flight case as an attack target: every candidate wind one run of one batched flight.

The case's controller and truth are built for as many runs as a generation has candidates
(`build_controller`, `build_truth`: rotorpy's batched vehicle and the MPC batched across runs),
all from the case's first start, and each run flies the mean wind plus its candidate's
deviation (`DisturbanceBox`: pieces over the flight, within the budget per axis). The cost is
each run's position RMSE against the path; a run that crashes is NaN (the searches count it
as the worst outcome). `wrench_target` is the same case's offline policy in our analytic
model against a disturbance wrench, where the gradient search applies too.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from torch_gtddp.attack.disturbance import DisturbanceBox
from torch_gtddp.attack.targets import PolicyRolloutTarget
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.cases import (
    VEHICLE,
    FlightCase,
    build_controller,
    build_truth,
    policy_solve,
    reference_positions,
    sample_times,
    start_states,
)
from torch_gtddp.flight.runner import Flight, fly
from torch_gtddp.flight.truths import TorchTruth
from torch_gtddp.models.quadrotor import QuadrotorDynamics, wrapped_difference
from torch_gtddp.models.vehicles import vehicle_params


def flight_box(case: FlightCase, budget: float | tuple[float, float, float], pieces: int) -> DisturbanceBox:
    """The wind's box for ``case``: its wind's mean vector +- ``budget`` m/s per axis, as ``pieces``
    pieces over the flight's control steps."""
    half = (float(budget),) * 3 if isinstance(budget, (int, float)) else tuple(float(b) for b in budget)
    steps = int(round(case.flight_time / case.dt))
    return DisturbanceBox(case.wind.vector, half, pieces=pieces, samples=steps)


class FlightCaseTarget:
    """``case`` (its controller, truth, path and first start) against winds in ``box``.

    Attributes:
        case: the flight case (its ``runs`` and ``wind`` are replaced per evaluation).
        box: the wind's box (3 axes) over the case's control steps.
        flights: how many batched flights it has flown; failures and fallbacks summed over
            them (the controller's counts, where it keeps them).
    """

    def __init__(self, case: FlightCase, box: DisturbanceBox):
        if box.axes != 3:
            raise ValueError(f"box: expected a wind box of 3 axes, got {box.axes}")
        steps = int(round(case.flight_time / case.dt))
        if box.samples != steps:
            raise ValueError(f"box: expected samples = the case's control steps ({steps}), got {box.samples}")
        self.case, self.box = case, box
        self.x0 = start_states(dataclasses.replace(case, runs=1, first_run=case.first_run))[0]
        self.flights, self.failures, self.fallbacks = 0, 0, 0

    def exogenous(self, z: Tensor) -> Tensor:
        """(R, T + 1, 3) the winds at the samples, the last held to the flight's end."""
        series = self.box.series(z.to(torch.float64))
        return torch.cat([series, series[:, -1:]], dim=1)

    def fly_winds(self, winds: Tensor, progress: bool = False) -> Flight:
        """Fly the case once per wind series (R, T + 1, 3) from its first start."""
        R = winds.shape[0]
        case = dataclasses.replace(self.case, runs=R)
        controller = build_controller([case], winds)
        flight = fly(controller, build_truth([case]), self.x0.expand(R, -1), duration=case.flight_time,
                     rate=1.0 / case.dt, exogenous=winds, reference=lambda t: reference_positions(case, t),
                     progress=progress)
        self.flights += 1
        for name in ("failures", "fallbacks"):
            counts = flight.stats.get(name)
            if counts is not None:
                setattr(self, name, getattr(self, name) + int(sum(counts)))
        return flight

    def flight(self, z: Tensor) -> Flight:
        return self.fly_winds(self.exogenous(z))

    def evaluate(self, z: Tensor) -> Tensor:
        """(R,) each candidate's position RMSE [m] (NaN: crashed)."""
        flight = self.flight(z)
        return torch.where(flight.crashed, torch.full_like(flight.rmse, float("nan")), flight.rmse)


def wrench_target(case: FlightCase, force: float, moment: float, pieces: int) -> PolicyRolloutTarget:
    """An offline policy case (``controller="policy"``) in our analytic quadrotor, written in torch,
    against a disturbance wrench added to its input: thrust within +- ``force`` N and each
    moment within +- ``moment`` N m (the control channel of eq. 44, the game's own), as
    ``pieces`` pieces. The truth steps the model as the solver does (its integrator, one step
    per control step), so the gradient search runs through the flight; the cost is the position
    RMSE against the path, differentiable."""
    if case.controller != "policy":
        raise ValueError(f"case: the wrench attack flies an offline policy (controller='policy'), got "
                         f"{case.controller!r}")
    model = QuadrotorDynamics(vehicle_params(VEHICLE))
    truth = TorchTruth(lambda x, u, d, t: model(x, u, d), integrator=vehicle_params(VEHICLE).stable_integrator(case.dt),
                       name="analytic quadrotor, wrench disturbance")
    steps = int(round(case.flight_time / case.dt))
    box = DisturbanceBox((0.0,) * 4, (float(force),) + (float(moment),) * 3, pieces=pieces, samples=steps)
    target = reference_positions(case, sample_times(case))

    def rmse(x: Tensor, command: Tensor) -> Tensor:
        return ((x[..., :3] - target.to(x)) ** 2).sum(-1).mean(-1).sqrt()

    x0 = start_states(dataclasses.replace(case, runs=1))[0]
    return PolicyRolloutTarget(truth, FeedbackPolicy.from_result(policy_solve(case), 0), x0, box, 1.0 / case.dt, rmse,
                               wrap=lambda dx: wrapped_difference(dx, torch.zeros_like(dx)))
