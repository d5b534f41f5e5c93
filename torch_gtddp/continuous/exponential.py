"""The value Riccati equation integrated by interval exponentials (``ode_solver="exponential"``).

In z = [1, dx] the value ODEs (17a-c) are one matrix Riccati equation for
W = V_hat = [[2V, V_x'], [V_x, V_xx]] (`value_odes.value_rates`). Continuous GT-DDP takes
Q_cc = L_cc (10e, f, i), so H = Q_cc^{-1} does not depend on V, and with R = Lc + G_hat'W
(Lc = [L_c, L_cx]) the rates -dW/dt = L_hat + F_hat'W + W F_hat - R'HR expand to

    -dW/dt = Q + A'W + WA - WSW,  A = F_hat - G_hat H Lc,  Q = L_hat - Lc'H Lc,  S = G_hat H G_hat',

whose coefficients depend on t only. In tau = -t, W = Y X^{-1} with d[X; Y]/dtau =
M [X; Y], M = [[-A, S], [Q, A']] (Radon's lemma), so an interval's Riccati map is the
exponential of M's integral over it. Per interval (`interval_exponents`):

- the fourth-order Magnus expansion with the two Gauss samples M_1, M_2 (in tau order),
  Omega = h (M_1 + M_2)/2 + sqrt(3) h^2 [M_2, M_1]/12, the scheme that is kept;
- the midpoint exponent h M(mid), second order, for the error estimate.

All intervals, members and both schemes go through one batched ``torch.linalg.matrix_exp``
of exp(Omega / 2^s). A stiff interval (|h lambda| in the hundreds on the quadrotor flip)
would hand exp(Omega) entries of e^{h lambda}, whose rounding buries the slow modes, so the
map is not applied as (Phi21 + Phi22 W)(Phi11 + Phi12 W)^{-1} from exp(Omega) itself: the
small step's exponential is turned into the map's scattering form

    W -> P + L W (I + G W)^{-1} R,  P = Phi21 Phi11^{-1}, G = Phi11^{-1} Phi12,
                                    R = Phi11^{-1}, L = Phi22 - P Phi12,

whose parameters stay bounded however stiff the interval, and squared s times by the
composition of such maps (a Redheffer star product, `_composed`), batched over every
interval. A sequential sweep from t_N to t_0 then applies one map per interval, starting
afresh from the W it reached (`_sweep`): small products, never one long flow.

The corner: F_hat's first row and G_hat's first row are zero, so W's corner enters no
other rate, and L enters the corner only, linearly (nothing multiplies the corner entry
of M in the commutator or the exponential's series). The maps are therefore built with
2L taken out of Q's corner and started from a zero corner: their corner is then 2E, E the
integral of (17a) less L (the expected change), exactly as the exponential gives it, and
V = phi + E + the integral of L by the quadrature the scheme implies (the Gauss rule for
Magnus, the midpoint rule for the midpoint exponent), summed along the sweep.

Error control. The estimate of an interval is the midpoint map's result against the
Magnus one, both from the same W, scaled like dopri5's error: atol + rtol |y| over
y = [E, V_hat], the worst member's RMS. Intervals whose estimate exceeds 1 are bisected,
all at once, their halves' samples taken in one more coefficient call, and the sweep
redone from the first one changed, up to ``max_bisections`` rounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

# The Gauss-Legendre nodes on [0, 1] and the Magnus commutator weight sqrt(3)/12.
_GAUSS = (0.5 - math.sqrt(3) / 6, 0.5 + math.sqrt(3) / 6)
_COMMUTATOR = math.sqrt(3) / 12
# exp(Omega / 2^s) is taken with |Omega / 2^s|_1 <= this: the scattering form of such a
# step is accurate to rounding, and the squarings that follow are stable.
_SMALL_STEP_NORM = 1.0
# Rounds of bisection. The estimate is the midpoint scheme's error, far above the kept
# scheme's (on the pendulum at dt = 0.01 and rtol 1e-8 it is 1e4 times the tolerance where
# J without any bisection agrees with a tight dopri5 solve to 1e-11), so it asks for
# refinement nearly everywhere; one round buys the fourth order's factor 16 for about
# 2.5 times the backward pass, and more rounds cost more than they return.
MAX_BISECTIONS = 1
SCHEMES = ("magnus4", "midpoint")


@dataclass(frozen=True)
class ExponentialValues:
    """The value Riccati equation's solution at the grid times, from `integrate_value_riccati`.

    Attributes:
        V_hat: (B, N+1, k, k) [[2V, V_x'], [V_x, V_xx]] at t_0..t_N, k = n+1.
        expected: (B,) E at t_0, the integral over [0, t_f] of (17a) less L.
        failed: (B,) members whose map turned singular, non-finite or beyond ``limit``.
        error_estimate: the largest scaled estimate over the final intervals (<= 1: all
            within rtol / atol). It estimates the midpoint scheme's local error, which
            bounds the kept scheme's loosely (`MAX_BISECTIONS`).
        samples: coefficient samples taken (three per interval computed, over all rounds);
        calls: calls of ``coefficients``; intervals: intervals of the final sweep.
    """

    V_hat: Tensor
    expected: Tensor
    failed: Tensor
    error_estimate: float
    samples: int
    calls: int
    intervals: int


def riccati_generator(minus_T: Tensor, minus_L_tilde: Tensor, H: Tensor) -> tuple[Tensor, Tensor]:
    """M = [[-A, S], [Q, A']] (..., 2k, 2k) of the value Riccati equation in tau = -t, and L (...).

    Args:
        minus_T, minus_L_tilde (..., k+m, k), H (..., m, m): `value_odes.value_coefficients`.

    Returns:
        M with 2L taken out of Q's corner (the corner then integrates 2E, module doc), and L.
    """
    k = minus_T.shape[-1]
    F_hat_t, G_hat_t = -minus_T[..., :k, :], -minus_T[..., k:, :]  # F_hat', G_hat' (m, k)
    L_hat, Lc = -2 * minus_L_tilde[..., :k, :], -minus_L_tilde[..., k:, :]
    L = -minus_L_tilde[..., 0, 0]
    H_Lc, H_G_t = H @ Lc, H @ G_hat_t
    A = F_hat_t.mT - G_hat_t.mT @ H_Lc
    Q = L_hat - Lc.mT @ H_Lc
    Q[..., 0, 0] -= 2 * L
    S = G_hat_t.mT @ H_G_t
    top = torch.cat([-A, S], dim=-1)
    return torch.cat([top, torch.cat([Q, A.mT], dim=-1)], dim=-2), L


def sample_times(upper: Tensor, lower: Tensor) -> Tensor:
    """(I, 3) float64 times in t of intervals [lower, upper] (I,), taken from ``upper``
    (the start in tau): the two Gauss nodes in tau order, then the midpoint."""
    h = (upper - lower)[:, None]
    nodes = torch.tensor([*_GAUSS, 0.5], dtype=torch.float64, device=upper.device)
    return upper[:, None] - nodes * h


def interval_exponents(M: Tensor, L: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """Both schemes' exponents over intervals of length h (I,).

    Args:
        M (B, I, 3, 2k, 2k), L (B, I, 3): `riccati_generator` at `sample_times`.

    Returns:
        Omega (B, I, 2, 2k, 2k), [Magnus, midpoint]; the integral of L by each scheme's
        quadrature (B, I, 2).
    """
    h = h.to(M.dtype)
    h_M = h[:, None, None] * M[:, :, 0], h[:, None, None] * M[:, :, 1]
    magnus = (h_M[0] + h_M[1]) / 2 + _COMMUTATOR * (h_M[1] @ h_M[0] - h_M[0] @ h_M[1])
    midpoint = h[:, None, None] * M[:, :, 2]
    quadrature = torch.stack([h * (L[..., 0] + L[..., 1]) / 2, h * L[..., 2]], dim=-1)
    return torch.stack([magnus, midpoint], dim=2), quadrature


def riccati_maps(omega: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The scattering form (P, L, G, R) of W -> Y X^{-1}, [X; Y] = exp(Omega) [I; W] (module doc).

    Omega is balanced first by the symplectic scaling X -> T X, Y -> T^{-1} Y, T diagonal
    in powers of two (`_balancing`): the value's blocks differ in scale by orders of
    magnitude (on the pendulum |Omega|_1 is 9 where its spectral radius is 0.14), and the
    norm sets both the squarings and the rounding that the smaller blocks see.

    Args:
        omega: (..., 2k, 2k) exponents.

    Returns:
        P, L, G, R, each (..., k, k), and (...) the sign of det X at the interval's end for
        W = 0 (`_sweep`'s conjugate-point test).
    """
    k = omega.shape[-1] // 2
    t = _balancing(omega)
    d = torch.cat([t, 1 / t], dim=-1)
    omega = omega * d[..., :, None] / d[..., None, :]
    norm = float(torch.linalg.matrix_norm(omega, ord=1).amax())
    squarings = max(0, math.ceil(math.log2(norm / _SMALL_STEP_NORM))) if norm > 0 else 0
    phi = torch.linalg.matrix_exp(omega / 2**squarings)
    R = torch.linalg.inv_ex(phi[..., :k, :k]).inverse
    P = phi[..., k:, :k] @ R
    G = R @ phi[..., :k, k:]
    maps = (P, phi[..., k:, k:] - P @ phi[..., :k, k:], G, R)
    # The sign of det Phi11 over the interval (det R = 1 / det Phi11): a map composed with
    # itself has det R = det R^2 / det(I + G P), so after a squaring the sign is det(I + G P)'s.
    orientation = torch.linalg.slogdet(phi[..., :k, :k]).sign
    for _ in range(squarings):
        maps, orientation = _composed(maps, maps)
    # Back to W = T W' T: P -> T P T, L -> T L T^{-1}, G -> T^{-1} G T^{-1}, R -> T^{-1} R T.
    P, L, G, R = maps
    row, col = t[..., :, None], t[..., None, :]
    return P * row * col, L * row / col, G / (row * col), R * col / row, orientation


def _balancing(omega: Tensor) -> Tensor:
    """(..., k) powers of two t_i = (|Omega_21 row i| / |Omega_12 row i|)^(1/4) (1 where
    either is zero), which bring S's and Q's blocks to one scale under X -> T X, Y -> T^-1 Y."""
    k = omega.shape[-1] // 2
    q = omega[..., k:, :k].abs().sum(-1)
    s = omega[..., :k, k:].abs().sum(-1)
    ratio = torch.where((q > 0) & (s > 0), q / s, torch.ones_like(q))
    return torch.exp2(torch.round(torch.log2(ratio) / 4))


def _composed(first: tuple[Tensor, ...], then: tuple[Tensor, ...]) -> tuple[tuple[Tensor, ...], Tensor]:
    """The map W -> first(then(W)) in scattering form (the Redheffer star product), and the
    sign of det D.

    With D = I + G_1 P_2: P = P_1 + L_1 P_2 D^{-1} R_1, L = L_1 D^{-T} L_2,
    G = G_2 + R_2 D^{-1} G_1 L_2, R = R_2 D^{-1} R_1.
    """
    P1, L1, G1, R1 = first
    P2, L2, G2, R2 = then
    eye = torch.eye(P1.shape[-1], dtype=P1.dtype, device=P1.device)
    D = eye + G1 @ P2
    D_inv = torch.linalg.inv_ex(D).inverse
    maps = P1 + L1 @ (P2 @ D_inv @ R1), L1 @ D_inv.mT @ L2, G2 + R2 @ D_inv @ (G1 @ L2), R2 @ D_inv @ R1
    return maps, torch.linalg.slogdet(D).sign


def _sweep(
    maps: tuple[Tensor, ...], W: list[Tensor], start: int, failed: Tensor, limit: Tensor
) -> tuple[Tensor, Tensor]:
    """Apply both schemes' maps interval by interval from ``W[start]``, the Magnus result carried.

    Args:
        maps: (P, L, G, R), each (B, I, 2, k, k), and the orientation (B, I, 2) of
            `riccati_maps`; W: I+1 states (B, k, k) at the interval
            ends in tau order, of which W[:start+1] are kept and the rest replaced; failed (B,)
            bool, updated in place; limit (B,): the largest |W| entry allowed.

    Returns:
        the midpoint results of the intervals from ``start`` on (B, I - start, k, k), and
        the members that failed on the way.
    """
    P, L, G, R, orientation = maps
    k, eps = P.shape[-1], torch.finfo(P.dtype).eps
    eye = torch.eye(k, dtype=P.dtype, device=P.device)
    del W[start + 1 :]
    midpoint = []
    for i in range(start, P.shape[1]):
        W_both = W[-1][:, None].expand(-1, 2, -1, -1)
        # P + L W (I + G W)^{-1} R; a singular I + G W is a conjugate point of the member.
        X = eye + G[:, i] @ W_both
        solved = torch.linalg.solve_ex(X, R[:, i])
        W_new = P[:, i] + L[:, i] @ (W_both @ solved.result)
        W_new = (W_new + W_new.mT) / 2
        # X(tau) = Phi11(tau) (I + G(tau) W) starts at I: a negative det X at the end says it
        # went singular inside the interval, W through infinity: a conjugate point. Trusted
        # only where the interval's own flow from W = 0 has none (det Phi11 > 0) and
        # rounding cannot move an eigenvalue of G W across -1 (eps k |G| |W| < 0.1): on the
        # undamped flip |G| |W| reaches 1e16 and the sign is noise. Elsewhere the limit on
        # |W| is the only test, as in the dopri5 path.
        rounding = eps * k * G[:, i, 0].flatten(1).abs().amax(1) * W[-1].flatten(1).abs().amax(1)
        trusted = (orientation[:, i, 0] > 0) & (rounding < 0.1)
        through_pole = trusted & (torch.linalg.slogdet(X[:, 0]).sign <= 0)
        bad = through_pole | (solved.info[:, 0] != 0) | ~torch.isfinite(W_new[:, 0]).flatten(1).all(1)
        bad |= W_new[:, 0].flatten(1).abs().amax(1) > limit
        failed |= bad
        # A failed member keeps its last state: it must not steer the error control.
        W_new = torch.where(failed[:, None, None, None], W[-1][:, None], W_new)
        W.append(W_new[:, 0])
        midpoint.append(W_new[:, 1])
    return torch.stack(midpoint, dim=1), failed


def integrate_value_riccati(
    coefficients: Callable[[Tensor], tuple[Tensor, Tensor, Tensor]],
    times: Tensor,
    V_hat_final: Tensor,
    rtol: float,
    atol: float,
    limit: Tensor,
    *,
    scheme: str = "magnus4",
    max_bisections: int | None = None,
) -> ExponentialValues:
    """Integrate the value Riccati equation from t_N to t_0 by interval exponentials (module doc).

    Args:
        coefficients: times (P,) in the grid's dtype -> `value_odes.value_coefficients`'
            (minus_T, minus_L_tilde, H), each (B, P, ...).
        times: (N+1,) the grid, increasing; V_hat_final: (B, k, k) (18) as `value_odes.augmented`.
        rtol, atol: the tolerance of the error estimate; limit: (B,) the largest |entry| of
            [2E, V_x, V_xx] a member may reach before it counts as escaped.
        scheme: "magnus4" (kept, with the midpoint estimate) or "midpoint" (kept alone: for
            tests of its order; its estimate is then 0); max_bisections: rounds of refinement.
    """
    max_bisections = MAX_BISECTIONS if max_bisections is None else max_bisections
    if scheme not in SCHEMES:
        raise ValueError(f"scheme: expected one of {SCHEMES}, got {scheme!r}")
    dtype, B = V_hat_final.dtype, V_hat_final.shape[0]
    # Interval ends in tau order (t decreasing), float64; which of them are grid times.
    ends = times.to(torch.float64).flip(0)
    on_grid = torch.ones_like(ends, dtype=torch.bool)
    pending = torch.ones(ends.numel() - 1, dtype=torch.bool, device=ends.device)  # intervals to compute
    maps: tuple[Tensor, ...] | None = None
    quadrature: Tensor | None = None
    W0 = V_hat_final.clone()
    W0[:, 0, 0] = 0.0  # the corner integrates 2E (module doc)
    W, failed = [W0], torch.zeros(B, dtype=torch.bool, device=W0.device)
    samples = calls = 0
    start, rounds = 0, 0
    estimates = torch.zeros(ends.numel() - 1, dtype=dtype, device=W0.device)  # per interval, (I,)
    while True:
        new = pending.nonzero().flatten()
        t = sample_times(ends[new], ends[new + 1])
        M, L = riccati_generator(*coefficients(t.flatten().to(times.dtype)))
        samples, calls = samples + t.numel(), calls + 1
        omega, part = interval_exponents(M.unflatten(1, (-1, 3)), L.unflatten(1, (-1, 3)), ends[new] - ends[new + 1])
        if scheme == "midpoint":
            omega, part = omega.flip(2), part.flip(-1)
        part_maps = riccati_maps(omega)
        if maps is None:
            maps, quadrature = part_maps, part
        else:
            maps = tuple(_scatter(whole, pieces, pending) for whole, pieces in zip(maps, part_maps))
            quadrature = _scatter(quadrature, part, pending)
        midpoint, failed = _sweep(maps, W, start, failed, limit)
        W_path = torch.stack(W, dim=1)  # (B, I+1, k, k)
        if scheme == "magnus4":
            estimates[start:] = _estimate(W_path, midpoint, quadrature, V_hat_final[:, 0, 0] / 2, start, rtol, atol,
                                          failed)
        refine = (estimates > 1).nonzero().flatten()
        if rounds == max_bisections or refine.numel() == 0:
            break
        rounds += 1
        ends, on_grid, pending, (*maps, quadrature, estimates) = _bisected(
            ends, on_grid, refine, (*maps, quadrature, estimates[None])
        )
        maps, estimates = tuple(maps), estimates[0]
        start = int(pending.nonzero()[0])
    V_hat = _with_value(W_path, quadrature[..., 0], V_hat_final[:, 0, 0] / 2)
    grid = V_hat[:, on_grid.nonzero().flatten()].flip(1)  # t_0..t_N
    return ExponentialValues(grid, W_path[:, -1, 0, 0] / 2, failed, float(estimates.max()), samples, calls,
                             estimates.numel())


def _with_value(W_path: Tensor, quadrature: Tensor, V_final: Tensor) -> Tensor:
    """W (B, I+1, k, k) at the interval ends, corner 2E, with the corner made 2V:
    2(phi + E + the integral of L from each end to t_f)."""
    integral = torch.cat([torch.zeros_like(quadrature[:, :1]), quadrature.cumsum(1)], dim=1)
    V_hat = W_path.clone()
    V_hat[..., 0, 0] = W_path[..., 0, 0] + 2 * (V_final[:, None] + integral)
    return V_hat


def _estimate(W_path: Tensor, midpoint: Tensor, quadrature: Tensor, V_final: Tensor, start: int, rtol: float,
              atol: float, failed: Tensor) -> Tensor:
    """(I - start,) the worst member's RMS of the scaled difference of the two schemes, over
    y = [E, V_hat], for the intervals from ``start`` on (failed members left out)."""
    V_hat = _with_value(W_path, quadrature[..., 0], V_final)[:, start + 1 :]
    E = W_path[:, start + 1 :, 0, 0] / 2
    difference = midpoint - W_path[:, start + 1 :]
    E_difference = difference[..., 0, 0] / 2
    difference = difference.clone()
    difference[..., 0, 0] += 2 * (quadrature[:, start:, 1] - quadrature[:, start:, 0])
    scaled = torch.cat([(E_difference / (atol + rtol * E.abs()))[..., None],
                        (difference / (atol + rtol * V_hat.abs())).flatten(2)], dim=-1)
    rms = torch.linalg.vector_norm(scaled, dim=-1) / scaled.shape[-1] ** 0.5  # (B, I - start)
    return rms.masked_fill(failed[:, None], 0.0).amax(0)


def _scatter(whole: Tensor, pieces: Tensor, pending: Tensor) -> Tensor:
    """``whole`` (B, I, ...) with the intervals marked ``pending`` (I,) replaced by ``pieces``."""
    whole = whole.clone()
    whole[:, pending] = pieces
    return whole


def _bisected(ends: Tensor, on_grid: Tensor, refine: Tensor, per_interval: tuple[Tensor, ...]):
    """The intervals ``refine`` (indices, increasing) split in two.

    Returns:
        the new ends and grid flags, the intervals to compute (the halves, bool), and each
        of ``per_interval`` (B, I, ...) with the kept intervals at their new places (the
        halves' slots zero, to be filled).
    """
    count = ends.numel() - 1
    splits = torch.zeros(count, dtype=torch.long, device=ends.device)
    splits[refine] = 1
    place = torch.arange(count, device=ends.device) + torch.cumsum(splits, 0) - splits  # first new index
    total = count + int(splits.sum())
    new_ends = torch.empty(total + 1, dtype=ends.dtype, device=ends.device)
    new_grid = torch.zeros(total + 1, dtype=torch.bool, device=ends.device)
    new_ends[place], new_ends[-1] = ends[:-1], ends[-1]
    new_grid[place], new_grid[-1] = on_grid[:-1], on_grid[-1]
    new_ends[place[refine] + 1] = (ends[refine] + ends[refine + 1]) / 2
    pending = torch.zeros(total, dtype=torch.bool, device=ends.device)
    pending[place[refine]] = True
    pending[place[refine] + 1] = True
    kept = splits == 0

    def moved(values: Tensor) -> Tensor:
        out = values.new_zeros(values.shape[0], total, *values.shape[2:])
        out[:, place[kept]] = values[:, kept]
        return out

    return new_ends, new_grid, pending, tuple(moved(value) for value in per_interval)
