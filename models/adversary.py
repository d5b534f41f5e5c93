"""Where a quadrotor model's maximiser acts, and the same model without one (for DDP).

A learned model (`torch_gtddp.training.model.LearnedQuadrotorDynamics`) can take the
maximiser in the control channel (v (4,) adds to u, the paper's eq. 44) or as the wind
(v (3,) is the wind velocity [m/s, world], for a model trained with wind input), and so can
the analytic model with rotorpy's aerodynamics (`torch_gtddp.models.aero_quadrotor`, which
always takes the wind); the drag-free analytic model only in the control channel.
"""

from __future__ import annotations

import copy
import dataclasses

import torch
from torch import Tensor, nn

from torch_gtddp.models.quadrotor import CONTROL_DIM, STATE_DIM, QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params

ADVERSARY_KINDS = ("control", "wind")


class WithoutAdversary(nn.Module):
    """``F(x, u, 0_{m_v})``: the DDP problem's dynamics, given an empty v."""

    def __init__(self, model: nn.Module, m_v: int) -> None:
        super().__init__()
        self.model = model
        self.model_m_v = m_v
        self.time_invariant = bool(getattr(model, "time_invariant", False))
        own = getattr(model, "jacobians", None)
        if callable(own):  # the model's own Jacobians, F_v empty
            self.jacobians = lambda x, u, v, t, *p: own(x, u, self._zeros(u), t)[:2] + (v.new_zeros(*x.shape, 0),)
        own_step = getattr(model, "linearized_step", None)
        if callable(own_step):  # the model's own step kernel, B_v empty
            self.linearized_step = lambda x, u, v, t, *p, **step: _without_v(own_step(x, u, self._zeros(u), t, **step))
        own_rate = getattr(model, "rate_kernel", None)
        if callable(own_rate):  # a compiled rate reads an empty v as zeros
            self.rate_kernel = own_rate

    def _zeros(self, u: Tensor) -> Tensor:
        return torch.zeros(*u.shape[:-1], self.model_m_v, dtype=u.dtype, device=u.device)

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> Tensor:
        return self.model(x, u, self._zeros(u), t)


def _without_v(linearized: tuple | None) -> tuple | None:
    """(x_next, A, B_u, B_v) with B_v's columns dropped (None stays None)."""
    return None if linearized is None else (*linearized[:3], linearized[3][..., :0])


class WindInputDynamics(nn.Module):
    """``G(x, u, v, t, w)``: a wind-input model's dynamics with the wind w (..., 3) [m/s, world]
    added to what it sees, its maximiser as in ``F(x, u, v, t)`` (``G(x, u, v, t, 0) = F``): in
    the control channel v adds to u and the wind is the model's fixed one plus w; in the wind
    channel v is the wind's deviation from w; without a maximiser (``adversary`` False, v empty)
    the wind is the model's fixed one plus w."""

    def __init__(self, model: nn.Module, adversary: bool) -> None:
        super().__init__()
        self.model, self.adversary = model, adversary
        self.kind = model.config.adversary
        self.time_invariant = bool(getattr(model, "time_invariant", False))
        if not callable(getattr(model, "input_jacobians", None)):  # then torch.func differentiates G
            self.jacobians = None
        if callable(getattr(model, "input_linearized_step", None)):
            self.linearized_step = self._linearized_step  # a learned model's step kernel

    def _inputs(self, u: Tensor, v: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        """What reaches the model: the input u_in and the wind."""
        if self.adversary and self.kind == "wind":
            return u, v + w
        base = self.model.wind if self.kind == "control" else torch.zeros_like(self.model.wind)
        return (u + v if self.adversary else u), base.to(w.dtype) + w

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor, w: Tensor) -> Tensor:
        return self.model.state_derivative(x, *self._inputs(u, v, w))

    def _linearized_step(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor, w: Tensor, **step) -> tuple | None:
        """The step of G at the wind w (M, 3) and its Jacobians, in the learned model's kernel
        (its ``input_linearized_step``), or None where the torch path must run."""
        step_of = self.model.input_linearized_step
        if self.adversary and self.kind == "wind":  # v is the wind's deviation from w
            return step_of(x, u, v, w, "wind", **step)
        return step_of(x, u, v, self._inputs(u, v, w)[1], "input" if self.adversary else "none", **step)

    def wind_step(self, x: Tensor, u: Tensor, w: Tensor, *, dt: float) -> tuple[Tensor, Tensor] | None:
        """The RK4 step of length dt of G(x, u, 0, t, w) from x (M, 16) under u (M, 4) and the wind
        w (M, 3), and its Jacobian in w (M, 16, 3), in a learned model's step kernel; None where
        there is none (a wind estimate then differentiates the step itself)."""
        if not callable(getattr(self, "linearized_step", None)):
            return None
        base = self.model.wind if self.kind == "control" else torch.zeros_like(self.model.wind)
        done = self.model.input_linearized_step(x, u, w, base, "wind", integrator="rk4", dt=dt)
        return None if done is None else (done[0], done[3])

    def jacobians(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor, w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """F_x, F_u, F_v of G at the wind w, from the model's own ``input_jacobians`` (by x, by the
        input that reaches it, by the wind)."""
        F_x, F_u, F_w = self.model.input_jacobians(x, *self._inputs(u, v, w))
        if not self.adversary:
            return F_x, F_u, F_u[..., :0]
        return F_x, F_u, (F_w if self.kind == "wind" else F_u.clone())


def wind_input_dynamics(model: nn.Module, adversary: bool) -> WindInputDynamics | None:
    """``model`` (as `quadrotor_dynamics` returns it) with the wind as an explicit input, for a
    wind estimate; None for a model that does not take the wind (the drag-free analytic one, or a
    learned one trained without wind input)."""
    config = getattr(model, "config", None)
    if not getattr(config, "wind_input", False) or not hasattr(model, "state_derivative"):
        return None
    return WindInputDynamics(model, adversary)


def with_adversary_kind(model: nn.Module, kind: str) -> nn.Module:
    """``model`` with its maximiser in the channel ``kind`` ("control": v (4,) adds to u; "wind":
    v (3,) is the wind velocity [m/s, world]).

    A learned model (``training.model.LearnedQuadrotorDynamics``) or the analytic model with
    aerodynamics (``models.aero_quadrotor.AeroQuadrotorDynamics``) carries the channel in its
    frozen config; a copy with the config replaced is returned when the channel differs (its
    ``forward`` reads ``config.adversary``). Any other model is taken as a control-channel one.

    Raises:
        ValueError: an unknown kind, or "wind" for a model without a wind input.
    """
    if kind not in ADVERSARY_KINDS:
        raise ValueError(f"adversary_kind: expected one of {ADVERSARY_KINDS}, got {kind!r}")
    config = getattr(model, "config", None)
    if config is None or not hasattr(config, "adversary"):
        if kind == "wind":
            raise ValueError(
                f"adversary_kind: 'wind' needs a model with a wind input (a learned model trained with "
                f"wind_input=True, or AeroQuadrotorDynamics), got {type(model).__name__}"
            )
        return model
    if config.adversary == kind:
        return model
    if kind == "wind" and not getattr(config, "wind_input", False):
        raise ValueError("adversary_kind: 'wind' needs a model trained with wind_input=True, got wind_input=False")
    other = copy.deepcopy(model)
    other.config = dataclasses.replace(config, adversary=kind)
    return other


def with_fixed_wind(model: nn.Module, wind: Tensor | tuple[float, float, float]) -> nn.Module:
    """A copy of a wind-input ``model`` whose ``wind`` buffer (3,) [m/s, world] is ``wind``: the
    fixed wind its "control" channel flies in."""
    wind = torch.as_tensor(wind, dtype=model.wind.dtype, device=model.wind.device)
    if tuple(wind.shape) != (3,) or not torch.isfinite(wind).all():
        raise ValueError(f"wind: expected a finite (3,) vector, got shape {tuple(wind.shape)}")
    other = copy.deepcopy(model)
    other.wind.copy_(wind)
    return other


def model_m_v(model: nn.Module) -> int:
    """The maximiser size a dynamics module takes: its ``m_v`` attribute, else 4 (control channel)."""
    return int(getattr(model, "m_v", CONTROL_DIM))


def quadrotor_dynamics(
    model: nn.Module | None,
    vehicle: str,
    adversary_kind: str,
    *,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
    task: str = "this problem",
    **analytic_options,
) -> nn.Module:
    """The dynamics a quadrotor problem solves on: ``model`` (e.g. a learned one) with its
    maximiser in the channel ``adversary_kind``, or the vehicle's analytic model.

    ``task`` names the caller in the message that refuses a model without the 16 states
    (such as a translational one, `torch_gtddp.models.translational`).

    Raises:
        ValueError: an unknown kind, "wind" without a wind-input model, a model that is not a
            16-state one, or a model built for another vehicle.
    """
    if adversary_kind not in ADVERSARY_KINDS:
        raise ValueError(f"adversary_kind: expected one of {ADVERSARY_KINDS}, got {adversary_kind!r}")
    if model is None:
        if adversary_kind == "wind":
            raise ValueError("adversary_kind: 'wind' needs a model with a wind input (pass model=, e.g. "
                             "models.aero_quadrotor.AeroQuadrotorDynamics), the drag-free analytic model has none")
        return QuadrotorDynamics(vehicle_params(vehicle), **analytic_options)
    if not callable(model):
        raise ValueError(f"model: expected a dynamics module F(x, u, v, t), got {type(model).__name__}")
    state_dim = getattr(model, "state_dim", STATE_DIM)
    if state_dim != STATE_DIM:
        kind = getattr(model, "kind", type(model).__name__)
        raise ValueError(
            f"model: {task} needs the 16-state quadrotor model (rotational dynamics and rotors), got a {kind} "
            f"model with state_dim {state_dim}"
            + (" (pos, vel; inputs specific thrust, roll, pitch, yaw): solve it on a translational tracking "
               "problem, figure8_translational or inclined_circle_translational" if kind == "translational" else "")
        )
    if analytic_options:
        raise ValueError(f"model: a given model takes none of {sorted(analytic_options)}")
    model_vehicle = getattr(getattr(model, "config", None), "vehicle", vehicle)
    if model_vehicle != vehicle:
        raise ValueError(f"model: it was built for vehicle {model_vehicle!r}, the problem is on {vehicle!r} "
                         f"(pass vehicle={model_vehicle!r})")
    model = with_adversary_kind(model, adversary_kind)
    return model.to(dtype=dtype, device=device) if isinstance(model, nn.Module) else model
