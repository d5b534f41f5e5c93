"""Newton steps on the stationarity conditions: the saddle polished to rounding, then differentiated.

`solve` stops on its cost and control tests with the controls still some 1e-5 from the
stationary point (the pendulum: a step of 1.7e-5 left, a KKT residual of 3e-8), and the
implicit gradient is that of the exact saddle: differentiating the solver's point would be
off by as much. A step here is second-order DDP: the exact Lagrangian curvature (the
dynamics' second derivatives included, `lagrangian.stage_curvature`) in the Riccati sweep,
the nonlinear rollout under its feedback. It converges quadratically, so two or three steps
reach rounding; a member keeps a step only where its residual falls.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torch_gtddp.core.derivatives import over_members
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.differentiable.adjoint import AdjointGame, factorize, feedforward
from torch_gtddp.differentiable.lagrangian import expansion_along, kkt_residual
from torch_gtddp.discrete.method import step_map


def residual_size(G_x: Tensor, G_c: Tensor) -> Tensor:
    """The largest stationarity residual of each member, (B,)."""
    return torch.cat([G_x.flatten(1), G_c.flatten(1)], dim=1).abs().amax(dim=1)


def _point(problem: Problem, options: SolverOptions, x: Tensor, u: Tensor, v: Tensor, params: Tensor | None):
    """Everything the sensitivities and the next Newton step need at (x, u, v)."""
    lam, F, M, _, P_N = expansion_along(problem, options, x, u, v, params)
    G_x, G_u, G_v, _ = kkt_residual(problem, options, x[:, 0], x[:, 1:], u, v, lam, params, graph=False)
    G_c = torch.cat([G_u, G_v], dim=-1)
    return dict(x=x, u=u, v=v, lam=lam, game=factorize(F, M, P_N), G_x=G_x, G_c=G_c,
                residual=residual_size(G_x, G_c))


def _newton_rollout(problem: Problem, options: SolverOptions, point: dict, params: Tensor | None):
    """The nonlinear rollout under the second-order step c = c* + l + K (x - x*)."""
    game: AdjointGame = point["game"]
    l = feedforward(game, -point["G_x"], -point["G_c"])
    step = over_members(step_map(problem, options), params, problem.batched)
    x_old, c_old = point["x"], torch.cat([point["u"], point["v"]], dim=-1)
    m_u, times = problem.m_u, problem.times
    states, controls = [x_old[:, 0]], []
    for k in range(problem.num_steps):
        c = c_old[:, k] + l[:, k] + (game.K[:, k] @ (states[-1] - x_old[:, k]).unsqueeze(-1)).squeeze(-1)
        controls.append(c)
        states.append(step(states[-1], c[:, :m_u], c[:, m_u:], times[k]))
    c = torch.stack(controls, dim=1)
    return torch.stack(states, dim=1), c[..., :m_u], c[..., m_u:]


def _choose(keep_new: Tensor, new, old):
    """Per member, ``new`` where ``keep_new`` (B,) else ``old``, through dicts and dataclasses."""
    if isinstance(new, Tensor):
        return torch.where(keep_new.reshape(-1, *[1] * (new.ndim - 1)), new, old)
    if isinstance(new, dict):
        return {key: _choose(keep_new, new[key], old[key]) for key in new}
    return type(new)(**{name: _choose(keep_new, getattr(new, name), getattr(old, name))
                        for name in new.__dataclass_fields__})


def polished_saddle(
    problem: Problem, options: SolverOptions, x: Tensor, u: Tensor, v: Tensor, params: Tensor | None,
    active: Tensor, steps: int = 3,
) -> dict:
    """Up to ``steps`` second-order Newton steps from (x, u, v) for the ``active`` (B,) members.

    Returns the point (x, u, v, lam), its `AdjointGame` (``game``), its residuals G_x, G_c
    and ``residual`` (B,), each member at the best of its steps.
    """
    with torch.no_grad():
        point = _point(problem, options, x, u, v, params)
        # Rounding's floor of the residual: a sum of terms the size of the costates.
        floor = 100 * torch.finfo(x.dtype).eps * (1 + point["lam"].abs().flatten(1).amax(dim=1))
        for _ in range(steps):
            pending = active & (point["residual"] > floor)
            if not bool(pending.any()):
                break
            trial = _point(problem, options, *_newton_rollout(problem, options, point, params), params)
            better = pending & torch.isfinite(trial["residual"]) & (trial["residual"] < point["residual"])
            if not bool(better.any()):
                break
            point = _choose(better, trial, point)
    return point
