"""The steady target under an estimated disturbance: where the tracked rows stay on the reference.

An estimate fed to the prediction model removes a steady offset only if the cost does not
fight the compensation: a tracking cost that penalises the tilt and the extra thrust a
constant push needs makes a finite horizon trade a little position error for less of them
(measured on our quadrotor model, a hover pushed by 0.8 m/s^2 along x and 0.4 along z, after
3 s: 7.2 mm off with a 0.6 s horizon and 1.7 mm with 1 s; with the target, 4 and 21 um).
Offset-free MPC (Muske and Badgwell 2002; Pannocchia and Rawlings 2003) therefore moves the
cost's target to the steady state that holds the tracked outputs under the disturbance.

Here the target is the reference (x_r, u_r) at the horizon's start moved by z = (dx, du), the
least-cost deviation that keeps the tracked rows on it and balances the disturbance:

    min 1/2 z' W z   s.t.   F(x_r + dx, u_r + du) + E d = F(x_r, u_r),   C dx = 0,

with W the running cost's curvature in (x, u), C the task's tracked rows and E d the
estimate on its rows; for a wind estimate w the balance is G(x_r + dx, u_r + du, w) =
G(x_r, u_r, 0), G the model with its wind input. For a reference that moves (the figure-eight) this is quasi-static:
the deviation is asked to stay put while the reference moves on. Each update takes Newton
steps on it from the last target (one a control step: the estimate moves slowly, and the
iterate follows it as the real-time iteration follows its optimum); the tilt a 0.8 m/s^2
push needs is 0.08 rad, where a single linearised step misses the balance by 0.03 m/s^2.
Where the system is singular (a direction the constraints leave free and the cost does not
weigh), that member's target is not moved.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torch_gtddp.core.derivatives import cost_expansion, dynamics_jacobians, evaluate_at_knots
from torch_gtddp.mpc.task import Task


class SteadyTarget:
    """The target deviation (dx (R, n), du (R, m_u)) of R runs, kept between updates.

    ``every``: the updates that take a Newton step (the others return the target as it is):
    the estimate follows the disturbance with a time constant of ten or more control steps,
    so a step every fifth costs a fifth and lags by a fraction of that.
    """

    def __init__(self, task: Task, runs: int, *, enters: str = "rates", every: int = 5,
                 dtype: torch.dtype = torch.float64, device="cpu"):
        if not task.tracked_rows:
            raise ValueError("task: a steady target needs tracked_rows")
        task.disturbance_size(enters)  # raises ValueError when the task has no such disturbance
        self.task, self.every, self._calls = task, every, 0
        self._disturbed = task.disturbed_dynamics(enters)
        factory = dict(dtype=dtype, device=device)
        self.deviation = torch.zeros(runs, task.n + task.m_u, **factory)
        n, tracked = task.n, task.tracked_rows
        self._C = torch.zeros(len(tracked), n + task.m_u, **factory)
        self._C[torch.arange(len(tracked)), torch.tensor(tracked)] = 1.0
        self._C_t = self._C.mT.contiguous()

    def reset(self) -> None:
        self.deviation.zero_()
        self._calls = 0

    def update(self, t: float, estimate: Tensor, steps: int = 1) -> tuple[Tensor, Tensor]:
        """``steps`` Newton steps towards the target at time ``t`` for the estimates (R, n_d), on
        every ``every``-th call; returns (dx (R, n), du (R, m_u))."""
        task, n, m_u = self.task, self.task.n, self.task.m_u
        self._calls += 1
        if (self._calls - 1) % self.every:
            return self.deviation[:, :n], self.deviation[:, n:]
        R = estimate.shape[0]
        time = torch.tensor([t], dtype=estimate.dtype, device=estimate.device)
        x_r, u_r = (a.to(estimate).expand(R, -1) for a in task.reference(time))
        v = torch.zeros(R, task.m_v, dtype=estimate.dtype, device=estimate.device)
        W = cost_expansion(task.running_cost, x_r[:1, None], u_r[:1, None], v[:1, None], time)[2][0, 0, : n + m_u,
                                                                                                  : n + m_u]
        rates = self._rates(x_r, u_r, v, time, torch.zeros_like(estimate))
        for _ in range(steps):
            z = self.deviation
            x, u = x_r + z[:, :n], u_r + z[:, n:]
            F_x, F_u, _ = dynamics_jacobians(self._disturbed, x[:, None], u[:, None], v[:, None], time, estimate)
            residual = self._rates(x, u, v, time, estimate) - rates
            G = torch.cat([torch.cat([F_x[:, 0], F_u[:, 0]], dim=-1), self._C.expand(R, -1, -1)], dim=-2)
            k = G.shape[-2]
            kkt = torch.cat([torch.cat([W.expand(R, -1, -1), G.mT], dim=-1),
                             torch.cat([G, torch.zeros(R, k, k, dtype=G.dtype, device=G.device)], dim=-1)], dim=-2)
            rhs = torch.cat([-(z @ W), -residual, -(z @ self._C_t)], dim=-1)  # W symmetric
            step = torch.linalg.solve_ex(kkt, rhs.unsqueeze(-1), check_errors=False).result[:, : n + m_u, 0]
            # A target the constraints leave free in a direction the cost does not weigh makes
            # the system singular: that member's target stays where it was.
            self.deviation = torch.where(torch.isfinite(step).all(-1, keepdim=True), z + step, z)
        return self.deviation[:, :n], self.deviation[:, n:]

    def _rates(self, x: Tensor, u: Tensor, v: Tensor, time: Tensor, d: Tensor) -> Tensor:
        """The disturbed dynamics at one shared time for the members (R, n) under their d (R, n_d):
        one direct call for batched dynamics."""
        if self.task.batched:
            return self._disturbed(x, u, v, time[0], d)
        return evaluate_at_knots(self._disturbed, x[:, None], u[:, None], v[:, None], time, d)[:, 0]
