"""Open-loop rollouts under logged inputs held over each log step, for training and evaluation.

A derivative here is ``derivative(x (W, 16), u (W, 4), wind (W, 3)) -> (W, 16)``: the
learned model's ``state_derivative``, or the analytic model through `analytic_derivative`.

Why each log step is its own integration: the logged command is held over
[t_k, t_k+1) (a zero-order hold), so an rk4 stage that crossed t_k+1 would read the wrong
input. Why rk4 with substeps: the hummingbird's motors have k_m = 200/s. At the log step
0.01 s, k_m dt = 2, the stability limit of explicit Euler; rk4 is stable to k_m h = 2.78
but its one-step motor factor at k_m h = 2 is 0.33 against the exact exp(-2) = 0.14. With
two substeps (k_m h = 1) the factor per log step is 0.141, so the rotor speeds follow the
command as the simulator's do.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchdiffeq import odeint

from torch_gtddp.models.quadrotor import QuadrotorDynamics


def rollout_held_inputs(derivative, x0: Tensor, u: Tensor, wind: Tensor, dt: float, substeps: int = 2) -> Tensor:
    """Integrate ``dx/dt = derivative(x, u_k, wind_k)`` with inputs held over each step.

    Each step [t_k, t_k + dt) is one torchdiffeq ``odeint`` call with fixed-step rk4 of
    ``dt / substeps``, so no rk4 stage ever reads the next step's input.

    Args:
        derivative: ``(x (W, 16), u (W, 4), wind (W, 3)) -> (W, 16)``.
        x0: (W, 16) start states.
        u: (W, K, 4) inputs; wind: (W, K, 3) wind [m/s, world].
        dt: step [s], > 0; substeps: rk4 steps per step, >= 1.

    Returns:
        (W, K+1, 16) states at t_0 .. t_K, x0 first.
    """
    if x0.ndim != 2 or u.ndim != 3 or u.shape[:2] != wind.shape[:2] or u.shape[0] != x0.shape[0]:
        raise ValueError(
            f"x0, u, wind: expected (W, n), (W, K, 4), (W, K, 3), "
            f"got {tuple(x0.shape)}, {tuple(u.shape)}, {tuple(wind.shape)}"
        )
    if not dt > 0:
        raise ValueError(f"dt: expected a positive step, got {dt!r}")
    if not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps: expected a positive int, got {substeps!r}")
    span = torch.tensor([0.0, dt], dtype=x0.dtype, device=x0.device)
    states = [x0]
    x = x0
    for k in range(u.shape[1]):
        step = _held(derivative, u[:, k], wind[:, k])
        x = odeint(step, x, span, method="rk4", options={"step_size": dt / substeps})[-1]
        states.append(x)
    return torch.stack(states, dim=1)


def analytic_derivative(dynamics: QuadrotorDynamics):
    """The analytic model as ``derivative(x, u, wind)``: it does not see the wind."""
    return lambda x, u, wind: dynamics(x, u, torch.zeros_like(u))


def _held(derivative, u_k: Tensor, wind_k: Tensor):
    """``f(t, x)`` for odeint with this step's input and wind bound (not the loop's latest)."""
    return lambda t, x: derivative(x, u_k, wind_k)
