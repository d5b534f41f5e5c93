"""The discrete method's rollouts in one numba kernel, for dynamics that supply their rate as compiled code.

The policy rollout of the forward pass and the open-loop rollout both run through it. A
rollout is sequential in the knots: in PyTorch each knot is some 15 small tensor operations
(the feedback law, the rate, the step), about 8 ms for the pendulum's 100 knots at B = 1, most of
a solve's iteration. Dynamics may supply ``rate_kernel()``, returning ``(rate, constants)``:
``rate`` a numba ``cfunc`` of `RATE_SIGNATURE` (decorate it with `rate_kernel`), writing
dx/dt (n,) of one sample at (x (n,), u (m_u,), v (m_v,), t, constants (P,)) into its last
argument, and ``constants`` a float64 array of the model's parameters. The kernel then runs
every member's knots: c_k = c_bar_k + gamma l_k + K_k (x_k - x_bar_k), clamped into the box
where there is one, then Euler's or RK4's step, in the order of operations of
`torch_gtddp.discrete.forward.policy_knot` and `torch_gtddp.discrete.discretization`.

The rate goes in as a first-class function of a fixed signature, so one compilation (cached on
disk) serves every model that supplies one.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import cfunc, prange, types
from torch import Tensor

from torch_gtddp.core.numba_jit import compilation, serial_and_parallel

RATE_SIGNATURE = types.void(types.float64[::1], types.float64[::1], types.float64[::1], types.float64,
                            types.float64[::1], types.float64[::1])
INTEGRATORS = {"euler": 0, "rk4": 1}
BLOCK = 64  # members per block of the kernel's (parallel) loop
PARALLEL_MEMBERS = 256  # from this many members the kernel runs over them in parallel (where there are threads)


def rate_kernel(fn):
    """``fn(x, u, v, t, constants, out)`` compiled as the rate a rollout kernel calls (`RATE_SIGNATURE`)."""
    return cfunc(RATE_SIGNATURE, cache=True, error_model="numpy")(fn)


def _policy_rollout(rate, constants, rk4, dt, x0, x_bar, feedforward, K, feedback, lower, upper, bounded, times,
                    m_u, xs, cs):
    """xs (B, N+1, n) and cs (B, N, m) of the policy c_k = feedforward_k + K_k (x_k - x_bar_k) (without
    the feedback term unless ``feedback``; clamped into [lower, upper] (B, m) where ``bounded``) from
    x0 (B, n), knot by knot."""
    B, N, m = feedforward.shape
    n = x0.shape[1]
    for block in prange((B + BLOCK - 1) // BLOCK):
        # The state and RK4's stages as rows of one array: as six separate allocations the RK4
        # rollout ran 1.6x slower in some processes than in others (12 against 20 ms for the
        # pendulum at B = 1024), by where the allocator put them.
        work = np.empty((6, n))
        x, stage, k1, k2, k3, k4 = work[0], work[1], work[2], work[3], work[4], work[5]
        u, v = np.empty(m_u), np.empty(m - m_u)
        for b in range(block * BLOCK, min(B, (block + 1) * BLOCK)):
            for i in range(n):
                x[i] = x0[b, i]
                xs[b, 0, i] = x[i]
            for j in range(N):
                for i in range(m):
                    c = feedforward[b, j, i]
                    if feedback:
                        acc = 0.0
                        for l in range(n):
                            acc += K[b, j, i, l] * (x[l] - x_bar[b, j, l])
                        c += acc
                    if bounded:
                        c = min(max(c, lower[b, i]), upper[b, i])
                    cs[b, j, i] = c
                    if i < m_u:
                        u[i] = c
                    else:
                        v[i - m_u] = c
                # Euler's or RK4's step of length dt, written out here: as a call to another
                # compiled function, with the rate and seven arrays for arguments, it cost about
                # 100 ns a knot, three quarters of the pendulum's rollout (inline="always" did not
                # remove it).
                t = times[j]
                rate(x, u, v, t, constants, k1)
                if not rk4:
                    for i in range(n):
                        x[i] = x[i] + dt * k1[i]
                else:
                    half = 0.5 * dt
                    for i in range(n):
                        stage[i] = x[i] + half * k1[i]
                    rate(stage, u, v, t + half, constants, k2)
                    for i in range(n):
                        stage[i] = x[i] + half * k2[i]
                    rate(stage, u, v, t + half, constants, k3)
                    for i in range(n):
                        stage[i] = x[i] + dt * k3[i]
                    rate(stage, u, v, t + dt, constants, k4)
                    sixth = dt / 6.0
                    for i in range(n):
                        x[i] = x[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
                for i in range(n):
                    xs[b, j + 1, i] = x[i]


_SERIAL, _PARALLEL = serial_and_parallel(_policy_rollout)


def kernel_rate(dynamics, integrator: str, *tensors: Tensor) -> tuple | None:
    """``dynamics``' (rate, constants) where a rollout kernel may stand in for the torch rollout:
    dynamics with a ``rate_kernel()``, a step the kernel knows, and ``tensors`` float64 on the
    CPU with no graph or torch.func transform to follow them; None otherwise (and where the
    dynamics' ``rate_kernel()`` gives None)."""
    supplier = getattr(dynamics, "rate_kernel", None)
    if (not callable(supplier) or integrator not in INTEGRATORS
            or any(t.dtype != torch.float64 or t.device.type != "cpu" or t.requires_grad
                   or torch._C._functorch.is_functorch_wrapped_tensor(t) for t in tensors)):
        return None
    return supplier()


def policy_rollout(rate: tuple, integrator: str, dt: float, x0: Tensor, x_bar: Tensor, feedforward: Tensor,
                   K: Tensor | None, times: Tensor, m_u: int, bounds: tuple[Tensor, Tensor] | None
                   ) -> tuple[Tensor, Tensor]:
    """The states (B, N+1, n) and controls (B, N, m) of c_k = feedforward_k + K_k (x_k - x_bar_k)
    from x0 (B, n): x_bar (B, >= N, n) (unread for K None), feedforward (B, N, m), K (B, N, m, n) or None (open loop),
    times (>= N,), bounds (lower, upper) each (B, m) or None; ``rate`` from `kernel_rate`."""
    B, N, m = feedforward.shape
    n = x0.shape[-1]
    x_bar = x0.new_zeros(B, N, n) if K is None else x_bar[:, :N]
    arrays = [np.ascontiguousarray(a.detach().numpy()) for a in (x0, x_bar, feedforward)]
    gains = np.zeros((B, N, m, n)) if K is None else np.ascontiguousarray(K.detach().numpy())
    lower, upper = (np.zeros((B, m)), np.zeros((B, m))) if bounds is None else \
        (np.ascontiguousarray(bounds[0].expand(B, m).numpy()), np.ascontiguousarray(bounds[1].expand(B, m).numpy()))
    xs, cs = np.empty((B, N + 1, n)), np.empty((B, N, m))
    kernel = compilation(_SERIAL, _PARALLEL, B >= PARALLEL_MEMBERS)
    kernel(rate[0], rate[1], INTEGRATORS[integrator] == 1, float(dt), *arrays, gains, K is not None, lower, upper,
           bounds is not None,
           np.ascontiguousarray(times[:N].numpy()), m_u, xs, cs)
    return torch.from_numpy(xs), torch.from_numpy(cs)
