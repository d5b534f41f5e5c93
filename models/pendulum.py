"""The inverted pendulum with conflicting torques (paper eq. 42) and the paper's swing-up game."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torch_gtddp.core.problem import Problem
from torch_gtddp.models.costs import QuadraticRunningCost, QuadraticTerminalCost
from torch_gtddp.models.starts import evenly_spread


class PendulumDynamics(nn.Module):
    """I theta'' + b theta' - m g l sin(theta) = u + v, state x = [theta, theta'].

    theta = 0 is upright (unstable), theta = pi hangs down. Both players' inputs are torques
    on the same channel; with ``m_v = 0`` the disturbance input is empty.
    """

    time_invariant = True  # t is ignored

    def __init__(self, mass: float = 1.0, length: float = 0.5, damping: float = 0.1, gravity: float = 9.81):
        super().__init__()
        self.mass, self.length, self.damping, self.gravity = mass, length, damping, gravity
        self.inertia = mass * length**2

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> Tensor:
        theta, omega = x[..., 0], x[..., 1]
        torque = u.sum(-1) + v.sum(-1)
        gravity = self.mass * self.gravity * self.length * torch.sin(theta)
        accel = (torque - self.damping * omega + gravity) / self.inertia
        return torch.stack([omega, accel], dim=-1)

    def rate_kernel(self) -> tuple:
        """The rate as compiled code and its constants, for the discrete method's rollout kernel
        (`torch_gtddp.discrete.rollout_kernel`; numba is imported at the first call)."""
        import numpy as np

        from torch_gtddp.models.pendulum_rate import pendulum_rate

        return pendulum_rate, np.array([self.mass * self.gravity * self.length, self.damping, self.inertia])

    def jacobians(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """F_x (..., 2, 2), F_u (..., 2, m_u), F_v (..., 2, m_v) in closed form, used by the
        solver instead of torch.func (`torch_gtddp.core.derivatives`)."""
        theta = x[..., 0]
        zero, one = torch.zeros_like(theta), torch.ones_like(theta)
        stiffness = self.mass * self.gravity * self.length * torch.cos(theta) / self.inertia
        F_x = torch.stack([torch.stack([zero, one], -1),
                           torch.stack([stiffness, torch.full_like(theta, -self.damping / self.inertia)], -1)], -2)
        # Every input is a torque on theta'' alone: the column [0, 1/I] for each.
        column = torch.stack([zero, one / self.inertia], -1).unsqueeze(-1)
        return F_x, column.expand(*column.shape[:-1], u.shape[-1]), column.expand(*column.shape[:-1], v.shape[-1])


def pendulum_problem(
    *,
    dt: float = 0.01,
    t_f: float = 1.0,
    R_u: float = 0.01,
    R_v: float = 1.0,
    adversary: bool = True,
    batch: int = 1,
    spread: float = 0.5,
    theta0: Tensor | None = None,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
) -> Problem:
    """The paper's swing-up game (Sec. V.A.1): x0 = [pi, 0] to [0, 0], cost (43), zero start.

    Args:
        dt, t_f: knot spacing and horizon (the paper: t_f = 1).
        R_u, R_v: control weights (the paper: 0.01 and 1).
        adversary: False removes the maximiser (m_v = 0), giving the DDP problem.
        batch: B members with initial angles evenly spread over pi +- spread/2 (B = 1: pi).
        theta0: explicit initial angles (B,), overriding ``batch`` and ``spread``.
    """
    if theta0 is None:  # built in the problem's dtype: a float32 pi would move the optimum
        theta0 = math.pi + evenly_spread(batch, spread, dtype=dtype, device=device)
    theta0 = torch.as_tensor(theta0, dtype=dtype, device=device).reshape(-1)
    x0 = torch.stack([theta0, torch.zeros_like(theta0)], dim=-1)
    m_v = 1 if adversary else 0
    factory = dict(dtype=dtype, device=device)
    running = QuadraticRunningCost(
        Q=torch.diag(torch.tensor([1.0, 0.1], **factory)),
        R_u=torch.full((1, 1), R_u, **factory),
        R_v=torch.full((m_v, m_v), R_v, **factory),
        x_goal=torch.zeros(2, **factory),
    )
    terminal = QuadraticTerminalCost(torch.zeros(2, 2, **factory), torch.zeros(2, **factory))
    return Problem(
        dynamics=PendulumDynamics(),
        running_cost=running,
        terminal_cost=terminal,
        n=2,
        m_u=1,
        m_v=m_v,
        t_f=t_f,
        dt=dt,
        x0=x0,
        batched=True,
    )
