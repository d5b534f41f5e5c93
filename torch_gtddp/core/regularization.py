"""Remark 2: make the local game's curvature blocks definite by clamping their eigenvalues."""

from __future__ import annotations

import torch
from torch import Tensor


def clamp_eigenvalues_below(H: Tensor, floor: float) -> tuple[Tensor, Tensor]:
    """Raise every eigenvalue of the symmetric ``H`` (B, m, m) below ``floor`` to ``floor``.

    Returns the clamped matrix (B, m, m) and the smallest original eigenvalue (B,).
    """
    if H.shape[-1] == 1:  # a 1x1 matrix is its own eigenvalue: skip LAPACK on the common case
        return H.clamp(min=floor), H[:, 0, 0]
    # A diverging member's NaNs must not reach LAPACK; the member is flagged downstream by
    # its non-finite gradient terms.
    eigenvalues, vectors = torch.linalg.eigh(torch.nan_to_num(H))
    clamped = (vectors * eigenvalues.clamp(min=floor).unsqueeze(-2)) @ vectors.mT
    return clamped, eigenvalues[:, 0]


def regularize_hessian(
    H_cc: Tensor, m_u: int, xi_u: float, xi_v: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Remark 2 on the joint control Hessian ``[[H_uu, H_uv], [H_vu, H_vv]]`` (B, m, m).

    H_uu is clamped to eigenvalues >= xi_u and H_vv to eigenvalues <= -xi_v; the cross block
    H_uv is left as it is.

    Returns:
        the regularised (B, m, m); whether H_uu was clamped (B,); whether H_vv was clamped
        (B,); whether H_vv was not negative definite, i.e. the local game has no saddle
        point (B,). The flags are 0/1 in H_cc's dtype.
    """
    H_uu, min_u = clamp_eigenvalues_below(H_cc[:, :m_u, :m_u], xi_u)
    clamped_u = (min_u < xi_u).to(H_cc.dtype)
    if H_cc.shape[-1] == m_u:
        no = torch.zeros_like(clamped_u)
        return H_uu, clamped_u, no, no
    neg_H_vv, min_neg_v = clamp_eigenvalues_below(-H_cc[:, m_u:, m_u:], xi_v)
    top = torch.cat([H_uu, H_cc[:, :m_u, m_u:]], dim=-1)
    bottom = torch.cat([H_cc[:, m_u:, :m_u], -neg_H_vv], dim=-1)
    flags = torch.stack([min_neg_v < xi_v, min_neg_v <= 0]).to(H_cc.dtype)
    return torch.cat([top, bottom], dim=-2), clamped_u, flags[0], flags[1]
