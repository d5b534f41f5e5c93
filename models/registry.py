"""The ready-made problems by name: what the command line can build, with each one's defaults."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Callable, Sequence

from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.models.figure8 import figure8_problem
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.models.quadrotor_flip import STATE_NAMES as QUADROTOR_STATE_NAMES
from torch_gtddp.models.quadrotor_flip import quadrotor_flip_problem
from torch_gtddp.models.translational import STATE_NAMES as TRANSLATIONAL_STATE_NAMES
from torch_gtddp.models.translational_tracking import translational_tracking_problem
from torch_gtddp.models.vehicles import vehicle_params

SOLVER_FIELDS = tuple(f.name for f in dataclasses.fields(SolverOptions))
WRENCH_NAMES = ("thrust", "roll moment", "pitch moment", "yaw moment")  # the quadrotor's input deviation
RV_FIGURE8 = 20.0  # the figure-eight maximiser's weight, in units of the minimiser's (see figure8_problem)


@dataclass(frozen=True)
class ProblemSpec:
    """A ready-made problem.

    Attributes:
        factory: makes the Problem from keywords; every factory takes dt, t_f, R_v,
            adversary, batch, spread, dtype and device.
        state_names: plot titles of the states.
        defaults: the problem's own values, keyed by the factory's keywords (dt, t_f, R_v,
            spread) and by `SolverOptions` fields (gamma, max_iter, step_rule, ...). A
            method's fixed settings (`Method.fixed_settings`) override them.
        describe_member: a short label of member b's start, for summary tables.
        derived_defaults: solver defaults that depend on the factory's keywords (such as the
            integrator a vehicle's motors need at a dt); they come before ``defaults``.
        method_defaults: solver defaults for one method only, by method name; they come
            after ``defaults``.
        control_names: plot labels of the control components.
    """

    factory: Callable[..., Problem]
    state_names: Sequence[str]
    defaults: dict
    describe_member: Callable[[Problem, int], str]
    derived_defaults: Callable[[dict], dict] = field(default=lambda settings: {})
    method_defaults: dict = field(default_factory=dict)
    control_names: Sequence[str] | None = None

    def target(self, problem: Problem):
        """The target states (N+1, n) at the knots, for plots: a tracking problem's reference,
        or the goal its costs pull towards; None when the costs name neither."""
        running = problem.running_cost
        reference = getattr(running, "reference", None)
        if callable(reference):
            return reference(problem.times)[0]
        goal = getattr(running, "x_goal", getattr(problem.terminal_cost, "x_goal", None))
        return None if goal is None else goal.expand(problem.num_steps + 1, -1)

    def solver_defaults(self, method: str, settings: dict) -> dict:
        """Every default of this problem for ``method``, given the factory's ``settings``:
        derived ones, then ``defaults``, then ``method_defaults``, each over the one before."""
        return {**self.derived_defaults(settings), **self.defaults, **self.method_defaults.get(method, {})}

    def solver_options(self, method: str, settings: dict, **overrides) -> SolverOptions:
        """`SolverOptions` for ``method`` from `solver_defaults` (its solver fields only: the
        factory's keywords are not options), with ``overrides`` over them."""
        defaults = self.solver_defaults(method, settings)
        chosen = {name: defaults[name] for name in SOLVER_FIELDS if name in defaults}
        return SolverOptions(**{**chosen, "method": method, **overrides})


def _pendulum_member(problem: Problem, b: int) -> str:
    return f"theta0={float(problem.x0[b, 0]):.4f}"


def _quadrotor_member(problem: Problem, b: int) -> str:
    x, y, z = (float(c) for c in problem.x0[b, :3])
    return f"r0=({x:.3f},{y:.3f},{z:.3f})"


def _stable_integrator(default_vehicle: str) -> Callable[[dict], dict]:
    """The step rule a quadrotor problem's vehicle needs at its dt: explicit Euler for GRASP's
    50 ms motors, RK4 where Euler is unstable on the motor rows (rotorpy's 5 ms motors at
    dt = 0.01: k_m dt = 2)."""

    def integrator(settings: dict) -> dict:
        vehicle = vehicle_params(settings.get("vehicle", default_vehicle))
        return {"integrator": vehicle.stable_integrator(settings["dt"])}

    return integrator


PROBLEMS: dict[str, ProblemSpec] = {
    "pendulum": ProblemSpec(
        factory=pendulum_problem,
        state_names=("theta [rad]", "theta_dot [rad/s]"),
        defaults=dict(dt=0.01, t_f=1.0, R_v=1.0, spread=0.5, max_iter=100),
        describe_member=_pendulum_member,
        control_names=("torque",),
    ),
    "quadrotor": ProblemSpec(
        factory=quadrotor_flip_problem,
        state_names=QUADROTOR_STATE_NAMES,
        # With the paper's fixed gamma and Remark 2 alone the discrete flip diverges at
        # iteration 2 (docs/results.md); backtracking with adaptive regularisation completes it. The
        # continuous value ODEs are stiff (modes near 1e4 1/s): dopri5 takes 2e-4 s steps.
        defaults=dict(dt=0.01, t_f=2.0, R_v=5e-4, spread=0.5, gamma=0.5, max_iter=50,
                      step_rule="backtracking", regularization="adaptive",
                      ode_solver="rosenbrock23", rtol=1e-4, atol=1e-6),
        describe_member=_quadrotor_member,
        control_names=WRENCH_NAMES,
        derived_defaults=_stable_integrator("grasp"),
        # Continuous time: the first policies from hover ask for wrenches of 1e4-1e6, and a
        # rollout under them escapes; mu_u must climb to about 10 before a step holds, so it
        # starts there, a rejected gamma should raise mu after 3 halvings rather than 10,
        # and an escape should be called at 1e4 (rotor speeds stay below 1e3 rad/s), not
        # after tens of seconds of shrinking steps at 1e8.
        method_defaults={"continuous": dict(backtracks=3, max_state=1e4, mu_init=10.0)},
    ),
    "figure8": ProblemSpec(
        factory=figure8_problem,
        state_names=QUADROTOR_STATE_NAMES,
        # One period of the paper's eight (4 pi / 1.256 = 10.005 s) to the nearest 10 ms below.
        # It starts on the target, flown exactly by the flatness feedforward (u_init), so the
        # work is in the batch's start errors and in the adversary. With the fixed gamma the
        # discrete iteration creeps away from the optimum after ~8 iterations (measured at
        # t_f = 1 s); backtracking with adaptive regularisation does not.
        defaults=dict(dt=0.01, t_f=10.0, R_v=RV_FIGURE8, spread=0.2, gamma=1.0, max_iter=30,
                      step_rule="backtracking", regularization="adaptive",
                      ode_solver="rosenbrock23", rtol=1e-4, atol=1e-6),
        describe_member=_quadrotor_member,
        control_names=WRENCH_NAMES,
        derived_defaults=_stable_integrator("rotorpy-hummingbird"),
    ),
    "inclined_circle": ProblemSpec(
        factory=functools.partial(figure8_problem, path="inclined_circle"),
        state_names=QUADROTOR_STATE_NAMES,
        # One period of the paper's inclined circle (2 pi / 0.98 = 6.41 s), as the eight otherwise.
        defaults=dict(dt=0.01, t_f=6.4, R_v=RV_FIGURE8, spread=0.2, gamma=1.0, max_iter=30,
                      step_rule="backtracking", regularization="adaptive",
                      ode_solver="rosenbrock23", rtol=1e-4, atol=1e-6),
        describe_member=_quadrotor_member,
        control_names=WRENCH_NAMES,
        derived_defaults=_stable_integrator("rotorpy-hummingbird"),
    ),
    # The tracking paths on the translational model (state pos, vel; input thrust and attitude),
    # which a learned model from logs without rotor speeds can fly. No motors: dt = 0.02 s
    # with RK4 is far inside its stability range. The maximiser's weight: at R_v = 20 and 100
    # (20 on the 16-state eight) the discrete game on 2 s of the eight has a knot without a
    # saddle point; at 500 it converges in 3 iterations. The inputs are angles [rad] and
    # m/s^2, so a control step of 1e-4 is converged.
    "figure8_translational": ProblemSpec(
        factory=translational_tracking_problem,
        state_names=TRANSLATIONAL_STATE_NAMES,
        defaults=dict(dt=0.02, t_f=10.0, R_v=500.0, spread=0.2, gamma=1.0, max_iter=30, integrator="rk4",
                      tol_control=1e-4,
                      step_rule="backtracking", regularization="adaptive",
                      ode_solver="rosenbrock23", rtol=1e-4, atol=1e-6),
        describe_member=_quadrotor_member,
        control_names=WRENCH_NAMES,
    ),
    "inclined_circle_translational": ProblemSpec(
        factory=functools.partial(translational_tracking_problem, path="inclined_circle"),
        state_names=TRANSLATIONAL_STATE_NAMES,
        defaults=dict(dt=0.02, t_f=6.4, R_v=500.0, spread=0.2, gamma=1.0, max_iter=30, integrator="rk4",
                      tol_control=1e-4,
                      step_rule="backtracking", regularization="adaptive",
                      ode_solver="rosenbrock23", rtol=1e-4, atol=1e-6),
        describe_member=_quadrotor_member,
        control_names=WRENCH_NAMES,
    ),
}


def problem_spec(name: str) -> ProblemSpec:
    """The ready-made problem called ``name``; a ValueError lists the names otherwise."""
    if name not in PROBLEMS:
        raise ValueError(f"problem: expected one of {tuple(PROBLEMS)}, got {name!r}")
    return PROBLEMS[name]
