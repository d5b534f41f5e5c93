"""Continuous method: a batch member ends as it would alone, to the ODE tolerance.

The batch shares one adaptive step, controlled by the worst member's scaled error
(`continuous.integration._worst_member_rms`), so a member in a batch takes steps no longer than
alone and each is integrated to rtol*|y| + atol per step: the two differ by the integration
error of one solve. Remark 2 is switched per member, so a member whose L_cc is definite is
solved unregularised whatever the others need.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torch_gtddp import SolverOptions, Status, solve
from torch_gtddp.continuous.value_odes import _LocalGame
from torch_gtddp.models.pendulum import pendulum_problem

F64 = torch.float64


def test_remark2_is_switched_per_member():
    # Point 0 has L_uu > 0 and L_vv < 0 (2x2 blocks, where the clamp goes through eigh and
    # would change a definite matrix by rounding); point 1 has an indefinite L_vv.
    n, m_u, m_v = 3, 2, 2
    m = m_u + m_v
    F_x = torch.randn(2, n, n, dtype=F64)
    F_c = torch.randn(2, n, m, dtype=F64)
    L_z = torch.randn(2, n + m, dtype=F64)
    a = torch.randn(2, n + m, n + m, dtype=F64)
    L_zz = 0.1 * (a + a.mT)
    L_zz[:, n : n + m_u, n : n + m_u] = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=F64)
    L_zz[:, n + m_u :, n + m_u :] = torch.tensor([[-2.0, 0.5], [0.5, -1.0]], dtype=F64)
    L_zz[1, n + m_u :, n + m_u :] = torch.tensor([[-2.0, 0.5], [0.5, 1.0]], dtype=F64)  # indefinite
    V_x = torch.randn(2, n, dtype=F64)
    b = torch.randn(2, n, n, dtype=F64)
    V_xx = b @ b.mT
    args = (F_x, F_c, L_z, L_zz, V_x, V_xx)
    per_member = _LocalGame(n, m_u, torch.tensor([False, True]), 1e-8, 1e-8)(*args)
    alone_plain = _LocalGame(n, m_u, None, 1e-8, 1e-8)(*(x[:1] for x in args))
    alone_clamped = _LocalGame(n, m_u, torch.tensor([True]), 1e-8, 1e-8)(*(x[1:] for x in args))
    for batched, plain, clamped in zip(per_member, alone_plain, alone_clamped):
        torch.testing.assert_close(batched[:1], plain, rtol=1e-14, atol=0)
        torch.testing.assert_close(batched[1:], clamped, rtol=1e-14, atol=0)
    assert not torch.allclose(per_member[0][1:], _LocalGame(n, m_u, None, 1e-8, 1e-8)(*(x[1:] for x in args))[0])


@pytest.mark.outcome
def test_pendulum_members_end_as_alone_to_the_ode_tolerance():
    rtol, atol = 1e-5, 1e-7
    options = SolverOptions.paper(method="continuous", max_iter=20, rtol=rtol, atol=atol)
    problem = pendulum_problem(dt=0.05, batch=2, spread=1.0)
    whole = solve(problem, options=options)
    assert all(s is Status.CONVERGED for s in whole.status), whole.messages
    # Member 0 (the lower cost) does not steer the shared step: the case where a batch
    # changes what a member gets. Its stopping iteration may differ from alone (the
    # convergence test sees differences at the tolerance); the result still agrees.
    for b in (0,):
        one = dict(x0=problem.x0[b : b + 1], u_init=problem.u_init[b : b + 1], v_init=problem.v_init[b : b + 1])
        alone = solve(dataclasses.replace(problem, **one), options=options)
        # Measured (dt = 0.02, 4 starts): |dJ| <= 0.012 rtol |J| at rtol = 1e-6 and 1e-8,
        # |du| <= 0.7 rtol (|u| up to ~5): a bound of rtol |J| + atol and 10 (rtol |u| + atol)
        # leaves a margin of 10-100 and still fails for a coupling beyond the tolerance.
        J = float(alone.cost[0])
        assert abs(float(whole.cost[b]) - J) <= rtol * abs(J) + atol
        scale = float(alone.u.abs().max())
        assert float((whole.u[b] - alone.u[0]).abs().max()) <= 10 * (rtol * scale + atol)
