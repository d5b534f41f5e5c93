"""Discrete-time GT-DDP (Sec. III) as the three steps `solve` iterates: start, backward, forward."""

from __future__ import annotations

import dataclasses
from typing import Callable

import torch
from torch import Tensor

from torch_gtddp.core.derivatives import (
    cost_expansion,
    dynamics_jacobians,
    evaluate_at_knots,
    evaluate_over_members,
    joined_columns,
    over_members,
    step_curvature,
    step_jacobians,
    terminal_expansion,
)
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.discrete.backward import backward_pass, step_box
from torch_gtddp.discrete.compiled import compiled
from torch_gtddp.discrete.discretization import STEP_MAPS
from torch_gtddp.discrete.forward import linearized_update, policy_rollout, rollout


def step_map(problem: Problem, options: SolverOptions) -> Callable:
    """Per-sample x_{k+1} = step(x_k, u_k, v_k, t_k[, p]); it carries ``jacobians`` (used
    instead of torch.func) when the dynamics supply theirs (`derivatives.step_jacobians`)."""
    step = STEP_MAPS[options.integrator](problem.dynamics, problem.dt)
    jacobians = step_jacobians(problem.dynamics, options.integrator, problem.dt)
    if jacobians is not None:
        step.jacobians = jacobians
    return step


def _maybe_compiled(fn: Callable, options: SolverOptions) -> Callable:
    return compiled(fn) if options.compile else fn


def trajectory_cost(
    problem: Problem, traj: Trajectory, params: Tensor | None, options: SolverOptions
) -> Tensor:
    """J = sum_k L(x_k, u_k, v_k, t_k) dt + phi(x_N), (B,)."""
    t = problem.times[:-1]
    evaluate = _maybe_compiled(evaluate_at_knots, options)
    running = evaluate(problem.running_cost, traj.x[:, :-1], traj.u, traj.v, t, params, batched=problem.batched)
    terminal = evaluate_over_members(problem.terminal_cost, traj.x[:, -1], params=params,
                                     batched=problem.batched)
    return running.sum(dim=1) * problem.dt + terminal


def _rollout_rate(problem: Problem, options: SolverOptions, params: Tensor | None, *tensors: Tensor) -> tuple | None:
    """The dynamics' compiled rate where the rollout kernel runs the forward pass
    (`rollout_kernel.kernel_rate`): ``options.kernel`` not "torch", no compile, no params.
    numba is imported only for dynamics that supply a rate kernel."""
    if (options.kernel == "torch" or options.compile or params is not None
            or not callable(getattr(problem.dynamics, "rate_kernel", None))):
        return None
    from torch_gtddp.discrete import rollout_kernel

    return rollout_kernel.kernel_rate(problem.dynamics, options.integrator, problem.x0, *tensors)


def _open_loop(problem: Problem, options: SolverOptions, params: Tensor | None, x0: Tensor, u: Tensor,
               v: Tensor) -> Tensor:
    """The states (B, N+1, n) from x0 (B, n) under u (B, N, m_u), v (B, N, m_v)."""
    rate = _rollout_rate(problem, options, params, x0, u, v)
    if rate is not None:
        from torch_gtddp.discrete import rollout_kernel

        c = torch.cat([u, v], dim=-1)
        return rollout_kernel.policy_rollout(rate, options.integrator, problem.dt, x0, x0, c, None,
                                             problem.times, problem.m_u, None)[0]
    step = over_members(step_map(problem, options), params, problem.batched)
    return rollout(step, x0, u, v, problem.times, fused=options.compile, chunk=options.compile_chunk)


def _closed_loop(problem: Problem, options: SolverOptions, params: Tensor | None, nominal: Trajectory,
                 policy: Policy, gamma: float) -> Trajectory:
    """`policy_rollout` of ``policy`` about ``nominal``, in the rollout kernel where it runs."""
    rate = _rollout_rate(problem, options, params, nominal.x, nominal.u, nominal.v, policy.l, policy.K)
    if rate is None:
        step = over_members(step_map(problem, options), params, problem.batched)
        return policy_rollout(step, nominal, policy, gamma, problem.times, fused=options.compile,
                              chunk=options.compile_chunk)
    from torch_gtddp.discrete import rollout_kernel

    feedforward = torch.cat([nominal.u, nominal.v], dim=-1) + gamma * policy.l
    x, c = rollout_kernel.policy_rollout(rate, options.integrator, problem.dt, nominal.x[:, 0], nominal.x,
                                         feedforward, policy.K, problem.times, problem.m_u, nominal.bounds)
    return Trajectory(x, c[..., :problem.m_u], c[..., problem.m_u:], nominal.bounds)


def initial(problem: Problem, options: SolverOptions) -> tuple[Trajectory, Tensor]:
    """Roll the initial controls out from x0: the first nominal and its cost."""
    x = _open_loop(problem, options, problem.params, problem.x0, problem.u_init, problem.v_init)
    traj = Trajectory(x, problem.u_init, problem.v_init, problem.control_bounds())
    return traj, trajectory_cost(problem, traj, problem.params, options)


def initial_from(problem: Problem, warm: Trajectory, K: Tensor, options: SolverOptions) -> tuple[Trajectory, Tensor]:
    """The first nominal from a warm start: ``warm`` (controls (B, N, m)) tracked by
    c = c_w + K (x - x_w) from x0 = ``warm.x[:, 0]``, K (B, N, m, n); and its cost."""
    warm = dataclasses.replace(warm, bounds=problem.control_bounds())  # the tracking law saturates too
    traj = _closed_loop(problem, options, problem.params, warm, Policy.feedback(K), 1.0)
    return traj, trajectory_cost(problem, traj, problem.params, options)


def backward(
    problem: Problem,
    nominal: Trajectory,
    params: Tensor | None,
    options: SolverOptions,
    damping: tuple[Tensor, Tensor] | None = None,
) -> Policy:
    """Linearise and quadratise along ``nominal``, then run the Theta recursion.

    ``damping``: per-member state-space regularisation (mu_u, mu_v), each (B,), or None.
    """
    t = problem.times[:-1]
    x = nominal.x[:, :-1]
    jacobians = _maybe_compiled(dynamics_jacobians, options)
    step = step_map(problem, options)
    A, B_u, B_v = jacobians(step, x, nominal.u, nominal.v, t, params)
    _, grad, hess = _maybe_compiled(cost_expansion, options)(problem.running_cost, x, nominal.u, nominal.v, t, params)
    _, V_x, V_xx = _maybe_compiled(terminal_expansion, options)(problem.terminal_cost, nominal.x[:, -1], params)  # (37)
    curvature = step_curvature(step, x, nominal.u, nominal.v, t, params) if options.second_order else None
    terms = ((A, B_u, B_v), grad * problem.dt, hess * problem.dt, V_x, V_xx)
    policy = _recursion(problem, options, nominal, *terms, damping, curvature)
    if curvature is not None:
        # Far from a solution the second-order terms can make a player's block indefinite; that
        # member's pass is then the first-order one, whose blocks are the cost's and Gauss-Newton's.
        fallback = ~policy.finite | (policy.clamped_u > 0) | (policy.clamped_v > 0) | (policy.no_saddle > 0)
        if bool(fallback.any()):
            members = fallback.nonzero().flatten()
            blocks, *rest = terms
            part = (tuple(b[members] for b in blocks), *(t[members] for t in rest))
            damped = None if damping is None else tuple(d[members] for d in damping)
            policy = policy.scatter(members, _recursion(problem, options, nominal.select(members), *part, damped, None))
    return _with_linearization(policy, A, B_u, B_v, options)


def _recursion(problem: Problem, options: SolverOptions, nominal: Trajectory, blocks: tuple[Tensor, Tensor, Tensor],
               cost_grad: Tensor, cost_hess: Tensor, V_x: Tensor, V_xx: Tensor,
               damping: tuple[Tensor, Tensor] | None, curvature: Tensor | None) -> Policy:
    """The Theta recursion on the terms of `backward` (the step's (A, B_u, B_v), L's gradient and
    Hessian times dt), as the numba kernel where it runs (`_on_numba`), else in PyTorch; with the
    step map's second derivatives ``curvature`` (B, N, n, n+m, n+m) or None."""
    A = blocks[0]
    if _on_numba(problem, options, *blocks, cost_grad, cost_hess, V_x, V_xx,
                 *(() if curvature is None else (curvature,))):
        from torch_gtddp.mpc import kernels

        return kernels.backward_policy(joined_columns(blocks), A.new_zeros(A.shape[:-1]), cost_grad, cost_hess, V_x,
                                       V_xx, problem.m_u, options.xi_u, options.xi_v, damping, curvature)
    fused = options.compile and curvature is None
    B_c = joined_columns(blocks[1:])
    return backward_pass(A, B_c, cost_grad, cost_hess, V_x, V_xx, problem.m_u, options.xi_u, options.xi_v,
                         damping=damping, fused=fused, bounds=step_box(nominal), chunk=options.compile_chunk,
                         curvature=curvature)


def _with_linearization(policy: Policy, A: Tensor, B_u: Tensor, B_v: Tensor, options: SolverOptions) -> Policy:
    """``policy`` carrying (A, B_c) for the linearised forward pass, which reuses them."""
    if options.forward_pass == "linearized":
        policy = dataclasses.replace(policy, linearization=(A, joined_columns((B_u, B_v))))
    return policy


def _on_numba(problem: Problem, options: SolverOptions, *terms: Tensor) -> bool:
    """Whether the backward recursion runs as the numba kernel (``options.kernel``): "auto" takes it
    where `torch_gtddp.mpc.rti.uses_numba` does (the CPU, no control bounds), with ``compile``
    off and no graph or torch.func transform to follow the pass's terms."""
    if options.kernel == "torch" or (options.kernel == "auto" and options.compile):
        return False
    from torch_gtddp.mpc.rti import uses_numba

    if not uses_numba(options.kernel, problem, options):
        return False
    traced = any(t.requires_grad or torch._C._functorch.is_functorch_wrapped_tensor(t) for t in terms)
    if traced and options.kernel == "numba":
        raise ValueError("kernel: 'numba' cannot run a backward pass that is to be differentiated; "
                         "use kernel='torch' (or 'auto')")
    return not traced


def forward(
    problem: Problem, nominal: Trajectory, policy: Policy, params: Tensor | None, options: SolverOptions
) -> tuple[Trajectory, Tensor]:
    """The next nominal: the nonlinear policy rollout, or Algorithm 1's linearised update."""
    if options.forward_pass == "nonlinear":
        traj = _closed_loop(problem, options, params, nominal, policy, options.gamma)
    else:
        u, v = linearized_update(nominal, policy, options.gamma)
        traj = Trajectory(_open_loop(problem, options, params, nominal.x[:, 0], u, v), u, v, nominal.bounds)
    return traj, trajectory_cost(problem, traj, params, options)


class DiscreteMethod:
    """Discrete-time GT-DDP (Sec. III, eqs. 25-37) as a `Method`: every option applies."""

    name = "discrete"
    fixed_settings: dict = {}

    @staticmethod
    def control_samples(num_steps: int) -> int:
        return num_steps

    @staticmethod
    def cost_accuracy(options: SolverOptions) -> float:
        return 0.0  # J is a sum over the knots, exact to rounding

    initial = staticmethod(initial)
    initial_from = staticmethod(initial_from)
    backward = staticmethod(backward)
    forward = staticmethod(forward)
