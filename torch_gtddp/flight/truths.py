"""The truth simulators a closed-loop flight runs in: rotorpy run by run or batched, and models written in torch.

A truth takes the controller's command (for a quadrotor: rotor-speed commands [rad/s], which
the vehicle clips to its limits, or with rotorpy's ``cmd_ctatt`` abstraction the collective
thrust [N] and attitude quaternion, `CTATT`, which rotorpy's own attitude loop flies) and an
exogenous input held over each step (the wind [m/s, world], or a disturbance), and returns
what the controller measures. `Truth` is the protocol; every implementation steps all R runs
of a flight together.

- `RotorpyTruth`: rotorpy's ``Multirotor`` (aero on by default), one run after another, its
  own RK45 over each step, as rotorpy's ``Environment`` steps it;
- `BatchedRotorpyTruth`: rotorpy's ``BatchedMultirotor`` (the ``rotorpy[batched]`` extra),
  all runs as one torch state, torchdiffeq's dopri5 (or rk4) over each step;
- `TorchTruth`: any rates ds/dt = f(s, command, exogenous, t) in torch, with fixed RK4 or
  Euler substeps, so that every run of a batch takes the same steps (a batch equals its runs
  one by one); `quadrotor_model_truth` builds one from our quadrotor models (the analytic one,
  a learned one with a wind input, or the sling load).
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor

from torch_gtddp.core.checks import require_choice, require_int
from torch_gtddp.flight.rotorpy_states import our_state, rotorpy_state
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.simulator.vehicle import rotorpy_modules, rotorpy_quad_params

SPEED_LIMIT = 20.0  # m/s per axis, rotorpy's safety_exit
SPIN_LIMIT = 100.0  # rad/s per axis, rotorpy's safety_exit
MOTOR_SPEEDS = "cmd_motor_speeds"
# A command (R, 5) = [collective thrust [N], attitude quaternion (x, y, z, w), body to world].
CTATT = "cmd_ctatt"
ABSTRACTIONS = (MOTOR_SPEEDS, CTATT)


class Truth(Protocol):
    """What the runner needs of a truth; its state is opaque to the runner."""

    name: str

    def start(self, x0: Tensor) -> object:
        """The truth's state for the runs' first measured states x0 (R, n)."""

    def observe(self, state: object) -> Tensor:
        """What the controller measures (R, n)."""

    def step(self, state: object, command: Tensor, exogenous: Tensor, t: float, dt: float) -> object:
        """The state after dt with the command (R, m) and the exogenous input (R, k) held."""

    def sane(self, x: Tensor) -> Tensor:
        """(R,) False where a measured state means the run crashed."""


def rotorpy_control(command, abstraction: str) -> dict:
    """rotorpy's control dict of one run's command (m,) or a batch's (R, m) under ``abstraction``
    (the batched vehicle takes its thrust as a column, the scalar one as a number)."""
    if abstraction == CTATT:
        return {"cmd_thrust": command[..., 0:1] if command.ndim == 2 else command[0], "cmd_q": command[..., 1:5]}
    return {MOTOR_SPEEDS: command}


def quadrotor_sane(x: Tensor) -> Tensor:
    """(R,) finite and within rotorpy's safety limits (|v| <= 20 m/s, |omega| <= 100 rad/s per axis)."""
    return (torch.isfinite(x).all(-1) & (x[..., 6:9].abs() <= SPEED_LIMIT).all(-1)
            & (x[..., 9:12].abs() <= SPIN_LIMIT).all(-1))


class RotorpyTruth:
    """rotorpy's ``Multirotor`` with rotor-speed commands, one instance stepping the runs in turn.

    Args:
        vehicle: one of ``torch_gtddp.models.vehicles.VEHICLES``.
        aero: rotorpy's aerodynamics (drag, rotor drag, inflow, translational lift).
        mass_scale: the flown vehicle's mass over the vehicle's (1.21: a 21 % payload).
        integrator_kwargs: for ``scipy.integrate.solve_ivp`` (None: rotorpy's RK45 default).
        abstraction: the command the vehicle takes: "cmd_motor_speeds" (R, 4) or "cmd_ctatt"
            (R, 5), `CTATT`.
    """

    def __init__(self, vehicle: str = "rotorpy-hummingbird", *, aero: bool = True, mass_scale: float = 1.0,
                 integrator_kwargs: dict | None = None, abstraction: str = MOTOR_SPEEDS):
        require_choice("abstraction", abstraction, ABSTRACTIONS)
        Multirotor, _, _ = rotorpy_modules()
        self.vehicle, self.aero, self.abstraction = vehicle, bool(aero), abstraction
        self.quad_params = rotorpy_quad_params(vehicle, mass_scale)
        payload = "" if mass_scale == 1.0 else f", mass x{mass_scale:g}"
        command = "" if abstraction == MOTOR_SPEEDS else f", {abstraction}"
        self.name = f"rotorpy({vehicle}, aero={'on' if aero else 'off'}{payload}{command})"
        self._multirotor = Multirotor(self.quad_params, aero=self.aero, control_abstraction=abstraction,
                                      integrator_kwargs=integrator_kwargs)

    def start(self, x0: Tensor) -> list[dict]:
        states = rotorpy_state(x0.detach().to(dtype=torch.float64, device="cpu"))
        return [{key: value[r].numpy().copy() for key, value in states.items()} for r in range(x0.shape[0])]

    def observe(self, state: list[dict]) -> Tensor:
        return torch.stack([our_state(s) for s in state])

    def step(self, state: list[dict], command: Tensor, exogenous: Tensor, t: float, dt: float) -> list[dict]:
        command, wind = command.detach().cpu().numpy(), exogenous.detach().cpu().numpy()
        out = []
        # Multirotor.step draws its motor noise from numpy's global generator (zero here, the
        # parameters' motor_noise_std = 0): the caller's generator is left as it was.
        saved = np.random.get_state()
        try:
            for r, s in enumerate(state):
                if not np.isfinite(command[r]).all():  # a crashed run stays where it is
                    out.append(s)
                    continue
                s = dict(s, wind=np.asarray(wind[r], dtype=float))
                out.append(self._multirotor.step(s, rotorpy_control(command[r], self.abstraction), dt))
        finally:
            np.random.set_state(saved)
        return out

    def sane(self, x: Tensor) -> Tensor:
        return quadrotor_sane(x)


class BatchedRotorpyTruth:
    """rotorpy's ``BatchedMultirotor``: every run in one torch state, one integration a step.

    Args:
        vehicle, aero: as for `RotorpyTruth`.
        mass_scale: the flown vehicle's mass over the vehicle's, one for every run or one per
            run (R,): runs of several payloads share one batched flight.
        integrator: "dopri5" (adaptive, shared by the batch) or "rk4" (one fixed step).
        abstraction: as for `RotorpyTruth`. rotorpy's batched ``cmd_ctatt`` reads the body
            rates of the stepped runs by their indices twice, right only when every run is
            stepped: under it a crashed run is stepped too, from its start and at hover, its
            samples NaN as every crashed run's.
    """

    def __init__(self, vehicle: str = "rotorpy-hummingbird", *, aero: bool = True,
                 mass_scale: float | Sequence[float] = 1.0, integrator: str = "dopri5",
                 abstraction: str = MOTOR_SPEEDS):
        require_choice("integrator", integrator, ("dopri5", "rk4"))
        require_choice("abstraction", abstraction, ABSTRACTIONS)
        self.abstraction = abstraction
        try:
            import roma  # noqa: F401
            from rotorpy.vehicles.multirotor import BatchedMultirotor, BatchedMultirotorParams  # noqa: F401
        except ImportError as error:
            raise ImportError(f"the batched rotorpy truth needs pip install 'rotorpy[batched]' ({error})") from error
        self.vehicle, self.aero, self.integrator = vehicle, bool(aero), integrator
        scales = [float(mass_scale)] if isinstance(mass_scale, (int, float)) else [float(m) for m in mass_scale]
        self.mass_scales = scales
        kinds = sorted(set(scales))
        payload = "" if kinds == [1.0] else ", mass x" + "/".join(f"{m:g}" for m in kinds)
        command = "" if abstraction == MOTOR_SPEEDS else f", {abstraction}"
        self.name = f"rotorpy-batched({vehicle}, aero={'on' if aero else 'off'}{payload}, {integrator}{command})"
        self._model, self._start = None, None

    def start(self, x0: Tensor) -> dict:
        from rotorpy.vehicles.multirotor import BatchedMultirotor, BatchedMultirotorParams

        R, device = x0.shape[0], torch.device("cpu")
        # Its buffers take torch's default dtype when built: float64, as the runner's states are.
        previous = torch.get_default_dtype()
        torch.set_default_dtype(torch.float64)
        try:
            if len(self.mass_scales) not in (1, R):
                raise ValueError(f"mass_scale: expected one value or one per run ({R}), got {len(self.mass_scales)}")
            scales = self.mass_scales * R if len(self.mass_scales) == 1 else self.mass_scales
            by_scale = {m: rotorpy_quad_params(self.vehicle, m) for m in set(scales)}
            params = BatchedMultirotorParams([by_scale[m] for m in scales], R, device)
            state = {key: value.clone() for key, value in rotorpy_state(x0.detach().to(torch.float64)).items()}
            self._model = BatchedMultirotor(params, R, state, device, control_abstraction=self.abstraction,
                                            aero=self.aero, integrator=self.integrator)
            self._start = {key: value.clone() for key, value in state.items()}
            self._hover = torch.tensor([float(by_scale[m]["mass"]) * 9.81 for m in scales], dtype=torch.float64)
        finally:
            torch.set_default_dtype(previous)
        return state

    def observe(self, state: dict) -> Tensor:
        return our_state(state)

    def step(self, state: dict, command: Tensor, exogenous: Tensor, t: float, dt: float) -> dict:
        running = torch.isfinite(command).all(-1)
        idxs = running.nonzero().flatten().tolist()
        if not idxs:
            return state
        state = {key: value.clone() for key, value in state.items()}
        state["wind"] = exogenous.to(torch.float64).clone()
        if self.abstraction == CTATT:
            return self._step_every_run(state, command, running, dt)
        safe = torch.where(running[:, None], command, torch.zeros_like(command)).to(torch.float64)
        return self._model.step(state, {"cmd_motor_speeds": safe}, dt, idxs=idxs)

    def _step_every_run(self, state: dict, command: Tensor, running: Tensor, dt: float) -> dict:
        for key, value in self._start.items():
            if key != "wind":
                state[key] = torch.where(running.view(-1, *([1] * (value.ndim - 1))), state[key], value)
        level = torch.tensor((0.0, 0.0, 0.0, 1.0), dtype=torch.float64).expand(len(running), 4)
        hover = torch.cat((self._hover[:, None], level), dim=-1)
        safe = torch.where(running[:, None], command, hover).to(torch.float64)
        return self._model.step(state, rotorpy_control(safe, CTATT), dt, idxs=list(range(len(running))))

    def sane(self, x: Tensor) -> Tensor:
        return quadrotor_sane(x)


Rates = Callable[[Tensor, Tensor, Tensor, float], Tensor]  # (s (R, S), command (R, m), exogenous (R, k), t) -> ds/dt


class TorchTruth:
    """A truth written in torch: ds/dt = ``rates(s, command, exogenous, t)`` for all R runs at
    once, with fixed substeps (RK4 or Euler) over each step, the command and exogenous input held.

    Args:
        rates: the batched rates.
        observe: s (R, S) -> measured x (R, n); None: the state itself.
        start: measured x0 (R, n) -> s0 (R, S); None: the state itself.
        substeps, integrator: the fixed integration over each step.
        sane: x (R, n) -> (R,) bool; None: finite.
        name: for reports.
    """

    def __init__(self, rates: Rates, *, observe: Callable[[Tensor], Tensor] | None = None,
                 start: Callable[[Tensor], Tensor] | None = None, substeps: int = 1, integrator: str = "rk4",
                 sane: Callable[[Tensor], Tensor] | None = None, name: str = "torch model"):
        require_int("substeps", substeps, 1)
        require_choice("integrator", integrator, ("rk4", "euler"))
        self.rates, self.substeps, self.integrator, self.name = rates, substeps, integrator, name
        self._observe, self._start, self._sane = observe, start, sane

    def start(self, x0: Tensor) -> Tensor:
        return x0.clone() if self._start is None else self._start(x0)

    def observe(self, state: Tensor) -> Tensor:
        return state if self._observe is None else self._observe(state)

    def step(self, state: Tensor, command: Tensor, exogenous: Tensor, t: float, dt: float) -> Tensor:
        with torch.no_grad():
            return self.advance(state, command, exogenous, t, dt)

    def advance(self, state: Tensor, command: Tensor, exogenous: Tensor, t: float, dt: float) -> Tensor:
        """`step` with autograd on: the state after dt, differentiable in every input (the
        gradient attack ascends through it)."""
        h = dt / self.substeps
        s = state
        for j in range(self.substeps):
            tj = t + j * h
            if self.integrator == "euler":
                s = s + h * self.rates(s, command, exogenous, tj)
                continue
            k1 = self.rates(s, command, exogenous, tj)
            k2 = self.rates(s + h / 2 * k1, command, exogenous, tj + h / 2)
            k3 = self.rates(s + h / 2 * k2, command, exogenous, tj + h / 2)
            k4 = self.rates(s + h * k3, command, exogenous, tj + h)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return s

    def sane(self, x: Tensor) -> Tensor:
        return torch.isfinite(x).all(-1) if self._sane is None else self._sane(x)


def quadrotor_model_truth(model, *, vehicle: str | None = None, substeps: int = 4) -> TorchTruth:
    """Our quadrotor models as the truth, rotor-speed commands in, clipped to the rotor limits.

    ``model``: ``QuadrotorDynamics`` (blind to the wind); a learned model with
    ``state_derivative(x, u, wind)`` (the wind reaches it when it has a wind input); or a truth
    model with ``rates(s, u, d, t)`` and ``observe(s)`` (``models.payload.SlingLoad``, whose
    ``hanging(x0)`` gives its start). The command becomes the model's input through the
    analytic model's own mixer inverse (``input_from_motor_command``), so the analytic model
    sees exactly the command's motor rows.
    """
    analytic = model
    for name in ("analytic", "model"):  # a learned model's analytic part, a sling load's vehicle
        if not isinstance(analytic, QuadrotorDynamics):
            analytic = getattr(model, name, None)
    if not isinstance(analytic, QuadrotorDynamics):
        raise ValueError(f"model: expected QuadrotorDynamics, or a model with an .analytic or .model "
                         f"QuadrotorDynamics, got {type(model).__name__}")
    params = analytic.params if vehicle is None else vehicle_params(vehicle)
    low, high = params.rotor_speed_min, params.rotor_speed_max

    def model_input(command: Tensor) -> Tensor:
        return analytic.input_from_motor_command(command.clamp(low, high))

    if hasattr(model, "rates") and hasattr(model, "observe"):
        def rates(s, command, wind, t):
            u = model_input(command)
            return model.rates(s, u, torch.zeros_like(u), t)

        return TorchTruth(rates, observe=model.observe, start=getattr(model, "hanging", None), substeps=substeps,
                          sane=quadrotor_sane, name=f"model({type(model).__name__}, {substeps} rk4 substeps)")

    def rates(x, command, wind, t):
        u = model_input(command)
        if hasattr(model, "state_derivative"):
            return model.state_derivative(x, u, wind)
        return model(x, u, torch.zeros_like(u))

    return TorchTruth(rates, substeps=substeps, sane=quadrotor_sane,
                      name=f"model({type(model).__name__}, {substeps} rk4 substeps)")
