"""The controllers a closed-loop flight can fly: a solved policy, receding-horizon GT-DDP, and rotorpy's SE3.

`Controller` is the protocol the runner calls: ``reset(t0, x0)`` with the runs' first measured
states, then ``control(t, x)`` once per control step, returning the command the truth takes
(R, m). For a quadrotor truth that is rotor-speed commands [rad/s]; controllers that plan in
our models' input (the wrench deviation, eq. 44) are wrapped by `MotorCommands`, which maps
it through the vehicle's linearised mixer, w_cmd = w_h + A^-1 u / (2 w_h), the same map the
analytic model uses (the truth clips it to the rotor limits). A controller that plans on the
translational model (input [s - g, phi, theta, psi], `torch_gtddp.models.translational`) is
wrapped by `AttitudeThrustCommands` instead: it sees the measured position and velocity and
sends rotorpy's ``cmd_ctatt`` command, the collective thrust [N] and attitude quaternion
(`CollectiveThrust` takes the planned specific thrust back to newtons).

- `PolicyController`: an offline solve's u*(t) + K_u(t) (x - x*(t)) (`FeedbackPolicy`);
- `torch_gtddp.mpc.MPCController`: re-solves from the measured state (it has the protocol's
  two methods itself);
- `SE3Controller`: rotorpy's stock geometric controller on the task's path, which commands
  rotor speeds directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
import torch
from torch import Tensor
from torch.func import jacfwd, vmap

from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.rotorpy_states import rotorpy_state
from torch_gtddp.models.paths import Path
from torch_gtddp.models.quadrotor import QuadrotorDynamics, wrapped_difference
from torch_gtddp.quaternions import quaternion_from_euler_zxy
from torch_gtddp.simulator.vehicle import rotorpy_modules, rotorpy_quad_params
from torch_gtddp.training.thrust_map import ThrustMap

# The translational state [pos, vel] in the 16-state measurement [pos, euler, vel, rates, rotors].
TRANSLATIONAL_ROWS = (0, 1, 2, 6, 7, 8)


class Controller(Protocol):
    """What the runner flies."""

    name: str

    def reset(self, t0: float, x: Tensor) -> None:
        """Start the runs at time ``t0`` from measured states ``x`` (R, n)."""

    def control(self, t: float, x: Tensor) -> Tensor:
        """The command (R, m) at time ``t`` for the measured states ``x`` (R, n)."""


class PolicyController:
    """A solved policy u = u*(t) + K_u(t) (x - x*(t)), one row per run (or one row for all).

    Args:
        policy: the `FeedbackPolicy` (R or 1 rows).
        wrap: maps a state error before the feedback (angles known modulo 2 pi); None: none.
        feedback_at_knots: called faster than the knot rate, read the feedback K_u (x - x*)
            at the knots only and hold it, the feed-forward u*(t) at every call: between knots
            x*(t) is only interpolated, and the gains would act on the interpolation's error.
    """

    def __init__(self, policy: FeedbackPolicy, *, wrap: Callable[[Tensor], Tensor] | None = None,
                 feedback_at_knots: bool = False, name: str = "policy"):
        self.policy, self.wrap, self.name = policy, wrap, name
        self.feedback_at_knots = feedback_at_knots
        self._feedback, self._knot = None, None

    def reset(self, t0: float, x: Tensor) -> None:
        self._feedback, self._knot = None, None
        R = x.shape[0]
        if self.policy.x.shape[0] == 1 and R > 1:
            self.policy = self.policy.take(torch.zeros(R, dtype=torch.long))
        if self.policy.x.shape[0] != R:
            raise ValueError(f"policy: expected 1 or R={R} rows, got {self.policy.x.shape[0]}")

    def control(self, t: float, x: Tensor) -> Tensor:
        x = x.to(self.policy.x.dtype)
        if not self.feedback_at_knots:
            return self.policy.control(t, x, wrap=self.wrap)
        k = self.policy.interval(t)
        if k != self._knot:  # the first call in a knot interval, on its knot
            self._knot, self._feedback = k, self.policy.feedback(t, x, self.wrap, k)
        return self.policy.feedforward(t, k) + self._feedback


class MotorCommands:
    """A controller that plans in a quadrotor model's input u (the wrench deviation), its command
    mapped to rotor speeds by the vehicle's linearised mixer (``motor_command_for_input``)."""

    def __init__(self, inner, mixer: QuadrotorDynamics):
        self.inner, self.mixer = inner, mixer
        self.name = getattr(inner, "name", type(inner).__name__)

    def reset(self, t0: float, x: Tensor) -> None:
        self.inner.reset(t0, x)

    def control(self, t: float, x: Tensor) -> Tensor:
        return self.mixer.motor_command_for_input(self.inner.control(t, x))

    def __getattr__(self, name):  # the inner controller's figures (latency, failures, estimate)
        return getattr(self.__dict__["inner"], name)


def quadrotor_policy_controller(policy: FeedbackPolicy, mixer: QuadrotorDynamics,
                                name: str = "policy") -> MotorCommands:
    """An offline quadrotor policy flown in rotor-speed commands, its Euler errors wrapped."""
    return MotorCommands(PolicyController(policy, wrap=lambda dx: wrapped_difference(dx, torch.zeros_like(dx)),
                                          name=name), mixer)


class SE3Controller:
    """rotorpy's ``SE3Control`` (its stock geometric controller and gains) on a path, run by run.

    Args:
        position: the path, a `torch_gtddp.models.paths.Path` or a function of times (T,) ->
            positions (T, 3) [m], differentiable four times in t (the flat outputs'
            derivatives come from torch.func); yaw held at 0.
        vehicle: the vehicle whose parameters (and rotorpy's gains) the controller takes.
        times: the control times, if known: their flat outputs are computed in one call
            (nested derivatives of the path cost milliseconds a call).
    """

    name = "SE3"

    def __init__(self, position: Path | Callable[[Tensor], Tensor], vehicle: str = "rotorpy-hummingbird",
                 times: Tensor | None = None):
        _, SE3Control, _ = rotorpy_modules()
        self._controller = SE3Control(rotorpy_quad_params(vehicle))
        if isinstance(position, Path):
            position = position.position_fn
        self.position = position

        def p(t: Tensor) -> Tensor:
            return position(t)

        derivatives = [p]
        for _ in range(4):
            derivatives.append(jacfwd(derivatives[-1]))
        self._derivatives = [vmap(d) for d in derivatives]
        self._table: dict[float, dict] = {}
        if times is not None:
            times = torch.as_tensor(times, dtype=torch.float64)
            values = [d(times).numpy() for d in self._derivatives]
            for k, t in enumerate(times.tolist()):
                self._table[t] = self._flat(*(v[k] for v in values))

    @staticmethod
    def _flat(x, v, a, j, s) -> dict:
        return {"x": x, "x_dot": v, "x_ddot": a, "x_dddot": j, "x_ddddot": s, "yaw": 0.0, "yaw_dot": 0.0,
                "yaw_ddot": 0.0}

    def flat_output(self, t: float) -> dict:
        """rotorpy's flat output dict at time t (position and its four derivatives, yaw 0)."""
        if t in self._table:
            return self._table[t]
        time = torch.tensor([t], dtype=torch.float64)
        return self._flat(*(d(time)[0].numpy() for d in self._derivatives))

    def reset(self, t0: float, x: Tensor) -> None:
        pass

    def control(self, t: float, x: Tensor) -> Tensor:
        flat = self.flat_output(t)
        states = rotorpy_state(x.detach().to(dtype=torch.float64, device="cpu"))
        commands = np.full((x.shape[0], 4), np.nan)
        for r in range(x.shape[0]):
            if not torch.isfinite(x[r]).all():
                continue
            state = {key: value[r].numpy() for key, value in states.items()}
            commands[r] = self._controller.update(t, state, flat)["cmd_motor_speeds"]
        return torch.from_numpy(commands)


@dataclass(frozen=True)
class CollectiveThrust:
    """The collective thrust [N] a vehicle is sent for a planned specific thrust s [m/s^2].

    A model trained on rotor-speed commands knows the thrust through its map s(w) (every motor
    alike: s = 4 (c2 w^2 + c1 w + c0)): the plan's s is taken back through the map to the
    rotor speed w that the model believes gives it, and the vehicle is sent the thrust its
    rotors make at that speed, 4 k_eta w^2, so that an error of the map reaches the flight as
    it would on the vehicle. Without a map, or with a map on a command rotorpy has no
    counterpart of (a normalised or PWM command), the thrust is m s.

    Attributes:
        mass: the vehicle's mass [kg]; k_eta: its rotors' thrust coefficient [N / (rad/s)^2].
        thrust_map: the model's map, or None.
    """

    mass: float
    k_eta: float
    thrust_map: ThrustMap | None = None

    def __post_init__(self) -> None:
        for name in ("mass", "k_eta"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        if self.thrust_map is not None and not isinstance(self.thrust_map, ThrustMap):
            raise ValueError(f"thrust_map: expected a ThrustMap or None, got {type(self.thrust_map).__name__}")

    @property
    def through_rotor_speeds(self) -> bool:
        return self.thrust_map is not None and self.thrust_map.command == "rotor_speeds"

    def rotor_speed(self, s: Tensor) -> Tensor:
        """The rotor speed w >= 0 (...) at which the model's map gives s (...), on its increasing
        branch (0 where the map is above s at every speed)."""
        c = self.thrust_map.coefficients
        per_motor = s / 4.0
        if self.thrust_map.form == "affine":
            return ((per_motor - c[1]) / c[0]).clamp_min(0.0)
        a, b, k = c[0], c[1], c[2] - per_motor
        if abs(a) < 1e-12 * max(abs(b), 1.0):
            return (-k / b).clamp_min(0.0)
        root = torch.sqrt((b * b - 4.0 * a * k).clamp_min(0.0))
        return ((-b + root) / (2.0 * a)).clamp_min(0.0)  # where the slope 2 a w + b = +root

    def newtons(self, s: Tensor) -> Tensor:
        """The thrust [N] (...) sent for s (...), never negative."""
        if self.through_rotor_speeds:
            return 4.0 * self.k_eta * self.rotor_speed(s) ** 2
        return self.mass * s.clamp_min(0.0)


def ctatt_command(u: Tensor, thrust: CollectiveThrust, gravity: float) -> Tensor:
    """rotorpy's ``cmd_ctatt`` command (..., 5) = [thrust [N], quaternion (x, y, z, w)] of a
    translational model's input u (..., 4) = [s - g, phi, theta, psi]."""
    return torch.cat((thrust.newtons(u[..., :1] + gravity), quaternion_from_euler_zxy(u[..., 1:4])), dim=-1)


class AttitudeThrustCommands:
    """A controller that plans on the translational model, flown through ``cmd_ctatt``: it is
    given the measurement's position and velocity (`TRANSLATIONAL_ROWS`) and its input
    [s - g, phi, theta, psi] is sent as the collective thrust and attitude (`ctatt_command`)."""

    def __init__(self, inner, thrust: CollectiveThrust, gravity: float):
        self.inner, self.thrust, self.gravity = inner, thrust, float(gravity)
        self.name = getattr(inner, "name", type(inner).__name__)

    @staticmethod
    def measurement(x: Tensor) -> Tensor:
        """The translational state (R, 6) of a 16-state measurement (R, 16)."""
        return x[..., list(TRANSLATIONAL_ROWS)]

    def reset(self, t0: float, x: Tensor) -> None:
        self.inner.reset(t0, self.measurement(x))

    def control(self, t: float, x: Tensor) -> Tensor:
        return ctatt_command(self.inner.control(t, self.measurement(x)), self.thrust, self.gravity)

    def __getattr__(self, name):  # the inner controller's figures (latency, failures, estimate)
        return getattr(self.__dict__["inner"], name)
