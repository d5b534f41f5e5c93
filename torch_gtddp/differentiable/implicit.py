"""`solve(..., differentiable=True)`: a converged result whose outputs carry gradients.

The solve itself runs without autograd. At its saddle point w* = (x, u, v, lam) the KKT
residual G(w, theta) = dL/dw vanishes, so dw*/dtheta = -H^-1 dG/dtheta with H = dG/dw, the
Lagrangian's Hessian (`lagrangian`). The outputs are built as ``w* + C(G(w*, theta))``, where
C is zero in value and applies -H^-1 to the gradient (`solve_adjoint`): autograd then carries
H^-1 to theta through G's own graph, whatever theta is (an nn.Module's weights, x0, a
member's ``params``, tensor cost weights). The cost takes the cheaper envelope path
(`saddle_value`); the gains are the solver's own backward pass run again on the outputs.
"""

from __future__ import annotations

import dataclasses
import warnings

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_choice
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveResult, Status
from torch_gtddp.core.trajectory import Trajectory
from torch_gtddp.differentiable.adjoint import AdjointGame, first_indefinite_knot, solve_adjoint
from torch_gtddp.differentiable.lagrangian import expansion_along, kkt_residual, lagrangian
from torch_gtddp.differentiable.polish import polished_saddle
from torch_gtddp.discrete.method import backward as discrete_backward

ON_UNCONVERGED = ("raise", "detach")


class _Refused(torch.autograd.Function):
    """The identity, whose backward raises if a gradient reaches a refused member."""

    @staticmethod
    def forward(ctx, reasons: dict, tensor: Tensor) -> Tensor:
        ctx.reasons = reasons
        return tensor.view_as(tensor)

    @staticmethod
    def backward(ctx, grad: Tensor):
        reached = [b for b in ctx.reasons if bool(grad[b].ne(0).any())]
        if reached:
            lines = "; ".join(f"member {b}: {ctx.reasons[b]}" for b in reached)
            raise RuntimeError(
                f"differentiable: no gradient through members that have no converged saddle point ({lines}); "
                "solve with on_unconverged='detach' to detach them and keep the others' gradients"
            )
        return None, grad


class _ImplicitStep(torch.autograd.Function):
    """Zero in value; its backward maps the gradient on (x_1..x_N, u, v) to -H^-1 of it."""

    @staticmethod
    def forward(ctx, game: AdjointGame, m_u: int, kept: Tensor, G_x: Tensor, G_u: Tensor, G_v: Tensor,
                G_lam: Tensor):
        ctx.game, ctx.m_u, ctx.kept = game, m_u, kept
        return torch.zeros_like(G_x), torch.zeros_like(G_u), torch.zeros_like(G_v)

    @staticmethod
    def backward(ctx, g_x: Tensor, g_u: Tensor, g_v: Tensor):
        s_x, s_c, s_lam = solve_adjoint(ctx.game, g_x, torch.cat([g_u, g_v], dim=-1))
        # An excluded member's factors may not be finite: its zero gradient must stay zero.
        s_x, s_c, s_lam = (torch.where(ctx.kept.reshape(-1, 1, 1), s, 0.0) for s in (s_x, s_c, s_lam))
        return None, None, None, -s_x, -s_c[..., : ctx.m_u], -s_c[..., ctx.m_u :], -s_lam


def require_differentiable(problem: Problem, options: SolverOptions, on_unconverged: str) -> None:
    require_choice("on_unconverged", on_unconverged, ON_UNCONVERGED)
    if options.method != "discrete":
        raise ValueError(
            f"differentiable: expected method='discrete', got {options.method!r}: the continuous method's "
            "saddle is not the stationary point of a finite Lagrangian (its grid is the integrator's)"
        )
    if problem.control_bounds() is not None:
        raise ValueError(
            "differentiable: control bounds (u_bounds / v_bounds) are not supported: an active bound "
            "makes the saddle point non-smooth in the parameters"
        )


def excluded_members(result: SolveResult, game: AdjointGame, m_u: int) -> dict[int, str]:
    """Members without a gradient, with the reason: not converged, or no definite saddle."""
    first = first_indefinite_knot(game, m_u).tolist()
    reasons = {}
    for b, status in enumerate(result.status):
        if status is not Status.CONVERGED:
            reasons[b] = f"status {status.value!r}"
        elif first[b] >= 0:
            reasons[b] = (f"the saddle has no definite control block at knot {first[b]} "
                          "(Q_uu not positive or its Schur complement in v not negative definite)")
    return reasons


def attach_gradients(
    problem: Problem, result: SolveResult, options: SolverOptions, on_unconverged: str = "raise"
) -> SolveResult:
    """``result`` (of ``problem`` solved with ``options``, discrete) with x, u, v, the gains and
    the cost carrying gradients to what the problem depends on.

    ``on_unconverged``: "raise" (a backward through a member that did not converge, or whose
    saddle has no definite control block, raises naming it) or "detach" (those members'
    outputs are detached, a warning names them, and ``stats["detached"]`` lists them; the
    others' gradients are unchanged).
    """
    require_differentiable(problem, options, on_unconverged)
    params = problem.params
    converged = torch.tensor([s is Status.CONVERGED for s in result.status], device=problem.device)
    point = polished_saddle(problem, options, result.x.detach(), result.u.detach(), result.v.detach(),
                            None if params is None else params.detach(), converged)
    x, u, v, lam, game = point["x"], point["u"], point["v"], point["lam"], point["game"]
    reasons = excluded_members(result, game, problem.m_u)
    kept = torch.ones(problem.batch_size, dtype=torch.bool, device=problem.device)
    kept[list(reasons)] = False
    if reasons and on_unconverged == "detach":
        warnings.warn("differentiable: detached " + "; ".join(f"member {b} ({r})" for b, r in reasons.items()),
                      stacklevel=3)

    G = kkt_residual(problem, options, problem.x0, x[:, 1:], u, v, lam, params)
    dx, du, dv = _ImplicitStep.apply(game, problem.m_u, kept, *G)
    x_out = torch.cat([problem.x0.unsqueeze(1), x[:, 1:] + dx], dim=1)
    u_out, v_out = u + du, v + dv
    policy = discrete_backward(problem, Trajectory(x_out, u_out, v_out), params, options)
    cost = lagrangian(problem, options, problem.x0, x[:, 1:], u, v, lam, params)

    m_u = problem.m_u
    outputs = dict(x=x_out, u=u_out, v=v_out, cost=cost, l_u=policy.l[..., :m_u], K_u=policy.K[..., :m_u, :],
                   l_v=policy.l[..., m_u:], K_v=policy.K[..., m_u:, :])
    for name, tensor in outputs.items():
        if reasons and on_unconverged == "detach":
            mask = kept.reshape(-1, *[1] * (tensor.ndim - 1))
            tensor = torch.where(mask, tensor, getattr(result, name).detach())
        elif reasons:
            tensor = _Refused.apply(reasons, tensor)
        outputs[name] = tensor
    detached = sorted(reasons) if on_unconverged == "detach" else []
    stats = {**result.stats, "detached": detached, "kkt_residual": point["residual"].tolist()}
    return dataclasses.replace(result, **outputs, stats=stats)


def saddle_value(problem: Problem, result: SolveResult, options: SolverOptions) -> Tensor:
    """J (B,) at ``result``'s saddle point, whose gradient in the problem's parameters (and x0)
    is the envelope theorem's partial derivative: no sensitivity solve, one autograd pass.
    Only for members that converged (the others' gradient is not the value's)."""
    require_differentiable(problem, options, "raise")
    params = problem.params
    x, u, v = (t.detach() for t in (result.x, result.u, result.v))
    with torch.no_grad():
        lam = expansion_along(problem, options, x, u, v, None if params is None else params.detach())[0]
    return lagrangian(problem, options, problem.x0, x[:, 1:], u, v, lam, params)
