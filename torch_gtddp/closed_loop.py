"""Fly a solved policy in closed loop: ``u = u*(t) + K_u(t) (x - x*(t))`` at a fixed rate in a truth simulator.

The truth is rotorpy (`RotorpyTruth`: ``Multirotor(quad_params, aero=..., control_abstraction=
"cmd_motor_speeds")``, its own RK45 over each step) or our own 16-state model (`ModelTruth`);
any object with `TruthSimulator`'s four methods plugs in (issue 13 adds a sling load this way).

The loop, per run, at t_k = k / rate:

1. measure the state in our 16-state form (`TruthSimulator.observe`);
2. the wind at t_k from a rotorpy wind object (`Wind`), held over the step, as rotorpy's
   ``Environment`` holds it;
3. the policy's wrench u_k (`FeedbackPolicy.control`, Euler errors wrapped), mapped to
   rotor-speed commands by the vehicle's mixer, the same linearised map the analytic model uses
   (``QuadrotorDynamics.motor_command_for_input``: ``w_cmd = w_h + A^-1 u / (2 w_h)``), then
   clipped to the vehicle's rotor limits (rotorpy's ``Multirotor.step`` clips the same way);
4. one step of the truth with command and wind held.

How the policy is read between knots: `torch_gtddp.feedback_policy`. At a flight rate equal
to 1 / dt the samples fall on the knots and the discrete policy is exactly the solver's
``u_k + K_u,k (x_k - x*_k)``.

Determinism: each run's only randomness is rotorpy's, which draws from numpy's global
generator (the Dryden filter; ``Multirotor.step``'s motor noise draw). It is seeded with the
run's seed before the run and restored after the call, so a run depends on its seed, initial
error and wind only: the runs of one call equal the same runs in any chunks.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor

from torch_gtddp.core.result import SolveResult
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params

STATE_DIM = 16
INPUT_DIM = 4
WIND_KINDS = ("none", "constant", "dryden")
SPEED_LIMIT = 20.0  # m/s per axis, rotorpy's safety_exit
SPIN_LIMIT = 100.0  # rad/s per axis, rotorpy's safety_exit


# --------------------------------------------------------------------------- policy
def wrap_angles(dx: Tensor) -> Tensor:
    """A state difference (..., 16) with its Euler entries wrapped to [-pi, pi): a measured
    angle is only known modulo 2 pi (the flip's nominal pitch runs to 2 pi)."""
    return torch.cat((dx[..., :3], torch.remainder(dx[..., 3:6] + math.pi, 2.0 * math.pi) - math.pi, dx[..., 6:]),
                     dim=-1)


def quadrotor_policy(policy: FeedbackPolicy | SolveResult | str | Path, member: int = 0, *,
                     feedback: bool = True) -> FeedbackPolicy:
    """One member's policy of a quadrotor solve (or of its saved file), float64 on the CPU.

    Raises:
        ValueError: a member out of range, more than one row, or not a quadrotor solve (n = 16, m_u = 4).
    """
    if not isinstance(policy, FeedbackPolicy):
        policy = FeedbackPolicy.from_result(policy, member, feedback=feedback)
    if policy.x.shape[0] != 1:
        raise ValueError(f"policy: expected one member's policy, got {policy.x.shape[0]}")
    if policy.x.shape[-1] != STATE_DIM or policy.u.shape[-1] != INPUT_DIM:
        raise ValueError(f"result: expected a quadrotor solve (n = 16, m_u = 4), got x {tuple(policy.x.shape[1:])}, "
                         f"u {tuple(policy.u.shape[1:])}")
    as64 = lambda a: a.detach().to(device="cpu", dtype=torch.float64)  # noqa: E731
    return FeedbackPolicy(as64(policy.times), as64(policy.x), as64(policy.u), as64(policy.K))


# ----------------------------------------------------------------------------- wind
@dataclass(frozen=True)
class Wind:
    """A wind for the flights, built as rotorpy wind objects.

    Attributes:
        kind: "none", "constant" or "dryden".
        vector: the constant wind, or the Dryden mean wind (3,) [m/s, world].
        intensity: the Dryden gusts' realised standard deviation per axis (3,) [m/s]
            (``training.simulate.dryden_unit_std`` rescales rotorpy's ``sig_wind`` to it).
        altitude: sets the Dryden length scales [m].
        pre_run_s: the Dryden filter runs this long before the flight, so the gust does not
            start from zero (its horizontal time constant is ~12 s at 2 m).
    """

    kind: str = "none"
    vector: tuple[float, float, float] = (0.0, 0.0, 0.0)
    intensity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    altitude: float = 2.0
    pre_run_s: float = 60.0

    def __post_init__(self) -> None:
        if self.kind not in WIND_KINDS:
            raise ValueError(f"kind: expected one of {WIND_KINDS}, got {self.kind!r}")
        for name in ("vector", "intensity"):
            value = tuple(float(c) for c in getattr(self, name))
            if len(value) != 3 or not all(math.isfinite(c) for c in value):
                raise ValueError(f"{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if any(c < 0 for c in self.intensity):
            raise ValueError(f"intensity: expected values >= 0, got {self.intensity!r}")
        if not (math.isfinite(self.altitude) and self.altitude > 0):
            raise ValueError(f"altitude: expected a positive number, got {self.altitude!r}")
        if not (math.isfinite(self.pre_run_s) and self.pre_run_s >= 0):
            raise ValueError(f"pre_run_s: expected a number >= 0, got {self.pre_run_s!r}")

    @classmethod
    def constant(cls, vector: Sequence[float]) -> "Wind":
        return cls(kind="constant", vector=tuple(vector))

    @classmethod
    def dryden(cls, mean: Sequence[float], intensity: Sequence[float], **kwargs) -> "Wind":
        return cls(kind="dryden", vector=tuple(mean), intensity=tuple(intensity), **kwargs)

    def settings(self) -> dict:
        """The dict ``training.simulate.build_wind`` reads."""
        if self.kind == "none":
            return {"kind": "none"}
        if self.kind == "constant":
            return {"kind": "constant", "wind": list(self.vector)}
        return {"kind": "dryden", "avg_wind": list(self.vector), "gust_std": list(self.intensity),
                "altitude": self.altitude, "pre_run_s": self.pre_run_s}


def build_wind_profile(wind: Wind, dt: float):
    """The rotorpy wind object (``update(t, position) -> (3,)``); draws from numpy's global generator."""
    from torch_gtddp.training.simulate import build_wind

    return build_wind(wind.settings(), dt)


# ---------------------------------------------------------------------------- truths
class TruthSimulator(Protocol):
    """What the runner needs of a truth simulator; its state is opaque to the runner."""

    name: str

    def start(self, x0: np.ndarray) -> object:
        """The simulator's state for our 16-state x0 (16,)."""

    def observe(self, state: object) -> np.ndarray:
        """Our 16-state form (16,) of the simulator's state."""

    def clip(self, command: np.ndarray) -> np.ndarray:
        """The rotor-speed command (4,) [rad/s] the vehicle actually takes."""

    def step(self, state: object, command: np.ndarray, wind: np.ndarray, dt: float) -> object:
        """The state after dt with the command (4,) and the wind (3,) [m/s, world] held."""


def _euler_from_quaternion(q: np.ndarray) -> np.ndarray:
    from torch_gtddp.training.logs import euler_zxy_from_quaternion

    return euler_zxy_from_quaternion(torch.as_tensor(q, dtype=torch.float64)).numpy()


def _quaternion_from_euler(euler: np.ndarray) -> np.ndarray:
    from torch_gtddp.training.logs import quaternion_from_euler_zxy

    return quaternion_from_euler_zxy(torch.as_tensor(euler, dtype=torch.float64)).numpy()


class RotorpyTruth:
    """rotorpy's ``Multirotor`` with rotor-speed commands (the vehicle the runner flies by default).

    Args:
        vehicle: one of ``torch_gtddp.models.vehicles.VEHICLES``; its parameters go into
            rotorpy's dict (``training.simulate.rotorpy_quad_params``).
        aero: rotorpy's aerodynamics (drag, rotor drag, inflow, translational lift).
        integrator_kwargs: passed to ``scipy.integrate.solve_ivp`` by ``Multirotor.step``
            (None: rotorpy's default, RK45 with its default tolerances).
        mass_scale: the flown vehicle's mass over the vehicle's (an unmodelled payload rigidly
            at the centre of mass: 1.21 for +21 %); the rotors and their command map are the
            vehicle's own.
    """

    def __init__(
        self,
        vehicle: str = "rotorpy-hummingbird",
        *,
        aero: bool = True,
        integrator_kwargs: dict | None = None,
        mass_scale: float = 1.0,
    ):
        from rotorpy.vehicles.multirotor import Multirotor

        from torch_gtddp.training.simulate import rotorpy_quad_params

        self.vehicle = vehicle
        self.quad_params = rotorpy_quad_params(vehicle)
        if not (isinstance(mass_scale, (int, float)) and math.isfinite(mass_scale) and mass_scale > 0):
            raise ValueError(f"mass_scale: expected a finite number > 0, got {mass_scale!r}")
        self.quad_params["mass"] *= mass_scale
        self.aero = bool(aero)
        payload = "" if mass_scale == 1.0 else f", mass x{mass_scale:g}"
        self.name = f"rotorpy({vehicle}, aero={'on' if aero else 'off'}{payload})"
        self._multirotor = Multirotor(self.quad_params, aero=self.aero, control_abstraction="cmd_motor_speeds",
                                      integrator_kwargs=integrator_kwargs)
        self._low, self._high = self.quad_params["rotor_speed_min"], self.quad_params["rotor_speed_max"]

    def start(self, x0: np.ndarray) -> dict:
        return {"x": np.array(x0[0:3], dtype=float), "q": _quaternion_from_euler(x0[3:6]),
                "v": np.array(x0[6:9], dtype=float), "w": np.array(x0[9:12], dtype=float),
                "wind": np.zeros(3), "rotor_speeds": np.array(x0[12:16], dtype=float)}

    def observe(self, state: dict) -> np.ndarray:
        return np.concatenate((state["x"], _euler_from_quaternion(state["q"]), state["v"], state["w"],
                               state["rotor_speeds"]))

    def clip(self, command: np.ndarray) -> np.ndarray:
        return np.clip(command, self._low, self._high)

    def step(self, state: dict, command: np.ndarray, wind: np.ndarray, dt: float) -> dict:
        state = dict(state, wind=np.asarray(wind, dtype=float))
        return self._multirotor.step(state, {"cmd_motor_speeds": command}, dt)


class ModelTruth:
    """Our own 16-state model as the truth, RK4 with ``substeps`` per step, command held.

    The command becomes the model's input through its own mixer inverse
    (``input_from_motor_command``), so the analytic model sees exactly the command's motor rows.

    Args:
        model: ``QuadrotorDynamics`` (blind to the wind), or a model with
            ``state_derivative(x, u_in, wind)`` (a learned model: the wind reaches it when it
            has a wind input).
        substeps: RK4 steps per runner step.
        vehicle: the rotor limits to clip to; None: the model's own parameters.
    """

    def __init__(self, model, *, substeps: int = 4, vehicle: str | None = None):
        if not isinstance(substeps, int) or isinstance(substeps, bool) or substeps < 1:
            raise ValueError(f"substeps: expected an int >= 1, got {substeps!r}")
        analytic = model if isinstance(model, QuadrotorDynamics) else getattr(model, "analytic", None)
        if not isinstance(analytic, QuadrotorDynamics):
            raise ValueError(f"model: expected QuadrotorDynamics or a model with an .analytic QuadrotorDynamics, "
                             f"got {type(model).__name__}")
        self.model, self.analytic, self.substeps = model, analytic, substeps
        params = analytic.params if vehicle is None else vehicle_params(vehicle)
        self._low, self._high = params.rotor_speed_min, params.rotor_speed_max
        self.name = f"model({type(model).__name__}, {substeps} rk4 substeps)"

    def start(self, x0: np.ndarray) -> np.ndarray:
        return np.array(x0, dtype=float)

    def observe(self, state: np.ndarray) -> np.ndarray:
        return np.array(state, dtype=float)

    def clip(self, command: np.ndarray) -> np.ndarray:
        return np.clip(command, self._low, self._high)

    def _derivative(self, x: Tensor, u: Tensor, wind: Tensor) -> Tensor:
        if hasattr(self.model, "state_derivative"):
            return self.model.state_derivative(x, u, wind)
        return self.model(x, u, torch.zeros_like(u))

    def step(self, state: np.ndarray, command: np.ndarray, wind: np.ndarray, dt: float) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(state, dtype=torch.float64)
            u = self.analytic.input_from_motor_command(torch.as_tensor(command, dtype=torch.float64))
            w = torch.as_tensor(wind, dtype=torch.float64)
            h = dt / self.substeps
            for _ in range(self.substeps):
                k1 = self._derivative(x, u, w)
                k2 = self._derivative(x + 0.5 * h * k1, u, w)
                k3 = self._derivative(x + 0.5 * h * k2, u, w)
                k4 = self._derivative(x + h * k3, u, w)
                x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return x.numpy()


# ---------------------------------------------------------------------------- runner
@dataclass(frozen=True)
class ClosedLoopResult:
    """R closed-loop runs of one policy.

    Attributes:
        t: (T,) sample times [s], t_k = k / rate.
        x: (R, T, 16) measured states in our form (NaN after a crash).
        u: (R, T-1, 4) the policy's wrench, applied over [t_k, t_k+1).
        motor_command: (R, T-1, 4) the clipped rotor-speed commands [rad/s].
        wind: (R, T, 3) the wind at each sample [m/s, world].
        seeds: the runs' seeds.
        initial_errors: (R, 16) the state errors added to x*(0).
        crashed: (R,) non-finite, or past rotorpy's speed (20 m/s) or spin (100 rad/s) limits.
        rmse_nominal: (R,) position RMSE [m] against x*(t) over the samples with t <= t_f.
        rmse_reference: (R,) the same against the given reference path (NaN without one).
            Both are NaN for a crashed run.
        truth: the truth simulator's name.
        wall_time_s: time of the call.
        stats: extras (the wind's settings, the rate, the duration).
    """

    t: Tensor
    x: Tensor
    u: Tensor
    motor_command: Tensor
    wind: Tensor
    seeds: tuple[int, ...]
    initial_errors: Tensor
    crashed: Tensor
    rmse_nominal: Tensor
    rmse_reference: Tensor
    truth: str
    wall_time_s: float
    stats: dict = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return self.x.shape[0]


def concatenate(results: Sequence[ClosedLoopResult]) -> ClosedLoopResult:
    """The runs of several calls (same times) as one result."""
    if not results:
        raise ValueError("results: expected at least one ClosedLoopResult")
    first = results[0]
    if any(r.t.shape != first.t.shape or not torch.equal(r.t, first.t) for r in results):
        raise ValueError("results: the calls have different sample times")
    names = ("x", "u", "motor_command", "wind", "initial_errors", "crashed", "rmse_nominal", "rmse_reference")
    cat = {name: torch.cat([getattr(r, name) for r in results]) for name in names}
    return ClosedLoopResult(t=first.t, seeds=tuple(s for r in results for s in r.seeds), truth=first.truth,
                            wall_time_s=sum(r.wall_time_s for r in results), stats=dict(first.stats), **cat)


def _initial_errors(initial_errors, runs: int) -> np.ndarray:
    if initial_errors is None:
        return np.zeros((runs, STATE_DIM))
    errors = np.asarray(initial_errors.detach().cpu() if isinstance(initial_errors, Tensor) else initial_errors,
                        dtype=float)
    if errors.ndim == 1:
        errors = errors[None]
    if errors.ndim != 2 or errors.shape[0] != runs or errors.shape[1] not in (3, STATE_DIM):
        raise ValueError(f"initial_errors: expected shape ({runs}, 3) (position) or ({runs}, 16), "
                         f"got {errors.shape}")
    if not np.isfinite(errors).all():
        raise ValueError("initial_errors: expected finite values")
    if errors.shape[1] == 3:
        errors = np.concatenate((errors, np.zeros((runs, STATE_DIM - 3))), axis=1)
    return errors


def _sane(x: np.ndarray) -> bool:
    return bool(
        np.isfinite(x).all() and np.all(np.abs(x[6:9]) <= SPEED_LIMIT) and np.all(np.abs(x[9:12]) <= SPIN_LIMIT)
    )


def _position_rmse(positions: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(R,) RMSE of positions (R, T, 3) against target (T, 3), run by run, so that a run's figure
    does not depend on how many runs share the call (numpy's reductions round by shape)."""
    return np.array([np.sqrt(np.mean(np.sum((run - target) ** 2, axis=-1))) for run in positions])


def fly_policy(
    policy: FeedbackPolicy | SolveResult | str | Path,
    *,
    member: int = 0,
    truth: TruthSimulator | str = "rotorpy",
    vehicle: str = "rotorpy-hummingbird",
    wind: Wind = Wind(),
    seeds: Sequence[int] = (0,),
    initial_errors=None,
    duration: float | None = None,
    rate: float = 100.0,
    reference: Callable[[np.ndarray], np.ndarray] | None = None,
    feedback: bool = True,
    mixer: QuadrotorDynamics | None = None,
) -> ClosedLoopResult:
    """Fly a policy R times (one per seed) in a truth simulator; see the module docstring.

    Args:
        policy: one member's `FeedbackPolicy`, or a solve / saved solve file (then ``member``
            and ``feedback`` pick it).
        member: the solve's member, when ``policy`` is a solve.
        truth: a `TruthSimulator`, or "rotorpy" (`RotorpyTruth` of the vehicle, aero on) or
            "rotorpy-no-aero".
        vehicle: the vehicle (its mixer and, for the named truths, rotorpy's parameters).
        wind: the wind of every run; Dryden gusts differ per seed.
        seeds: one int >= 0 per run.
        initial_errors: (R, 3) position or (R, 16) state errors added to x*(0); None: zeros.
        duration: flight time [s]; None: the policy's horizon t_f.
        rate: control (and sample) rate [Hz]; the truth steps 1 / rate.
        reference: the target path, t (T,) -> positions (T, 3), for ``rmse_reference``.
        feedback: False flies the open-loop u*(t) (only when ``policy`` is a solve).
        mixer: the model whose ``motor_command_for_input`` maps u to rotor speeds; None: the
            vehicle's analytic model (learned models share it: their ``.analytic``).

    Returns:
        a `ClosedLoopResult` with R runs.
    """
    start_time = time.perf_counter()
    policy = quadrotor_policy(policy, member, feedback=feedback)
    seeds = tuple(seeds)
    if not seeds or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise ValueError(f"seeds: expected a non-empty sequence of ints >= 0, got {seeds!r}")
    seeds = tuple(int(s) for s in seeds)
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate: expected a positive number of steps per second, got {rate!r}")
    if duration is None:
        duration = policy.t_f
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration * rate >= 1):
        raise ValueError(f"duration: expected a positive number of seconds of at least one step, got {duration!r}")
    if not isinstance(wind, Wind):
        raise ValueError(f"wind: expected a Wind, got {type(wind).__name__}")
    errors = _initial_errors(initial_errors, len(seeds))
    if isinstance(truth, str):
        if truth not in ("rotorpy", "rotorpy-no-aero"):
            raise ValueError(f"truth: expected a TruthSimulator, 'rotorpy' or 'rotorpy-no-aero', got {truth!r}")
        truth = RotorpyTruth(vehicle, aero=truth == "rotorpy")
    if mixer is None:
        mixer = QuadrotorDynamics(vehicle_params(vehicle))
    w_h = mixer.hover_motor_speed
    mixer_inverse = mixer.motor_command_for_input(torch.eye(INPUT_DIM, dtype=torch.float64)).numpy() - w_h  # (4, 4)

    dt = 1.0 / rate
    count = int(round(duration * rate)) + 1
    times = dt * np.arange(count)
    R = len(seeds)
    xs = np.full((R, count, STATE_DIM), np.nan)
    us = np.full((R, count - 1, INPUT_DIM), np.nan)
    commands = np.full((R, count - 1, INPUT_DIM), np.nan)
    winds = np.full((R, count, 3), np.nan)
    crashed = np.zeros(R, dtype=bool)
    saved = np.random.get_state()
    try:
        for r, seed in enumerate(seeds):
            np.random.seed(seed)  # rotorpy draws its gusts (and motor noise) from the global generator
            profile = build_wind_profile(wind, dt)
            state = truth.start(policy.x[0, 0].numpy() + errors[r])
            for k in range(count):
                x = truth.observe(state)
                xs[r, k] = x
                winds[r, k] = np.asarray(profile.update(times[k], x[0:3]), dtype=float)
                if not _sane(x):
                    crashed[r] = True
                    xs[r, k] = np.nan
                    break
                if k + 1 == count:
                    break
                u = policy.control(float(times[k]), torch.from_numpy(x)[None], wrap=wrap_angles)[0].numpy()
                command = truth.clip(w_h + u @ mixer_inverse)  # row-vector form of A^-1 u / (2 w_h)
                us[r, k], commands[r, k] = u, command
                state = truth.step(state, command, winds[r, k], dt)
    finally:
        np.random.set_state(saved)

    inside = times <= policy.t_f + 1e-9
    nominal = np.stack([policy.nominal(float(t))[0, 0:3].numpy() for t in times[inside]])
    rmse_nominal = _position_rmse(xs[:, inside, 0:3], nominal)
    if reference is None:
        rmse_reference = np.full(R, np.nan)
    else:
        path = np.asarray(reference(times[inside]), dtype=float)
        if path.shape != (int(inside.sum()), 3):
            raise ValueError(f"reference: expected positions ({int(inside.sum())}, 3), got {path.shape}")
        rmse_reference = _position_rmse(xs[:, inside, 0:3], path)
    as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    return ClosedLoopResult(
        t=as_tensor(times), x=as_tensor(xs), u=as_tensor(us), motor_command=as_tensor(commands), wind=as_tensor(winds),
        seeds=seeds, initial_errors=as_tensor(errors), crashed=torch.as_tensor(crashed),
        rmse_nominal=as_tensor(rmse_nominal), rmse_reference=as_tensor(rmse_reference), truth=truth.name,
        wall_time_s=time.perf_counter() - start_time,
        stats={"wind": wind.settings(), "rate": rate, "duration": duration, "vehicle": vehicle},
    )


def realized_cost(problem, flight: ClosedLoopResult) -> Tensor:
    """The problem's cost of each flown run with v = 0: ``sum_k L(x_k, u_k, 0, t_k) dt + phi(x_N)`` (R,).

    The flight's samples must fall on the problem's knots (rate = 1 / dt) and cover t_f; a
    crashed run costs inf.
    """
    from torch_gtddp.core.derivatives import evaluate_at_knots, evaluate_over_members

    N, dt = problem.num_steps, problem.dt
    flight_dt = float(flight.t[1] - flight.t[0])
    if abs(flight_dt - dt) > 1e-9 * dt or flight.t.shape[0] < N + 1:
        raise ValueError(f"flight: expected samples every dt = {dt} s over t_f = {problem.t_f} s, "
                         f"got a step of {flight_dt} s and {flight.t.shape[0]} samples")
    factory = dict(dtype=problem.dtype, device=problem.device)
    x = flight.x[:, : N + 1].to(**factory)
    u = flight.u[:, :N].to(**factory)
    v = torch.zeros(*u.shape[:-1], problem.m_v, **factory)
    t = dt * torch.arange(N, **factory)
    safe = ~flight.crashed.to(problem.device)
    x_safe = torch.where(safe[:, None, None], x, torch.as_tensor(0.0, **factory).expand_as(x))
    u_safe = torch.where(safe[:, None, None], u, torch.as_tensor(0.0, **factory).expand_as(u))
    running = evaluate_at_knots(problem.running_cost, x_safe[:, :N], u_safe, v, t).sum(-1) * dt
    terminal = evaluate_over_members(problem.terminal_cost, x_safe[:, N])
    cost = running + terminal
    return torch.where(safe, cost, torch.as_tensor(math.inf, **factory))
