"""The maximiser's best response to a fixed feedback policy, on the model: the policy's exploitability.

With the controller's policy pi_k(x) = u*_k + K_k (x - x*_k) fixed, the closed loop
x' = F(x, pi(t, x), v, t) is a one-player problem in v. Its maximisation inside the box is
the solver's own DDP on the negated cost, with v as the only player (m_v = 0) and the box as
that player's bounds (`core.box`). Against GT-DDP's own saddle-point policy the best response
gives back the saddle value (a feedback saddle point: no v does better); against any other
policy, DDP's, it does better, by the policy's exploitability.

The closed loop reads the policy of the knot interval that holds t and applies it at each
stage of the step map: for the explicit Euler step that is exactly the flown policy (held over
the step from x_k); for RK4 its stages see the feedback at their own states.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveResult, Status
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.solver.solve import solve


class ClosedLoopDynamics(nn.Module):
    """``F(x, pi_k(x), v, t[, p])`` per sample, the member's policy picked by ``p[0]`` (its index).

    Args:
        dynamics: the problem's ``F(x, u, v, t[, p])``.
        policy: the members' policies (B rows, held over each knot interval).
        dt: the knot spacing.
        wrap: maps a state error before the feedback (angles known modulo 2 pi).
        with_params: the problem's own functions take ``p`` (then ``p[1:]`` is passed on).
    """

    def __init__(self, dynamics: Callable, policy: FeedbackPolicy, dt: float,
                 wrap: Callable[[Tensor], Tensor] | None, with_params: bool):
        super().__init__()
        self.dynamics, self.policy, self.dt, self.wrap, self.with_params = dynamics, policy, dt, wrap, with_params
        # One row per (member, knot), read by one index: vmap batches a single gather.
        B, N = policy.u.shape[:2]
        self._x, self._u, self._K = policy.x[:, :N].reshape(B * N, -1), policy.u.reshape(B * N, -1), \
            policy.K.reshape(B * N, *policy.K.shape[2:])

    def control(self, x: Tensor, t: Tensor, p: Tensor) -> Tensor:
        """pi_k(x) (m_u,) at one sample."""
        N = self.policy.num_steps
        k = torch.clamp(torch.floor(t / self.dt + 1e-6).long(), 0, N - 1)
        row = (p[0].round().long() * N + k).reshape(1)
        dx = x - torch.index_select(self._x, 0, row)[0]
        if self.wrap is not None:
            dx = self.wrap(dx)
        return torch.index_select(self._u, 0, row)[0] + torch.index_select(self._K, 0, row)[0] @ dx

    def forward(self, x: Tensor, v: Tensor, empty: Tensor, t: Tensor, p: Tensor) -> Tensor:
        extra = (p[1:],) if self.with_params else ()
        return self.dynamics(x, self.control(x, t, p), v, t, *extra)


class NegatedRunningCost(nn.Module):
    """``-L(x, pi_k(x), v, t[, p]) + curvature |v|^2 / 2``: the maximiser's cost to minimise.

    A cost whose v enters only through the dynamics (a pure budget) has L_vv = 0, which the
    problem refuses (its minimiser needs L_uu > 0); ``curvature`` is the smallest such term,
    and `best_response` reports the cost without it."""

    def __init__(self, cost: Callable, loop: ClosedLoopDynamics, curvature: float):
        super().__init__()
        self.cost, self.loop, self.curvature = cost, loop, curvature

    def original(self, x: Tensor, v: Tensor, t: Tensor, p: Tensor) -> Tensor:
        extra = (p[1:],) if self.loop.with_params else ()
        return self.cost(x, self.loop.control(x, t, p), v, t, *extra)

    def forward(self, x: Tensor, v: Tensor, empty: Tensor, t: Tensor, p: Tensor) -> Tensor:
        return -self.original(x, v, t, p) + 0.5 * self.curvature * (v * v).sum(-1)


class NegatedTerminalCost(nn.Module):
    def __init__(self, cost: Callable, with_params: bool):
        super().__init__()
        self.cost, self.with_params = cost, with_params

    def forward(self, x: Tensor, p: Tensor) -> Tensor:
        return -(self.cost(x, p[1:]) if self.with_params else self.cost(x))


@dataclass(frozen=True)
class BestResponse:
    """The maximiser's best response to each member's fixed policy.

    Attributes:
        v: (B, N, m_v) the worst disturbance found; x: (B, N+1, n) the closed loop under it.
        u: (B, N, m_u) the policy's controls along x.
        cost: (B,) the maximised cost J(pi, v) (the problem's running and terminal costs, or the
            ones given).
        status: the inner solve's status per member (`Status`); converged means a local
            maximum to the solver's tolerances.
        result: the inner solve (its u is the maximiser's v).
    """

    v: Tensor
    x: Tensor
    u: Tensor
    cost: Tensor
    status: list[Status]
    result: SolveResult


def best_response(
    problem: Problem,
    policy: FeedbackPolicy,
    *,
    v_bounds: tuple | None = None,
    running_cost: Callable | None = None,
    terminal_cost: Callable | None = None,
    options: SolverOptions = SolverOptions(),
    v_init: Tensor | None = None,
    wrap: Callable[[Tensor], Tensor] | None = None,
    curvature: float = 1e-8,
) -> BestResponse:
    """Maximise J(pi, v) over v for each member's policy (see the module docstring).

    Args:
        problem: the game (B members, m_v >= 1): its dynamics, grid and starts; its costs
            unless ``running_cost`` / ``terminal_cost`` are given.
        policy: B rows (or one, for every member), discrete (held over each interval).
        v_bounds: the maximiser's box (lo, hi), as `Problem`'s; None: the problem's own.
        running_cost, terminal_cost: the cost to maximise, with the problem's signatures
            (e.g. the game's without the -v'R_v v term, for a pure budget).
        options: of the inner discrete solve.
        v_init: (B, N, m_v) the search's start (a restart); None: the problem's v_init.
        wrap: as `ClosedLoopDynamics`.
        curvature: see `NegatedRunningCost` (only the search sees it).

    Raises:
        ValueError: a problem without a maximiser, a policy of another grid or size, or a
            continuous-time policy.
    """
    if problem.m_v < 1:
        raise ValueError("problem: expected a game with a maximiser (m_v >= 1), got m_v = 0")
    B, N = problem.batch_size, problem.num_steps
    if policy.x.shape[0] == 1 and B > 1:
        policy = policy.take(torch.zeros(B, dtype=torch.long))
    if policy.x.shape[0] != B or policy.num_steps != N or policy.u.shape[-1] != problem.m_u \
            or policy.x.shape[-1] != problem.n:
        raise ValueError(f"policy: expected B={B} (or 1) rows over N={N} knots with n={problem.n}, "
                         f"m_u={problem.m_u}, got x {tuple(policy.x.shape)} and u {tuple(policy.u.shape)}")
    if not policy.held:
        raise ValueError("policy: expected a discrete policy (controls held over each knot interval); the "
                         "continuous method's is not supported")
    if abs(policy.dt - problem.dt) > 1e-9 * problem.dt:
        raise ValueError(f"policy: expected knots every dt = {problem.dt!r} s, got {policy.dt!r}")
    if options.method != "discrete":
        raise ValueError(f"options: the best response is solved by the discrete method, got method={options.method!r}")
    factory = dict(dtype=problem.dtype, device=problem.device)
    policy = FeedbackPolicy(policy.times.to(**factory), policy.x.to(**factory), policy.u.to(**factory),
                            policy.K.to(**factory))
    with_params = problem.params is not None
    index = torch.arange(B, **factory)[:, None]
    params = index if not with_params else torch.cat([index, problem.params], dim=-1)
    loop = ClosedLoopDynamics(problem.dynamics, policy, problem.dt, wrap, with_params)
    running = NegatedRunningCost(problem.running_cost if running_cost is None else running_cost, loop, curvature)
    terminal = NegatedTerminalCost(problem.terminal_cost if terminal_cost is None else terminal_cost, with_params)
    inner = Problem(loop, running, terminal, n=problem.n, m_u=problem.m_v, m_v=0, t_f=problem.t_f, dt=problem.dt,
                    x0=problem.x0, u_init=problem.v_init if v_init is None else v_init, params=params,
                    u_bounds=problem.v_bounds if v_bounds is None else v_bounds)
    result = solve(inner, options=dataclasses.replace(options, method="discrete"))
    x_k = result.x[:, :-1].reshape(B * N, -1)
    t_k = problem.times[:-1].repeat(B)
    p_k = params.repeat_interleave(N, dim=0)
    u = torch.func.vmap(loop.control)(x_k, t_k, p_k).reshape(B, N, -1)
    stage = torch.func.vmap(running.original)(x_k, result.u.reshape(B * N, -1), t_k, p_k).reshape(B, N)
    cost = stage.sum(-1) * problem.dt - torch.func.vmap(terminal)(result.x[:, -1], params)
    return BestResponse(v=result.u, x=result.x, u=u, cost=cost, status=list(result.status), result=result)
