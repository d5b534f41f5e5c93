"""What an attack flies: a controller in a truth from one start, the disturbance given as pieces.

`PolicyRolloutTarget`: an offline feedback policy in a truth written in torch, through the
closed-loop runner (`fly`) for the derivative-free searches and through the same arithmetic
with autograd on (`TorchTruth.advance`) for the gradient search. The quadrotor's flight cases
in rotorpy are `torch_gtddp.flight.attack.FlightCaseTarget`; both give ``evaluate(z) -> (R,)``
(NaN for a run that crashed) and ``flight(z)`` for the plots.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from torch_gtddp.attack.disturbance import DisturbanceBox
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.controllers import PolicyController
from torch_gtddp.flight.runner import Flight, fly
from torch_gtddp.flight.truths import TorchTruth

FlightCost = Callable[[Tensor, Tensor], Tensor]  # x (R, T, n), command (R, T-1, m) -> (R,)


class PolicyRolloutTarget:
    """A feedback policy (one row, flown by every candidate) in a torch truth from ``x0`` (n,),
    at ``rate`` Hz over the box's samples, the disturbance as the truth's exogenous input.

    Args:
        cost: the flight's cost to maximise, from its measured states and commands.
        wrap: as `PolicyController`'s.
    """

    def __init__(self, truth: TorchTruth, policy: FeedbackPolicy, x0: Tensor, box: DisturbanceBox, rate: float,
                 cost: FlightCost, *, wrap: Callable[[Tensor], Tensor] | None = None):
        if policy.x.shape[0] != 1:
            raise ValueError(f"policy: expected one row (every candidate flies it), got {policy.x.shape[0]}")
        self.truth, self.policy, self.box, self.rate, self.cost, self.wrap = truth, policy, box, rate, cost, wrap
        self.x0 = torch.as_tensor(x0, dtype=torch.float64).reshape(-1)

    @property
    def duration(self) -> float:
        return self.box.samples / self.rate

    def exogenous(self, z: Tensor) -> Tensor:
        """(R, T + 1, k): the pieces' series at the samples, the last held to the flight's end."""
        series = self.box.series(z)
        return torch.cat([series, series[:, -1:]], dim=1)

    def flight(self, z: Tensor) -> Flight:
        R = z.shape[0]
        return fly(PolicyController(self.policy.take(torch.zeros(R, dtype=torch.long)), wrap=self.wrap), self.truth,
                   self.x0.expand(R, -1), duration=self.duration, rate=self.rate, exogenous=self.exogenous(z))

    def evaluate(self, z: Tensor) -> Tensor:
        flight = self.flight(z.detach())
        return self.cost(flight.x, flight.command)

    def differentiable_cost(self, z: Tensor) -> Tensor:
        """`evaluate`'s cost by the same steps with autograd on (R,)."""
        R, dt = z.shape[0], 1.0 / self.rate
        policy = self.policy.take(torch.zeros(R, dtype=torch.long))
        d = self.exogenous(z)
        state = self.truth.start(self.x0.expand(R, -1).to(z.dtype))
        xs, commands = [self.truth.observe(state)], []
        for k in range(self.box.samples):
            t = k * dt
            command = policy.control(t, xs[-1], wrap=self.wrap)
            state = self.truth.advance(state, command, d[:, k], t, dt)
            commands.append(command)
            xs.append(self.truth.observe(state))
        return self.cost(torch.stack(xs, dim=1), torch.stack(commands, dim=1))
