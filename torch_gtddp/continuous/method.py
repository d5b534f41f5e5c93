"""Continuous-time GT-DDP (Sec. II, Algorithm 1) as a `Method`: the first nominal, and the passes it runs.

Representation. On the grid t_k = k*dt, k = 0..N (``problem.times``) a continuous nominal is
a `Trajectory` with x (B, N+1, n), u (B, N+1, m_u) and v (B, N+1, m_v): the controls are
piecewise linear through their N+1 samples (``problem.u_init`` (B, N, m_u) gets its last row
repeated), and between grid times the state is the cubic Hermite interpolant with slopes
F(x_k, u_k, v_k, t_k) (`interpolation.NominalPath`). The gains of a backward pass are
sampled at the N+1 grid times and interpolated linearly by the forward pass.

Passes. The backward pass integrates the value ODEs (`value_odes`); the forward passes
integrate (1) under the new policy (`forward`); both go through `integration`, which
integrates the whole batch with one adaptive step. Function evaluations of each integration
are counted: ``policy.stats`` gets ``nfe_backward`` (and ``derivative_calls_backward``) from
the backward pass, and ``nfe_forward`` from the forward passes of the same iteration.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torch_gtddp.continuous.forward import flown_nominal, forward, rollout
from torch_gtddp.continuous.squashing import squashed_problem
from torch_gtddp.continuous.value_odes import backward, maximiser_at_least
from torch_gtddp.core.checks import require_definite
from torch_gtddp.core.derivatives import cost_expansion
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.trajectory import Policy, Trajectory


def _refuse_bounds(problem: Problem) -> None:
    """These passes take unbounded problems only: `solve` gives them a bounded one squashed.

    A box's active sets would switch inside an integration step, so the value ODEs'
    right-hand side would jump there and the adaptive step control of dopri5 / rosenbrock23
    (which assumes a smooth field) would have to locate every switch, per member. Instead
    `solve` flies each bounded input through a smooth squash into its box and solves for the
    unconstrained input (`squashing.squashed_problem`).
    """
    for name in ("u_bounds", "v_bounds"):
        if getattr(problem, name) is not None:
            raise ValueError(
                f"{name}: method='continuous' takes control bounds through solve(), which squashes each "
                "bounded input smoothly into its box (torch_gtddp.continuous.squashing.squashed_problem); "
                "its passes take the squashed, unbounded problem"
            )


def initial(problem: Problem, options: SolverOptions) -> tuple[Trajectory, Tensor]:
    """Roll the initial controls out from x0 and check L's curvature along the result.

    ``problem.u_init`` (B, N, m_u) and ``v_init`` get their last row repeated to N+1 samples.

    Raises:
        ValueError: naming ``running_cost`` where L_uu is not positive definite or L_vv not
            negative definite at some grid time of the initial nominal (eqs. 10e-f, 38-39).
    """
    _refuse_bounds(problem)
    u, v = _extend(problem.u_init), _extend(problem.v_init)
    traj, cost, _ = rollout(problem, problem.x0, u, v, problem.params, options)
    _require_saddle_curvature(problem, traj, traj.is_sane(options.max_state))
    return traj, cost


def initial_from(problem: Problem, warm: Trajectory, K: Tensor, options: SolverOptions) -> tuple[Trajectory, Tensor]:
    """The first nominal from a warm start: ``warm`` (controls (B, N+1, m)) tracked by
    c = c_w + K (x - x_w) from x0 = ``warm.x[:, 0]``, K (B, N+1, m, n), integrated like the
    nonlinear forward pass; and its cost. Raises like `initial`."""
    _refuse_bounds(problem)
    traj, cost, _ = flown_nominal(problem, warm, Policy.feedback(K), problem.params, options)
    _require_saddle_curvature(problem, traj, traj.is_sane(options.max_state) & torch.isfinite(cost))
    return traj, cost


def _extend(controls: Tensor) -> Tensor:
    """(B, N, m) samples at t_0..t_{N-1} to (B, N+1, m): the last is held to t_N."""
    return torch.cat([controls, controls[:, -1:]], dim=1)


def _require_saddle_curvature(problem: Problem, traj: Trajectory, members: Tensor) -> None:
    """Raise unless L_uu > 0 and L_vv < 0 at every grid time of ``traj`` for the ``members`` (B,)."""
    n, m_u = problem.n, problem.m_u
    _, _, hess = cost_expansion(problem.running_cost, traj.x, traj.u, traj.v, problem.times, problem.params)
    context = " along the whole initial nominal (continuous GT-DDP takes Q_uu = L_uu, Q_vv = L_vv, eqs. 10e-f)"
    require_definite("running_cost", "L_uu", "positive", hess[..., n : n + m_u, n : n + m_u],
                     problem.times, members, context)
    if problem.m_v:
        require_definite("running_cost", "L_vv", "negative", hess[..., n + m_u :, n + m_u :],
                         problem.times, members, context)


class ContinuousMethod:
    """Continuous-time GT-DDP (Sec. II, Algorithm 1) as a `Method`.

    Every step rule and regularisation applies; ``damping`` (adaptive regularisation) is in
    control space, inside the value ODEs (`damped`). compile works on the discrete knot
    recursion only.
    """

    name = "continuous"
    fixed_settings = {"compile": False, "second_order": False}

    @staticmethod
    def control_samples(num_steps: int) -> int:
        return num_steps + 1  # piecewise-linear controls: a sample at every grid time

    @staticmethod
    def cost_accuracy(options: SolverOptions) -> float:
        return options.rtol  # J is integrated with the states, to the ODE tolerance

    initial = staticmethod(initial)
    initial_from = staticmethod(initial_from)
    # u_bounds / v_bounds as a smooth squash into the box: `solve` solves the squashed problem.
    squashed = staticmethod(squashed_problem)
    forward = staticmethod(forward)

    @staticmethod
    def backward(
        problem: Problem,
        nominal: Trajectory,
        params: Tensor | None,
        options: SolverOptions,
        damping: tuple[Tensor, Tensor] | None = None,
    ) -> Policy:
        return backward(problem, nominal, params, options, None if damping is None else maximiser_at_least(*damping))
