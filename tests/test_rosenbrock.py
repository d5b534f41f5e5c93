"""The stiff integrator (`torch_gtddp.continuous.rosenbrock`) against closed forms, and its failure handling."""

from __future__ import annotations

import pytest
import torch
from torchdiffeq import odeint

from torch_gtddp.continuous import rosenbrock
from torch_gtddp.continuous.integration import _Field, _worst_member_rms

F64 = torch.float64
RATES = torch.tensor([1.0, 1e3, 1e5], dtype=F64)  # one mild and two stiff members


def _tracking(rates: torch.Tensor):
    """y' = -lambda (y - cos t) - sin t, solved by y = cos t + (y0 - 1) exp(-lambda t)."""
    return lambda t, y: -rates[:, None].to(y.dtype) * (y - torch.cos(t)) - torch.sin(t)


def _tracking_solution(times: torch.Tensor, y0: float, rates: torch.Tensor) -> torch.Tensor:
    return torch.cos(times)[:, None] + (y0 - 1) * torch.exp(-rates * times[:, None])  # (T, B)


@pytest.mark.parametrize("rtol", [1e-3, 1e-5])
def test_stiff_tracking_problem_matches_its_closed_form(rtol):
    times = torch.linspace(0, 1, 11, dtype=F64)
    field = _Field(_tracking(RATES), torch.full((3, 1), 2.0, dtype=F64), 1e8)
    y = rosenbrock.integrate(field, times, rtol, 1e-2 * rtol, _worst_member_rms)
    error = (y[..., 0] - _tracking_solution(times, 2.0, RATES)).abs().max()
    assert error < 50 * rtol
    assert not field.stopped.any()


def test_step_size_is_set_by_accuracy_not_by_the_stiff_mode():
    times = torch.linspace(0, 0.5, 6, dtype=F64)
    rates, tolerances = RATES[1:2] * 10, dict(rtol=1e-6, atol=1e-8)  # lambda = 1e4
    stiff = _Field(_tracking(rates), torch.full((1, 1), 2.0, dtype=F64), 1e8)
    y = rosenbrock.integrate(stiff, times, norm=_worst_member_rms, **tolerances)
    explicit = _Field(_tracking(rates), torch.full((1, 1), 2.0, dtype=F64), 1e8)
    odeint(explicit, explicit.y0, times, method="dopri5", **tolerances)
    # dopri5 is held to |h lambda| < 3.3 after the transient: over 1500 steps of 6 evaluations.
    assert explicit.nfe > 6 * 1500
    assert stiff.nfe < explicit.nfe / 4  # an order-2 method: accuracy, not stability, sets its step
    torch.testing.assert_close(y[:, 0, 0], _tracking_solution(times, 2.0, rates)[:, 0], rtol=0, atol=1e-5)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("reverse", [False, True])
def test_coupled_stiff_linear_system_matches_the_matrix_exponential(dtype, reverse):
    # Non-normal, eigenvalues -1 and -2e4: the slow mode is fed by the fast one.
    A = torch.tensor([[-1.0, 50.0], [0.0, -2e4]], dtype=F64)
    if reverse:  # integrate y' = -A y backwards in time: stable in the direction of integration
        A = -A
    y0 = torch.tensor([[1.0, 1.0], [0.0, -2.0]], dtype=F64)
    times = torch.linspace(0, 0.5, 6, dtype=F64)
    start = times[-1] if reverse else times[0]
    exact = torch.stack([y0 @ torch.linalg.matrix_exp(A * (t - start)).T for t in times])  # (T, B, 2)
    field = _Field(lambda t, y: y @ A.T.to(dtype), y0.to(dtype), 1e8)
    rtol = 1e-6 if dtype == F64 else 1e-4
    y = rosenbrock.integrate(field, times.to(dtype), rtol, 1e-2 * rtol, _worst_member_rms, reverse=reverse)
    assert y.dtype == dtype
    torch.testing.assert_close(y.to(F64), exact, rtol=0, atol=100 * rtol)


def test_a_member_that_blows_up_is_stopped_and_the_others_finish_as_alone():
    # y' = y^2 from y0 = 1 reaches infinity at t = 1; the other member is the mild tracker.
    def rates(t, y):
        return torch.cat([y[:1] ** 2, -(y[1:] - torch.cos(t)) - torch.sin(t)])

    times = torch.linspace(0, 2, 5, dtype=F64)
    field = _Field(rates, torch.tensor([[1.0], [2.0]], dtype=F64), 1e6)
    y = rosenbrock.integrate(field, times, 1e-6, 1e-8, _worst_member_rms)
    assert field.failed(y.transpose(0, 1)).tolist() == [True, False]
    alone = _Field(lambda t, y: -(y - torch.cos(t)) - torch.sin(t), torch.tensor([[2.0]], dtype=F64), 1e6)
    y_alone = rosenbrock.integrate(alone, times, 1e-6, 1e-8, _worst_member_rms)
    exact = _tracking_solution(times, 2.0, torch.ones(1, dtype=F64))[:, 0]
    torch.testing.assert_close(y[:, 1, 0], exact, rtol=0, atol=1e-4)
    torch.testing.assert_close(y_alone[:, 0, 0], exact, rtol=0, atol=1e-4)
