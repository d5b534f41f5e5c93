"""The value ODEs' Jacobian as the Lyapunov operator it is, solved by Bartels-Stewart.

In [E, V_hat] (`method.value_rates`) the Jacobian of the rates is W -> -(M'W + W M) on
V_hat, M = F_hat + G_hat [l, K] the local game's closed loop, plus one row for E that reads
the first column of W. A rosenbrock step solves (I - c J) k = r three times: as a dense
(1+(n+1)^2)-square system that is an LU of 290 x 290 per member on the flip (2.4e7 flops,
0.12 s a step at B = 64), where the Lyapunov equation

    A X + X A' = R,  A = I/2 + c M',

takes a real Schur form of the (n+1)-square M' and one quasi-triangular Sylvester solve
(Bartels and Stewart, Comm. ACM 15 (1972); LAPACK's trsyl). The Schur form is the step's:
every attempt with another c reuses it. Its eigenvectors will not do instead: along the
flip M' is near defective (eigenvector condition numbers 1e6 at the median, some singular).

torch has neither a Schur decomposition nor a Sylvester solver, so scipy's (LAPACK gees and
trsyl) run per member on the CPU; the changes of basis stay on the tensors' device.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.linalg
import torch
from scipy.linalg.lapack import get_lapack_funcs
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
        T_A = (c * T + 0.5 * torch.eye(k, dtype=T.dtype)).numpy()  # Z'AZ, quasi-upper-triangular
        trsyl = get_lapack_funcs("trsyl", (T_A,))

        def solve(r: Tensor) -> Tensor:
            # A = Z T_A Z', so Y = Z'XZ solves T_A Y + Y T_A' = Z'RZ.
            R = r[:, 1:].reshape(B, k, k)
            S = (Z.mT @ (0.5 * (R + R.mT)) @ Z).cpu().numpy()
            Y = np.empty_like(S)
            for b in range(B):
                y, scale, _ = trsyl(T_A[b], T_A[b], S[b], tranb="T")  # scale < 1 only against overflow
                Y[b] = y / scale
            X = Z @ torch.from_numpy(Y).to(Z.device) @ Z.mT
            x_E = r[:, 0] + c * (self.g * X[:, :, 0]).sum(-1)
            return torch.cat([x_E[:, None], X.flatten(1)], dim=-1)

        return solve

    def schur(self) -> tuple[Tensor, Tensor]:
        """The real Schur form M' = Z T Z' per member: T (B, k, k) on the CPU, quasi-upper-
        triangular (2 x 2 blocks for complex pairs), and Z orthogonal on M's device."""
        if self._schur is None:
            forms = [scipy.linalg.schur(a, output="real") for a in self.M_t.detach().cpu().numpy()]
            if forms:
                T, Z = (torch.from_numpy(np.stack(part)) for part in zip(*forms))
            else:  # no members
                T = Z = self.M_t.detach().cpu().new_empty(self.M_t.shape)
            self._schur = T, Z.to(self.M_t.device)
        return self._schur
