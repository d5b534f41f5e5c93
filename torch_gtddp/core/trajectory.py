"""Batch-first containers passed between the passes: a nominal trajectory and a policy."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor


def _select(value, index: Tensor):
    """Members ``index`` of a per-member field: a tensor, a tuple of tensors, or shared (kept)."""
    if isinstance(value, Tensor):
        return value[index]
    if isinstance(value, tuple):
        return tuple(a[index] for a in value)
    return value


def _put(whole, index: Tensor, piece):
    """A copy of the per-member field ``whole`` with members ``index`` set to ``piece``."""
    if isinstance(whole, Tensor):
        whole = whole.clone()
        whole[index] = piece
        return whole
    if isinstance(whole, tuple):
        return tuple(_put(a, index, b) for a, b in zip(whole, piece))
    return whole


def select_members(container, index: Tensor):
    """The dataclass ``container`` for members ``index`` only: every tensor field (and tuple
    of tensors) is indexed along its first dim; other fields are shared and kept."""
    return dataclasses.replace(
        container, **{f.name: _select(getattr(container, f.name), index) for f in dataclasses.fields(container)}
    )


def scatter_members(container, index: Tensor, part):
    """A copy of the dataclass ``container`` with members ``index`` replaced by ``part``'s
    (``container``'s shared fields are kept)."""
    return dataclasses.replace(
        container,
        **{f.name: _put(getattr(container, f.name), index, getattr(part, f.name))
           for f in dataclasses.fields(container)},
    )


@dataclass(frozen=True)
class Trajectory:
    """States and both players' controls of B members.

    Attributes:
        x: (B, N+1, n) states at t_0..t_N.
        u: (B, N, m_u) minimiser controls at t_0..t_{N-1} (the continuous method stores
            N+1 samples of its piecewise-linear controls).
        v: (B, N, m_v) maximiser controls, likewise.
        bounds: None, or each member's control box (lower, upper), each (B, m_u + m_v),
            rows [u, v], +-inf where unbounded (`Problem.control_bounds`). It travels with
            the nominal, so that every subset of members the solver works on has its own.
    """

    x: Tensor
    u: Tensor
    v: Tensor
    bounds: tuple[Tensor, Tensor] | None = None

    def select(self, index: Tensor) -> "Trajectory":
        """The trajectories of members ``index`` only."""
        return select_members(self, index)

    def scatter(self, index: Tensor, part: "Trajectory") -> "Trajectory":
        """A copy with members ``index`` replaced by ``part``."""
        return scatter_members(self, index, part)

    def is_sane(self, max_state: float) -> Tensor:
        """(B,) True where every entry is finite and every |x| <= max_state.

        Kept on the trajectory for the last ``max_state`` asked (its tensors are never written
        in place): the step rule and the solver's bookkeeping both ask of the same trial."""
        kept = self.__dict__.get("_sane")
        if kept is not None and kept[0] == max_state:
            return kept[1].clone()  # the caller's own, to write to
        # The largest |entry| of each member is NaN if any entry is (amax propagates NaN).
        largest = self.x.abs().flatten(1).amax(dim=1)
        sane = torch.isfinite(largest) & (largest <= max_state)
        for value in (self.u, self.v):
            if value.shape[-1] and value.shape[1]:
                sane &= torch.isfinite(value.abs().flatten(1).amax(dim=1))
        object.__setattr__(self, "_sane", (max_state, sane))
        return sane


@dataclass(frozen=True)
class Policy:
    """The affine policy of one backward pass, rows of l and K ordered [u, v].

    Attributes:
        l: (B, K, m_u+m_v) feed-forward gains at the K policy knots.
        K: (B, K, m_u+m_v, n) feedback gains.
        expected_change: (B,) the sum of eq. (34)'s terms, E = sum l'Theta_c / 2 (continuous:
            the integral of (17a)'s terms beyond L), the change of the value the local model
            predicts for a full step; a step gamma is predicted to change J by gamma*(2 - gamma)*E.
        clamped_u, clamped_v: (B,) knots where Remark 2 clamped Theta_uu / Theta_vv.
        no_saddle: (B,) knots without a saddle point: Theta_vv not negative definite (with a box,
            its block on the free components, `core.box.unclamped_box_saddle_point`).
        finite: (B,) False where the pass produced NaN or inf.
        stats: extra per-pass figures of a method (e.g. ODE function evaluations).
        linearization: what the pass linearised about, for a forward pass that reuses it: (A, B_c)
            in the discrete method's linearised forward pass, (F, defects) in the receding-horizon
            iteration (`torch_gtddp.mpc.rti`).
        active_u, active_v: None, or with control bounds (B,) the knots where some bound of
            u / of v is active in the box-constrained local game.
        box_unsolved: None, or (B,) the knots whose box game's active sets did not settle.
    """

    l: Tensor
    K: Tensor
    expected_change: Tensor
    clamped_u: Tensor
    clamped_v: Tensor
    no_saddle: Tensor
    finite: Tensor
    stats: dict
    linearization: tuple[Tensor, ...] | None = None
    active_u: Tensor | None = None
    active_v: Tensor | None = None
    box_unsolved: Tensor | None = None

    @staticmethod
    def feedback(K: Tensor) -> "Policy":
        """The pure feedback policy dc = K dx (no feed-forward), K (B, K, m, n): a warm start's tracking law."""
        B = K.shape[0]
        zeros = torch.zeros(B, dtype=torch.long, device=K.device)
        return Policy(K.new_zeros(K.shape[:-1]), K, K.new_zeros(B), zeros, zeros, zeros,
                      torch.ones(B, dtype=torch.bool, device=K.device), {})

    def select(self, index: Tensor) -> "Policy":
        """The policy of members ``index`` only (``stats`` are shared)."""
        return select_members(self, index)

    def scatter(self, index: Tensor, part: "Policy") -> "Policy":
        """A copy with members ``index`` replaced by ``part`` (this policy's stats are kept)."""
        return scatter_members(self, index, part)
