"""Vectorised evaluation and derivatives of per-sample user functions (the one home of vmap).

Every function here takes batch-first tensors: ``x`` (B, N, n), ``u`` (B, N, m_u),
``v`` (B, N, m_v), knot times ``t`` (N,) and optional per-member ``params`` (B, P), and
evaluates the user's per-sample function at all B x N points in one vmapped call.

Known derivatives: a dynamics object with a method ``jacobians(x, u, v, t[, p])`` and a
cost with a method ``expansion(x, u, v, t[, p])`` (terminal: ``expansion(x[, p])``) supply
their own, batched over leading dims, and torch.func is then not used for them (the
contracts are in `dynamics_jacobians`, `cost_expansion` and `terminal_expansion`). Any other
function is differentiated by torch.func, the default.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor
from torch.func import grad_and_value, jacfwd, jacrev, vjp, vmap


def supplied(fn: Callable, name: str) -> Callable | None:
    """``fn``'s own derivative method ``name`` ("jacobians" or "expansion"), or None."""
    method = getattr(fn, name, None)
    return method if callable(method) else None


def _with_params(args: tuple, params: Tensor | None) -> tuple:
    return args if params is None else (*args, params)


def _as(dtype: torch.dtype, *tensors: Tensor) -> tuple[Tensor, ...]:
    # torch 2.13's autodiff can promote a 0-d float32 tensor combined with a Python float
    # (e.g. ``x[0] - 0.1``) to float64 derivatives; keep them in the problem's dtype.
    return tuple(t.to(dtype) for t in tensors)


def evaluate_over_members(
    fn: Callable, *args: Tensor, params: Tensor | None = None, batched: bool = False
) -> Tensor:
    """Evaluate per-sample ``fn`` along the leading (B,) dim of every argument.

    ``batched``: ``fn`` broadcasts over the leading dim already (`Problem.batched`), and is
    called once without vmap. Returns ``fn``'s per-sample output stacked to (B, ...).
    """
    if batched:
        return fn(*_with_params(args, params))
    return vmap(fn)(*_with_params(args, params))


def over_members(fn: Callable, params: Tensor | None = None, batched: bool = False) -> Callable:
    """Batch a per-sample ``fn(x, u, v, t[, p])`` over members, with one shared time.

    The returned function maps ``x`` (B, n), ``u`` (B, m_u), ``v`` (B, m_v), ``t`` () to
    (B, ...); it is what the forward rollouts call at each knot. ``batched`` says that
    ``fn`` broadcasts over leading dims already, so no vmap is needed.
    """
    if batched:
        return fn if params is None else (lambda x, u, v, t: fn(x, u, v, t, params))
    if params is None:
        step = vmap(fn, in_dims=(0, 0, 0, None))
    else:
        over_p = vmap(fn, in_dims=(0, 0, 0, None, 0))

        def step(x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> Tensor:
            return over_p(x, u, v, t, params)

    # A rollout vmaps its whole chunk of knots once with these, not every knot (`chunk_over_members`).
    step.per_member = (fn, params)
    return step


def chunk_over_members(chunk: Callable, step: Callable, in_dims: tuple) -> Callable:
    """``chunk`` (`forward.rollout_chunk` or `forward.policy_chunk`) as it runs with the batched ``step``.

    Where ``step`` is `over_members`' vmap of a per-sample function (it carries
    ``per_member`` = (fn, params)), the whole chunk is vmapped over the members instead, in one
    call with ``fn`` inside: entering vmap costs about 0.15 ms of Python, which a vmap at every
    knot paid N times a rollout; the values are the same. ``in_dims``: the member dim (0 or
    None) of each of the chunk's arguments after ``step`` and x (B, n).
    """
    per_member = getattr(step, "per_member", None)
    if per_member is None:
        return chunk
    fn, params = per_member

    def member(x: Tensor, p: Tensor | None, *args):
        def member_step(x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> Tensor:
            return fn(x, u, v, t) if p is None else fn(x, u, v, t, p)

        return chunk(member_step, x, *args)

    over_members = vmap(member, in_dims=(0, None if params is None else 0, *in_dims))
    return lambda _step, x, *args: over_members(x, params, *args)


def flatten_knots(x: Tensor, u: Tensor, v: Tensor, t: Tensor, params: Tensor | None) -> tuple:
    """(B, N, .) tensors to (B*N, .), with t (N,) and params (B, P) expanded to match."""
    B, N = x.shape[:2]
    flat = (
        x.reshape(B * N, -1),
        u.reshape(B * N, -1),
        v.reshape(B * N, -1),
        t.expand(B, N).reshape(B * N),
    )
    if params is not None:
        flat = (*flat, params[:, None].expand(B, N, -1).reshape(B * N, -1))
    return flat


def evaluate_at_knots(
    fn: Callable, x: Tensor, u: Tensor, v: Tensor, t: Tensor, params: Tensor | None = None, batched: bool = False
) -> Tensor:
    """``fn(x_k, u_k, v_k, t_k[, p])`` at every member and knot: (B, N, ...).

    ``batched``: ``fn`` broadcasts over leading dims (`Problem.batched`); with a ``time_invariant``
    attribute that is True (t ignored) it is then called once on all the points, not vmapped.
    """
    B, N = x.shape[:2]
    flat = flatten_knots(x, u, v, t, params)
    if batched and getattr(fn, "time_invariant", False):
        out = fn(*flat[:3], t[0], *flat[4:])
    else:
        out = vmap(fn)(*flat)
    return out.reshape(B, N, *out.shape[1:])


def dynamics_jacobians(
    fn: Callable, x: Tensor, u: Tensor, v: Tensor, t: Tensor, params: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Jacobians of a per-sample map ``fn(x, u, v, t[, p]) -> (n,)`` at every knot.

    Used for the continuous dynamics F (giving F_x, F_u, F_v of eq. 8) and for the discrete
    step map (giving A, B_u, B_v of eq. 25).

    If ``fn`` has a method ``jacobians(x, u, v, t[, p])`` taking x (M, n), u (M, m_u),
    v (M, m_v), t (M,), p (M, P) and returning (M, n, n), (M, n, m_u), (M, n, m_v), it is
    called once on all B*N points instead of torch.func (`supplied`).

    Returns:
        (B, N, n, n), (B, N, n, m_u), (B, N, n, m_v).
    """
    B, N = x.shape[:2]
    own = supplied(fn, "jacobians")
    if own is not None:
        jac = own(*flatten_knots(x, u, v, t, params))
        return _as(x.dtype, *(j.reshape(B, N, *j.shape[1:]) for j in jac))
    # Reverse mode, although F is square-ish: torch 2.13's forward-mode AD runs Python
    # decompositions and measured 2-3x slower here (pendulum and quadrotor, benchmarks/).
    jac = vmap(jacrev(fn, argnums=(0, 1, 2)))(*flatten_knots(x, u, v, t, params))
    return _as(x.dtype, *(j.reshape(B, N, *j.shape[1:]) for j in jac))


# Stage nodes c_i (stage i starts from x + c_i dt k_{i-1}, at t + c_i dt) and weights of the
# explicit step maps in `torch_gtddp.discrete.discretization`, for the chain rule below.
_STAGES = {"euler": ((0.0,), (1.0,)), "rk4": ((0.0, 0.5, 0.5, 1.0), (1 / 6, 1 / 3, 1 / 3, 1 / 6))}


def step_jacobians(
    dynamics: Callable, integrator: str, dt: float, *, with_value: bool = False, batched: bool = False
) -> Callable | None:
    """The batched ``jacobians`` of the step map ``integrator`` ("euler" or "rk4") of
    ``dynamics``, from the dynamics' own `jacobians` by the chain rule through the stages;
    None when ``dynamics`` supplies none (torch.func then differentiates the step map).

    The returned function maps x (M, n), u (M, m_u), v (M, m_v), t (M,)[, p (M, P)] to
    A (M, n, n), B_u (M, n, m_u), B_v (M, n, m_v) of x_{k+1} = step(x_k, u_k, v_k, t_k);
    with ``with_value`` to (x_{k+1} (M, n), A, B_u, B_v): the stages the chain rule needs
    are most of the step's own (a multiple-shooting nominal's defects come with them).
    Dynamics with a ``linearized_step(x, u, v, t, *p, integrator=, dt=)`` that returns
    (x_{k+1}, A, B_u, B_v) have the whole chain computed by it instead, where it does not
    return None (`QuadrotorDynamics`' numba kernel).
    ``batched``: ``dynamics`` broadcasts over leading dims (`Problem.batched`); with a
    ``time_invariant`` attribute that is True (t ignored) the stage values of all the knots
    are then one direct call instead of a vmapped one.
    """
    own = supplied(dynamics, "jacobians")
    if own is None:
        return None
    nodes, weights = _STAGES[integrator]
    rate = dynamics if batched and getattr(dynamics, "time_invariant", False) else vmap(dynamics)
    whole_step = supplied(dynamics, "linearized_step")

    def jacobians(x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> tuple[Tensor, ...]:
        if whole_step is not None:  # the model's own kernel for the whole chain, where it applies
            done = whole_step(x, u, v, t, *p, integrator=integrator, dt=dt)
            if done is not None:
                return done if with_value else done[1:]
        # With every knot of a batch at once the tensors are large (B N n n): each stage is one
        # fused product d k_i = F_x,i (I + c_i dt d k_{i-1}) = F_x,i + c_i dt F_x,i d k_{i-1}
        # and the sum is accumulated in place, where separate sums and scalings were each a
        # pass over memory (a B = 100 receding-horizon step spent most of its time in them).
        total = k = dk = slope = None
        for i, (c, w) in enumerate(zip(nodes, weights)):
            # x_i = x + c_i dt k_{i-1} and its derivative in (x, u, v); k_i = F(x_i, u, v).
            x_i = x if i == 0 else x + (c * dt) * k
            F_x, F_u, F_v = own(x_i, u, v, t + c * dt, *p)
            if i == 0:
                dk = (F_x, F_u, F_v)
            else:
                h = c * dt
                dk = (_fused_chain(F_x, dk[0], h), F_u + h * (F_x @ dk[1]), F_v + h * (F_x @ dk[2]))
            if total is None:
                total = tuple((w * d).contiguous() for d in dk)
            else:
                for a, d in zip(total, dk):
                    a.add_(d, alpha=w)
            if i + 1 < len(nodes) or with_value:  # stage values: between rk4's stages, and for the step's value
                k = rate(x_i, u, v, t + c * dt, *p)
                slope = w * k if slope is None else slope + w * k
        A = total[0].mul_(dt)
        A.diagonal(dim1=-2, dim2=-1).add_(1.0)
        jac = (A, total[1].mul_(dt), total[2].mul_(dt))
        return (x + dt * slope, *jac) if with_value else jac

    return jacobians


def step_curvature(
    fn: Callable, x: Tensor, u: Tensor, v: Tensor, t: Tensor, params: Tensor | None = None
) -> Tensor:
    """Second derivatives of a per-sample step map ``fn(x, u, v, t[, p]) -> (n,)`` at every knot, in
    the stacked z = [x, u, v]: (B, N, n, nz, nz), nz = n+m_u+m_v, by torch.func (forward over reverse).

    They are the dynamics' second-order terms of DDP, V_x' f_zz, which the paper's expansion
    (a first-order one of the dynamics) leaves out (`SolverOptions.second_order`).
    """
    B, N, n = x.shape
    m_u = u.shape[-1]

    def stacked(z: Tensor, *rest: Tensor) -> Tensor:
        return fn(z[:n], z[n : n + m_u], z[n + m_u :], *rest)

    flat = flatten_knots(x, u, v, t, params)
    z = torch.cat(flat[:3], dim=-1)
    hess = vmap(jacfwd(jacrev(stacked)))(z, *flat[3:])
    nz = z.shape[-1]
    return hess.reshape(B, N, n, nz, nz).to(x.dtype)


def joined_columns(blocks: tuple[Tensor, ...]) -> Tensor:
    """``torch.cat(blocks, dim=-1)``, as a view without the copy where the blocks already lie side
    by side in one contiguous tensor (the step kernels write A, B_u and B_v so: at B = 100 the
    copy of the horizon's [A, B_u, B_v] was a tenth of a receding-horizon step)."""
    blocks = tuple(blocks)
    first = blocks[0]
    lead, total = tuple(first.shape[:-1]), sum(b.shape[-1] for b in blocks)
    stride = [1]
    for size in reversed((*lead, total)[1:]):
        stride.insert(0, stride[0] * size)
    offset = first.storage_offset()
    for b in blocks:
        if b.shape[-1] == 0:
            continue
        if (tuple(b.shape[:-1]) != lead or list(b.stride()) != stride or b.storage_offset() != offset
                or b.untyped_storage().data_ptr() != first.untyped_storage().data_ptr()):
            return torch.cat(blocks, dim=-1)
        offset += b.shape[-1]
    return first.as_strided((*lead, total), stride, first.storage_offset())


def _fused_chain(F_x: Tensor, dk: Tensor, h: float) -> Tensor:
    """F_x (I + h dk) = F_x + h F_x dk for (..., n, n) stacks, as one fused batched product."""
    if F_x.ndim == 3:
        return torch.baddbmm(F_x, F_x, dk, alpha=h)
    return F_x + h * (F_x @ dk)


def cost_expansion(
    fn: Callable, x: Tensor, u: Tensor, v: Tensor, t: Tensor, params: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Value, gradient and Hessian of a per-sample ``L(x, u, v, t[, p]) -> ()`` at every knot.

    Derivatives are taken with respect to the stacked ``z = [x, u, v]`` so that every cross
    block (L_xu, L_xv, L_uv) comes out of one call.

    If ``fn`` has a method ``expansion(x, u, v, t[, p])`` taking x (M, n), u (M, m_u),
    v (M, m_v), t (M,), p (M, P) and returning the value (M,), the gradient (M, nz) and the
    Hessian, (M, nz, nz) or a constant (nz, nz), nz = n+m_u+m_v, it is used instead of
    torch.func; a constant Hessian is broadcast to every knot as a view, not copied.

    Returns:
        value (B, N), gradient (B, N, n+m_u+m_v), Hessian (B, N, n+m_u+m_v, n+m_u+m_v).
    """
    B, N, n = x.shape
    m_u = u.shape[-1]
    own = supplied(fn, "expansion")
    if own is not None:
        value, grad, hess = own(*flatten_knots(x, u, v, t, params))
        nz = grad.shape[-1]
        hess = hess.expand(B, N, nz, nz) if hess.ndim == 2 else hess.reshape(B, N, nz, nz)
        return _as(x.dtype, value.reshape(B, N), grad.reshape(B, N, nz), hess)

    def stacked(z: Tensor, *rest: Tensor) -> Tensor:
        return fn(z[:n], z[n : n + m_u], z[n + m_u :], *rest)

    def gradient(z: Tensor, *rest: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        g, value = grad_and_value(stacked)(z, *rest)
        return g, (g, value)

    flat = flatten_knots(x, u, v, t, params)
    z = torch.cat(flat[:3], dim=-1)
    hess, (grad, value) = vmap(jacrev(gradient, has_aux=True))(z, *flat[3:])
    nz = z.shape[-1]
    return _as(x.dtype, value.reshape(B, N), grad.reshape(B, N, nz), hess.reshape(B, N, nz, nz))


def terminal_expansion(
    fn: Callable, x: Tensor, params: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Value, gradient and Hessian of ``phi(x[, p]) -> ()`` for each member.

    Args:
        x: final states (B, n).

    If ``fn`` has a method ``expansion(x[, p])`` taking x (B, n), p (B, P) and returning
    (B,), (B, n) and (B, n, n) or a constant (n, n), it is used instead of torch.func.

    Returns:
        (B,), (B, n), (B, n, n).
    """
    own = supplied(fn, "expansion")
    if own is not None:
        value, grad, hess = own(*_with_params((x,), params))
        return _as(x.dtype, value, grad, hess.expand(x.shape[0], *hess.shape[-2:]) if hess.ndim == 2 else hess)

    def gradient(x_: Tensor, *rest: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        g, value = grad_and_value(fn)(x_, *rest)
        return g, (g, value)

    hess, (grad, value) = vmap(jacrev(gradient, has_aux=True))(*_with_params((x,), params))
    return _as(x.dtype, value, grad, hess)


def member_jacobian(fn: Callable[[Tensor], Tensor], y: Tensor) -> tuple[Tensor, Tensor]:
    """fn(y) (B, E) and d fn(y)_b / d y_b (B, E, D) of a batched ``fn`` (B, D) -> (B, E) whose
    members are independent.

    Output row b depends on input row b only, so one reverse pass from e_i in every member
    at once gives row i of all B blocks: E passes, vmapped, whatever B. (Reverse mode: some
    of torch's forward-mode rules run as Python decompositions, several times slower.)
    """
    out, pullback = vjp(fn, y)
    E = out.shape[-1]
    basis = torch.eye(E, dtype=out.dtype, device=out.device)[:, None, :].expand(E, *out.shape)
    rows = vmap(lambda cotangent: pullback(cotangent)[0])(basis)  # (E, B, D)
    return out, rows.transpose(0, 1)
