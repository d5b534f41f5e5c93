"""The RK4 (or Euler) step of `LearnedQuadrotorDynamics` and its Jacobians, for a batch of knots in one numba kernel.

The learned model is the analytic quadrotor plus learned accelerations on the velocity and
body-rate rows (training/model.py). In PyTorch its step's Jacobians are the closed-form
F_x, F_u of `training.model_jacobians` at each of RK4's four stages and the rate between
them, some 150 small tensor operations a stage: at B = 1 (100 knots) about 20 ms a
receding-horizon step, against 0.8 ms for the analytic model's kernel. Here each knot is one
pass of scalar loops: at each stage the analytic rate and F_x (models/quadrotor_step.py), the
body-frame features and their Jacobian by (x, u_in, wind), the network by a reverse pass over
its layers (6 outputs, so the 6 x F Jacobian is cheaper backwards than forwards), the linear
head, and the chain rule through the stages with the learned rows dense.

Where the maximiser's v goes (``V_MODES``): added to the input that reaches the vehicle
(the control channel), added to the wind the features see (the wind channel), or nowhere
(DDP, m_v = 0). ``rate_offset`` (M, 16) is a rate added to every stage, not differentiated
(a disturbance estimate, `torch_gtddp.mpc.task.RateDisturbance`).

The tests compare the kernel with torch.func's Jacobians of the torch step to 1e-10.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor, nn

from torch_gtddp.core.numba_jit import JIT, compilation, serial_and_parallel
from torch_gtddp.models.quadrotor_step import (
    BLOCK,
    NODES,
    PARALLEL_KNOTS,
    WEIGHTS,
    _column_blocks,
    _rate_and_jacobian,
    add_chain_row,
    as_tensors,
    kernel_constants,
    kernel_takes,
    start_chain_row,
)
from torch_gtddp.training.features import SMOOTH_SPEED

if TYPE_CHECKING:
    from torch_gtddp.training.model import LearnedQuadrotorDynamics

INPUTS = 16 + 4 + 3  # what the learned rows depend on: x, the input reaching the vehicle, the wind
FEATURES = 17 + 30  # the basic features and the aero products (training/features.py)
V_MODES = {"input": 0, "wind": 1, "none": 2}
ACTIVATIONS = {nn.SiLU: 0, nn.Tanh: 1, nn.Softplus: 2}
_SOFTPLUS_THRESHOLD = 20.0  # nn.Softplus' default: the identity above it


@njit(**JIT)
def _rotation(x, R, dR):
    """R (3, 3) = Rz(psi) Rx(phi) Ry(theta) of the state's angles (phi, theta, psi) = x[3:6] and dR (3, 3, 3), the angle
    last (`models.quadrotor.rotation_matrix`, `training.model_jacobians.rotation_derivatives`)."""
    cf, sf, ct, st, cp, sp = np.cos(x[3]), np.sin(x[3]), np.cos(x[4]), np.sin(x[4]), np.cos(x[5]), np.sin(x[5])
    R[0, 0], R[0, 1], R[0, 2] = cp * ct - sf * sp * st, -cf * sp, cp * st + ct * sf * sp
    R[1, 0], R[1, 1], R[1, 2] = ct * sp + cp * sf * st, cf * cp, sp * st - cp * ct * sf
    R[2, 0], R[2, 1], R[2, 2] = -cf * st, sf, cf * ct
    dR[0, 0, 0], dR[0, 0, 1], dR[0, 0, 2] = -cf * sp * st, -cp * st - sf * sp * ct, -sp * ct - sf * cp * st
    dR[0, 1, 0], dR[0, 1, 1], dR[0, 1, 2] = sf * sp, 0.0, -cf * cp
    dR[0, 2, 0], dR[0, 2, 1], dR[0, 2, 2] = ct * cf * sp, cp * ct - st * sf * sp, -sp * st + ct * sf * cp
    dR[1, 0, 0], dR[1, 0, 1], dR[1, 0, 2] = cp * cf * st, -st * sp + cp * sf * ct, ct * cp - sp * sf * st
    dR[1, 1, 0], dR[1, 1, 1], dR[1, 1, 2] = -sf * cp, 0.0, -cf * sp
    dR[1, 2, 0], dR[1, 2, 1], dR[1, 2, 2] = -cp * ct * cf, sp * ct + cp * st * sf, cp * st + sp * ct * sf
    dR[2, 0, 0], dR[2, 0, 1], dR[2, 0, 2] = sf * st, -cf * ct, 0.0
    dR[2, 1, 0], dR[2, 1, 1], dR[2, 1, 2] = cf, 0.0, 0.0
    dR[2, 2, 0], dR[2, 2, 1], dR[2, 2, 2] = -sf * ct, -cf * st, 0.0


@njit(**JIT)
def _features(x, s, wind, R, air, f):
    """All 47 features f (47,) of `training.features` at (x, u_in = s, wind): the 17 basic ones,
    then the 30 aero products; air (3,) gets the world airspeed v - wind."""
    for i in range(3):
        air[i] = x[6 + i] - wind[i]
    for j in range(3):
        f[j] = R[0, j] * air[0] + R[1, j] * air[1] + R[2, j] * air[2]
        f[3 + j] = R[2, j]
        f[6 + j] = x[9 + j]
    for i in range(4):
        f[9 + i] = x[12 + i]
        f[13 + i] = s[i]
    for i in range(4):
        for a in range(3):
            f[17 + 3 * i + a] = f[9 + i] * f[a]
            f[35 + 3 * i + a] = f[9 + i] * f[6 + a]
    norm = np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2] + SMOOTH_SPEED * SMOOTH_SPEED)
    for a in range(3):
        f[29 + a] = norm * f[a]
    f[32], f[33], f[34] = f[0] * f[0], f[1] * f[1], f[0] * f[1]
    return norm


@njit(**JIT)
def _feature_pullback(G, f, norm, R, dR, air, Gf, J_out):
    """J_out (6, 23) = G (6, 47) d f / d(x, u_in, wind): a gradient over the 47 features taken back
    through the aero products to the 17 basic ones (Gf (6, 17)) and then to the inputs, whose
    derivatives are few (the airspeed's by the angles, velocity and wind; the gravity's by the
    angles; the rest one each)."""
    for r in range(6):
        for c in range(17):
            Gf[r, c] = G[r, c]
        for i in range(4):
            for a in range(3):  # w_i a_a and w_i omega_a
                g, h = G[r, 17 + 3 * i + a], G[r, 35 + 3 * i + a]
                Gf[r, 9 + i] += g * f[a] + h * f[6 + a]
                Gf[r, a] += g * f[9 + i]
                Gf[r, 6 + a] += h * f[9 + i]
        for a in range(3):  # |a|_smooth a_a: d / d a_b = norm delta_ab + a_a a_b / norm
            g = G[r, 29 + a]
            for b in range(3):
                Gf[r, b] += g * f[a] * f[b] / norm
            Gf[r, a] += g * norm
        Gf[r, 0] += 2.0 * G[r, 32] * f[0] + G[r, 34] * f[1]
        Gf[r, 1] += 2.0 * G[r, 33] * f[1] + G[r, 34] * f[0]
        for c in range(INPUTS):
            J_out[r, c] = 0.0
        for k in range(3):  # the angles: a_b = R' air and g_b = R[2, :]
            d = 0.0
            for j in range(3):
                d += Gf[r, j] * (dR[0, j, k] * air[0] + dR[1, j, k] * air[1] + dR[2, j, k] * air[2])
                d += Gf[r, 3 + j] * dR[2, j, k]
            J_out[r, 3 + k] = d
        for i in range(3):
            d = Gf[r, 0] * R[i, 0] + Gf[r, 1] * R[i, 1] + Gf[r, 2] * R[i, 2]
            J_out[r, 6 + i], J_out[r, 20 + i] = d, -d
            J_out[r, 9 + i] = Gf[r, 6 + i]
        for i in range(4):
            J_out[r, 12 + i] = Gf[r, 9 + i]
            J_out[r, 16 + i] = Gf[r, 13 + i]


@njit(**JIT)
def _learned_rows(j, x, s, wind, columns, norm, net_raw, net_back, head, head_start, work, rows, L):
    """The learned accelerations on the rate's rows 6:12, rows (6,), and their Jacobian L (6, 23) by
    (x, u_in = s, wind), at knot j of the network's output net_raw (M, 6) and its gradient net_back
    (M, 6, F) by the normalised features. norm (4, max(F, 6)): feature mean and scale, then output
    mean and scale; head (6, H + 1): the linear head's weight and bias on n[head_start:] (H = 0: none)."""
    R, dR, air, f, n, G, Gf, out, J_out = work
    _rotation(x, R, dR)
    feature_norm = _features(x, s, wind, R, air, f)
    F = columns.shape[0]
    for c in range(F):
        n[c] = (f[columns[c]] - norm[0, c]) / norm[1, c]
    H = head.shape[1] - 1
    for r in range(6):
        raw = net_raw[j, r] + head[r, H]
        for c in range(H):
            raw += head[r, c] * n[head_start + c]
        out[r] = raw * norm[3, r] + norm[2, r]
        for c in range(FEATURES):
            G[r, c] = 0.0
        for c in range(F):  # d out / d f, the normalisations folded in
            back = net_back[j, r, c] + (head[r, c - head_start] if c >= head_start and H > 0 else 0.0)
            G[r, columns[c]] += norm[3, r] * back / norm[1, c]
    _feature_pullback(G, f, feature_norm, R, dR, air, Gf, J_out)
    for i in range(3):  # the body-frame acceleration to the world's, R a: d = R dA + dR_k a on the angles
        rows[i] = R[i, 0] * out[0] + R[i, 1] * out[1] + R[i, 2] * out[2]
        rows[3 + i] = out[3 + i]
        for z in range(INPUTS):
            L[i, z] = R[i, 0] * J_out[0, z] + R[i, 1] * J_out[1, z] + R[i, 2] * J_out[2, z]
            L[3 + i, z] = J_out[3 + i, z]
        for k in range(3):
            L[i, 3 + k] += dR[i, 0, k] * out[0] + dR[i, 1, k] * out[1] + dR[i, 2, k] * out[2]


@njit(**JIT)
def _knot_inputs(j, x, u, v, wind, v_mode, s, air):
    """s (4,) = u_in and air (3,) = the wind the features see, at knot j."""
    for i in range(4):
        s[i] = u[j, i] + (v[j, i] if v_mode == 0 else 0.0)
    for i in range(3):
        air[i] = wind[j, i] + (v[j, i] if v_mode == 1 else 0.0)


def _stage_features(x, k, h, u, v, wind, v_mode, columns, norm, x_i, n):
    """The stage's states x_i (M, 16) = x + h k and the network's input n (M, F), the normalised
    features at them."""
    M = x.shape[0]
    for block in prange((M + BLOCK - 1) // BLOCK):
        R, dR, s, air, world, f = np.zeros((3, 3)), np.zeros((3, 3, 3)), np.zeros(4), np.zeros(3), np.zeros(3), \
            np.zeros(FEATURES)
        xs = np.zeros(x.shape[1])
        for j in range(block * BLOCK, min(M, (block + 1) * BLOCK)):
            for i in range(x.shape[1]):
                x_i[j, i] = x[j, i] + h * k[j, i]
                xs[i] = x_i[j, i]
            _knot_inputs(j, x, u, v, wind, v_mode, s, air)
            _rotation(xs, R, dR)
            _features(xs, s, air, R, world, f)
            for c in range(columns.shape[0]):
                n[j, c] = (f[columns[c]] - norm[0, c]) / norm[1, c]


def _stage_chain(first, h, w, x_i, u, v, wind, offset, analytic, learned, residual, v_mode, net_raw, net_back,
                 k, dk, total, slope):
    """One stage at every knot: its rate k (M, 16) at x_i, and the chain rule dk_i = F_s (I + h dk_{i-1})
    + [0, d k / d u, d k / d v] into dk (M, 16, nz), accumulated with the weight w into total and
    slope. F_s is the analytic F_x (its rows 6:12 dropped in the "full" form) plus the learned rows'."""
    scalars, mixer, G = analytic
    columns, norm, head, head_start = learned
    M, n = x_i.shape
    m_v = v.shape[1]
    nz = n + 4 + m_v
    for block in prange((M + BLOCK - 1) // BLOCK):
        F = columns.shape[0]
        work = (np.zeros((3, 3)), np.zeros((3, 3, 3)), np.zeros(3), np.zeros(FEATURES), np.zeros(F),
                np.zeros((6, FEATURES)), np.zeros((6, 17)), np.zeros(6), np.zeros((6, INPUTS)))
        kk, xs, F_a, F_s, new_dk = np.zeros(n), np.zeros(n), np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, nz))
        previous = np.zeros((n, nz))  # the knot's dk of the stage before
        wrench, s, air, rows, L = np.zeros(4), np.zeros(4), np.zeros(3), np.zeros(6), np.zeros((6, INPUTS))
        for j in range(block * BLOCK, min(M, (block + 1) * BLOCK)):
            for i in range(n):
                xs[i] = x_i[j, i]
            for a in range(n):
                for c in range(nz):
                    previous[a, c] = dk[j, a, c]
            _knot_inputs(j, x_i, u, v, wind, v_mode, s, air)
            _rate_and_jacobian(xs, s, offset, j, scalars, mixer, G, kk, F_a, wrench)
            _learned_rows(j, xs, s, air, columns, norm, net_raw, net_back, head, head_start, work, rows, L)
            for a in range(n):
                keep = residual or a < 6 or a >= 12
                for b in range(n):
                    F_s[a, b] = F_a[a, b] if keep else 0.0
            for r in range(6):
                kk[6 + r] = (kk[6 + r] if residual else offset[j, 6 + r]) + rows[r]
                for b in range(n):
                    F_s[6 + r, b] += L[r, b]
            for a in range(n):
                start_chain_row(a, G, new_dk, v_mode == 0)
                if 6 <= a < 12:
                    for c in range(4):
                        new_dk[a, n + c] += L[a - 6, 16 + c]
                    for c in range(m_v):
                        new_dk[a, n + 4 + c] += L[a - 6, (16 if v_mode == 0 else 20) + c]
                add_chain_row(F_s, a, h, previous, new_dk, first)
            for a in range(n):
                k[j, a] = kk[a]
                slope[j, a] += w * kk[a]
                for c in range(nz):
                    dk[j, a, c] = new_dk[a, c]
                    total[j, a, c] += w * new_dk[a, c]


def _finish(x, dt, slope, total, x_next, A, B_u, B_v):
    """x_next = x + dt slope and [A, B_u, B_v] = [I, 0, 0] + dt total, at every knot."""
    M, n = x.shape
    for j in prange(M):
        for a in range(n):
            x_next[j, a] = x[j, a] + dt * slope[j, a]
            for c in range(n):
                A[j, a, c] = dt * total[j, a, c] + (1.0 if a == c else 0.0)
            for c in range(4):
                B_u[j, a, c] = dt * total[j, a, n + c]
            for c in range(B_v.shape[2]):
                B_v[j, a, c] = dt * total[j, a, n + 4 + c]


_KERNELS = {fn.__name__: serial_and_parallel(fn) for fn in (_stage_features, _stage_chain, _finish)}


def _network(n: np.ndarray, layers: tuple, code: int) -> tuple[np.ndarray, np.ndarray]:
    """The MLP's output raw (M, 6) at the normalised features n (M, F) and its gradient by them
    (M, 6, F), every knot in one matrix product per layer (the reverse pass as (M 6, width) products
    with each layer's weight): zeros without a network. The products are torch's, on the threads
    the caller set for torch (an MPC step's own, `torch_gtddp.mpc.threads`), not numpy's pool."""
    M, F = n.shape
    if not layers:
        return np.zeros((M, 6)), np.zeros((M, 6, F))
    values, slopes = torch.from_numpy(n), []
    for weight, bias in layers[:-1]:
        z = torch.addmm(bias, values, weight.T)
        sig = torch.sigmoid(z)
        if code == 0:  # SiLU
            values, slope = z * sig, sig * (1.0 + z * (1.0 - sig))
        elif code == 1:  # Tanh
            values = torch.tanh(z)
            slope = 1.0 - values * values
        else:  # Softplus: the identity above its threshold, as nn.Softplus
            values = torch.nn.functional.softplus(z)
            slope = torch.where(z > _SOFTPLUS_THRESHOLD, 1.0, sig)
        slopes.append(slope)
    weight, bias = layers[-1]
    raw = torch.addmm(bias, values, weight.T)
    back = weight.expand(M, *weight.shape)
    for (weight, _), slope in zip(reversed(layers[:-1]), reversed(slopes)):
        back = ((back * slope[:, None, :]).reshape(M * 6, -1) @ weight).reshape(M, 6, -1)
    return raw.numpy(), back.contiguous().numpy()


def linearize_knots(x, u, v, wind, offset, analytic, learned, residual, v_mode, dt, integrator):
    """numpy arrays x (M, 16), u (M, 4), v (M, m_v), wind (M, 3), offset (M, 16) -> x_next (M, 16),
    A (M, 16, 16), B_u (M, 16, 4), B_v (M, 16, m_v) of the ``integrator`` step of length dt; the
    stages one after another, each over every knot (the network's products batched over them)."""
    M, n = x.shape
    m_v, dtype = v.shape[1], x.dtype
    columns, norm, layers, code, head, head_start = learned
    kernel = {name: compilation(*pair, M >= PARALLEL_KNOTS) for name, pair in _KERNELS.items()}
    k, x_i, slope = np.zeros((M, n)), np.zeros((M, n)), np.zeros((M, n))
    dk, total = np.zeros((M, n, n + 4 + m_v)), np.zeros((M, n, n + 4 + m_v))
    features = np.zeros((M, columns.shape[0]))
    for stage, (c, w) in enumerate(zip(NODES[integrator], WEIGHTS[integrator])):
        h = float(c * dt)
        kernel["_stage_features"](x, k, h, u, v, wind, v_mode, columns, norm, x_i, features)
        net_raw, net_back = _network(features, layers, code)
        kernel["_stage_chain"](stage == 0, h, float(w), x_i, u, v, wind, offset, analytic,
                               (columns, norm, head, head_start), residual, v_mode, net_raw, net_back,
                               k, dk, total, slope)
    jacobian = np.empty((M, n, n + 4 + m_v), dtype)  # A, B_u, B_v side by side, as the analytic kernel's
    out = (np.empty((M, n), dtype), *_column_blocks(jacobian, (n, 4, m_v)))
    kernel["_finish"](x, float(dt), slope, total, *out)
    return out


def kernel_arguments(model: LearnedQuadrotorDynamics) -> tuple | None:
    """The kernel's (analytic, learned, residual) arguments for ``model``, float64; None for a
    model the kernel does not know (a subclass, another network, another analytic model).

    Kept on the model with the identity of what they were built from (each parameter's and
    buffer's storage and in-place version, the network, the config): a receding-horizon step
    calls the kernel several times, and building them took about 0.1 ms a call."""
    key = (model.config, id(model.network), id(model.linear_head),
           tuple((t.data_ptr(), t._version, t.dtype) for t in (*model.parameters(), *model.buffers())))
    kept = getattr(model, "_kernel_arguments", None)
    if kept is not None and kept[0] == key:
        return kept[1]
    arguments = _build_kernel_arguments(model)
    model._kernel_arguments = (key, arguments)
    return arguments


def _build_kernel_arguments(model: LearnedQuadrotorDynamics) -> tuple | None:
    from torch_gtddp.models.quadrotor import QuadrotorDynamics
    from torch_gtddp.training.model import LearnedQuadrotorDynamics

    base = model.analytic
    if (any(getattr(type(model), name) is not getattr(LearnedQuadrotorDynamics, name)
            for name in ("forward", "state_derivative", "learned_accelerations", "features"))
            or type(base).drift is not QuadrotorDynamics.drift or type(base).forward is not QuadrotorDynamics.forward):
        return None
    network = _network_arguments(model.network)
    if network is None:
        return None
    scalars, mixer, G = kernel_constants(base)
    residual = model.config.form == "residual"
    if not residual:
        G = G.copy()
        G[6:12] = 0.0
    F = model.feature_index.shape[0]
    norm = np.ones((4, max(F, 6)))
    norm[0, :F], norm[1, :F] = _numpy(model.feature_mean), _numpy(model.feature_scale)
    norm[2, :6], norm[3, :6] = _numpy(model.output_mean), _numpy(model.output_scale)
    head = np.zeros((6, 1))
    if model.linear_head is not None:
        head = np.concatenate((_numpy(model.linear_head.weight), _numpy(model.linear_head.bias)[:, None]), axis=1)
    columns = model.feature_index.cpu().numpy().astype(np.int64)
    learned = (columns, norm, *network, np.ascontiguousarray(head), int(model.linear_columns.start))
    # ``learned``: (feature columns, normalisations, network layers, activation code, head, head's first column)
    return (scalars, mixer, G), learned, residual


def _network_arguments(network: nn.Module) -> tuple | None:
    """(layers, activation code) of an MLP of `nn.Linear` layers and one kind of activation between
    them (`ACTIVATIONS`, Softplus with its default beta and threshold), each layer (weight, bias)
    as float64 tensors; None for another network."""
    from torch_gtddp.training.model import NoNetwork

    if isinstance(network, NoNetwork):
        return (), 0
    if not isinstance(network, nn.Sequential):
        return None
    linears = [layer for layer in network if isinstance(layer, nn.Linear)]
    kinds = {type(layer) for layer in network if not isinstance(layer, nn.Linear)}
    if (len(kinds) > 1 or not kinds <= set(ACTIVATIONS) or len(network) != 2 * len(linears) - 1
            or any(isinstance(layer, nn.Linear) != (i % 2 == 0) for i, layer in enumerate(network))
            or any(isinstance(layer, nn.Softplus) and (layer.beta != 1.0 or layer.threshold != _SOFTPLUS_THRESHOLD)
                   for layer in network)
            or linears[-1].out_features != 6):
        return None
    layers = tuple((_float64(a.weight), _float64(a.bias)) for a in linears)
    return layers, ACTIVATIONS[next(iter(kinds))] if kinds else 0


def _float64(a: Tensor) -> Tensor:
    return a.detach().to(device="cpu", dtype=torch.float64)


def _numpy(a: Tensor) -> np.ndarray:
    return _float64(a).numpy()


def linearized_step(model: LearnedQuadrotorDynamics, x: Tensor, u: Tensor, v: Tensor, wind: Tensor, v_enters: str,
                    *, integrator: str, dt: float, rate_offset: Tensor | None = None) -> tuple[Tensor, ...] | None:
    """The ``integrator`` step of length ``dt`` of ``model.state_derivative`` from the knots x (M, 16)
    with u (M, 4) and v (M, m_v) (entering as ``v_enters``: "input", "wind" or "none"), the wind
    (M, 3) or (3,) the features see (before v), ``rate_offset`` (M, 16) added to the rate:
    x_next (M, 16), A (M, 16, 16), B_u (M, 16, 4), B_v (M, 16, m_v).

    None where the torch path must run instead (`models.quadrotor_step.kernel_takes`, or a model
    `kernel_arguments` does not know).
    """
    tensors = (x, u, v, wind) if rate_offset is None else (x, u, v, wind, rate_offset)
    if not kernel_takes(tensors, integrator) or v.shape[-1] > (3 if v_enters == "wind" else 4):
        return None
    arguments = kernel_arguments(model)
    if arguments is None:
        return None
    M = x.shape[0]
    if not model.config.wind_input:
        wind = torch.zeros_like(wind)  # the model was built blind to the wind
    offset = torch.zeros_like(x) if rate_offset is None else rate_offset.expand_as(x)
    arrays = [np.ascontiguousarray(a.detach().to(x.dtype).expand(M, a.shape[-1]).numpy())
              for a in (x, u, v, wind, offset)]
    return as_tensors(linearize_knots(*arrays, *arguments, V_MODES[v_enters], dt, integrator))
