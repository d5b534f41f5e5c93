"""The learned model's step kernel (training/learned_step.py) equals torch.func's Jacobians of the torch step map."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.func import jacrev, vmap

from tests.test_learned_model import _random_model
from torch_gtddp.core import derivatives
from torch_gtddp.discrete.discretization import STEP_MAPS
from torch_gtddp.models.adversary import WindInputDynamics, WithoutAdversary
from torch_gtddp.mpc.task import RateDisturbance
from torch_gtddp.training.features import ALL_FEATURE_GROUPS
from torch_gtddp.training.model import LearnedQuadrotorDynamics

F64 = torch.float64
TOL = dict(rtol=1e-10, atol=1e-10)


def _model(seed=3, **config):
    """A learned model with random weights, its features normalised over the states of `_knots` as
    training would (inputs of order one to the network: random scales would give it features of
    order 1e3 and derivatives of order 1e11, whose rounding no tolerance of 1e-10 survives)."""
    config = {"wind_input": True, "hidden_sizes": (8, 5), "features": ALL_FEATURE_GROUPS, "linear_head": True,
              **config}
    model = _random_model(torch.Generator().manual_seed(seed), **config)
    x, u, v, _, w, _ = _knots(model, 200, seed=seed)
    features = model.features(x, u, w if model.config.wind_input else torch.zeros_like(w))
    model.set_normalization(features.mean(0), features.std(0) + 1e-3, model.output_mean, model.output_scale)
    control = config.get("adversary", "control") == "control"
    return model.with_wind((1.0, -2.0, 0.5)) if control and config["wind_input"] else model


def _knots(model, M, seed=1):
    """M states far from hover (angles and rates of order 0.5, rotor speeds +-30 rad/s), inputs,
    winds and rate offsets."""
    g = torch.Generator().manual_seed(seed)
    x = model.analytic.hover_state().repeat(M, 1)
    x[:, 3:12] += 0.5 * torch.randn(M, 9, generator=g, dtype=F64)
    x[:, 12:] += 30 * torch.randn(M, 4, generator=g, dtype=F64)
    u = 0.1 * torch.randn(M, 4, generator=g, dtype=F64)
    v = torch.randn(M, model.m_v, generator=g, dtype=F64)
    return x, u, v, torch.zeros(M, dtype=F64), torch.randn(M, 3, generator=g, dtype=F64), \
        torch.randn(M, 16, generator=g, dtype=F64)


def _reference(fn, integrator, x, u, v, t, *rest, offset=None, dt=0.01):
    """x_next and its Jacobians in (x, u, v) by torch.func, from the torch step of fn (+ offset)."""
    offset = torch.zeros_like(x) if offset is None else offset

    def rate(x, u, v, t, offset, *rest):
        return fn(x, u, v, t, *rest) + offset

    step = STEP_MAPS[integrator](rate, dt)
    return (vmap(step)(x, u, v, t, offset, *rest), *vmap(jacrev(step, argnums=(0, 1, 2)))(x, u, v, t, offset, *rest))


def _assert_equal(got, want, tolerance=TOL):
    assert got is not None
    for name, a, b in zip(("x_next", "A", "B_u", "B_v"), got, want):
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, **tolerance, msg=name)


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
@pytest.mark.parametrize("form", ["residual", "full"])
@pytest.mark.parametrize("adversary", ["control", "wind"])
def test_the_kernel_equals_torch_func_of_the_step(integrator, form, adversary):
    model = _model(form=form, adversary=adversary)
    x, u, v, t, _, offset = _knots(model, 70)  # one block of 64 knots and a part of the next
    for rate_offset in (offset, None):
        got = model.linearized_step(x, u, v, t, integrator=integrator, dt=0.01, rate_offset=rate_offset)
        _assert_equal(got, _reference(model, integrator, x, u, v, t, offset=rate_offset))


@pytest.mark.parametrize("config", [
    {"activation": "tanh", "features": ("airspeed_body", "body_rates", "input"), "linear_head": False},
    {"activation": "softplus", "hidden_sizes": (6,)},
    {"hidden_sizes": ()},  # the linear head alone
    {"hidden_sizes": (), "linear_head": False, "wind_input": False},  # the analytic model, as a learned one
])
def test_other_networks_features_and_heads(config):
    model = _model(seed=5, **config)
    x, u, v, t, _, offset = _knots(model, 9)
    got = model.linearized_step(x, u, v, t, integrator="rk4", dt=0.02, rate_offset=offset)
    _assert_equal(got, _reference(model, "rk4", x, u, v, t, offset=offset, dt=0.02))


@pytest.mark.parametrize("adversary", ["control", "wind"])
def test_the_wrappers_pass_the_kernel_on(adversary):
    """The model with the wind as an explicit input (a wind estimate's horizon), with and without its
    maximiser; the model without a maximiser (DDP); the model with a rate disturbance."""
    model = _model(adversary=adversary)
    x, u, v, t, w, offset = _knots(model, 7)
    for with_maximiser in (True, False):
        G = WindInputDynamics(model, with_maximiser)
        v_in = v if with_maximiser else v[:, :0]
        _assert_equal(G.linearized_step(x, u, v_in, t, w, integrator="rk4", dt=0.01),
                      _reference(G, "rk4", x, u, v_in, t, w))
    ddp = WithoutAdversary(model, model.m_v)
    _assert_equal(ddp.linearized_step(x, u, v[:, :0], t, integrator="rk4", dt=0.01),
                  _reference(ddp, "rk4", x, u, v[:, :0], t))
    disturbed = RateDisturbance(model, (6, 7, 8), 16)
    d = offset[:, :3]
    _assert_equal(disturbed.linearized_step(x, u, v, t, d, integrator="rk4", dt=0.01),
                  _reference(disturbed, "rk4", x, u, v, t, d))


def test_the_wind_step_is_the_steps_derivative_in_the_wind():
    model = _model(adversary="control")
    x, u, _, t, w, _ = _knots(model, 5)
    G = WindInputDynamics(model, True)
    x_next, by_wind = G.wind_step(x, u, w, dt=0.01)

    def step(x, u, w):
        v = torch.zeros(4, dtype=F64)
        return STEP_MAPS["rk4"](lambda x, u, v, t, w: G(x, u, v, t, w), 0.01)(x, u, v, torch.zeros((), dtype=F64), w)

    torch.testing.assert_close(x_next, vmap(step)(x, u, w), **TOL)
    torch.testing.assert_close(by_wind, vmap(jacrev(step, argnums=2))(x, u, w), **TOL)


def test_float32_knots_give_float32_results_close_to_float64():
    model = _model()
    x, u, v, t, _, offset = _knots(model, 5)
    wide = model.linearized_step(x, u, v, t, integrator="rk4", dt=0.01, rate_offset=offset)
    narrow = model.float().linearized_step(*(a.float() for a in (x, u, v, t)), integrator="rk4", dt=0.01,
                                           rate_offset=offset.float())
    for a, b in zip(narrow, wide):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, rtol=1e-4, atol=1e-3)


def test_the_step_jacobians_take_the_kernel_and_it_gives_way_where_it_cannot_run():
    model = _model()
    x, u, v, t, _, _ = _knots(model, 6)
    want = _reference(model, "rk4", x, u, v, t)
    calls = []
    model.linearized_step = lambda *a, **k: calls.append(1) or LearnedQuadrotorDynamics.linearized_step(model, *a, **k)
    chain = derivatives.step_jacobians(model, "rk4", 0.01, with_value=True, batched=True)
    _assert_equal(chain(x, u, v, t), want)
    assert calls  # the kernel ran
    del model.linearized_step

    step = dict(integrator="rk4", dt=0.01)
    assert model.linearized_step(x.requires_grad_(), u, v, t, **step) is None  # a graph to follow
    x = x.detach()
    assert model.linearized_step(x, u, v, t, integrator="midpoint", dt=0.01) is None

    class Other(LearnedQuadrotorDynamics):  # a subclass may change the dynamics
        def forward(self, x, u, v, t=None):
            return 2 * super().forward(x, u, v, t)

    other = Other(model.config)
    other.load_state_dict(model.state_dict())
    assert other.linearized_step(x, u, v, t, **step) is None
    relu = _model()
    relu.network = nn.Sequential(nn.Linear(47, 4, dtype=F64), nn.ReLU(), nn.Linear(4, 6, dtype=F64))
    assert relu.linearized_step(x, u, v, t, **step) is None  # an activation the kernel does not know


def test_the_kernel_follows_the_weights_after_they_change_in_place():
    """The kernel's arguments are kept on the model between calls; a training step that changes
    the weights in place, or new normalisations, must reach the next call."""
    model = _model(hidden_sizes=(6,))
    x, u, v, t, _, _ = _knots(model, 5)
    step = dict(integrator="rk4", dt=0.01)
    before = model.linearized_step(x, u, v, t, **step)
    with torch.no_grad():
        model.network[0].weight.mul_(1.5)
        model.linear_head.bias.add_(0.1)
    model.set_normalization(model.feature_mean + 0.1, model.feature_scale, model.output_mean, model.output_scale)
    after = model.linearized_step(x, u, v, t, **step)
    assert not torch.allclose(after[1], before[1])
    _assert_equal(after, _reference(model, "rk4", x, u, v, t))
