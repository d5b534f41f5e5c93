"""The payload truth models against conservation laws, equilibria and their limits."""

from __future__ import annotations

import math

import pytest
import torch

from torch_gtddp.flight.truths import TorchTruth
from torch_gtddp.models.payload import RigidPayload, SlingLoad
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params

F64 = torch.float64
MODEL = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))


def _held(model, u: torch.Tensor, s0: torch.Tensor, steps: int, dt: float, substeps: int) -> torch.Tensor:
    """The truth model's states (steps+1, S) from s0 (1, S) with the input u (4,) held, RK4 substeps."""
    truth = TorchTruth(lambda s, c, d, t: model.rates(s, c, torch.zeros_like(c), t), substeps=substeps)
    states = [s0]
    for k in range(steps):
        states.append(truth.step(states[-1], u[None], torch.zeros(1, 0, dtype=F64), k * dt, dt))
    return torch.cat(states)


def _energy(sling: SlingLoad, s: torch.Tensor, force: torch.Tensor) -> torch.Tensor:
    """Kinetic + gravitational energy, less the work potential of a constant force on the vehicle."""
    m_Q, m_L, g = MODEL.params.mass, sling.load_mass, MODEL.params.gravity
    v_Q, v_L = s[..., 6:9], sling.load_velocity(s)
    z_Q, z_L = s[..., 2], sling.load_position(s)[..., 2]
    kinetic = 0.5 * m_Q * (v_Q**2).sum(-1) + 0.5 * m_L * (v_L**2).sum(-1)
    return kinetic + g * (m_Q * z_Q + m_L * z_L) - (force * s[..., :3]).sum(-1)


def test_a_swinging_load_conserves_energy():
    # Hover thrust held, level attitude: the thrust is a constant force m_Q g e3, so
    # kinetic + potential energy less its work potential is conserved.
    sling = SlingLoad(MODEL)
    x = MODEL.hover_state(dtype=F64)[None]
    s0 = sling.hanging(x)
    angle = 0.6
    s0[0, 16:19] = torch.tensor([math.sin(angle), 0.0, -math.cos(angle)], dtype=F64)
    s0[0, 19:22] = torch.tensor([0.0, 1.5, 0.0], dtype=F64)  # tangent to the sphere: a conical swing
    states = _held(sling, torch.zeros(4, dtype=F64), s0, 100, 0.01, substeps=5)
    force = torch.tensor([0.0, 0.0, MODEL.params.mass * MODEL.params.gravity], dtype=F64)
    energy = _energy(sling, states, force)
    assert float((energy - energy[0]).abs().max()) < 1e-8 * float(energy.abs().max() + 1)
    # The load swings (the test is not of a system at rest), and the cable keeps its length.
    assert float(states[:, 16].abs().max()) > 0.5
    assert float((states[:, 16:19].norm(dim=-1) - 1).abs().max()) < 1e-8


def test_the_hanging_equilibrium_is_an_equilibrium():
    sling = SlingLoad(MODEL)
    total = (1 + sling.mass_ratio) * MODEL.params.mass * MODEL.params.gravity
    w = math.sqrt(total / (4 * MODEL.params.thrust_coefficient))  # rotors that carry vehicle and load
    x = MODEL.hover_state(dtype=F64)
    x[12:16] = w
    u = MODEL.input_from_motor_command(torch.full((4,), w, dtype=F64))
    s = sling.hanging(x[None])
    rates = sling.rates(s, u[None], torch.zeros(1, 4, dtype=F64), 0.0)
    assert float(rates.abs().max()) < 1e-9
    assert float(sling.tension(s)) == pytest.approx(sling.load_mass * MODEL.params.gravity, rel=1e-12)


def test_a_short_cable_approaches_the_rigid_payload():
    # A pitch manoeuvre: the load swings on the cable, and ever less as the cable shortens.
    u = torch.tensor([0.3, 0.0, 2e-3, 0.0], dtype=F64)
    steps, x = 30, MODEL.hover_state(dtype=F64)[None]
    rigid = _held(RigidPayload(MODEL), u, x, steps, 0.01, substeps=20)
    gaps = []
    for length in (0.1, 0.01, 0.001):
        sling = SlingLoad(MODEL, length=length)
        flown = sling.observe(_held(sling, u, sling.hanging(x), steps, 0.01, substeps=20))
        gaps.append(float((flown[:, :3] - rigid[:, :3]).norm(dim=-1).max()))
    # The swing, and with it the gap, shrinks in proportion to the length.
    assert gaps[1] < 0.2 * gaps[0] and gaps[2] < 0.2 * gaps[1] and gaps[2] < 1e-4, gaps
    moved = float((rigid[-1, :3] - x[0, :3]).norm())
    assert moved > 0.01  # the manoeuvre does move the vehicle


def test_a_rigid_payload_of_zero_mass_is_the_bare_vehicle():
    x = MODEL.hover_state(dtype=F64)[None] + 0.1
    u, d = torch.randn(1, 4, dtype=F64), torch.zeros(1, 4, dtype=F64)
    torch.testing.assert_close(RigidPayload(MODEL, 0.0).rates(x, u, d, 0.0), MODEL(x, u, d), rtol=1e-14, atol=1e-12)
    heavier = RigidPayload(MODEL, 0.21).rates(x, u, d, 0.0)
    bare = MODEL(x, u, d)
    g = torch.tensor([0.0, 0.0, MODEL.params.gravity], dtype=F64)
    torch.testing.assert_close(heavier[0, 6:9] + g, (bare[0, 6:9] + g) / 1.21)
