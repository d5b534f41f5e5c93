"""The learned quadrotor model (training/model.py): forms, adversary channels, derivatives, Problem."""

from __future__ import annotations

import pytest
import torch
from helpers import central_jacobian
from torch.func import hessian, jacrev, vmap

from torch_gtddp import Problem, SolverOptions, solve
from torch_gtddp.models.costs import QuadraticRunningCost, QuadraticTerminalCost
from torch_gtddp.models.quadrotor import QuadrotorDynamics, rotation_matrix
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.training.model import LearnedModelConfig, LearnedQuadrotorDynamics, freeze

VEHICLE = "rotorpy-hummingbird"


@pytest.fixture(autouse=True)
def _float64():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def random_model(**config) -> LearnedQuadrotorDynamics:
    """A frozen model with random (non-zero) weights and normalisation, float64.

    Small hidden layers unless asked: what these tests check (rows, frames, derivatives,
    the solver's interface) does not depend on the width, and the solves run faster.
    """
    config = {"hidden_sizes": (16, 16), **config}
    model = LearnedQuadrotorDynamics(LearnedModelConfig(vehicle=VEHICLE, **config))
    with torch.no_grad():
        for p in model.network.parameters():
            p.copy_(0.5 * torch.randn_like(p))
    model.set_normalization(
        torch.randn(17), 0.5 + torch.rand(17), torch.randn(6), 0.5 + torch.rand(6)
    )
    return freeze(model)


def random_state(batch: int = 3) -> torch.Tensor:
    analytic = QuadrotorDynamics(vehicle_params(VEHICLE))
    x = analytic.hover_state().repeat(batch, 1)
    x[:, :12] += 0.3 * torch.randn(batch, 12)
    x[:, 12:] += 20.0 * torch.randn(batch, 4)
    return x


def test_residual_with_zero_network_is_the_analytic_model():
    # A fresh residual model has a zero last layer; with zero output mean it IS the analytic model.
    model = freeze(LearnedQuadrotorDynamics(LearnedModelConfig(vehicle=VEHICLE)))
    analytic = QuadrotorDynamics(vehicle_params(VEHICLE))
    x, u, v = random_state(), 0.1 * torch.randn(3, 4), 0.1 * torch.randn(3, 4)
    torch.testing.assert_close(model(x, u, v, 0.0), analytic(x, u, v), rtol=0, atol=0)


def test_constant_output_enters_velocity_rows_rotated_and_body_rate_rows_as_is():
    # With the network zeroed, the output is output_mean: a body-frame acceleration c
    # must appear in the world as R c, an angular acceleration a as a.
    model = LearnedQuadrotorDynamics(LearnedModelConfig(vehicle=VEHICLE))
    c, a = torch.tensor([0.3, -0.2, 0.5]), torch.tensor([1.0, 2.0, -3.0])
    model.set_normalization(torch.zeros(17), torch.ones(17), torch.cat((c, a)), torch.ones(6))
    analytic = QuadrotorDynamics(vehicle_params(VEHICLE))
    x, u, v = random_state(), torch.zeros(3, 4), torch.zeros(3, 4)
    difference = model(x, u, v, 0.0) - analytic(x, u, v)
    torch.testing.assert_close(difference[:, 6:9], rotation_matrix(x[:, 3:6]) @ c)
    torch.testing.assert_close(difference[:, 9:12], a.expand(3, 3))
    assert difference[:, :6].abs().max() == 0 and difference[:, 12:].abs().max() == 0


def test_full_form_keeps_kinematic_and_motor_rows_analytic():
    model = random_model(form="full")
    analytic = QuadrotorDynamics(vehicle_params(VEHICLE))
    x, u = random_state(), 0.1 * torch.randn(3, 4)
    out, reference = model(x, u, torch.zeros(3, 4), 0.0), analytic(x, u, torch.zeros(3, 4))
    torch.testing.assert_close(out[:, :6], reference[:, :6])
    torch.testing.assert_close(out[:, 12:], reference[:, 12:])


@pytest.mark.parametrize("form", ["residual", "full"])
@pytest.mark.parametrize("adversary", ["control", "wind"])
def test_jacobians_match_central_differences(form, adversary):
    model = random_model(form=form, wind_input=True, adversary=adversary)
    x = random_state(1)[0]
    u = 0.1 * torch.randn(4)
    v = torch.randn(model.m_v)  # a control deviation, or the wind in m/s
    jx, ju, jv = jacrev(model, argnums=(0, 1, 2))(x, u, v, 0.0)
    torch.testing.assert_close(jx, central_jacobian(lambda z: model(z, u, v, 0.0), x), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ju, central_jacobian(lambda z: model(x, z, v, 0.0), u), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(jv, central_jacobian(lambda z: model(x, u, z, 0.0), v), rtol=1e-5, atol=1e-5)


def test_wind_changes_the_derivative_and_its_jacobian_is_not_zero():
    model = random_model(wind_input=True, adversary="wind")
    assert model.m_v == 3
    x, u = random_state(1)[0], torch.zeros(4)
    jw = jacrev(model, argnums=2)(x, u, torch.zeros(3), 0.0)
    assert jw[6:12].abs().max() > 1e-3 and jw[:6].abs().max() == 0 and jw[12:].abs().max() == 0


def test_fixed_wind_in_control_mode_equals_explicit_wind():
    model = random_model(wind_input=True)
    wind = torch.tensor([2.0, -1.0, 0.3])
    windy = model.with_wind(wind)
    x, u, v = random_state(), 0.1 * torch.randn(3, 4), 0.1 * torch.randn(3, 4)
    torch.testing.assert_close(windy(x, u, v, 0.0), model.state_derivative(x, u + v, wind.expand(3, 3)))
    assert not torch.equal(windy(x, u, v, 0.0), model(x, u, v, 0.0))  # still air by default
    with pytest.raises(ValueError, match="wind_input"):
        random_model().with_wind(wind)


def test_batched_call_matches_per_sample_vmap_and_float32():
    model = random_model(wind_input=True, adversary="wind")
    x, u, w = random_state(5), 0.1 * torch.randn(5, 4), torch.randn(5, 3)
    torch.testing.assert_close(model(x, u, w, 0.0), vmap(model, in_dims=(0, 0, 0, None))(x, u, w, 0.0))
    single = model.float()(x.float(), u.float(), w.float(), 0.0)
    assert single.dtype == torch.float32
    torch.testing.assert_close(single.double(), model.double()(x, u, w, 0.0), rtol=1e-4, atol=1e-3)


def test_bad_configs_and_inputs_are_value_errors():
    with pytest.raises(ValueError, match="adversary"):
        LearnedModelConfig(adversary="wind")  # needs wind_input
    with pytest.raises(ValueError, match="form"):
        LearnedModelConfig(form="linear")
    with pytest.raises(ValueError, match="vehicle"):
        LearnedModelConfig(vehicle="nope")
    model = random_model()
    with pytest.raises(ValueError, match="v"):
        model(random_state(), torch.zeros(3, 4), torch.zeros(3, 3), 0.0)


# A full step (gamma = 1) of Algorithm 1's linearised forward pass: one iteration from zero
# controls is then the saddle point of the local LQ game, which `lq_game_saddle` finds apart.
DISCRETE = SolverOptions(method="discrete", integrator="rk4", max_iter=1, step_rule="fixed", forward_pass="linearized")
# The quadrotor's own continuous tolerances (`solve quadrotor`): one iteration's interface is
# under test here, not the integration error.
CONTINUOUS = SolverOptions(method="continuous", ode_solver="rosenbrock23", rtol=1e-4, atol=1e-6, max_iter=1)


def lq_game_saddle(model, running, terminal, x0: torch.Tensor, dt: float, steps: int) -> torch.Tensor:
    """The stationary point (steps, 4 + m_v) of the cost of the rk4 rollout linearised about zero controls.

    The cost is quadratic in the states and controls, so on the linearised rollout it is a
    quadratic in the stacked controls z; for a zero-sum LQ game its stationary point is the
    trajectory of the feedback saddle point that the backward pass computes. The rollout's
    sensitivity comes from torch.func through ``forward``, not from the model's closed forms.
    """
    def rk4_step(x, z_k, t):
        f = lambda y, s: model(y, z_k[:4], z_k[4:], s)  # noqa: E731
        k1 = f(x, t)
        k2 = f(x + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = f(x + 0.5 * dt * k2, t + 0.5 * dt)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + f(x + dt * k3, t + dt))

    def states(z):
        xs = [x0]
        for k in range(steps):
            xs.append(rk4_step(xs[-1], z[k], torch.tensor(k * dt)))
        return torch.stack(xs)

    zero = torch.zeros(steps, 4 + model.m_v)
    nominal, sensitivity = states(zero), jacrev(states)(zero)  # (N+1, n), (N+1, n, N, m)

    def cost(z):
        xs = nominal + (sensitivity * z).sum((-1, -2))
        stages = sum(running(xs[k], z[k, :4], z[k, 4:], torch.tensor(k * dt)) * dt for k in range(steps))
        return stages + terminal(xs[steps])

    gradient, curvature = jacrev(cost)(zero).reshape(-1), hessian(cost)(zero).reshape(zero.numel(), -1)
    return torch.linalg.solve(curvature, -gradient).reshape(zero.shape)


# Continuous for the wind adversary only: its stiff value ODEs cost 15-40 s a solve on a
# shared 2-core machine. The continuous method calls the dynamics and their derivatives the
# same way whatever m_v, and the control channel (m_v = 4) is solved by the discrete case.
@pytest.mark.parametrize(
    ("options", "adversary"),
    [(DISCRETE, "control"), (DISCRETE, "wind"), (CONTINUOUS, "wind")],
    ids=["discrete-control", "discrete-wind", "continuous-wind"],
)
def test_problem_accepts_the_model_and_gtddp_runs_one_iteration(options, adversary):
    model = random_model(wind_input=True, adversary=adversary)
    with torch.no_grad():  # a small correction, so the hover-to-offset problem stays tame
        model.network[-1].weight.mul_(0.01)
        model.output_mean.zero_()
    x_goal = model.analytic.hover_state()
    x_goal[0] = 0.1
    n, m_v = 16, model.m_v
    Q = torch.diag(torch.cat((torch.full((12,), 1.0), torch.full((4,), 1e-6))))
    # Input weights in the inputs' own scales (thrust ~0.1 N, moments ~1e-3 N m): with unit
    # weights on the moments the value ODEs' fastest mode is so fast that rosenbrock23
    # takes hundreds of steps per iteration (measured: 600 evaluations, 50 s, at t_f = 0.04).
    R_u = torch.diag(torch.tensor([1.0, 1e4, 1e4, 1e4]))
    # The control channel's v moves the thrust and moments as u does: it needs a far larger
    # weight than the wind for Theta_vv to stay negative definite (a saddle point at each knot).
    R_v = 1e4 * R_u if adversary == "control" else 10.0 * torch.eye(3)  # the wind in m/s
    running = QuadraticRunningCost(Q, R_u, R_v, x_goal, scale=0.5)
    terminal = QuadraticTerminalCost(100.0 * Q, x_goal, scale=0.5)
    x0 = model.analytic.hover_state().repeat(2, 1)
    x0[1, 1] = 0.05
    # Two steps: the interface (shapes, m_v, torch.func through the network) is what is
    # under test, and it is the same at any horizon.
    problem = Problem(model, running, terminal, n=n, m_u=4, m_v=m_v, t_f=0.04, dt=0.02, x0=x0, batched=True)
    result = solve(problem, options=options)
    assert torch.isfinite(result.x).all() and torch.isfinite(result.cost).all()
    assert result.iterations.tolist() == [1, 1]
    # The iteration moved both players off their zero initial guess toward / against the goal.
    assert result.u.abs().amax() > 0 and result.v.abs().amax() > 0
    if options.method == "discrete":
        for member in range(2):
            saddle = lq_game_saddle(model, running, terminal, x0[member], problem.dt, 2)
            for got, want in ((result.u[member], saddle[:, :4]), (result.v[member], saddle[:, 4:])):
                torch.testing.assert_close(got, want, rtol=1e-7, atol=1e-9 * float(want.abs().max()))


def _random_model(generator: torch.Generator, **config) -> LearnedQuadrotorDynamics:
    """A learned model with random weights and normalisation (nothing zero), frozen."""
    model = LearnedQuadrotorDynamics(LearnedModelConfig(**config))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.copy_(0.3 * torch.randn(parameter.shape, generator=generator, dtype=parameter.dtype))
        F = model.feature_mean.shape[0]
        model.set_normalization(torch.randn(F, generator=generator, dtype=torch.float64),
                                1 + torch.rand(F, generator=generator, dtype=torch.float64),
                                torch.randn(6, generator=generator, dtype=torch.float64),
                                1 + torch.rand(6, generator=generator, dtype=torch.float64))
    return freeze(model)


@pytest.mark.parametrize("form", ["residual", "full"])
@pytest.mark.parametrize("adversary", ["control", "wind"])
@pytest.mark.parametrize("activation", ["silu", "tanh", "softplus"])
def test_the_closed_form_jacobians_are_reverse_modes(form, adversary, activation):
    from torch_gtddp.models.adversary import WindInputDynamics
    from torch_gtddp.training.features import ALL_FEATURE_GROUPS

    generator = torch.Generator().manual_seed(3)
    model = _random_model(generator, form=form, wind_input=True, adversary=adversary, activation=activation,
                          hidden_sizes=(8, 5), features=ALL_FEATURE_GROUPS, linear_head=True)
    if adversary == "control":
        model = model.with_wind((1.0, -2.0, 0.5))
    M = 5
    x = model.analytic.hover_state().repeat(M, 1)
    x[:, 3:12] += 0.5 * torch.randn(M, 9, generator=generator, dtype=torch.float64)
    x[:, 12:] += 30 * torch.randn(M, 4, generator=generator, dtype=torch.float64)
    u = 0.1 * torch.randn(M, 4, generator=generator, dtype=torch.float64)
    v = torch.randn(M, model.m_v, generator=generator, dtype=torch.float64)
    t = torch.zeros(M, dtype=torch.float64)
    expected = vmap(jacrev(model, argnums=(0, 1, 2)))(x, u, v, t)
    # softplus turns linear past its threshold, where torch's own derivative is exactly 1.
    tolerance = dict(rtol=1e-9, atol=1e-9) if activation == "softplus" else dict(rtol=1e-11, atol=1e-12)
    for got, want in zip(model.jacobians(x, u, v, t), expected):
        torch.testing.assert_close(got, want, **tolerance)
    # The model with the wind as an explicit input (a wind estimate's horizon), with and without
    # its maximiser.
    w = torch.randn(M, 3, generator=generator, dtype=torch.float64)
    for playing in (True, False):
        G = WindInputDynamics(model, playing)
        v_G = v if playing else v[:, :0]
        want = vmap(jacrev(G, argnums=(0, 1, 2)))(x, u, v_G, t, w)
        for got, ref in zip(G.jacobians(x, u, v_G, t, w), want):
            torch.testing.assert_close(got, ref, **tolerance)
