"""The discrete step maps against closed forms on a linear ODE."""

import math

import torch

from torch_gtddp.discrete.discretization import euler_step, rk4_step

DT = torch.float64


def _linear(a):
    return lambda x, u, v, t: a * x + u + v


def test_euler_is_the_first_order_taylor_step():
    x, u, v = torch.tensor([2.0], dtype=DT), torch.zeros(1, dtype=DT), torch.zeros(1, dtype=DT)
    t = torch.zeros((), dtype=DT)
    out = euler_step(_linear(-3.0), 0.1)(x, u, v, t)
    torch.testing.assert_close(out, x * (1 - 0.3))


def test_rk4_is_the_fourth_order_taylor_polynomial_of_exp():
    a, h = -3.0, 0.1
    x, zero, t = torch.tensor([2.0], dtype=DT), torch.zeros(1, dtype=DT), torch.zeros((), dtype=DT)
    out = rk4_step(_linear(a), h)(x, zero, zero, t)
    z = a * h
    torch.testing.assert_close(out, x * (1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24), rtol=1e-14, atol=0)


def test_rk4_error_is_fourth_order_over_a_horizon():
    a, T = -1.3, 1.0
    f = _linear(a)
    x0, zero, t = torch.tensor([1.0], dtype=DT), torch.zeros(1, dtype=DT), torch.zeros((), dtype=DT)
    errors = []
    for steps in (10, 20):
        step, x = rk4_step(f, T / steps), x0
        for _ in range(steps):
            x = step(x, zero, zero, t)
        errors.append(abs(float(x) - math.exp(a * T)))
    assert 14 < errors[0] / errors[1] < 18  # 2^4 = 16
