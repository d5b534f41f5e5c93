"""Fly a solved policy through a torch truth model, for many runs at once.

The policy (`torch_gtddp.feedback_policy.FeedbackPolicy`) is a member's
u(t) = u*(t) + K_u(t_k) (x(t_k) - x*(t_k)), the feedback sampled at the knots as a controller
running at the knot rate would: a discrete solution's u* (N samples) is held over each knot
interval, exactly as the discrete game assumed; a continuous one's (N+1 samples) is linear
between them, as the continuous solver assumed. Along the solved trajectory either
reproduces it, to integration accuracy.

The truth is any model with the `TruthModel` methods (our own dynamics with a disturbance
input, or a richer one such as a sling load), integrated with fixed RK4 or Euler substeps so
that every run of a batch sees the same steps: a batch of R runs is one tensor rollout,
equal to R single runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import torch
from torch import Tensor
from tqdm import tqdm

from torch_gtddp.core.checks import require_choice, require_int
from torch_gtddp.feedback_policy import FeedbackPolicy


class TruthModel(Protocol):
    """What the runner integrates: a state s (R, S) of which the policy sees ``observe(s)``."""

    def rates(self, s: Tensor, u: Tensor, d: Tensor, t: float) -> Tensor:
        """ds/dt (R, S) under controls u (R, m_u) and disturbance d (R, m_d)."""
        ...

    def observe(self, s: Tensor) -> Tensor:
        """The policy's state x (R, n) of truth states s (R, S)."""
        ...


@dataclass(frozen=True)
class DynamicsTruth:
    """A `Problem`-style batched dynamics F(x, u, v, t) as the truth, the disturbance d as v."""

    dynamics: Callable[..., Tensor]

    def rates(self, s: Tensor, u: Tensor, d: Tensor, t: float) -> Tensor:
        return self.dynamics(s, u, d, torch.as_tensor(t, dtype=s.dtype, device=s.device))

    def observe(self, s: Tensor) -> Tensor:
        return s


@dataclass(frozen=True)
class ClosedLoopRuns:
    """R runs of a policy through a truth model.

    Attributes:
        times: (N+1,) knot times.
        x: (R, N+1, n) the states the policy saw, at the knots.
        states: (R, N+1, S) the truth states at the knots.
        u: (R, N, m_u) the controls at the knots (for a held policy: the controls applied).
        d: (R, N, m_d) the disturbance held over each interval.
    """

    times: Tensor
    x: Tensor
    states: Tensor
    u: Tensor
    d: Tensor


def fly(
    truth: TruthModel,
    policy: FeedbackPolicy,
    s0: Tensor,
    disturbance: Tensor,
    *,
    substeps: int = 1,
    integrator: str = "rk4",
    progress: bool = False,
) -> ClosedLoopRuns:
    """Integrate R closed-loop runs from truth states s0 (R, S); run r flies ``policy``'s row r
    (a policy of one member is flown by every run).

    Args:
        disturbance: (R, N, m_d), held over each knot interval.
        substeps: fixed integration steps per knot interval.
        integrator: "rk4" or "euler" (Euler with one substep is the discrete game's own step).
        progress: a progress bar over the knots.
    """
    require_int("substeps", substeps, 1)
    require_choice("integrator", integrator, ("rk4", "euler"))
    N = policy.num_steps
    if disturbance.ndim != 3 or disturbance.shape[:2] != (s0.shape[0], N):
        raise ValueError(f"disturbance: expected shape (R={s0.shape[0]}, N={N}, m_d), got {tuple(disturbance.shape)}")
    if policy.x.shape[0] == 1:
        policy = policy.take(torch.zeros(s0.shape[0], dtype=torch.long))
    if policy.x.shape[0] != s0.shape[0]:
        raise ValueError(f"policy: expected 1 or R={s0.shape[0]} rows, got {policy.x.shape[0]}")
    h = policy.dt / substeps
    s, states, controls = s0, [s0], []
    for k in tqdm(range(N), desc="closed loop", unit="knot", disable=not progress):
        t0, d = float(policy.times[k]), disturbance[:, k]
        feedback = policy.feedback(t0, truth.observe(s))
        controls.append(policy.feedforward(t0, k) + feedback)

        def rate(t: float, state: Tensor, k: int = k, feedback: Tensor = feedback, d: Tensor = d) -> Tensor:
            return truth.rates(state, policy.feedforward(t, k) + feedback, d, t)

        for j in range(substeps):
            t = t0 + j * h
            if integrator == "euler":
                s = s + h * rate(t, s)
                continue
            k1 = rate(t, s)
            k2 = rate(t + h / 2, s + h / 2 * k1)
            k3 = rate(t + h / 2, s + h / 2 * k2)
            k4 = rate(t + h, s + h * k3)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        states.append(s)
    states = torch.stack(states, dim=1)
    x = truth.observe(states.flatten(0, 1)).reshape(states.shape[0], N + 1, -1)
    return ClosedLoopRuns(policy.times, x, states, torch.stack(controls, dim=1), disturbance)
