"""The real-time iteration's two recursions as numba kernels: the backward pass and the linear forward pass.

They are the twins of `torch_gtddp.discrete.backward.knot_step` (with the multiple-shooting
defects, Remark 2 and the state-space damping) and of the linearised rollout, for problems
without control bounds, on the CPU. A receding-horizon step at B = 1 runs 100 knots of
16 x 24 matrices one after another; in eager PyTorch each of a knot's dozen small products
and solves is an overhead-bound kernel call of tens of microseconds, so the recursion alone
takes tens of milliseconds. Compiled to machine code with every small product written as
loops, a knot takes microseconds. ``cache=True`` keeps the machine code on disk (beside
this file, or under numba's user cache where that is not writable), so the compile of
about 15 s is paid once per installation and dtype, not per flight.

Members are independent: the outer loop runs over them (in parallel threads when numba
has more than one), each with its own arithmetic, so a member's result does not depend on
the others or on the batch size. The tests compare both kernels with the PyTorch path
(`torch_gtddp.mpc.rti`) to 1e-10.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from torch_gtddp.core.numba_jit import JIT, compilation, serial_and_parallel
from torch_gtddp.core.trajectory import Policy
from torch_gtddp.mpc.threads import PARALLEL_FROM  # below it the serial compilation runs


@njit(**JIT)
def _cholesky_ok(M: np.ndarray, start: int, k: int, sign: float, shift: float, L: np.ndarray) -> bool:
    """Whether the symmetric block sign * M[start:start+k, start:start+k] - shift I is positive
    definite (its Cholesky factor exists); L (>= k, >= k) is the factor's scratch (allocated once
    per member). The block is read in place: a view of it and a negated copy per knot were a fifth
    of a 2-state game's knot."""
    for j in range(k):
        s = sign * M[start + j, start + j] - shift
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if not s > 0.0:  # NaN fails too
            return False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, k):
            s = sign * M[start + i, start + j]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            L[i, j] = s / L[j, j]
    return True


@njit(**JIT)
def _clamp_below(M: np.ndarray, floor: float) -> float:
    """Raise the eigenvalues of the symmetric M (k, k) below ``floor`` to it, in place; returns the
    smallest eigenvalue before (Remark 2, as `torch_gtddp.core.regularization.clamp_eigenvalues_below`).
    A non-finite M is left as it is (NaN returned): its member is reported non-finite."""
    k = M.shape[0]
    for i in range(k):
        for j in range(k):
            if not np.isfinite(M[i, j]):
                return np.nan
    if k == 1:  # the eigendecomposition's own value, without LAPACK's call (a scalar player's block)
        smallest = M[0, 0]
        M[0, 0] = max(smallest, floor)
        return smallest
    values, vectors = np.linalg.eigh(M)
    for i in range(k):
        for j in range(k):
            s = 0.0
            for p in range(k):
                s += vectors[i, p] * max(values[p], floor) * vectors[j, p]
            M[i, j] = s
    return values[0]


@njit(**JIT)
def _solve_in_place(H: np.ndarray, R: np.ndarray) -> None:
    """R <- H^-1 R for H (m, m), R (m, r), by LU with partial pivoting; H is overwritten.
    A singular H gives non-finite values, which the caller reports, rather than an exception."""
    m, r = H.shape[0], R.shape[1]
    for j in range(m):
        pivot = j
        for i in range(j + 1, m):
            if abs(H[i, j]) > abs(H[pivot, j]):
                pivot = i
        if pivot != j:
            for c in range(m):
                H[j, c], H[pivot, c] = H[pivot, c], H[j, c]
            for c in range(r):
                R[j, c], R[pivot, c] = R[pivot, c], R[j, c]
        for i in range(j + 1, m):
            factor = H[i, j] / H[j, j]
            for c in range(j, m):
                H[i, c] -= factor * H[j, c]
            for c in range(r):
                R[i, c] -= factor * R[j, c]
    for j in range(m - 1, -1, -1):
        for c in range(r):
            s = R[j, c]
            for p in range(j + 1, m):
                s -= H[j, p] * R[p, c]
            R[j, c] = s / H[j, j]


@njit(**JIT)
def _member_backward(F, d, g, H, V_x, V_xx, mu_u, mu_v, m_u, xi_u, xi_v, T, second, l, K, flags):
    """The backward pass of one member, from V at t_N to the policy at every knot.

    F (N, n, n+m), d (N, n), g (N, n+m), H (N, n+m, n+m), V_x (n,), V_xx (n, n) (both
    overwritten, ending at t_0); with ``second``, T (N, n, n+m, n+m) the step map's second
    derivatives, whose terms V_x' T enter Theta (unread otherwise). Writes l (N, m), K (N, m, n)
    and flags (5,): the knots
    where Remark 2 clamped Theta_uu, Theta_vv, where Theta_vv was not negative definite, the
    expected change sum dV, and 1 if every value is finite.
    """
    N, n, nz = F.shape
    m = nz - n
    dtype = F.dtype
    VF = np.empty((n, nz), dtype=dtype)
    Theta = np.empty((nz, nz), dtype=dtype)
    theta = np.empty(nz, dtype=dtype)
    w = np.empty(n, dtype=dtype)
    H_cc = np.empty((m, m), dtype=dtype)
    rhs = np.empty((m, n + 1), dtype=dtype)
    V_new = np.empty((n, n), dtype=dtype)
    factor = np.zeros((m, m), dtype=dtype)
    neg = np.empty((m - m_u, m - m_u), dtype=dtype)
    expected = 0.0
    for k in range(N - 1, -1, -1):
        # V at t_{k+1} read at the defect's end: x_{k+1} = f(x_k, c_k) - d_k's gap closed.
        for i in range(n):
            s = V_x[i]
            for j in range(n):
                s += V_xx[i, j] * d[k, j]
            w[i] = s
        # The products with the contiguous index innermost, so that they vectorise.
        VF[:, :] = 0.0
        for i in range(n):
            for j in range(n):
                a = V_xx[i, j]
                for c in range(nz):
                    VF[i, c] += a * F[k, j, c]
        for a in range(nz):  # (27a-j): Theta = L_zz dt + F' V_xx F, theta = L_z dt + F' w
            theta[a] = g[k, a]
            for b in range(nz):
                Theta[a, b] = H[k, a, b]
        for j in range(n):
            wj = w[j]
            for a in range(nz):
                fa = F[k, j, a]
                theta[a] += fa * wj
                for b in range(nz):
                    Theta[a, b] += fa * VF[j, b]
        if second:  # DDP's second-order terms of the dynamics, at V_x of the knot's end
            for j in range(n):
                wj = w[j]
                for a in range(nz):
                    for b in range(nz):
                        Theta[a, b] += wj * T[k, j, a, b]
        if mu_u != 0.0 or mu_v != 0.0:  # state-space damping, as knot_step's: +-mu B_c' F on each player's rows
            for i in range(m):
                mu = mu_u if i < m_u else -mu_v
                if mu == 0.0:
                    continue
                for c in range(nz):
                    if c >= n and (i < m_u) != (c - n < m_u):
                        continue  # the cross block Theta_uv is left alone
                    s = 0.0
                    for j in range(n):
                        s += F[k, j, n + i] * F[k, j, c]
                    Theta[n + i, c] += mu * s
                    if c < n:
                        Theta[c, n + i] = Theta[n + i, c]
        for i in range(m):
            for j in range(m):
                H_cc[i, j] = Theta[n + i, n + j]
        # Remark 2: clamp only where the block is not already definite beyond xi (same values).
        if not _cholesky_ok(H_cc, 0, m_u, 1.0, xi_u, factor):
            block = H_cc[:m_u, :m_u].copy()
            if _clamp_below(block, xi_u) < xi_u:
                flags[0] += 1.0
            H_cc[:m_u, :m_u] = block
        if m > m_u and not _cholesky_ok(H_cc, m_u, m - m_u, -1.0, xi_v, factor):
            for i in range(m - m_u):
                for j in range(m - m_u):
                    neg[i, j] = -H_cc[m_u + i, m_u + j]
            smallest = _clamp_below(neg, xi_v)
            if smallest < xi_v:
                flags[1] += 1.0
            if smallest <= 0.0:
                flags[2] += 1.0
            H_cc[m_u:, m_u:] = -neg
        for i in range(m):  # (29)-(33): H_cc [l, K] = -[g_c, H_cx]
            rhs[i, 0] = -theta[n + i]
            for j in range(n):
                rhs[i, 1 + j] = -Theta[n + i, j]
        _solve_in_place(H_cc, rhs)
        dV = 0.0
        for i in range(m):
            l[k, i] = rhs[i, 0]
            dV += rhs[i, 0] * theta[n + i]
            for j in range(n):
                K[k, i, j] = rhs[i, 1 + j]
        expected += 0.5 * dV
        for i in range(n):  # (34)-(36), collapsed as in value_expansion
            s = theta[i]
            for p in range(m):
                s += Theta[n + p, i] * l[k, p]
            V_x[i] = s
            for j in range(n):
                V_new[i, j] = Theta[i, j]
            for p in range(m):
                a = Theta[n + p, i]
                for j in range(n):
                    V_new[i, j] += a * K[k, p, j]
        for i in range(n):
            for j in range(n):
                V_xx[i, j] = 0.5 * (V_new[i, j] + V_new[j, i])
    flags[3] = expected
    finite = True
    for k in range(N):
        for i in range(m):
            finite = finite and np.isfinite(l[k, i])
            for j in range(n):
                finite = finite and np.isfinite(K[k, i, j])
    for i in range(n):
        finite = finite and np.isfinite(V_x[i])
        for j in range(n):
            finite = finite and np.isfinite(V_xx[i, j])
    flags[4] = 1.0 if finite else 0.0


def _backward_members(F, d, g, H, V_x, V_xx, mu_u, mu_v, m_u, xi_u, xi_v, T, second, run):
    """The backward pass of the members ``run`` (B,) bool, in parallel over members.

    F (B, N, n, n+m), d (B, N, n), g (B, N, n+m), H (B, N, n+m, n+m), V_x (B, n),
    V_xx (B, n, n), mu_u, mu_v (B,), T (B, N, n, n+m, n+m) where ``second`` (else any
    (B, 1, 1, 1, 1)). Returns l (B, N, m), K (B, N, m, n) and the flags (B, 5) of
    `_member_backward`; members not run get zeros.
    """
    B, N, n, nz = F.shape
    m = nz - n
    l = np.zeros((B, N, m), dtype=F.dtype)
    K = np.zeros((B, N, m, n), dtype=F.dtype)
    flags = np.zeros((B, 5), dtype=F.dtype)
    for b in prange(B):
        if run[b]:
            _member_backward(F[b], d[b], g[b], H[b], V_x[b].copy(), V_xx[b].copy(), mu_u[b], mu_v[b], m_u, xi_u,
                             xi_v, T[b], second, l[b], K[b], flags[b])
    return l, K, flags


def _linear_forward_members(F, d, l, K, dx0, gamma):
    """dx_{k+1} = A_k dx_k + B_k dc_k + d_k under dc_k = gamma l_k + K_k dx_k, from dx_0 = ``dx0``.

    F (B, N, n, n+m), d (B, N, n), l (B, N, m), K (B, N, m, n), dx0 (B, n). Returns
    dx (B, N+1, n) and dc (B, N, m).
    """
    B, N, n, nz = F.shape
    m = nz - n
    dx = np.zeros((B, N + 1, n), dtype=F.dtype)
    dc = np.zeros((B, N, m), dtype=F.dtype)
    for b in prange(B):
        for i in range(n):
            dx[b, 0, i] = dx0[b, i]
        for k in range(N):
            for i in range(m):
                s = gamma * l[b, k, i]
                for j in range(n):
                    s += K[b, k, i, j] * dx[b, k, j]
                dc[b, k, i] = s
            for i in range(n):
                s = d[b, k, i]
                for j in range(n):
                    s += F[b, k, i, j] * dx[b, k, j]
                for j in range(m):
                    s += F[b, k, i, n + j] * dc[b, k, j]
                dx[b, k + 1, i] = s
    return dx, dc


_SERIAL, _PARALLEL = zip(serial_and_parallel(_backward_members), serial_and_parallel(_linear_forward_members))


def _compiled(members: int) -> tuple:
    """The serial compilations for small batches; the parallel ones from `PARALLEL_FROM` members."""
    return compilation(_SERIAL, _PARALLEL, members >= PARALLEL_FROM)


def backward_pass(F, d, g, H, V_x, V_xx, mu_u, mu_v, m_u, xi_u, xi_v, run, curvature=None):
    """The backward pass of the members ``run`` (B,) bool, with the second-order terms of
    ``curvature`` (B, N, n, n+m, n+m) where given (see `_backward_members`)."""
    second = curvature is not None
    T = curvature if second else np.zeros((F.shape[0], 1, 1, 1, 1), dtype=F.dtype)
    return _compiled(F.shape[0])[0](F, d, g, H, V_x, V_xx, mu_u, mu_v, m_u, xi_u, xi_v, T, second, run)


def linear_forward(F, d, l, K, dx0, gamma):
    """The linearised step of every member (see `_linear_forward_members`)."""
    return _compiled(F.shape[0])[1](F, d, l, K, dx0, gamma)


def backward_policy(F: Tensor, defects: Tensor, cost_grad: Tensor, cost_hess: Tensor, V_x: Tensor, V_xx: Tensor,
                    m_u: int, xi_u: float, xi_v: float, damping: tuple[Tensor, Tensor] | None,
                    curvature: Tensor | None = None) -> Policy:
    """The backward pass of every member as a `Policy`, from CPU tensors: F (B, N, n, n+m),
    defects (B, N, n), cost_grad (B, N, n+m), cost_hess (B, N, n+m, n+m), V_x (B, n),
    V_xx (B, n, n), ``damping`` (mu_u, mu_v) (B,) or None, ``curvature`` (B, N, n, n+m, n+m)
    the step map's second derivatives or None (see `_backward_members`)."""
    B = F.shape[0]
    zeros = torch.zeros(B, dtype=F.dtype)
    mu_u, mu_v = (zeros, zeros) if damping is None else (d.to(F.dtype).cpu() for d in damping)
    arrays = (as_numpy(a) for a in (F, defects, cost_grad, cost_hess, V_x, V_xx, mu_u, mu_v))
    l, K, flags = backward_pass(*arrays, m_u, xi_u, xi_v, np.ones(B, dtype=bool),
                                None if curvature is None else as_numpy(curvature))
    flags = torch.from_numpy(flags)
    counts = flags[:, :3].round().long()
    return Policy(torch.from_numpy(l), torch.from_numpy(K), flags[:, 3], counts[:, 0], counts[:, 1], counts[:, 2],
                  flags[:, 4] > 0, stats={})


def as_numpy(t: Tensor) -> np.ndarray:
    """``t`` as the numpy array the kernels take (a view where it can be)."""
    return t.detach().cpu().numpy()
