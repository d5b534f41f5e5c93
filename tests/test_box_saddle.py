"""The saddle test with a box: concavity of the maximiser is required only on its free
components, the held ones being checked over the whole box.

References are independent of the code under test: numpy eigenvalues of the free block,
closed-form saddle points of the face with the held component fixed, the exact maximum of
the maximiser's quadratic over its rectangle (interior, edges and corners enumerated), and
the clamped game of Remark 2 assembled from its parts (`regularize_hessian`,
`box_saddle_point`, `value_expansion`).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gtddp.core.box import box_saddle_point, free_block_concave
from torch_gtddp.core.regularization import regularize_hessian
from torch_gtddp.core.saddle import value_expansion
from torch_gtddp.discrete.backward import knot_step

F64 = torch.float64
N_X, M_U, XI = 2, 1, 1e-6
H_XX = np.array([[1.0, 0.1], [0.1, 2.0]])
H_CX = np.array([[0.3, -0.1], [0.2, 0.4], [-0.5, 0.1]])
G_X = np.array([0.3, -0.4])


def _knot(H_cc, g_c, lower, upper, box=True):
    """`knot_step` on one knot whose Theta is given: V at t_{k+1} is zero and F = [I, 0], so
    Theta is the stage cost's Hessian [[H_xx, H_xc], [H_cx, H_cc]] and theta its gradient."""
    m = len(g_c)
    hess = np.block([[H_XX, H_CX.T], [H_CX, H_cc]])
    grad = np.concatenate([G_X, g_c])
    F = np.concatenate([np.eye(N_X), np.zeros((N_X, m))], axis=1)
    args = [torch.tensor(a, dtype=F64)[None] for a in (F, grad, hess, np.zeros(N_X), np.zeros((N_X, N_X)))]
    bounds = (torch.tensor(lower, dtype=F64)[None], torch.tensor(upper, dtype=F64)[None]) if box else None
    l, K, dV, V_x, V_xx, flags = knot_step(*args, M_U, XI, XI, box=bounds)
    return l[0].numpy(), K[0].numpy(), float(dV[0]), V_x[0].numpy(), V_xx[0].numpy(), flags[:, 0].numpy()


def _value(H, g, c):
    return g @ c + 0.5 * c @ H @ c


def _max_over_rectangle(H_vv, g_v, lo, hi):
    """The exact maximum of g_v'v + v'H_vv v / 2 over the box [lo, hi] of R^2: the largest of
    the interior stationary point, each edge's 1-D maximum and the corners."""
    candidates = [np.array([a, b]) for a in (lo[0], hi[0]) for b in (lo[1], hi[1])]
    if np.linalg.det(H_vv) != 0:
        candidates.append(np.linalg.solve(H_vv, -g_v))
    for i in range(2):
        j = 1 - i
        for fixed in (lo[j], hi[j]):
            if H_vv[i, i] != 0:
                v = np.zeros(2)
                v[j] = fixed
                v[i] = -(g_v[i] + H_vv[i, j] * fixed) / H_vv[i, i]
                candidates.append(v)
    inside = [v for v in candidates if np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12)]
    return max(g_v @ v + 0.5 * v @ H_vv @ v for v in inside)


def _is_box_saddle(H, g, c, lo, hi, tol=1e-9):
    """(u*, v*) of a game with m_u = 1, m_v = 2 is a saddle point of the box game: u* the
    minimiser of the convex u-problem on its interval, v* a maximiser over its rectangle."""
    H_uu, h_uv = H[0, 0], H[0, 1:]
    u_best = np.clip(-(g[0] + h_uv @ c[1:]) / H_uu, lo[0], hi[0])
    g_v = g[1:] + H[1:, 0] * c[0]
    best_v = _max_over_rectangle(H[1:, 1:], g_v, lo[1:], hi[1:])
    at_v = g_v @ c[1:] + 0.5 * c[1:] @ H[1:, 1:] @ c[1:]
    return abs(u_best - c[0]) <= tol * (1 + abs(c[0])) and best_v <= at_v + tol * (1 + abs(at_v))


# Theta_vv = [[1, 0.2], [0.2, -2]] is indefinite; v_1, of positive curvature, is pushed to its
# upper bound by g_v1 = 5, and v_2's block [-2] is negative definite.
H_FACE = np.array([[2.0, 0.5, 0.3], [0.5, 1.0, 0.2], [0.3, 0.2, -2.0]])
G_FACE = np.array([0.1, 5.0, 0.2])
LO_FACE, HI_FACE = np.array([-1.0, -0.5, -1.0]), np.array([1.0, 0.5, 1.0])


def _face_saddle(v1):
    """The saddle point with v_1 held at ``v1``: the 2x2 saddle system of the free [u, v_2]."""
    free = [0, 2]
    rhs = -(G_FACE[free] + H_FACE[free, 1] * v1)
    u, v2 = np.linalg.solve(H_FACE[np.ix_(free, free)], rhs)
    return np.array([u, v1, v2])


@pytest.mark.parametrize("seed", [0, 1])
def test_free_block_concave_matches_eigenvalues_of_the_sub_block(seed):
    # The three named members, then random symmetric matrices and masks, empty ones included.
    H = torch.tensor([
        [[1.0, 0.0, 0.0], [0.0, -2.0, 0.5], [0.0, 0.5, -1.0]],  # indefinite; free {1, 2} negative definite
        [[-1.0, 0.0, 0.0], [0.0, -1.0, 2.0], [0.0, 2.0, -1.0]],  # free {1, 2} indefinite (eigenvalues 1, -3)
        [[-3.0, 0.5, 0.1], [0.5, -2.0, 0.3], [0.1, 0.3, -1.0]],  # all free, negative definite
    ], dtype=F64)
    free = torch.tensor([[False, True, True], [True, True, True], [True, True, True]])
    assert free_block_concave(H, free).tolist() == [True, False, True]
    assert free_block_concave(H[1:2], torch.tensor([[True, False, False]])).tolist() == [True]
    assert free_block_concave(H, torch.zeros(3, 3, dtype=torch.bool)).tolist() == [True, True, True]

    generator = torch.Generator().manual_seed(seed)
    B, m = 300, 4
    root = torch.randn(B, m, m, dtype=F64, generator=generator)
    shift = 2.0 * torch.rand(B, 1, 1, dtype=F64, generator=generator)
    H = -(root @ root.mT) / m + shift * torch.eye(m, dtype=F64)
    free = torch.rand(B, m, generator=generator) < 0.6
    got = free_block_concave(H, free).numpy()
    expected = []
    for b in range(B):
        f = free[b].numpy()
        block = H[b].numpy()[np.ix_(f, f)]
        expected.append(f.sum() == 0 or bool(np.linalg.eigvalsh(block).max() < 0))
    assert np.array_equal(got, np.array(expected))
    assert 0 < got.sum() < B  # both verdicts occur


def test_knot_whose_convex_direction_is_held_has_the_box_saddle_point():
    l, K, dV, V_x, V_xx, flags = _knot(H_FACE, G_FACE, LO_FACE, HI_FACE)
    expected = _face_saddle(HI_FACE[1])
    # The reference lies on the face: u, v_2 strictly inside, and the maximiser's gradient in
    # v_1 points out of the box at its upper bound (KKT); and it is a saddle point of the box.
    assert np.all(np.abs(expected[[0, 2]]) < 1.0)
    assert (H_FACE @ expected + G_FACE)[1] > 0
    assert _is_box_saddle(H_FACE, G_FACE, expected, LO_FACE, HI_FACE)
    np.testing.assert_allclose(l, expected, rtol=1e-12, atol=1e-14)
    # flags: Theta_uu clamped, Theta_vv clamped, no saddle, u active, v active, unsolved
    assert flags.tolist() == [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    # The unclamped game's policy: K zero on the held row, the free rows' own solve.
    free = [0, 2]
    K_expected = np.zeros((3, N_X))
    K_expected[free] = -np.linalg.solve(H_FACE[np.ix_(free, free)], H_CX[free])
    np.testing.assert_allclose(K, K_expected, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(dV, _value(H_FACE, G_FACE, expected), rtol=1e-12)
    np.testing.assert_allclose(V_x, G_X + H_CX.T @ expected, rtol=1e-12)
    V_xx_expected = H_XX + H_CX.T @ K_expected
    np.testing.assert_allclose(V_xx, 0.5 * (V_xx_expected + V_xx_expected.T), rtol=1e-12)
    # Remark 2's clamped game gives another point: the test above is of the unclamped one.
    H_clamped = regularize_hessian(torch.tensor(H_FACE)[None], M_U, XI, XI)[0][0].numpy()
    clamped = box_saddle_point(torch.tensor(H_clamped)[None], torch.tensor(G_FACE)[None], torch.tensor(H_CX)[None],
                               torch.tensor(LO_FACE)[None], torch.tensor(HI_FACE)[None], M_U)[0][0].numpy()
    assert np.abs(clamped - expected).max() > 1e-3


def test_same_knot_without_the_box_is_flagged():
    *_, flags = _knot(H_FACE, G_FACE, LO_FACE, HI_FACE, box=False)
    assert flags.tolist() == [0.0, 1.0, 1.0]


def test_knot_whose_free_block_is_indefinite_stays_flagged():
    # Theta_vv = [[-1, 2], [2, -1]] (eigenvalues 1, -3) with both v free: u is held at its
    # upper bound, and the stationary point of the free v satisfies every KKT condition of
    # the unclamped game inside the box, so only the concavity of the free block refuses it.
    H = np.array([[2.0, 0.5, 0.3], [0.5, -1.0, 2.0], [0.3, 2.0, -1.0]])
    g = np.array([-5.0, 0.05, -0.05])
    lo, hi = np.array([-0.5, -10.0, -10.0]), np.array([0.5, 10.0, 10.0])
    v = np.linalg.solve(H[1:, 1:], -(g[1:] + H[1:, 0] * hi[0]))
    c = np.concatenate([[hi[0]], v])
    assert np.all(np.abs(v) < 10.0) and (H @ c + g)[0] < 0  # KKT: u pushed out of its upper bound
    assert not _is_box_saddle(H, g, c, lo, hi)
    *_, flags = _knot(H, g, lo, hi)
    assert flags[1:3].tolist() == [1.0, 1.0]


@pytest.mark.parametrize("far_end", [-np.inf, -20.0])
def test_held_direction_whose_other_end_pays_more_stays_flagged(far_end):
    # v_1 held at its upper bound with the KKT sign, v_2's block negative definite, as in the
    # accepted knot; but v_1's box reaches far (or without end) on the other side, where its
    # positive curvature pays the maximiser more: not a saddle point of the box game.
    lo = LO_FACE.copy()
    lo[1] = far_end
    c = _face_saddle(HI_FACE[1])
    assert (H_FACE @ c + G_FACE)[1] > 0
    if np.isfinite(far_end):
        assert not _is_box_saddle(H_FACE, G_FACE, c, lo, HI_FACE)
    *_, flags = _knot(H_FACE, G_FACE, lo, HI_FACE)
    assert flags[1:3].tolist() == [1.0, 1.0]


def _clamped_knot(Theta, theta, lower, upper):
    """`knot_step` with a box and the saddle test of the whole Theta_vv: Remark 2, then the box
    game of the clamped Hessian, for the Theta and theta of `_batch` (V = 0, F = [I, 0])."""
    H_cc, clamped_u, clamped_v, no_saddle = regularize_hessian(Theta[:, N_X:, N_X:], M_U, XI, XI)
    g_x, g_c, H_xx, H_cx = theta[:, :N_X], theta[:, N_X:], Theta[:, :N_X, :N_X], Theta[:, N_X:, :N_X]
    l, K, dV, active, solved = box_saddle_point(H_cc, g_c, H_cx, lower, upper, M_U)
    _, V_x, V_xx = value_expansion(g_x, H_xx, g_c, H_cx, l, K)
    extra = torch.stack([active[:, :M_U].any(-1), active[:, M_U:].any(-1), ~solved]).to(F64)
    return l, K, dV, V_x, V_xx, torch.cat([torch.stack([clamped_u, clamped_v, no_saddle]), extra])


def _batch(B, seed):
    """Random one-knot games, m_u = 1, m_v = 2: half with Theta_vv negative definite, half
    indefinite, with boxes that often bind."""
    generator = torch.Generator().manual_seed(seed)
    m = 3
    root = torch.randn(B, N_X + m, N_X + m, dtype=F64, generator=generator)
    Theta = root @ root.mT / (N_X + m)
    Theta[:, N_X + M_U:, N_X + M_U:] *= -1.0  # Theta_uu > 0, Theta_vv < 0 ...
    bump = torch.zeros(B, N_X + m, N_X + m, dtype=F64)
    bump[B // 2:, N_X + M_U, N_X + M_U] = 3.0 * torch.rand(B - B // 2, dtype=F64, generator=generator)
    Theta = Theta + bump  # ... except on the second half, where v_1 may curve upwards
    theta = 3.0 * torch.randn(B, N_X + m, dtype=F64, generator=generator)
    half = 0.05 + torch.rand(B, m, dtype=F64, generator=generator)
    offset = 0.5 * torch.rand(B, m, dtype=F64, generator=generator) * half
    return Theta, theta, offset - half, offset + half


def test_negative_definite_members_are_bit_identical_and_accepted_members_are_box_saddles():
    B = 200
    Theta, theta, lower, upper = _batch(B, seed=3)
    F = torch.cat([torch.eye(N_X, dtype=F64), torch.zeros(N_X, 3, dtype=F64)], dim=-1).expand(B, -1, -1)
    zeros = torch.zeros(B, N_X, dtype=F64), torch.zeros(B, N_X, N_X, dtype=F64)
    got = knot_step(F, theta, Theta, *zeros, M_U, XI, XI, box=(lower, upper))
    old = _clamped_knot(Theta, theta, lower, upper)
    flags, old_flags = got[5], old[5]
    was_flagged = old_flags[2] > 0
    accepted = was_flagged & (flags[2] == 0)
    assert 20 < int(was_flagged.sum()) < B and int(accepted.sum()) > 5 and int((was_flagged & ~accepted).sum()) > 5
    assert bool(old_flags[4][~was_flagged].any())  # boxes bind among the definite members too
    # Every member not accepted, those with Theta_vv negative definite first of all: to the bit.
    for new_part, old_part in zip(got, old):
        dim = -1 if new_part is flags else 0
        assert torch.equal(new_part[..., ~accepted] if dim == -1 else new_part[~accepted],
                           old_part[..., ~accepted] if dim == -1 else old_part[~accepted])
    # Alone, without the other members, the definite ones give the same bits again.
    keep = ~was_flagged
    alone = knot_step(F[keep], theta[keep], Theta[keep], zeros[0][keep], zeros[1][keep], M_U, XI, XI,
                      box=(lower[keep], upper[keep]))
    for part, whole in zip(alone[:5], got[:5]):
        assert torch.equal(part, whole[keep])
    # The accepted members: neither flag, and a saddle point of the unclamped box game.
    assert torch.equal(flags[1][accepted], torch.zeros(int(accepted.sum()), dtype=F64))
    for b in accepted.nonzero().flatten().tolist():
        H, g = Theta[b, N_X:, N_X:].numpy(), theta[b, N_X:].numpy()
        assert _is_box_saddle(H, g, got[0][b].numpy(), lower[b].numpy(), upper[b].numpy())


def test_box_that_never_binds_gives_the_unbounded_knot_for_an_indefinite_game():
    B = 200
    Theta, theta, _, _ = _batch(B, seed=4)
    F = torch.cat([torch.eye(N_X, dtype=F64), torch.zeros(N_X, 3, dtype=F64)], dim=-1).expand(B, -1, -1)
    zeros = torch.zeros(B, N_X, dtype=F64), torch.zeros(B, N_X, N_X, dtype=F64)
    wide = torch.full((B, 3), 1e6, dtype=F64)
    boxed = knot_step(F, theta, Theta, *zeros, M_U, XI, XI, box=(-wide, wide))
    free = knot_step(F, theta, Theta, *zeros, M_U, XI, XI)
    assert bool((free[5][2] > 0).any())
    for a, b in zip(boxed[:5], free[:5]):
        assert torch.equal(a, b)
    assert torch.equal(boxed[5][:3], free[5])
