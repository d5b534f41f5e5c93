"""The value ODEs' Jacobian as the Lyapunov operator it is, solved by Bartels-Stewart.

In [E, V_hat] (`method.value_rates`) the Jacobian of the rates is W -> -(M'W + W M) on
V_hat, M = F_hat + G_hat [l, K] the local game's closed loop, plus one row for E that reads
the first column of W. A rosenbrock step solves (I - c J) k = r three times: as a dense
(1+(n+1)^2)-square system that is an LU of 290 x 290 per member on the flip (2.4e7 flops,
0.12 s a step at B = 64), where the Lyapunov equation

    A X + X A' = R,  A = I/2 + c M',

takes a Schur form of the (n+1)-square M' and k triangular solves (Bartels and Stewart,
Comm. ACM 15 (1972)). The Schur form is the step's: every attempt with another c reuses it.
Its eigenvectors will not do instead: along the flip M' is near defective (eigenvector
condition numbers 1e6 at the median, some singular).

torch has no Schur decomposition, so scipy's (LAPACK gees, complex form) runs per member on
the CPU; everything else stays on the tensors' device.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.linalg
import torch
from torch import Tensor


class LyapunovJacobian:
    """d[E, vec V_hat] rates / d[E, vec V_hat] for a batch, held as M' and the E row.

    Args:
        M_t: (B, k, k) M' per member, k = n+1; the V_hat block is W -> -(M'W + W M) on
            symmetric W.
        g: (B, k) the E row: dE-rate = g . W[:, 0] (nothing depends on E).
    """

    def __init__(self, M_t: Tensor, g: Tensor):
        self.M_t, self.g = M_t, g
        self._schur: tuple[Tensor, Tensor] | None = None

    def finite(self) -> Tensor:
        """(B,) members whose Jacobian is finite."""
        return torch.isfinite(self.M_t).flatten(1).all(1) & torch.isfinite(self.g).all(1)

    def without(self, stopped: Tensor) -> LyapunovJacobian:
        """The Jacobian with the ``stopped`` (B,) members' set to zero (their rates are zero)."""
        M_t = self.M_t.masked_fill(stopped[:, None, None], 0.0)  # masked_fill, not a product: NaN * 0 is NaN
        return LyapunovJacobian(M_t, self.g.masked_fill(stopped[:, None], 0.0))

    def shifted_solver(self, c: float) -> Callable[[Tensor], Tensor]:
        """A function solving (I - c J) x = r for r (B, 1+k^2), the rows of V_hat row-major.

        J is the Jacobian on symmetric V_hat, the only kind the value ODEs integrate (on a
        general W it is W -> -(M'W + W'M)): r's V_hat block is symmetrised, which only drops
        rounding, and x's comes out symmetric.
        """
        T, Z = self.schur()
        B, k = self.g.shape
        T_A = c * T + 0.5 * torch.eye(k, dtype=T.dtype, device=T.device)  # Z'AZ, upper triangular
        diagonal = T_A.diagonal(dim1=-2, dim2=-1)
        # Column j of Y solves (T_A + T_A[j, j] I) y_j = s_j - sum_{l > j} T_A[j, l] y_l.
        shifted = T_A[:, None] + torch.diag_embed(diagonal[:, :, None].expand(B, k, k))  # (B, j, k, k)
        Z_h, Z_t, Z_c = Z.mH, Z.mT, Z.conj()

        def solve(r: Tensor) -> Tensor:
            # A = Z T_A Z^H and A' = conj(Z) T_A' Z', so Y = Z^H X conj(Z) has T_A Y + Y T_A' = S.
            R = r[:, 1:].reshape(B, k, k)
            S = Z_h @ (0.5 * (R + R.mT)).to(T.dtype) @ Z_c
            Y = torch.empty_like(S)
            for j in range(k - 1, -1, -1):
                y = torch.linalg.solve_triangular(shifted[:, j], S[:, :, j : j + 1], upper=True)
                Y[:, :, j : j + 1] = y
                if j:
                    S[:, :, :j] -= y * T_A[:, None, :j, j]
            X = (Z @ Y @ Z_t).real.to(r.dtype)
            x_E = r[:, 0] + c * (self.g * X[:, :, 0]).sum(-1)
            return torch.cat([x_E[:, None], X.flatten(1)], dim=-1)

        return solve

    def schur(self) -> tuple[Tensor, Tensor]:
        """The complex Schur form M' = Z T Z^H per member: T (B, k, k) upper triangular, Z unitary."""
        if self._schur is None:
            forms = [scipy.linalg.schur(a, output="complex") for a in self.M_t.detach().cpu().numpy()]
            if forms:
                T, Z = (torch.from_numpy(np.stack(part)) for part in zip(*forms))
            else:  # no members
                T = Z = self.M_t.new_empty(self.M_t.shape)
            complex_dtype = torch.promote_types(self.M_t.dtype, torch.complex64)
            self._schur = T.to(self.M_t.device, complex_dtype), Z.to(self.M_t.device, complex_dtype)
        return self._schur
