"""The quadrotor's rate (eq. 44) as compiled code, for the discrete method's rollout kernel."""

from __future__ import annotations

import numpy as np

from torch_gtddp.discrete.rollout_kernel import rate_kernel
from torch_gtddp.models.quadrotor_step import _rate_and_jacobian

SCALARS, MIXER, INPUT_MATRIX = slice(0, 7), slice(7, 23), slice(23, 87)  # the constants' layout


@rate_kernel
def quadrotor_rate(x, u, v, t, constants, out):
    """dx/dt = f(x) + G (u + v) at one sample, by the step kernel's own `_rate_and_jacobian` (its
    F_x computed beside it and dropped); constants = [the kernel's scalars (7), mixer (4 x 4), G (16 x 4)]."""
    mixer = np.ascontiguousarray(constants[MIXER]).reshape((4, 4))
    G = np.ascontiguousarray(constants[INPUT_MATRIX]).reshape((16, 4))
    s = np.zeros(4)
    for i in range(4):
        s[i] = u[i] + (v[i] if i < v.shape[0] else 0.0)
    _rate_and_jacobian(x, s, np.zeros((1, 16)), 0, constants[SCALARS], mixer, G, out, np.zeros((16, 16)), np.zeros(4))
