"""Discrete step maps x_{k+1} = step(x_k, u_k, v_k, t_k) built from continuous dynamics F."""

from __future__ import annotations

from typing import Callable

from torch import Tensor


def euler_step(dynamics: Callable, dt: float) -> Callable:
    """Explicit Euler, the paper's discretisation: x + F(x, u, v, t) dt (eq. 25)."""

    def step(x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        return x + dt * dynamics(x, u, v, t, *p)

    return step


def rk4_step(dynamics: Callable, dt: float) -> Callable:
    """Classical fourth-order Runge-Kutta with u and v held over the step (zero-order hold)."""

    def step(x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        k1 = dynamics(x, u, v, t, *p)
        k2 = dynamics(x + 0.5 * dt * k1, u, v, t + 0.5 * dt, *p)
        k3 = dynamics(x + 0.5 * dt * k2, u, v, t + 0.5 * dt, *p)
        k4 = dynamics(x + dt * k3, u, v, t + dt, *p)
        return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    return step


STEP_MAPS: dict[str, Callable[[Callable, float], Callable]] = {"euler": euler_step, "rk4": rk4_step}
