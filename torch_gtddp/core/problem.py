"""The min-max trajectory optimisation problem: dynamics, costs, horizon and a batch of starts."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_definite, require_finite, require_int, require_positive

# Only to validate the functions at construction: call them once, and L's curvature at t = 0.
from torch_gtddp.core.derivatives import cost_expansion, evaluate_over_members

# Per-sample signatures; when `Problem.params` is given, each function takes the member's
# parameter vector p (P,) as one more, last, argument.
Dynamics = Callable[..., Tensor]  # F(x (n,), u (m_u,), v (m_v,), t ()) -> dx/dt (n,)
RunningCost = Callable[..., Tensor]  # L(x, u, v, t) -> () ; integrand, the stage cost is L*dt
TerminalCost = Callable[..., Tensor]  # phi(x (n,)) -> ()


@dataclass(frozen=True, eq=False)
class Problem:
    """A batch of B two-player zero-sum problems sharing dynamics, costs and horizon.

    The controller ``u`` minimises and the disturbance ``v`` maximises
    ``J = phi(x(t_f)) + int_0^t_f L(x, u, v, t) dt`` subject to ``dx/dt = F(x, u, v, t)``
    (paper eqs. 1-2). ``m_v = 0`` removes the maximiser: the solver is then standard DDP.

    Users write per-sample functions (or nn.Modules called per sample); the solver
    vectorises them with ``torch.func.vmap``. The batch differs in ``x0``, in the initial
    controls and, optionally, in ``params`` (B, P): then every user function receives the
    member's ``p`` (P,) as its last argument, e.g. ``F(x, u, v, t, p)``, ``phi(x, p)``.

    Attributes:
        dynamics: ``F(x, u, v, t[, p]) -> (n,)``.
        running_cost: ``L(x, u, v, t[, p]) -> ()``, the integrand of the cost.
        terminal_cost: ``phi(x[, p]) -> ()``.
        n, m_u, m_v: state, minimiser and maximiser sizes.
        t_f: final time; the horizon is ``[0, t_f]``.
        dt: knot spacing; ``t_f`` must be a whole multiple of it (N = t_f / dt knots).
        x0: initial states (B, n); a single (n,) state is taken as B = 1. Its dtype and
            device are the problem's.
        u_init: initial minimiser controls (B, N, m_u); zeros by default.
        v_init: initial maximiser controls (B, N, m_v); zeros by default.
        params: optional per-member parameters (B, P).
        batched: True if the functions also accept leading batch dims (``x`` (B, n), ``u``
            (B, m_u), ``v`` (B, m_v), a shared scalar ``t``, ``p`` (B, P)) and broadcast over
            them, as the models in ``torch_gtddp.models`` do: rollouts and the terminal cost
            then call them directly instead of through vmap, which is faster. Derivatives
            always vmap.
        u_bounds: optional box (lo, hi) of the minimiser's controls, lo <= u <= hi; each a
            number, a shared (m_u,) or a per-member (B, m_u) tensor, with -inf / +inf for
            an unbounded side. Stored as two (B, m_u) tensors. Initial controls outside
            are clipped into it, with a warning.
        v_bounds: the same for the maximiser (its disturbance budget), (m_v,) or (B, m_v).
    """

    dynamics: Dynamics
    running_cost: RunningCost
    terminal_cost: TerminalCost
    n: int
    m_u: int
    m_v: int
    t_f: float
    dt: float
    x0: Tensor
    u_init: Tensor | None = None
    v_init: Tensor | None = None
    params: Tensor | None = None
    batched: bool = False
    u_bounds: tuple | None = None
    v_bounds: tuple | None = None
    num_steps: int = field(init=False)
    _times: Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("n", "m_u", "m_v"):
            require_int(name, getattr(self, name), 0 if name == "m_v" else 1)
        require_positive("dt", self.dt)
        require_positive("t_f", self.t_f)
        steps = self.t_f / self.dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ValueError(
                f"t_f: expected a whole multiple of dt={self.dt!r}, got t_f={self.t_f!r} "
                f"(t_f / dt = {steps!r})"
            )
        object.__setattr__(self, "num_steps", int(round(steps)))
        self._check_x0()
        # Built once: the solver asks for the knot times several times an iteration.
        times = torch.arange(self.num_steps + 1, dtype=self.dtype, device=self.device) * self.dt
        object.__setattr__(self, "_times", times)
        self._check_controls()
        self._check_bounds()
        self._check_params()
        self._check_functions()

    @property
    def batch_size(self) -> int:
        return self.x0.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.x0.dtype

    @property
    def device(self) -> torch.device:
        return self.x0.device

    @property
    def times(self) -> Tensor:
        """Knot times t_0..t_N, (N+1,); shared, not to be written to."""
        return self._times

    def _check_x0(self) -> None:
        x0 = self.x0
        if not isinstance(x0, Tensor):
            raise ValueError(f"x0: expected a torch.Tensor of shape (B, {self.n}), got {type(x0).__name__}")
        if x0.ndim == 1:
            x0 = x0.unsqueeze(0)
        if x0.ndim != 2 or x0.shape[1] != self.n or x0.shape[0] == 0:
            raise ValueError(f"x0: expected shape (B, {self.n}) with B >= 1, got {tuple(self.x0.shape)}")
        if not x0.is_floating_point():
            raise ValueError(f"x0: expected a floating-point tensor, got dtype {x0.dtype}")
        require_finite("x0", x0)
        object.__setattr__(self, "x0", x0)

    def _check_controls(self) -> None:
        B, N = self.batch_size, self.num_steps
        for name, m in (("u_init", self.m_u), ("v_init", self.m_v)):
            value = getattr(self, name)
            if value is None:
                value = torch.zeros(B, N, m, dtype=self.dtype, device=self.device)
            elif not isinstance(value, Tensor) or tuple(value.shape) != (B, N, m):
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"{name}: expected shape (B, N, {m}) = ({B}, {N}, {m}), got {got}")
            elif not torch.isfinite(value).all():
                raise ValueError(f"{name}: expected finite values, got NaN or inf")
            object.__setattr__(self, name, value.to(dtype=self.dtype, device=self.device))

    def control_bounds(self) -> tuple[Tensor, Tensor] | None:
        """Both players' boxes stacked, rows [u, v]: (lower, upper), each (B, m_u + m_v), with
        +-inf for a player without bounds; None if neither player is bounded."""
        if self.u_bounds is None and self.v_bounds is None:
            return None
        B, factory = self.batch_size, dict(dtype=self.dtype, device=self.device)
        sides = []
        for side, sign in ((0, -1.0), (1, 1.0)):
            parts = []
            for box, m in ((self.u_bounds, self.m_u), (self.v_bounds, self.m_v)):
                parts.append(torch.full((B, m), sign * float("inf"), **factory) if box is None else box[side])
            sides.append(torch.cat(parts, dim=-1))
        return sides[0], sides[1]

    def _check_bounds(self) -> None:
        """Bring u_bounds / v_bounds to two (B, m) tensors each, and clip the initial controls."""
        B, factory = self.batch_size, dict(dtype=self.dtype, device=self.device)
        for name, m, init in (("u_bounds", self.m_u, "u_init"), ("v_bounds", self.m_v, "v_init")):
            box = getattr(self, name)
            if box is None:
                continue
            if not isinstance(box, (tuple, list)) or len(box) != 2:
                raise ValueError(f"{name}: expected a pair (lo, hi), got {box!r}")
            sides = []
            for side_name, side in zip(("lo", "hi"), box):
                try:
                    value = torch.as_tensor(side, **factory)
                except (TypeError, ValueError, RuntimeError) as error:
                    raise ValueError(f"{name}: {side_name} is not a number or tensor: {error}") from error
                if value.ndim > 2 or (value.ndim >= 1 and value.shape[-1] != m) or (
                    value.ndim == 2 and value.shape[0] != B
                ):
                    raise ValueError(
                        f"{name}: expected {side_name} as a number, (m,) = ({m},) or (B, m) = ({B}, {m}), "
                        f"got shape {tuple(value.shape)}"
                    )
                if torch.isnan(value).any():
                    raise ValueError(f"{name}: {side_name} contains NaN")
                sides.append(value.expand(B, m).clone())
            lo, hi = sides
            if (lo == float("inf")).any() or (hi == -float("inf")).any():
                raise ValueError(f"{name}: expected lo < +inf and hi > -inf, got lo={lo.tolist()}, hi={hi.tolist()}")
            if (lo > hi).any():
                b, i = (int(j) for j in (lo > hi).nonzero()[0])
                raise ValueError(
                    f"{name}: expected lo <= hi, got lo = {float(lo[b, i])!r} > hi = {float(hi[b, i])!r} "
                    f"for member {b}, component {i}"
                )
            object.__setattr__(self, name, (lo, hi))
            controls = getattr(self, init)
            clipped = torch.minimum(torch.maximum(controls, lo[:, None]), hi[:, None])
            if not torch.equal(clipped, controls):
                members = (clipped != controls).flatten(1).any(1).nonzero().flatten().tolist()
                warnings.warn(
                    f"{init}: members {members} start outside {name}; their initial controls were clipped into it",
                    stacklevel=4,
                )
                object.__setattr__(self, init, clipped)

    def _check_params(self) -> None:
        p = self.params
        if p is None:
            return
        if not isinstance(p, Tensor) or p.ndim != 2 or p.shape[0] != self.batch_size:
            got = tuple(p.shape) if isinstance(p, Tensor) else type(p).__name__
            raise ValueError(f"params: expected shape (B, P) with B = {self.batch_size}, got {got}")
        if not p.is_floating_point():
            raise ValueError(f"params: expected a floating-point tensor, got dtype {p.dtype}")
        require_finite("params", p)
        object.__setattr__(self, "params", p.to(dtype=self.dtype, device=self.device))

    def _check_functions(self) -> None:
        """Call each user function once per member at t = 0 to check shapes and L's curvature."""
        x, u, v = self.x0, self.u_init[:, 0], self.v_init[:, 0]
        t = torch.zeros(self.batch_size, dtype=self.dtype, device=self.device)
        for name, fn, args, shape in (
            ("dynamics", self.dynamics, (x, u, v, t), (self.n,)),
            ("running_cost", self.running_cost, (x, u, v, t), ()),
            ("terminal_cost", self.terminal_cost, (x,), ()),
        ):
            try:
                out = evaluate_over_members(fn, *args, params=self.params)
            except Exception as error:  # a user function that fails is bad input, say which
                raise ValueError(f"{name}: calling it on x0 and the initial controls failed: {error}") from error
            if tuple(out.shape[1:]) != shape:
                raise ValueError(
                    f"{name}: expected a per-sample output of shape {shape}, got {tuple(out.shape[1:])}"
                )
            if self.batched:  # the rollouts and the cost call them on the whole batch
                shared = (x,) if name == "terminal_cost" else (x, u, v, t[0])
                direct = fn(*shared, *(() if self.params is None else (self.params,)))
                if tuple(direct.shape) != tuple(out.shape) or not torch.allclose(direct, out, equal_nan=True):
                    raise ValueError(
                        f"batched: the {name} called on the whole batch disagree with their "
                        "per-sample values; pass batched=False"
                    )
        _, _, hess = cost_expansion(
            self.running_cost, x[:, None], u[:, None], v[:, None], t[:1], params=self.params
        )
        n, m_u = self.n, self.m_u
        require_definite("running_cost", "L_uu", "positive", hess[:, :, n : n + m_u, n : n + m_u], t[:1])
        if self.m_v:
            require_definite("running_cost", "L_vv", "negative", hess[:, :, n + m_u :, n + m_u :], t[:1])

