"""The RK4 (or Euler) step of `QuadrotorDynamics` and its Jacobians, for a batch of knots in one numba kernel.

A receding-horizon step linearises the step map at every knot of its horizon. Built from
torch operations, the rate and the closed-form F_x of `quadrotor_jacobians` at each of RK4's
four stages, chained through the stages, are some 600 small tensor operations per step: at
B = 1 (100 knots of 16 states) their per-call overhead, not their arithmetic, takes about
5 ms of a 10 ms step. Here each knot is one pass of scalar loops: the rate and F_x of
eq. (44) at a stage, and the chain rule dk_i = F_x(x_i) (I + c_i dt dk_{i-1}) + [0, G, G_v]
through the stages, with F_x's zero entries skipped (about 60 of its 256 are not zero).

``rate_offset`` (16,) per knot is a constant added to the rate, a disturbance estimate
carried on the velocity rows (`torch_gtddp.mpc.task.RateDisturbance`): it moves the stages,
and so the Jacobians, but is not differentiated.

The tests compare the kernel with torch.func's Jacobians of the torch step to 1e-10.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from torch_gtddp.core.numba_jit import JIT, compilation, serial_and_parallel

if TYPE_CHECKING:  # models/quadrotor.py imports this module where its linearized_step is first called
    from torch_gtddp.models.quadrotor import QuadrotorDynamics

STATE_DIM = 16
# From this many knots the kernel runs over them in parallel (where the caller has threads):
# a B = 1 horizon of 100 knots takes about 0.3 ms serially, little more than a pool's wake-up.
PARALLEL_KNOTS = 1024
BLOCK = 64  # knots per block of the kernel's (parallel) loop
# The stages of the explicit Runge-Kutta maps the kernel knows (torch_gtddp.core.derivatives' _STAGES).
NODES = {"euler": np.array([0.0]), "rk4": np.array([0.0, 0.5, 0.5, 1.0])}
WEIGHTS = {"euler": np.array([1.0]), "rk4": np.array([1.0, 2.0, 2.0, 1.0]) / 6.0}


@njit(**JIT)
def _rate_and_jacobian(x, s, offset, knot, scalars, mixer, G, k, F, wrench):
    """k (16,) = f(x) + G s + offset[knot] and F (16, 16) = df/dx at x (16,); s (4,) is u + v.

    scalars: (mass, gravity, I_x, I_y, I_z, motor_gain, hover speed); mixer (4, 4): w^2 ->
    (thrust, moments); G (16, 4); wrench (4,) scratch. F must come in zero where this does not
    write (every call writes the same entries).
    """
    mass, gravity, I_x, I_y, I_z = scalars[0], scalars[1], scalars[2], scalars[3], scalars[4]
    k_m, w_h = scalars[5], scalars[6]
    phi, theta, psi = x[3], x[4], x[5]
    p, q, r = x[9], x[10], x[11]
    c_phi, s_phi = np.cos(phi), np.sin(phi)
    c_th, s_th = np.cos(theta), np.sin(theta)
    c_psi, s_psi = np.cos(psi), np.sin(psi)

    # Euler-angle rates, models/quadrotor.py's euler_rates, and their derivatives.
    roll = c_th * p + s_th * r
    yaw = (c_th * r - s_th * p) / c_phi
    pitch = q - s_phi * yaw
    yaw_phi, yaw_th = yaw * s_phi / c_phi, (-s_th * r - c_th * p) / c_phi
    yaw_p, yaw_r = -s_th / c_phi, c_th / c_phi
    F[3, 4], F[3, 9], F[3, 11] = -s_th * p + c_th * r, c_th, s_th
    F[4, 3], F[4, 4] = -c_phi * yaw - s_phi * yaw_phi, -s_phi * yaw_th
    F[4, 9], F[4, 10], F[4, 11] = -s_phi * yaw_p, 1.0, -s_phi * yaw_r
    F[5, 3], F[5, 4], F[5, 9], F[5, 11] = yaw_phi, yaw_th, yaw_p, yaw_r

    # The rotors' wrench A w^2 and its derivative 2 A_ij w_j.
    for i in range(4):
        wrench[i] = 0.0
        for j in range(4):
            wrench[i] += mixer[i, j] * x[12 + j] * x[12 + j]
    thrust = wrench[0]

    # r_ddot = z_B T / m - g e3, z_B the third column of Rz(psi) Rx(phi) Ry(theta).
    z0 = c_psi * s_th + c_th * s_phi * s_psi
    z1 = s_psi * s_th - c_psi * c_th * s_phi
    z2 = c_phi * c_th
    a = thrust / mass
    F[6, 3], F[6, 4], F[6, 5] = a * c_th * c_phi * s_psi, a * (c_psi * c_th - s_th * s_phi * s_psi), \
        a * (-s_psi * s_th + c_th * s_phi * c_psi)
    F[7, 3], F[7, 4], F[7, 5] = -a * c_psi * c_th * c_phi, a * (s_psi * c_th + c_psi * s_th * s_phi), \
        a * (c_psi * s_th + s_psi * c_th * s_phi)
    F[8, 3], F[8, 4] = -a * s_phi * c_th, -a * c_phi * s_th

    # omega_dot = (M - omega x I omega) / I.
    inertia = (I_x, I_y, I_z)
    gyro = ((I_z - I_y) * q * r, (I_x - I_z) * r * p, (I_y - I_x) * p * q)
    F[9, 10], F[9, 11] = -(I_z - I_y) * r / I_x, -(I_z - I_y) * q / I_x
    F[10, 9], F[10, 11] = -(I_x - I_z) * r / I_y, -(I_x - I_z) * p / I_y
    F[11, 9], F[11, 10] = -(I_y - I_x) * q / I_z, -(I_y - I_x) * p / I_z
    for j in range(4):
        w2 = 2.0 * x[12 + j]
        F[6, 12 + j] = z0 * mixer[0, j] * w2 / mass
        F[7, 12 + j] = z1 * mixer[0, j] * w2 / mass
        F[8, 12 + j] = z2 * mixer[0, j] * w2 / mass
        for i in range(3):
            F[9 + i, 12 + j] = mixer[1 + i, j] * w2 / inertia[i]
        F[12 + j, 12 + j] = -k_m
    for i in range(3):
        F[i, 6 + i] = 1.0

    for i in range(3):
        k[i] = x[6 + i]
    k[3], k[4], k[5] = roll, pitch, yaw
    k[6], k[7], k[8] = z0 * a, z1 * a, z2 * a - gravity
    for i in range(3):
        k[9 + i] = (wrench[1 + i] - gyro[i]) / inertia[i]
    for j in range(4):
        k[12 + j] = k_m * (w_h - x[12 + j])
    for i in range(STATE_DIM):
        acc = offset[knot, i]
        for j in range(4):
            acc += G[i, j] * s[j]
        k[i] += acc


@njit(**JIT)
def start_chain_row(a, G, new_dk, v_in_input):
    """new_dk[a] (n + 4 + m_v,) = [0, G[a], G[a] (``v_in_input``: v adds to u) or 0]: a row of
    d k_i / d(x, u, v)'s direct input columns, before F's part (`add_chain_row`)."""
    n = G.shape[0]
    for c in range(n):
        new_dk[a, c] = 0.0
    for c in range(4):
        new_dk[a, n + c] = G[a, c]
    for c in range(new_dk.shape[1] - n - 4):
        new_dk[a, n + 4 + c] = G[a, c] if v_in_input else 0.0


@njit(**JIT)
def add_chain_row(F, a, h, dk, new_dk, first):
    """new_dk[a] += F[a] (I + h dk) over F's nonzeros in row a (the identity's part alone at the
    ``first`` stage): a row of the chain rule through the stages, F (n, n), dk and new_dk (n, nz)."""
    for b in range(F.shape[1]):
        f = F[a, b]
        if f != 0.0:
            new_dk[a, b] += f
            if not first:
                for c in range(new_dk.shape[1]):
                    new_dk[a, c] += f * h * dk[b, c]


@njit(**JIT)
def _linearize_knot(j, x, s, offset, scalars, mixer, G, dt, nodes, weights, work, x_next, A, B_u, B_v):
    """Knot j of `_linearize_knots`' arrays, s = u_j + v_j (4,). ``work``: the scratch of `_scratch`.
    The arrays go in whole with the index, not as views x[j]: a view counts a reference to its
    parent, and threads counting on one parent's counter wait on each other."""
    k, x_i, slope, F, dk, new_dk, total, wrench = work
    n, m_v = x.shape[1], B_v.shape[2]
    nz = n + 4 + m_v
    slope[:] = 0.0
    total[:, :nz] = 0.0
    for stage in range(nodes.shape[0]):
        h = nodes[stage] * dt
        for i in range(n):
            x_i[i] = x[j, i] + h * k[i] if stage > 0 else x[j, i]
        _rate_and_jacobian(x_i, s, offset, j, scalars, mixer, G, k, F, wrench)
        # dk_i = F (I + h dk_{i-1}) + [0, G, G_v]: the identity's part and then F's nonzeros.
        for a in range(n):
            start_chain_row(a, G, new_dk, True)
            add_chain_row(F, a, h, dk, new_dk, stage == 0)
        w = weights[stage]
        for a in range(n):
            slope[a] += w * k[a]
            for c in range(nz):
                total[a, c] += w * new_dk[a, c]
        dk, new_dk = new_dk, dk
    for a in range(n):
        x_next[j, a] = x[j, a] + dt * slope[a]
        for c in range(n):
            A[j, a, c] = dt * total[a, c] + (1.0 if a == c else 0.0)
        for c in range(4):
            B_u[j, a, c] = dt * total[a, n + c]
        for c in range(m_v):
            B_v[j, a, c] = dt * total[a, n + 4 + c]


@njit(**JIT)
def _scratch(n, nz):
    """k, x_i, slope (n,); F (n, n), zeroed once (every stage writes the same entries); dk,
    new_dk, total (n, nz); the wrench (4,)."""
    return (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros((n, n)), np.zeros((n, nz)), np.zeros((n, nz)),
            np.zeros((n, nz)), np.zeros(4))


def _linearize_knots(x, u, v, offset, scalars, mixer, G, dt, nodes, weights, x_next, A, B_u, B_v):
    """For each knot j of x (M, 16), u (M, 4), v (M, m_v), offset (M, 16): the step's value
    x_next[j] (16,) and its Jacobians A[j] (16, 16), B_u[j] (16, 4), B_v[j] (16, m_v), written
    into the given arrays. ``nodes``, ``weights``: the explicit stages (c_i, b_i). The knots go
    in blocks of `BLOCK`, each with its own scratch (allocated once per block, not per knot)."""
    M, n = x.shape
    m_v = v.shape[1]
    for block in prange((M + BLOCK - 1) // BLOCK):
        work = _scratch(n, n + 4 + m_v)
        s = np.zeros(4)
        for j in range(block * BLOCK, min(M, (block + 1) * BLOCK)):
            for i in range(4):
                s[i] = u[j, i] + (v[j, i] if i < m_v else 0.0)
            _linearize_knot(j, x, s, offset, scalars, mixer, G, dt, nodes, weights, work, x_next, A, B_u, B_v)


_SERIAL, _PARALLEL = serial_and_parallel(_linearize_knots)


def linearized_step(model: QuadrotorDynamics, x: Tensor, u: Tensor, v: Tensor, t: Tensor | None = None, *,
                    integrator: str, dt: float, rate_offset: Tensor | None = None) -> tuple[Tensor, ...] | None:
    """The ``integrator`` ("rk4" or "euler") step of length ``dt`` of ``model`` from the knots
    x (M, 16) under u (M, 4), v (M, m_v), with ``rate_offset`` (M, 16) added to the rate (none:
    zero): x_next (M, 16), A (M, 16, 16), B_u (M, 16, 4), B_v (M, 16, m_v).

    None where the torch path must run instead: a graph or a torch.func transform is to follow
    the result, the tensors are not on the CPU, the step is another, or ``model`` is a subclass
    that may change the dynamics. ``t`` is unused (time-invariant).
    """
    from torch_gtddp.models.quadrotor import QuadrotorDynamics

    tensors = (x, u, v) if rate_offset is None else (x, u, v, rate_offset)
    if (type(model).drift is not QuadrotorDynamics.drift or type(model).forward is not QuadrotorDynamics.forward
            or v.shape[-1] > 4 or not kernel_takes(tensors, integrator)):
        return None
    M = x.shape[0]
    offset = torch.zeros_like(x) if rate_offset is None else rate_offset.expand_as(x)
    arrays = [_array(a, x.dtype) for a in (x, u.expand(M, 4), v.expand(M, v.shape[-1]), offset)]
    return as_tensors(linearize_knots(*arrays, *kernel_constants(model), dt, integrator))


def kernel_takes(tensors: tuple[Tensor, ...], integrator: str) -> bool:
    """Whether a kernel may stand in for the torch step: a step it knows, knots (M, n) first among
    ``tensors``, float32 or float64 on the CPU, and no graph or torch.func transform to follow."""
    x = tensors[0]
    return (integrator in NODES and x.ndim == 2 and x.dtype in (torch.float32, torch.float64)
            and not any(a.device.type != "cpu" or a.requires_grad or torch._C._functorch.is_functorch_wrapped_tensor(a)
                        for a in tensors))


def kernel_constants(model: QuadrotorDynamics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_rate_and_jacobian``'s constants of ``model``: the scalars (7,), the mixer (4, 4) and G (16, 4),
    float64, built at the first call and kept on the model (its parameters are fixed at construction)."""
    constants = getattr(model, "_kernel_constants", None)
    if constants is None:
        p = model.params
        scalars = np.array([p.mass, p.gravity, p.inertia_xx, p.inertia_yy, p.inertia_zz, p.motor_gain,
                            p.hover_motor_speed])
        constants = (scalars, np.array(model._mixer), np.array(model._constant_values["input_matrix"]))
        model._kernel_constants = constants
    return constants


def _array(a: Tensor, dtype: torch.dtype) -> np.ndarray:
    return np.ascontiguousarray(a.detach().to(dtype).numpy())


def linearize_knots(x, u, v, offset, scalars, mixer, G, dt, integrator):
    """numpy arrays x (M, 16), u (M, 4), v (M, m_v), offset (M, 16) -> x_next (M, 16),
    A (M, 16, 16), B_u (M, 16, 4), B_v (M, 16, m_v) of the ``integrator`` step of length dt.
    A, B_u and B_v are side by side in one (M, 16, 20 + m_v) array
    (`torch_gtddp.core.derivatives.joined_columns` takes it back without a copy)."""
    M, dtype = x.shape[0], x.dtype
    jacobian = np.empty((M, STATE_DIM, STATE_DIM + 4 + v.shape[1]), dtype)
    out = (np.empty((M, STATE_DIM), dtype), *_column_blocks(jacobian, (STATE_DIM, 4, v.shape[1])))
    kernel = compilation(_SERIAL, _PARALLEL, M >= PARALLEL_KNOTS)
    kernel(x, u, v, offset, scalars, mixer, G, float(dt), NODES[integrator], WEIGHTS[integrator], *out)
    return out



def _column_blocks(array: np.ndarray, widths: tuple[int, ...]) -> list[np.ndarray]:
    """The views of ``array`` (..., sum(widths)) on consecutive column blocks of these widths."""
    starts = np.cumsum((0, *widths))
    return [array[..., a:b] for a, b in zip(starts[:-1], starts[1:])]


def as_tensors(out: tuple[np.ndarray, ...]) -> tuple[Tensor, ...]:
    """(x_next, A, B_u, B_v) of a step kernel as tensors, the three blocks kept views of their one
    joined array (`torch_gtddp.core.derivatives.joined_columns` then joins them without a copy)."""
    x_next, *blocks = out
    joined = torch.from_numpy(blocks[0].base)
    widths = [b.shape[-1] for b in blocks]
    return (torch.from_numpy(x_next), *joined.split(widths, dim=-1))

