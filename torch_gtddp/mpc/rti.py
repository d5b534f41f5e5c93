"""One real-time iteration of discrete GT-DDP on a multiple-shooting nominal: the receding-horizon step.

The nominal is a trajectory x_0..x_N with controls c_k = [u_k, v_k] that need not be a
rollout: the gaps d_k = f(x_k, c_k) - x_{k+1} (the defects) are carried, as in multiple
shooting (Diehl, Bock and Schlöder's real-time iteration; crocoddyl's feasibility-driven DDP
keeps them the same way). One iteration is

1. `linearize`: the step map's Jacobians [A_k, B_k], the defects, and the stage and terminal
   cost expansions, for all members and knots in a few batched calls (no rollout);
2. `backward`: the Theta recursion of eqs. (27)-(36) with V at t_{k+1} read at the defect
   (`torch_gtddp.discrete.backward.knot_step`), giving l_k, K_k for both players;
3. `advance`: the full step of the linearised dynamics, dx_{k+1} = A dx + B dc + d_k,
   dc = l + K dx, from dx_0 = x_measured - x_0, so that the new nominal starts at the
   measured state and closes the linearised gaps.

Only steps 1's derivatives depend on the model; 2 and 3 are small linear algebra, run as
numba kernels on the CPU without control bounds (`torch_gtddp.mpc.kernels`, about 100x
faster at B = 1 than the same arithmetic in eager PyTorch) and in PyTorch otherwise (bounds,
CUDA, or ``kernel="torch"``). Near the optimum of a horizon one iteration is a Newton step of
the game, so from a shifted solution the iterate converges over the control steps.

`ddp_iteration` is the same iteration of the horizon's DDP problem, the maximiser removed
(v held at 0): the step a controller falls back to where the game has no saddle point.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from torch_gtddp.core.derivatives import (
    cost_expansion,
    dynamics_jacobians,
    evaluate_at_knots,
    flatten_knots,
    joined_columns,
    step_jacobians,
    terminal_expansion,
)
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.trajectory import Policy, Trajectory
from torch_gtddp.discrete.backward import backward_pass, step_box
from torch_gtddp.discrete.compiled import compiled
from torch_gtddp.discrete.discretization import STEP_MAPS
from torch_gtddp.discrete.forward import linear_rollout


@dataclass(frozen=True)
class Linearization:
    """The local game along a multiple-shooting nominal of B members and N knots.

    Attributes:
        F: (B, N, n, n+m) the step map's Jacobians [A, B_u, B_v].
        defects: (B, N, n) f(x_k, c_k) - x_{k+1}.
        cost_grad: (B, N, n+m), cost_hess: (B, N, n+m, n+m): the stage cost L dt in z = [x, u, v].
        V_x: (B, n), V_xx: (B, n, n): the terminal cost's gradient and Hessian.
    """

    F: Tensor
    defects: Tensor
    cost_grad: Tensor
    cost_hess: Tensor
    V_x: Tensor
    V_xx: Tensor


def linearize(problem: Problem, nominal: Trajectory, params: Tensor | None, options: SolverOptions) -> Linearization:
    """Derivatives and defects along ``nominal`` (x (B, N+1, n), u (B, N, m_u), v (B, N, m_v));
    with ``options.compile`` as one torch.compile graph (the horizon's shapes never change, so
    it compiles once; inductor's on-disk cache keeps it across processes)."""
    terms = (compiled(_linearization) if options.compile else _linearization)(
        problem, nominal.x, nominal.u, nominal.v, params, options.integrator)
    return Linearization(*terms)


def _linearization(problem: Problem, x_bar: Tensor, u: Tensor, v: Tensor, params: Tensor | None,
                   integrator: str) -> tuple[Tensor, ...]:
    t = problem.times[:-1]
    x = x_bar[:, :-1]
    chain = step_jacobians(problem.dynamics, integrator, problem.dt, with_value=True, batched=problem.batched)
    if chain is None:
        step = STEP_MAPS[integrator](problem.dynamics, problem.dt)
        A, B_u, B_v = dynamics_jacobians(step, x, u, v, t, params)
        x_next = evaluate_at_knots(step, x, u, v, t, params)
    else:  # the model's own Jacobians, and the step's value from the same stages
        B, N = x.shape[:2]
        x_next, A, B_u, B_v = (a.reshape(B, N, *a.shape[1:]) for a in chain(*flatten_knots(x, u, v, t, params)))
    _, grad, hess = cost_expansion(problem.running_cost, x, u, v, t, params)
    _, V_x, V_xx = terminal_expansion(problem.terminal_cost, x_bar[:, -1], params)
    return (joined_columns((A, B_u, B_v)), x_next - x_bar[:, 1:], grad * problem.dt, _scaled(hess, problem.dt),
            V_x, V_xx)


def _scaled(hess: Tensor, dt: float) -> Tensor:
    """hess * dt, a constant Hessian broadcast to every knot kept a broadcast view (at B = 100,
    N = 100 its copy would be 46 MB written and read a step)."""
    if hess.ndim == 4 and hess.stride(0) == 0 and hess.stride(1) == 0:
        return (hess[:1, :1] * dt).expand_as(hess)
    return hess * dt


def uses_numba(kernel: str, problem: Problem, options: SolverOptions) -> bool:
    """Whether the recursions run as numba kernels: "auto" takes them on the CPU for problems
    without control bounds, when numba imports (``compile`` then applies to the derivatives)."""
    if kernel == "torch":
        return False
    possible = problem.device.type == "cpu" and problem.control_bounds() is None
    if kernel == "numba" and not possible:
        raise ValueError("kernel: 'numba' runs on the CPU and without control bounds; use kernel='torch' (or 'auto')")
    if not possible:
        return False
    try:
        import numba  # noqa: F401
    except ImportError:
        if kernel == "numba":
            raise ValueError("kernel: 'numba' needs the numba package (pip install numba)") from None
        return False
    return True


def without_maximiser(linearization: Linearization, n: int, m_u: int) -> Linearization:
    """The local problem with the maximiser removed (m_v = 0): the step map's columns [A, B_u]
    and the cost blocks of z = [x, u] only, so that v stays at its nominal. Shapes as
    `Linearization`'s with m = m_u."""
    lin, z = linearization, n + m_u
    return Linearization(lin.F[..., :z], lin.defects, lin.cost_grad[..., :z], lin.cost_hess[..., :z, :z], lin.V_x,
                         lin.V_xx)


def backward(
    problem: Problem,
    nominal: Trajectory,
    linearization: Linearization,
    options: SolverOptions,
    damping: tuple[Tensor, Tensor] | None,
    numba: bool,
) -> Policy:
    """The policy of the local game along ``nominal``, eqs. (27)-(36) with the defects;
    ``damping`` (mu_u, mu_v), each (B,), as `knot_step`'s state-space regularisation."""
    lin, m_u, n = linearization, problem.m_u, problem.n
    if not numba:
        policy = backward_pass(
            lin.F[..., :n], lin.F[..., n:], lin.cost_grad, lin.cost_hess, lin.V_x, lin.V_xx, m_u, options.xi_u,
            options.xi_v, damping=damping, fused=options.compile, bounds=step_box(nominal),
            chunk=options.compile_chunk, defects=lin.defects,
        )
        return dataclasses.replace(policy, linearization=(lin.F, lin.defects))
    from torch_gtddp.mpc import kernels

    policy = kernels.backward_policy(lin.F, lin.defects, lin.cost_grad, lin.cost_hess, lin.V_x, lin.V_xx, m_u,
                                     options.xi_u, options.xi_v, damping)
    return dataclasses.replace(policy, linearization=(lin.F, lin.defects))


def advance(nominal: Trajectory, policy: Policy, dx0: Tensor, gamma: float, numba: bool) -> Trajectory:
    """The nominal after the linearised step from dx_0 = ``dx0`` (B, n): x + dx, c + dc,
    with each dc clamped into the control box less the nominal."""
    F, defects = policy.linearization
    n, m_u = nominal.x.shape[-1], nominal.u.shape[-1]
    c_bar = torch.cat([nominal.u, nominal.v], dim=-1)
    if numba:
        from torch_gtddp.mpc import kernels

        arrays = (kernels.as_numpy(a) for a in (F, defects, policy.l, policy.K, dx0))
        dx, dc = (torch.from_numpy(a) for a in kernels.linear_forward(*arrays, float(gamma)))
    else:
        box = step_box(nominal)
        dx, dc = linear_rollout(F[..., :n], F[..., n:], policy.l, policy.K, dx0, gamma, defects, box)
    c = c_bar + dc
    return Trajectory(nominal.x + dx, c[..., :m_u], c[..., m_u:], nominal.bounds)


def ddp_iteration(
    problem: Problem,
    nominal: Trajectory,
    params: Tensor | None,
    options: SolverOptions,
    damping: tuple[Tensor, Tensor] | None,
    dx0: Tensor,
    numba: bool,
) -> tuple[Trajectory, Tensor, Tensor]:
    """One real-time iteration of ``problem``'s DDP problem, the game with the maximiser removed
    (v held at 0), from ``nominal`` (x (B, N+1, n), u (B, N, m_u); its v is replaced by 0):
    `linearize` at v = 0, `without_maximiser`, `backward` with m_v = 0 (u's box only) and
    `advance` with dv = 0 from dx_0 = ``dx0`` (B, n). ``params`` (B, P) and ``damping`` (mu_u,
    mu_v) (B,) are the members'; mu_v has no rows to act on.

    Returns the new nominal (v = 0, ``nominal``'s bounds), its gains K (B, N, m_u + m_v, n)
    with zero v rows, and (B,) where the pass was finite. With ``options.compile`` a batch of
    a size not seen before compiles once more (`torch_gtddp.discrete.compiled`).
    """
    n, m_u, m_v = problem.n, problem.m_u, problem.m_v
    held = Trajectory(nominal.x, nominal.u, torch.zeros_like(nominal.v), nominal.bounds)
    lin = without_maximiser(linearize(problem, held, params, options), n, m_u)
    bounds = None if nominal.bounds is None else tuple(b[:, :m_u] for b in nominal.bounds)
    alone = Trajectory(nominal.x, nominal.u, nominal.v[..., :0], bounds)
    policy = backward(problem, alone, lin, options, damping, numba)
    new = advance(alone, policy, dx0, options.gamma, numba)
    gains = torch.cat([policy.K, policy.K.new_zeros(*policy.K.shape[:-2], m_v, n)], dim=-2)
    return Trajectory(new.x, new.u, torch.zeros_like(nominal.v), nominal.bounds), gains, policy.finite


class MultipleShooting:
    """The backward pass of a multiple-shooting nominal, in the shape of `Method.backward`, so
    that the solver's adaptive regularisation (`torch_gtddp.solver.damping.backward_with_saddle`)
    raises mu_v for it as it does for a solve."""

    def __init__(self, numba: bool):
        self.numba = numba

    def backward(
        self, problem: Problem, nominal: Trajectory, params: Tensor | None, options: SolverOptions,
        damping: tuple[Tensor, Tensor] | None = None,
    ) -> Policy:
        return backward(problem, nominal, linearize(problem, nominal, params, options), options, damping, self.numba)
