"""The quadrotor's step kernel (models/quadrotor_step.py) equals torch.func's Jacobians of the torch step map."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.func import jacrev, vmap

from tests.test_learned_model import _random_model
from torch_gtddp.core import derivatives
from torch_gtddp.discrete.discretization import STEP_MAPS
from torch_gtddp.models import quadrotor_step
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.mpc import kernels
from torch_gtddp.mpc.task import RateDisturbance

F64 = torch.float64
TOL = dict(rtol=1e-10, atol=1e-10)


def _knots(model, M, m_v, seed):
    """M states far from hover (angles of order 1, rotor speeds +-30 %), inputs and rate offsets."""
    g = torch.Generator().manual_seed(seed)
    x = model.hover_state().expand(M, 16).clone()
    x[:, :12] += torch.randn(M, 12, generator=g, dtype=F64) * torch.tensor([1.0] * 3 + [0.8] * 3 + [2.0] * 6,
                                                                          dtype=F64)
    x[:, 12:] *= 1 + 0.3 * torch.randn(M, 4, generator=g, dtype=F64).tanh()
    scale = 0.3 if model.input == "wrench" else 30.0
    u = scale * torch.randn(M, 4, generator=g, dtype=F64)
    v = scale * torch.randn(M, m_v, generator=g, dtype=F64)
    return x, u, v, torch.rand(M, generator=g, dtype=F64), torch.randn(M, 16, generator=g, dtype=F64)


def _reference(model, integrator, dt, x, u, v, t, offset):
    """x_next and its Jacobians in (x, u, v) by torch.func, from the torch step of F + offset."""
    m_v = v.shape[-1]

    def rate(x, u, v, t, offset):
        return model(x, u, torch.cat([v, v.new_zeros(4 - m_v)]), t) + offset

    step = STEP_MAPS[integrator](rate, dt)
    return (vmap(step)(x, u, v, t, offset), *vmap(jacrev(step, argnums=(0, 1, 2)))(x, u, v, t, offset))


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
@pytest.mark.parametrize("vehicle, input, m_v", [("rotorpy-hummingbird", "wrench", 4), ("grasp", "wrench", 2),
                                                 ("grasp", "rotor_speeds", 4)])
def test_the_kernel_equals_torch_func_of_the_step(integrator, vehicle, input, m_v):
    model = QuadrotorDynamics(vehicle_params(vehicle), input=input)
    x, u, v, t, offset = _knots(model, 70, m_v, seed=1)  # one block of 64 knots and a part of the next
    for rate_offset in (offset, None):
        got = model.linearized_step(x, u, v, t, integrator=integrator, dt=0.01, rate_offset=rate_offset)
        want = _reference(model, integrator, 0.01, x, u, v, t, torch.zeros_like(x) if rate_offset is None else offset)
        for name, a, b in zip(("x_next", "A", "B_u", "B_v"), got, want):
            torch.testing.assert_close(a, b, **TOL, msg=name)


def test_float32_knots_give_float32_results_close_to_float64():
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    x, u, v, t, offset = _knots(model, 5, 4, seed=2)
    wide = model.linearized_step(x, u, v, t, integrator="rk4", dt=0.01, rate_offset=offset)
    narrow = model.linearized_step(*(a.float() for a in (x, u, v, t)), integrator="rk4", dt=0.01,
                                   rate_offset=offset.float())
    for a, b in zip(narrow, wide):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, rtol=1e-4, atol=1e-4)


def test_the_step_jacobians_take_the_kernel_and_give_way_to_the_torch_chain_where_it_cannot_run():
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    x, u, v, t, _ = _knots(model, 6, 4, seed=3)
    want = _reference(model, "rk4", 0.01, x, u, v, t, torch.zeros_like(x))
    calls = []
    model.linearized_step = lambda *a, **k: calls.append(1) or QuadrotorDynamics.linearized_step(model, *a, **k)
    chain = derivatives.step_jacobians(model, "rk4", 0.01, with_value=True)
    for a, b in zip(chain(x, u, v, t), want):
        torch.testing.assert_close(a, b, **TOL)
    assert calls  # the kernel ran

    # With a graph to follow, the torch chain runs (and its result carries the graph).
    assert model.linearized_step(x.requires_grad_(), u, v, t, integrator="rk4", dt=0.01) is None
    x_next, A, _, _ = chain(x, u, v, t)
    assert A.requires_grad
    x.requires_grad_(False)
    # Under a torch.func transform too: the step's value differentiated through the chain.
    value = lambda x_: chain(x_[None], u[:1], v[:1], t[:1])[0][0]  # noqa: E731
    torch.testing.assert_close(jacrev(value)(x[0]), want[1][0], **TOL)
    # A step the kernel does not know, and a subclass with other dynamics.
    assert model.linearized_step(x, u, v, t, integrator="midpoint", dt=0.01) is None

    class Heavier(QuadrotorDynamics):
        def drift(self, x):
            return 2.0 * super().drift(x)

    assert Heavier(vehicle_params("rotorpy-hummingbird")).linearized_step(x, u, v, t, integrator="rk4",
                                                                          dt=0.01) is None


def test_a_rate_disturbance_moves_the_stages_of_the_kernels_step():
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    x, u, v, t, _ = _knots(model, 8, 4, seed=4)
    # On the velocity rows (the MPC's estimate) d moves the value only: the quadrotor's F_x does not
    # depend on the velocity. On an angle and the body rates it moves the Jacobians too.
    d = torch.randn(8, 4, generator=torch.Generator().manual_seed(5), dtype=F64)
    disturbed = RateDisturbance(model, (3, 9, 10, 11), 16)
    step = STEP_MAPS["rk4"](disturbed, 0.01)
    want = (vmap(step)(x, u, v, t, d), *vmap(jacrev(step, argnums=(0, 1, 2)))(x, u, v, t, d))
    got = disturbed.linearized_step(x, u, v, t, d, integrator="rk4", dt=0.01)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, **TOL)
    # The disturbance does change them: the value and A at d = 0 differ by far more than rounding.
    still = disturbed.linearized_step(x, u, v, t, 0 * d, integrator="rk4", dt=0.01)
    assert (still[0] - got[0]).abs().max() > 1e-3 and (still[1] - got[1]).abs().max() > 1e-9


def test_the_parallel_compilations_are_cached_apart_and_equal_the_serial_ones():
    # numba's cache keys machine code by the function's name and line, not its flags: one
    # function compiled serially and in parallel under the same name shared one cache entry.
    pairs = [(quadrotor_step._SERIAL, quadrotor_step._PARALLEL), *zip(kernels._SERIAL, kernels._PARALLEL)]
    for serial, parallel in pairs:
        assert serial._cache._impl._filename_base != parallel._cache._impl._filename_base
        assert parallel.targetoptions.get("parallel") and not serial.targetoptions.get("parallel")
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    x, u, v, _, offset = (a.numpy() for a in _knots(model, 300, 4, seed=6))
    constants = (np.array([1.0, 9.81, 1e-3, 2e-3, 3e-3, 20.0, 400.0]), np.array(model._mixer),
                 np.array(model._constant_values["input_matrix"]), 0.01, quadrotor_step.NODES["rk4"],
                 quadrotor_step.WEIGHTS["rk4"])
    results = []
    for kernel in (quadrotor_step._SERIAL, quadrotor_step._PARALLEL):
        out = (np.empty((300, 16)), np.empty((300, 16, 16)), np.empty((300, 16, 4)), np.empty((300, 16, 4)))
        kernel(x, u, v, offset, *constants, *out)
        results.append(out)
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)  # each knot's arithmetic is its own


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_the_step_chain_on_a_learned_models_jacobians_equals_torch_func(integrator):
    model = _random_model(torch.Generator().manual_seed(7), form="residual", hidden_sizes=(8, 5))
    x, u, v, t, _ = _knots(model.analytic, 6, model.m_v, seed=8)
    chain = derivatives.step_jacobians(model, integrator, 0.01, with_value=True, batched=True)
    step = STEP_MAPS[integrator](model, 0.01)
    want = (vmap(step)(x, u, v, t), *vmap(jacrev(step, argnums=(0, 1, 2)))(x, u, v, t))
    for a, b in zip(chain(x, u, v, t), want):
        torch.testing.assert_close(a, b, **TOL)


def test_the_kernels_jacobians_join_without_a_copy_and_other_blocks_are_concatenated():
    model = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    x, u, v, t, offset = _knots(model, 12, 4, seed=6)
    _, A, B_u, B_v = model.linearized_step(x, u, v, t, integrator="rk4", dt=0.01, rate_offset=offset)
    blocks = tuple(a.reshape(3, 4, *a.shape[1:]) for a in (A, B_u, B_v))  # as a horizon reshapes them
    joined = derivatives.joined_columns(blocks)
    torch.testing.assert_close(joined, torch.cat(blocks, dim=-1), rtol=0, atol=0)
    assert joined.data_ptr() == A.data_ptr() and joined.is_contiguous()  # a view, not a copy
    apart = (A.clone(), B_u.clone(), B_v.clone())
    joined = derivatives.joined_columns(apart)
    assert joined.data_ptr() not in {a.data_ptr() for a in apart}
    torch.testing.assert_close(joined, torch.cat(apart, dim=-1), rtol=0, atol=0)
    swapped = derivatives.joined_columns((B_u, A, B_v))  # side by side, but not in this order
    torch.testing.assert_close(swapped, torch.cat((B_u, A, B_v), dim=-1), rtol=0, atol=0)
