"""The solver's per-member state: where each member of the batch stands after each iteration."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.core.result import Status
from torch_gtddp.core.trajectory import Policy, Trajectory

# How a member stands, as an index into CODES; RUNNING is not a final status.
RUNNING = 0
CODES: tuple[Status | None, ...] = (None, Status.CONVERGED, Status.MAX_ITERATIONS, Status.DIVERGED, Status.STALLED)
CONVERGED, MAX_ITERATIONS, DIVERGED, STALLED = (CODES.index(s) for s in CODES[1:])
# Which test a converged member met, as an index into REASONS.
REASONS = ("", "cost and control step", "expected change", "cost at rounding")


@dataclass
class SolverState:
    """Per-member figures of a solve in progress, all (B,) tensors on the problem's device.

    Attributes:
        nominal: the current nominal trajectory of every member.
        cost: its cost J.
        code: RUNNING, or the index in `CODES` of the status the member ended with.
        iterations: iterations taken.
        stopped_at: the iteration at which a member diverged (0: the initial rollout).
        change: the last relative cost change |J_new - J_old| / |J_old|.
        step: the last control step max|du| + max|dv|.
        clamped_u, clamped_v: knot-iterations where Remark 2 clamped Theta_uu / Theta_vv.
        mu_u, mu_v: the adaptive state-space regularisation (zero unless it is on).
        reason: for a converged member, the index in `REASONS` of the test it met.
    """

    nominal: Trajectory
    cost: Tensor
    code: Tensor
    iterations: Tensor
    stopped_at: Tensor
    change: Tensor
    step: Tensor
    clamped_u: Tensor
    clamped_v: Tensor
    mu_u: Tensor
    mu_v: Tensor
    reason: Tensor

    @staticmethod
    def start(nominal: Trajectory, cost: Tensor, max_state: float, mu_u: float = 0.0) -> "SolverState":
        """Every member running, except those whose first nominal is not sane (diverged);
        each starts with the minimiser's regularisation ``mu_u`` (the maximiser's at 0)."""
        sane = nominal.is_sane(max_state) & torch.isfinite(cost)
        zeros = torch.zeros_like(cost, dtype=torch.long)
        inf = torch.full_like(cost, float("inf"))
        return SolverState(
            nominal=nominal,
            cost=cost,
            code=torch.where(sane, RUNNING, DIVERGED),
            iterations=zeros,
            stopped_at=zeros.clone(),
            change=inf,
            step=inf.clone(),
            clamped_u=zeros.clone(),
            clamped_v=zeros.clone(),
            mu_u=torch.full_like(cost, mu_u),
            mu_v=torch.zeros_like(cost),
            reason=zeros.clone(),
        )

    def running(self) -> Tensor:
        """Indices of the members still running."""
        return (self.code == RUNNING).nonzero().flatten()

    def update(
        self,
        idx: Tensor,
        iteration: int,
        policy: Policy,
        new: Trajectory,
        new_cost: Tensor,
        gamma: Tensor,
        max_state: float,
        tol_cost: float,
        tol_control: float,
        tol_expected: float = 0.0,
        rounding: float = 0.0,
    ) -> Tensor:
        """Record iteration ``iteration`` of members ``idx``: a step to ``new`` (cost
        ``new_cost``) taken with ``gamma`` (0: none accepted) under ``policy``.

        A member converges on an accepted step that meets ``tol_cost`` and ``tol_control``
        (times the controls' size, 1 + their largest entry), or, with ``tol_expected`` > 0,
        `expected_change_converged`, or whose relative cost change is at most ``rounding``
        (the cost's own rounding: nothing beyond it moves). A diverged member
        (non-finite pass or a state beyond ``max_state``) and a stalled one keep their old
        nominal. Returns which of ``idx`` accepted their step (bool).
        """
        diverged = ~policy.finite | ~(new.is_sane(max_state) & torch.isfinite(new_cost))
        stalled = ~diverged & (gamma == 0)
        accepted = ~diverged & ~stalled
        # With every member running (a batch's usual case, and always at B = 1) the members are
        # written through a slice and the nominal is not copied: fewer small operations.
        everyone = idx.numel() == self.cost.shape[0]
        members = slice(None) if everyone else idx
        old_cost = self.cost[idx]
        tiny = torch.finfo(old_cost.dtype).tiny
        change = (new_cost - old_cost).abs() / old_cost.abs().clamp_min(tiny)
        old = self.nominal if everyone else self.nominal.select(idx)
        step = largest_step(old, new)
        scale = 1.0 + control_size(old)
        if everyone and bool(accepted.all()):
            self.nominal = new
        else:
            self.nominal = self.nominal.scatter(idx[accepted], new.select(accepted))
        self.cost[members] = torch.where(accepted, new_cost, old_cost)
        self.change[members] = change
        self.step[members] = step
        self.iterations[members] = iteration
        self.clamped_u[members] += policy.clamped_u
        self.clamped_v[members] += policy.clamped_v
        # The test a member met (0: none), in REASONS' order of precedence.
        tests = (accepted & (change <= tol_cost) & (step <= tol_control * scale)).long()
        if tol_expected > 0:
            E = policy.expected_change
            expected = accepted & expected_change_converged(E, old_cost, change, tol_expected)
            tests = torch.where(expected & (tests == 0), 2, tests)
        tests = torch.where(accepted & (change <= rounding) & (tests == 0), 3, tests)
        self.reason[members] = tests  # a running member's reason is 0 until it converges
        self.code[members] = torch.where(diverged, DIVERGED, torch.where(stalled, STALLED,
                                                                         torch.where(tests > 0, CONVERGED, RUNNING)))
        self.stopped_at[members] = torch.where(diverged, iteration, 0)
        return accepted

    def finish(self, finite: Tensor) -> None:
        """After the last iteration: members still running reached max_iter; a member whose
        final backward pass is not ``finite`` (B,) is diverged."""
        self.code[self.code == RUNNING] = MAX_ITERATIONS
        self.code[~finite] = DIVERGED


def expected_change_converged(expected: Tensor, cost: Tensor, change: Tensor, tol: float) -> Tensor:
    """(B,) True where the local model predicts no further change: |E| <= tol |J| for the
    expected change E of the backward pass at the nominal of cost J, and the step taken
    changed J by at most ``tol`` relative (``change``), so that a model which predicts
    little while the cost still moves (or a game whose players' terms cancel in E) goes
    on. ``tol`` is raised to 100 machine epsilons of the cost's dtype."""
    tol = max(tol, 100 * torch.finfo(cost.dtype).eps)
    tiny = torch.finfo(cost.dtype).tiny
    return (expected.abs() <= tol * cost.abs().clamp_min(tiny)) & (change <= tol)


def control_size(nominal: Trajectory) -> Tensor:
    """max_k |u| + max_k |v| per member, (B,): the size a control step is measured against."""
    total = torch.zeros(nominal.u.shape[0], dtype=nominal.u.dtype, device=nominal.u.device)
    for c in (nominal.u, nominal.v):
        if c.shape[-1]:
            total = total + c.abs().flatten(1).amax(dim=1)
    return torch.nan_to_num(total)


def largest_step(old: Trajectory, new: Trajectory) -> Tensor:
    """max_k |u_new - u_old| + max_k |v_new - v_old| per member, (B,)."""
    total = torch.zeros(old.u.shape[0], dtype=old.u.dtype, device=old.u.device)
    for a, b in ((old.u, new.u), (old.v, new.v)):
        if a.shape[-1]:
            total = total + (b - a).abs().flatten(1).amax(dim=1)
    return torch.nan_to_num(total, nan=float("inf"))
