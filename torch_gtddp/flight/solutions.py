"""Flying an offline quadrotor solve in closed loop, and the cost its flights realise."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from torch_gtddp.core.derivatives import evaluate_at_knots, evaluate_over_members
from torch_gtddp.core.result import SolveResult
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.controllers import quadrotor_policy_controller
from torch_gtddp.flight.runner import Flight, fly
from torch_gtddp.flight.truths import BatchedRotorpyTruth, RotorpyTruth, Truth
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.simulator.wind import Wind, wind_series

STATE_DIM = 16


def fly_solution(
    solution: SolveResult | str | Path,
    *,
    member: int = 0,
    truth: Truth | str = "rotorpy",
    vehicle: str = "rotorpy-hummingbird",
    wind: Wind = Wind(),
    seeds: Sequence[int] = (0,),
    initial_errors=None,
    duration: float | None = None,
    rate: float | None = None,
    reference: Callable[[Tensor], Tensor] | None = None,
    feedback: bool = True,
) -> Flight:
    """Fly one member's policy u*(t) + K_u(t) (x - x*(t)) of a quadrotor solve R times, one per seed.

    Args:
        solution: a solve, or a file written by ``SolveResult.save``.
        truth: a `Truth`, or "rotorpy", "rotorpy-no-aero", "rotorpy-batched".
        wind: every run's wind (gusts differ per seed).
        initial_errors: (R, 3) position or (R, 16) state errors added to x*(0); None: zeros.
        duration: flight time [s] (None: the solve's t_f); rate: control rate (None: 1 / dt).
        reference: times (T,) -> positions (T, 3), for the flight's ``rmse``.
        feedback: False flies the open-loop u*(t).

    Raises:
        ValueError: a bad member, seed, error shape, or not a quadrotor solve.
    """
    policy = FeedbackPolicy.from_result(solution, member, feedback=feedback)
    if policy.x.shape[-1] != STATE_DIM or policy.u.shape[-1] != 4:
        raise ValueError(f"solution: expected a quadrotor solve (n = 16, m_u = 4), got x {tuple(policy.x.shape[1:])}")
    seeds = tuple(seeds)
    if not seeds or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise ValueError(f"seeds: expected a non-empty sequence of ints >= 0, got {seeds!r}")
    R = len(seeds)
    errors = torch.zeros(R, STATE_DIM, dtype=torch.float64)
    if initial_errors is not None:
        given = torch.as_tensor(np.asarray(initial_errors), dtype=torch.float64)
        given = given[None] if given.ndim == 1 else given
        if given.ndim != 2 or given.shape[0] != R or given.shape[1] not in (3, STATE_DIM):
            raise ValueError(f"initial_errors: expected shape ({R}, 3) or ({R}, 16), got {tuple(given.shape)}")
        errors[:, : given.shape[1]] = given
    if isinstance(truth, str):
        truths = {"rotorpy": lambda: RotorpyTruth(vehicle),
                  "rotorpy-no-aero": lambda: RotorpyTruth(vehicle, aero=False),
                  "rotorpy-batched": lambda: BatchedRotorpyTruth(vehicle)}
        if truth not in truths:
            raise ValueError(f"truth: expected a Truth or one of {tuple(truths)}, got {truth!r}")
        truth = truths[truth]()
    rate = 1.0 / policy.dt if rate is None else rate
    duration = policy.t_f if duration is None else duration
    times = np.arange(int(round(duration * rate)) + 1) / rate
    x0 = policy.x[:1, 0].to(torch.float64).expand(R, STATE_DIM) + errors
    controller = quadrotor_policy_controller(policy.take(torch.zeros(R, dtype=torch.long)),
                                             QuadrotorDynamics(vehicle_params(vehicle)))
    return fly(controller, truth, x0, duration=duration, rate=rate, exogenous=wind_series(wind, times, seeds),
               reference=reference)


def realized_cost(problem, flight: Flight, vehicle: str = "rotorpy-hummingbird") -> Tensor:
    """The problem's cost of each flown run with v = 0: ``sum_k L(x_k, u_k, 0, t_k) dt + phi(x_N)``
    (R,), u_k the model input of the flight's rotor-speed commands (the mixer's inverse).

    The flight's samples must fall on the problem's knots (rate = 1 / dt) and cover t_f; a
    crashed run costs inf.
    """
    N, dt = problem.num_steps, problem.dt
    flight_dt = float(flight.t[1] - flight.t[0])
    if abs(flight_dt - dt) > 1e-9 * dt or flight.t.shape[0] < N + 1:
        raise ValueError(f"flight: expected samples every dt = {dt} s over t_f = {problem.t_f} s, "
                         f"got a step of {flight_dt} s and {flight.t.shape[0]} samples")
    factory = dict(dtype=problem.dtype, device=problem.device)
    mixer = QuadrotorDynamics(vehicle_params(vehicle))
    safe = ~flight.crashed.to(problem.device)
    x = torch.nan_to_num(flight.x[:, : N + 1].to(**factory))
    u = torch.nan_to_num(mixer.input_from_motor_command(flight.command[:, :N].to(**factory)))
    v = torch.zeros(*u.shape[:-1], problem.m_v, **factory)
    t = dt * torch.arange(N, **factory)
    running = evaluate_at_knots(problem.running_cost, x[:, :N], u, v, t).sum(-1) * dt
    cost = running + evaluate_over_members(problem.terminal_cost, x[:, N])
    return torch.where(safe, cost, torch.as_tensor(math.inf, **factory))
