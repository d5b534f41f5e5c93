"""The pendulum's rate (eq. 42) as compiled code, for the discrete method's rollout kernel."""

from __future__ import annotations

import numpy as np

from torch_gtddp.discrete.rollout_kernel import rate_kernel


@rate_kernel
def pendulum_rate(x, u, v, t, constants, out):
    """dx/dt of `PendulumDynamics.forward` at one sample, in its order of operations; constants =
    (m g l, damping, inertia)."""
    torque = 0.0
    for i in range(u.shape[0]):
        torque += u[i]
    disturbance = 0.0
    for i in range(v.shape[0]):
        disturbance += v[i]
    out[0] = x[1]
    out[1] = ((torque + disturbance) - constants[1] * x[1] + constants[0] * np.sin(x[0])) / constants[2]
