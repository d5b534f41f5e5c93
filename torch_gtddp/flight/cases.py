"""A quadrotor flight case in one frozen dataclass: the path, the controller, the truth and the wind, and `fly_case`.

The command line's ``fly``, the robustness study and the MPC examples all describe their
flights as `FlightCase` values and fly them with `fly_case`, so that a case means the same
everywhere and its outcome depends on its fields only (its seed draws the start errors and
the gusts of every run; the same seed gives every controller the same runs).

A learned translational model (state [pos, vel], input [s - g, phi, theta, psi], trained on
logs without rotor speeds) is flown by the MPC on `translational_tracking_task`, its commands
sent to rotorpy's vehicle as the collective thrust and attitude (``cmd_ctatt``,
`torch_gtddp.flight.controllers.AttitudeThrustCommands`), which rotorpy's attitude loop flies.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torch_gtddp.core.checks import require_int, require_positive
from torch_gtddp.core.result import SolveResult
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.controllers import (
    AttitudeThrustCommands,
    CollectiveThrust,
    MotorCommands,
    SE3Controller,
    quadrotor_policy_controller,
)
from torch_gtddp.flight.runner import Flight, fly
from torch_gtddp.flight.truths import CTATT, MOTOR_SPEEDS, BatchedRotorpyTruth, RotorpyTruth, quadrotor_model_truth
from torch_gtddp.models.adversary import quadrotor_dynamics
from torch_gtddp.models.aero_quadrotor import AeroModelConfig, AeroQuadrotorDynamics
from torch_gtddp.models.figure8 import PATHS, figure8_problem, figure8_task, flat_reference, resolve_path
from torch_gtddp.models.paths import Path
from torch_gtddp.models.payload import SlingLoad
from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.registry import PROBLEMS
from torch_gtddp.models.translational import KIND as TRANSLATIONAL
from torch_gtddp.models.translational_tracking import DEFAULT_R_V, model_gravity, translational_tracking_task
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.mpc import EstimatorOptions, KnownWind, MPCController, MPCOptions, WindEstimatorOptions
from torch_gtddp.simulator.wind import Wind, wind_series
from torch_gtddp.solver.solve import solve

CONTROLLERS = ("mpc", "policy", "se3")
# The MPC's disturbance estimate: a generic one on the accelerations, the wind through a
# wind-input model, the truth's own wind (a reference), or none.
ESTIMATORS = ("generic", "wind", "known-wind", "off")
WIND_ESTIMATORS = ("wind", "known-wind")
TRUTHS = ("rotorpy", "rotorpy-batched", "model")
VEHICLE = "rotorpy-hummingbird"


@dataclass(frozen=True)
class FlightCase:
    """R closed-loop runs of one controller on one path, in one truth and wind.

    Attributes:
        path: "figure8", "inclined_circle" or "hover" (`torch_gtddp.models.figure8.PATHS`), or a
            user's `torch_gtddp.models.paths.Path` (a function of t, a rotorpy trajectory, timed
            waypoints): the MPC's target, the SE3 baseline's and the RMSE's reference.
        controller: "mpc" (receding-horizon GT-DDP, or DDP with ``adversary=False``),
            "policy" (the offline solve over the flight, flown with its gains) or "se3"
            (rotorpy's SE3Control).
        adversary: GT-DDP (True, the control-channel game at ``R_v``) or DDP.
        R_v: the game's weight: in units of R_u in the control channel (None: the path's
            default, 20); on the wind [(m/s)^-2] in the budgeted wind game (None: 1).
        horizon, resolve_every, iterations: the MPC's (`MPCOptions`).
        estimator: the MPC's disturbance estimate (with its steady target): "generic" (on the
            accelerations, corner ``bandwidth`` [rad/s], None: `estimate_bandwidth`; True means it), "wind" (the wind
            through the planning model's wind input, `WindEstimatorOptions` with
            ``wind_process_noise`` and ``wind_measurement_noise``), "known-wind" (the truth's
            wind fed as the estimate: what a perfect wind estimate gives) or "off" (False).
        wind_budget: the wind game (GT-DDP only, with a wind estimate): the maximiser is the
            wind's deviation from the estimate, inside a box of this many m/s per axis; None:
            the control-channel game.
        control_budget: (f [N], m [N m]): the control-channel game (GT-DDP, "mpc" or "policy")
            with the maximiser v, which adds to the wrench deviation u, inside the box
            |v_thrust| <= f, |v_moment_i| <= m; None: unbounded (R_v's penalty alone).
        compile: the MPC's derivatives, recursion and rollouts through torch.compile
            (`SolverOptions.compile`): a one-off compile of tens of seconds, then a learned
            model's step several times faster.
        model: a learned model to plan on (a ``train`` checkpoint); None: the analytic model,
            with rotorpy's aerodynamics in the wind (`AeroQuadrotorDynamics`) where the MPC
            estimates or is given the wind (estimator "wind" or "known-wind"; `planning_model`).
        truth: "rotorpy-batched" (rotorpy's BatchedMultirotor, dopri5), "rotorpy" (its
            Multirotor run by run, RK45) or "model" (our analytic model, RK4).
        wind: the wind of every run (gusts differ per run).
        mass_scale: the flown vehicle's mass over the modelled one (1.21: +21 %).
        sling: fly the vehicle with ``sling_ratio`` of its mass on a ``sling_length`` m cable
            (our own model: rotorpy has none), instead of the truth above.
        runs, seed: runs, and the seed of their start errors and gusts.
        first_run: the index of the first run among the seed's: runs first_run..first_run+runs-1
            get the same start errors and gusts whatever the split (a sweep flies a case in chunks).
        start_error: standard deviation of each run's initial position error per axis [m].
        duration: flight time [s]; None: one period of the path.
        dt: the control step [s] (the rate is 1 / dt).
        max_iter: the offline policy's iterations; None: the registry's for the path (30).
        threads: the MPC step's torch (and numba) threads (`MPCOptions.threads`); None: its own
            choice from the runs (one below 16).
        deadline_ms: the MPC step's deadline, enforced (`MPCOptions.deadline_ms`); None: timed
            against the control period only.
    """

    path: str | Path = "figure8"
    controller: str = "mpc"
    adversary: bool = True
    R_v: float | None = None
    horizon: float = 1.0
    resolve_every: int = 1
    iterations: int | None = 1
    estimator: str | bool = "generic"
    bandwidth: float | None = None
    wind_process_noise: float = WindEstimatorOptions().process_noise
    wind_measurement_noise: float = WindEstimatorOptions().measurement_noise
    wind_budget: float | None = None
    control_budget: tuple[float, float] | None = None
    compile: bool = False
    model: str | None = None
    truth: str = "rotorpy-batched"
    wind: Wind = Wind()
    mass_scale: float = 1.0
    sling: bool = False
    sling_ratio: float = 0.21
    sling_length: float = 0.57
    runs: int = 1
    seed: int = 0
    first_run: int = 0
    start_error: float = 0.05
    duration: float | None = None
    dt: float = 0.01
    max_iter: int | None = None
    threads: int | None = None
    deadline_ms: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.path, Path) and self.path not in PATHS:
            raise ValueError(f"path: expected one of {tuple(PATHS)} or a torch_gtddp.models.paths.Path, "
                             f"got {self.path!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller: expected one of {CONTROLLERS}, got {self.controller!r}")
        if self.truth not in TRUTHS:
            raise ValueError(f"truth: expected one of {TRUTHS}, got {self.truth!r}")
        if not isinstance(self.runs, int) or isinstance(self.runs, bool) or self.runs < 1:
            raise ValueError(f"runs: expected an integer >= 1, got {self.runs!r}")
        for name in ("seed", "first_run"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
        if not isinstance(self.wind, Wind):
            raise ValueError(f"wind: expected a Wind, got {type(self.wind).__name__}")
        if isinstance(self.estimator, bool):
            object.__setattr__(self, "estimator", "generic" if self.estimator else "off")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator: expected one of {ESTIMATORS} (or a bool), got {self.estimator!r}")
        if self.wind_budget is not None:
            if not _is_budget(self.wind_budget):
                raise ValueError(f"wind_budget: expected a finite number >= 0 [m/s], got {self.wind_budget!r}")
            if self.controller != "mpc" or not self.adversary or self.estimator not in WIND_ESTIMATORS:
                raise ValueError("wind_budget: the budgeted wind game needs controller='mpc', adversary=True and "
                                 "estimator='wind' or 'known-wind'")
        if self.control_budget is not None:
            budget = self.control_budget
            if not (isinstance(budget, (tuple, list)) and len(budget) == 2 and all(map(_is_budget, budget))):
                raise ValueError(f"control_budget: expected (force [N], moment [N m]), two finite numbers >= 0, "
                                 f"got {budget!r}")
            object.__setattr__(self, "control_budget", tuple(float(b) for b in budget))
            if self.controller not in ("mpc", "policy") or not self.adversary:
                raise ValueError("control_budget: the budgeted control-channel game needs controller='mpc' or "
                                 "'policy' and adversary=True")
            if self.wind_budget is not None:
                raise ValueError("control_budget: the game has one channel; pass wind_budget or control_budget, "
                                 "not both")
        if self.compile and (self.wind_budget is not None or self.control_budget is not None):
            raise ValueError("compile: a budgeted game's box is solved by active-set iterations, which "
                             "torch.compile cannot fuse; pass compile=False with wind_budget or control_budget")
        for name in ("start_error", "mass_scale", "dt", "horizon", "bandwidth", "wind_process_noise",
                     "wind_measurement_noise"):
            value = getattr(self, name)
            if name == "bandwidth" and value is None:
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
        steps = self.horizon / self.dt
        if self.controller == "mpc" and (abs(steps - round(steps)) > 1e-9 * max(1.0, steps) or round(steps) < 1):
            raise ValueError(f"horizon: expected a whole multiple of dt = {self.dt!r} s, got {self.horizon!r} s")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration >= self.dt):
            raise ValueError(f"duration: expected at least one step of {self.dt} s, got {self.duration!r}")
        if self.threads is not None:
            require_int("threads", self.threads, 1)
        if self.deadline_ms is not None:
            require_positive("deadline_ms", self.deadline_ms)

    @property
    def flight_time(self) -> float:
        """The flight's length [s]: ``duration``, or one period of the path to a whole dt below."""
        if self.duration is not None:
            return self.duration
        return self.dt * math.floor(self.reference_path.period / self.dt + 1e-9)

    @property
    def reference_path(self) -> Path:
        """The tracked `Path`: the registered one of that name, or the case's own."""
        return resolve_path(self.path)

    @property
    def planning_model(self) -> str:
        """What the controller plans on: "learned" (``model``), "analytic-aero" (the analytic
        model with rotorpy's aerodynamics, for an MPC with a wind estimate and no ``model``)
        or "analytic" (the drag-free analytic model)."""
        if self.model is not None:
            return "learned"
        if self.controller == "mpc" and self.estimator in WIND_ESTIMATORS:
            return "analytic-aero"
        return "analytic"

    @property
    def v_bounds(self) -> tuple | None:
        """The maximiser's box (lower, upper) of the budgeted game, in its channel's units; None without."""
        if self.wind_budget is not None:
            return (-self.wind_budget,) * 3, (self.wind_budget,) * 3
        if self.control_budget is not None:
            f, m = self.control_budget
            return (-f, -m, -m, -m), (f, m, m, m)
        return None

    @property
    def label(self) -> str:
        """A short name of the controller: "SE3", "DDP policy", "GT-DDP-MPC (estimate)", ..."""
        if self.controller == "se3":
            return "SE3"
        player = "GT-DDP" if self.adversary else "DDP"
        control = "" if self.control_budget is None else \
            f"control budget {self.control_budget[0]:g} N, {self.control_budget[1]:g} N m"
        if self.controller == "policy":
            return f"{player} policy" + (f" ({control})" if control else "")
        estimate = {"generic": "estimate", "wind": "wind estimate", "known-wind": "known wind",
                    "off": "no estimate"}[self.estimator]
        budget = "" if self.wind_budget is None else f", wind budget {self.wind_budget:g} m/s"
        budget += f", {control}" if control else ""
        return f"{player}-MPC ({estimate}{budget})"


def _is_budget(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0


def reference_positions(case: FlightCase, times: Tensor) -> Tensor:
    """The path's positions (T, 3) at ``times`` (T,)."""
    return case.reference_path.position(torch.as_tensor(times, dtype=torch.float64))


def start_states(case: FlightCase) -> Tensor:
    """Every run's first state (R, 16): the path's flatness target at t = 0, its position moved
    by N(0, start_error^2) per axis from the case's seed."""
    x0 = path_start(case.path).expand(case.runs, 16).clone()
    rng = np.random.default_rng(case.seed)
    errors = rng.standard_normal((case.first_run + case.runs, 3))[case.first_run:]
    x0[:, :3] += torch.from_numpy(case.start_error * errors)
    return x0


@functools.lru_cache(maxsize=16)
def path_start(path: str | Path) -> Tensor:
    """The path's flatness target at t = 0 (16,), kept for the process (nested derivatives of a
    path cost seconds; every flight of a study starts there)."""
    x, _ = flat_reference(resolve_path(path).position_fn, torch.zeros(1, dtype=torch.float64),
                          vehicle_params(VEHICLE))
    return x[0]


def run_seeds(case: FlightCase) -> list[int]:
    """One seed per run for its gusts, from the case's seed."""
    seeds = np.random.default_rng(case.seed + 1).integers(0, 2**31, case.first_run + case.runs)
    return [int(s) for s in seeds[case.first_run:]]


def _planning_model(path: str | None):
    if path is None:
        return None
    from torch_gtddp.training.checkpoint import load_model

    return load_model(path)


def planning_dynamics(case: FlightCase):
    """The model the case's controller plans on (`FlightCase.planning_model`): the learned one
    loaded, `AeroQuadrotorDynamics` of the vehicle, or None (the analytic model)."""
    if case.planning_model == "analytic-aero":
        return AeroQuadrotorDynamics(AeroModelConfig(vehicle=VEHICLE))
    return _planning_model(case.model)


def check_planning_model(case: FlightCase) -> None:
    """Load the case's learned model and check that its controller can plan on it, before any
    flight: a ValueError (or FileNotFoundError) names the file or the model's kind (and a wind
    estimate or a wind game on a model without a wind input)."""
    if case.model is None or case.controller == "se3":
        return
    model = _planning_model(case.model)
    if getattr(model, "kind", None) == TRANSLATIONAL:
        if case.controller != "mpc":
            raise ValueError(f"model: flying {case.path} on a model needs the 16-state quadrotor model with "
                             f"controller={case.controller!r}; {case.model} is a translational model (pos, vel; "
                             f"inputs specific thrust and attitude), which flies with controller='mpc' "
                             f"(--controller mpc)")
        check_translational_case(case)
        return
    quadrotor_dynamics(model, VEHICLE, "control", task=f"flying {case.path} on a model")
    if case.controller == "mpc" and case.estimator in ("wind", "known-wind") and \
            not getattr(getattr(model, "config", None), "wind_input", False):
        raise ValueError(f"model: {case.model} was trained without wind input; estimator={case.estimator!r} "
                         f"needs a model that takes the wind (train --wind-input)")


def plans_on_translational(case: FlightCase) -> bool:
    """Whether the case's controller plans on a translational model (its ``model`` is one)."""
    return case.model is not None and case.controller != "se3" and \
        getattr(_planning_model(case.model), "kind", None) == TRANSLATIONAL


def check_translational_case(case: FlightCase) -> None:
    """A case on a translational model flies the MPC with the generic estimate (or none) in
    rotorpy through ``cmd_ctatt``; a ValueError names the field that asks for anything else."""
    name = f"model: {case.model} is a translational model (pos, vel; inputs specific thrust and attitude)"
    if case.controller != "mpc":
        raise ValueError(f"{name}; it flies with controller='mpc' (--controller mpc), got {case.controller!r}")
    if case.estimator not in ("generic", "off"):
        raise ValueError(f"{name}; its MPC estimates a disturbance on the accelerations (estimator 'generic' or "
                         f"'off'), got estimator={case.estimator!r}")
    if case.wind_budget is not None or case.control_budget is not None:
        raise ValueError(f"{name}; its MPC plays the unbounded control-channel game: leave out wind_budget and "
                         f"control_budget")
    if case.truth == "model" or case.sling:
        raise ValueError(f"{name}; it is sent rotorpy's collective thrust and attitude commands: truth "
                         f"'rotorpy' or 'rotorpy-batched', without sling, got truth={case.truth!r}"
                         + (" with sling" if case.sling else ""))


def sample_times(case: FlightCase) -> Tensor:
    """The flight's sample times (T,): every dt over ``flight_time``."""
    return case.dt * torch.arange(int(round(case.flight_time / case.dt)) + 1, dtype=torch.float64)


@functools.lru_cache(maxsize=16)
def solved_policy(path: str | Path, adversary: bool, R_v: float, model: str | None, dt: float, t_f: float,
                  max_iter: int | None = None, v_bounds: tuple | None = None) -> SolveResult:
    """The offline solve a "policy" case flies: the path's tracking game (DDP with ``adversary``
    False) over [0, t_f] from on the path, with the registry's settings and the maximiser's box
    ``v_bounds`` (None: unbounded); kept for the process, so that the cases of a study that fly
    one policy solve it once."""
    spec = PROBLEMS["figure8"]
    problem = figure8_problem(path=path, dt=dt, t_f=t_f, adversary=adversary, R_v=R_v, vehicle=VEHICLE,
                              model=None if model is None else _planning_model(model), v_bounds=v_bounds)
    overrides = {"integrator": vehicle_params(VEHICLE).stable_integrator(dt)}
    if max_iter is not None:
        overrides["max_iter"] = max_iter
    return solve(problem, options=spec.solver_options("discrete", {"dt": dt, "vehicle": VEHICLE}, **overrides))


def build_controller(cases: list[FlightCase], winds: Tensor | None = None):
    """One controller, in rotor-speed commands, for the runs of cases that share a `batch_key`:
    an offline policy flies each case's solve (one row of a concatenated policy per run); SE3
    and MPC are the same controller for every case. ``winds`` (R, T, 3): the runs' true wind at
    the samples, which a "known-wind" estimate reads."""
    case, runs = cases[0], sum(c.runs for c in cases)
    mixer = QuadrotorDynamics(vehicle_params(VEHICLE))
    if case.controller == "se3":
        return SE3Controller(case.reference_path, VEHICLE, times=sample_times(case))
    if case.controller == "policy":
        policies = [FeedbackPolicy.from_result(policy_solve(c)) for c in cases]
        rows = torch.cat([torch.full((c.runs,), i, dtype=torch.long) for i, c in enumerate(cases)])
        name = " + ".join(sorted({c.label for c in cases}))
        return quadrotor_policy_controller(FeedbackPolicy.concatenate(policies).take(rows), mixer, name=name)
    if plans_on_translational(case):
        return translational_controller(case, runs)
    integrator = vehicle_params(VEHICLE).stable_integrator(case.dt)
    task = figure8_task(path=case.path, duration=case.flight_time + case.horizon + 4 * case.dt, dt=case.dt,
                        adversary=case.adversary, R_v=game_weight(case), vehicle=VEHICLE,
                        model=planning_dynamics(case), adversary_kind="control" if case.wind_budget is None else "wind",
                        v_bounds=case.v_bounds)
    estimators = {"generic": EstimatorOptions(bandwidth=estimate_bandwidth(case)),
                  "wind": WindEstimatorOptions(process_noise=case.wind_process_noise,
                                               measurement_noise=case.wind_measurement_noise),
                  "known-wind": WindEstimatorOptions(), "off": None}
    base = MPCOptions()
    options = MPCOptions(horizon=case.horizon, resolve_every=case.resolve_every, iterations=case.iterations,
                         estimator=estimators[case.estimator], threads=case.threads, deadline_ms=case.deadline_ms,
                         solver=dataclasses.replace(base.solver, integrator=integrator, compile=case.compile))
    known = None
    if case.estimator == "known-wind":
        if winds is None:
            raise ValueError("winds: a known-wind estimate needs the runs' true wind, got None")
        known = KnownWind(winds, case.dt)
    controller = MPCController(task, options, runs=runs, estimator=known)
    controller.name = case.label
    return MotorCommands(controller, mixer)


# The translational model's plan takes the commanded attitude as reached at once; rotorpy's
# attitude loop lags it, and at 4 rad/s the estimate feeds that lag back as a disturbance: in
# the 4.4 m/s wind the figure-eight's roll command swings at ~2.5 Hz and grows until the
# vehicle is lost (2.3 s), where at 1 rad/s it tracks to 0.76 cm (docs/results.md).
TRANSLATIONAL_BANDWIDTH = 1.0


def estimate_bandwidth(case: FlightCase) -> float:
    """The generic estimate's corner [rad/s]: the case's, or by default 4 (`EstimatorOptions`)
    and `TRANSLATIONAL_BANDWIDTH` on a translational model."""
    if case.bandwidth is not None:
        return case.bandwidth
    return TRANSLATIONAL_BANDWIDTH if plans_on_translational(case) else EstimatorOptions().bandwidth


def translational_controller(case: FlightCase, runs: int) -> AttitudeThrustCommands:
    """The MPC on the case's translational model (`translational_tracking_task`, R_v 500 in units
    of R_u unless the case gives one), its input sent as rotorpy's ``cmd_ctatt`` command: the
    thrust back through the model's thrust map (`CollectiveThrust`)."""
    check_translational_case(case)
    model = _planning_model(case.model)
    task = translational_tracking_task(path=case.path, duration=case.flight_time + case.horizon + 4 * case.dt,
                                       dt=case.dt, adversary=case.adversary,
                                       R_v=DEFAULT_R_V if case.R_v is None else case.R_v, model=model)
    estimator = None if case.estimator == "off" else EstimatorOptions(bandwidth=estimate_bandwidth(case))
    base = MPCOptions()
    options = MPCOptions(horizon=case.horizon, resolve_every=case.resolve_every, iterations=case.iterations,
                         estimator=estimator, threads=case.threads, deadline_ms=case.deadline_ms,
                         solver=dataclasses.replace(base.solver, compile=case.compile))
    controller = MPCController(task, options, runs=runs)
    controller.name = case.label
    params = vehicle_params(VEHICLE)
    thrust = CollectiveThrust(params.mass, params.thrust_coefficient, getattr(model, "thrust_map", None))
    return AttitudeThrustCommands(controller, thrust, model_gravity(model))


def build_truth(cases: list[FlightCase]):
    """One truth simulator for the runs of cases that share a `batch_key` (rotorpy's batched
    vehicle with each run's mass); for a translational model's MPC, rotorpy's vehicle under
    its ``cmd_ctatt`` abstraction."""
    case = cases[0]
    if plans_on_translational(case):
        check_translational_case(case)
        abstraction = CTATT
    else:
        abstraction = MOTOR_SPEEDS
    if case.sling:
        return quadrotor_model_truth(SlingLoad(QuadrotorDynamics(vehicle_params(VEHICLE)), case.sling_ratio,
                                               case.sling_length), substeps=5)
    if case.truth == "model":
        return quadrotor_model_truth(QuadrotorDynamics(vehicle_params(VEHICLE)), substeps=4)
    if case.truth == "rotorpy":
        return RotorpyTruth(VEHICLE, mass_scale=case.mass_scale, abstraction=abstraction)
    return BatchedRotorpyTruth(VEHICLE, mass_scale=[c.mass_scale for c in cases for _ in range(c.runs)],
                               abstraction=abstraction)


def fly_case(case: FlightCase, *, progress: bool = False) -> Flight:
    """Fly the case's runs; the flight's ``rmse`` is each run's position RMSE against the path."""
    return fly_cases([case], progress=progress)[0]


# Fields in which the cases of one batched flight may differ: per-run inputs of the truth (the
# wind, and the mass where the truth takes one per run) and, for an offline policy, the policy
# each run flies (one row of a concatenated policy).
PER_RUN_FIELDS = ("wind", "start_error", "runs", "seed", "first_run")
PER_RUN_POLICY_FIELDS = ("adversary", "R_v", "model", "max_iter", "control_budget")


def batch_key(case: FlightCase) -> dict:
    """The fields that cases flown in one batched flight (`fly_cases`) must share."""
    varying = set(PER_RUN_FIELDS)
    if case.controller == "policy":
        varying |= set(PER_RUN_POLICY_FIELDS)
    if case.truth == "rotorpy-batched" and not case.sling:
        varying.add("mass_scale")
    settings = {**case_settings(case), "path": case.path}  # a user's Path by identity, not by its name
    return {name: value for name, value in settings.items() if name not in varying}


def fly_cases(cases: list[FlightCase], *, progress: bool = False) -> list[Flight]:
    """Fly several cases' runs as one batched flight, where they share a `batch_key`: one
    controller and one truth for all runs (an offline policy's rows per case, rotorpy's
    vehicle with each run's mass); one `Flight` per case, its runs as `fly_case` gives them
    up to the truth's shared adaptive step (within its tolerance)."""
    if not cases:
        raise ValueError("cases: expected at least one FlightCase")
    keys = [batch_key(c) for c in cases]
    if any(k != keys[0] for k in keys[1:]):
        differing = sorted(name for name in keys[0] if any(k[name] != keys[0][name] for k in keys[1:]))
        raise ValueError(f"cases: expected cases that can share one flight; they differ in {differing}")
    first = cases[0]
    times = sample_times(first).numpy()
    wind = torch.cat([wind_series(c.wind, times, run_seeds(c)) for c in cases])
    x0 = torch.cat([start_states(c) for c in cases])
    flight = fly(build_controller(cases, wind), build_truth(cases), x0, duration=first.flight_time, rate=1.0 / first.dt,
                 exogenous=wind, reference=lambda t: reference_positions(first, t), progress=progress)
    flights, start = [], 0
    for case in cases:
        rows = slice(start, start + case.runs)
        start += case.runs
        stats = {**flight.stats, "case": case_settings(case)}
        for name in ("failures", "fallbacks", "fallback_steps", "estimates", "planned_v"):
            if name in stats:
                stats[name] = stats[name][rows]
        flights.append(dataclasses.replace(
            flight, x=flight.x[rows], command=flight.command[rows], exogenous=flight.exogenous[rows],
            crashed=flight.crashed[rows], rmse=flight.rmse[rows], stats=stats,
            controller=case.label))
    return flights


WIND_GAME_R_V = 1.0  # (m/s)^-2, the budgeted wind game's default weight


def game_weight(case: FlightCase) -> float:
    """The case's R_v: its own, or the default of its game (the path's in units of R_u for the
    control channel, `WIND_GAME_R_V` for the budgeted wind game)."""
    if case.R_v is not None:
        return case.R_v
    if case.wind_budget is not None:
        return WIND_GAME_R_V
    return PROBLEMS[case.path if case.path in PROBLEMS else "figure8"].defaults["R_v"]


def policy_solve(case: FlightCase) -> SolveResult:
    """The offline solve a "policy" case flies (`solved_policy`, kept for the process)."""
    return solved_policy(case.path, case.adversary, game_weight(case), case.model, case.dt, case.flight_time,
                         case.max_iter, case.v_bounds)


def case_settings(case: FlightCase) -> dict:
    """The case's fields, JSON-ready (a user's `Path` by its name)."""
    settings = {field.name: getattr(case, field.name) for field in dataclasses.fields(case)}
    settings["wind"] = case.wind.settings()
    settings["path"] = str(case.path)
    return settings
