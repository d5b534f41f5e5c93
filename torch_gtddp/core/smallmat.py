"""Small-matrix algebra as broadcast elementwise ops, so that torch.compile fuses it.

The knot recursion works on a batch of tiny matrices (n, m of a few). Eager PyTorch runs
each ``bmm`` or LAPACK solve as its own overhead-bound kernel; written as elementwise
products and sums, inductor turns a whole knot into a few loops over the batch. In eager
mode these forms are slower than ``torch.matmul`` / ``torch.linalg.solve``: use them only
under torch.compile (`torch_gtddp.discrete.compiled`).
"""

from __future__ import annotations

import torch
from torch import Tensor


def matmul(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` for (..., p, q) and (..., q, r), as one broadcast product and a sum."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def solve_quasidefinite(H: Tensor, rhs: Tensor) -> Tensor:
    """Solve ``H X = rhs`` for a symmetric quasi-definite ``H`` by unpivoted elimination.

    ``H = [[H_uu, H_uv], [H_vu, H_vv]]`` with H_uu positive and H_vv negative definite (the
    saddle-point systems after Remark 2) is quasi-definite, so every symmetric ordering has
    an LDL' factorisation (Vanderbei, SIAM J. Optim. 5(1), 1995) and no pivoting is needed:
    the first pivots are those of H_uu > 0, the later ones those of its Schur complement
    H_vv - H_vu H_uu^-1 H_uv < 0. Gauss-Jordan is unrolled over the m columns.

    Args:
        H: (B, m, m); rhs: (B, m, k).

    Returns:
        X (B, m, k).
    """
    m = H.shape[-1]
    system = torch.cat([H, rhs], dim=-1)
    rows = list(system.unbind(-2))  # m rows of (B, m + k)
    for j in range(m):
        pivot_row = rows[j] / rows[j][:, j : j + 1]
        rows = [pivot_row if i == j else row - row[:, j : j + 1] * pivot_row for i, row in enumerate(rows)]
    return torch.stack(rows, dim=-2)[..., m:]
