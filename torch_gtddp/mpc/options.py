"""Options of the receding-horizon controller: one frozen dataclass, every knob with a default."""

from __future__ import annotations

from dataclasses import dataclass

from torch_gtddp.core.checks import require_choice, require_int, require_positive
from torch_gtddp.core.options import KERNELS, SolverOptions
from torch_gtddp.mpc.estimator import EstimatorOptions
from torch_gtddp.mpc.wind_estimator import WindEstimatorOptions

TAILS = ("reference", "hold")


@dataclass(frozen=True)
class MPCOptions:
    """How `torch_gtddp.mpc.MPCController` re-plans.

    Attributes:
        horizon: the horizon [s], a whole multiple of the task's dt.
        resolve_every: control steps between solves (1: every step); between solves the
            controller plays the current solution's u* + K_u (x - x*).
        iterations: real-time iterations per solve from the shifted warm start (1: the
            real-time iteration); None runs `solve` to convergence from it (at most
            ``solver.max_iter`` iterations of its line-searched single-shooting iteration).
        first_iterations: the same for the first solve, from the task's reference (None, the
            default: to convergence, as a controller is started from a converged plan; the
            full steps of the real-time iteration need a start near the solution: on the
            figure-eight 5 cm off the path they oscillate, 5 mm off they converge).
        tail: what fills the knots a shift leaves at the horizon's end: "reference" (the
            task's x_ref, u_ref and v = 0) or "hold" (the last knot repeated).
        kernel: the discrete iteration's recursions: "auto" (numba kernels on the CPU
            without control bounds, PyTorch otherwise), "numba" or "torch".
        estimator: the disturbance estimate fed to the horizon problem as a known input
            (offset-free tracking): `EstimatorOptions` (a generic one on the task's
            acceleration rows), `WindEstimatorOptions` (the wind, through a model that takes
            it, `Task.wind`), or None for none.
        solver: the solver's options. The discrete method (the default) iterates by
            `torch_gtddp.mpc.rti` (the step is ``gamma`` of the feed-forward, no line
            search); the continuous method always by ``solve`` with the shifted solution as
            ``warm_start``, about a hundred times slower a step.
        threads: the torch intra-op (and numba) threads each step runs with, the caller's
            restored after it; None: the controller's own choice from the batch size
            (`torch_gtddp.mpc.threads.step_threads`: 1 below
            `torch_gtddp.mpc.threads.PARALLEL_FROM` runs, the process's cores from there).
        deadline_ms: a deadline [ms] from each measurement to its plan, enforced: a solve that
            ends later is not flown at that step, whose command is the last plan's feedback law
            u_plan(t) + K (x - x_plan(t)) (what a real-time loop sends when the new plan is
            late; the flight then depends on the machine's speed). None: the steps are timed
            against the control period (1000 dt) and the misses counted, but the new plan is
            flown even when late, so that a flight depends on its seed and start only.
        freeze_gc: after each `MPCController.reset` (its first solve), collect and then move every
            object the process holds into Python's permanent generation (``gc.freeze``), so
            that the collector's full passes, which come every few hundred steps, no longer scan
            them (some 390 000 objects in a flight's process: a 170 ms step on the 2-core
            machine). Objects made later are collected as before; the next reset unfreezes and
            collects first (about 0.13 s). False leaves the collector alone.
    """

    horizon: float = 1.0
    resolve_every: int = 1
    iterations: int | None = 1
    first_iterations: int | None = None
    tail: str = "reference"
    kernel: str = "auto"
    estimator: EstimatorOptions | WindEstimatorOptions | None = EstimatorOptions()
    solver: SolverOptions = SolverOptions(gamma=1.0, step_rule="backtracking", tol_expected=1e-10, integrator="rk4",
                                          regularization="adaptive", max_iter=30)
    threads: int | None = None
    deadline_ms: float | None = None
    freeze_gc: bool = True

    def __post_init__(self) -> None:
        require_positive("horizon", self.horizon)
        require_int("resolve_every", self.resolve_every, 1)
        for name in ("iterations", "first_iterations"):
            if getattr(self, name) is not None:
                require_int(name, getattr(self, name), 1)
        require_choice("tail", self.tail, TAILS)
        require_choice("kernel", self.kernel, KERNELS)
        if self.estimator is not None and not isinstance(self.estimator, (EstimatorOptions, WindEstimatorOptions)):
            raise ValueError(f"estimator: expected EstimatorOptions, WindEstimatorOptions or None, "
                             f"got {type(self.estimator).__name__}")
        if self.threads is not None:
            require_int("threads", self.threads, 1)
        if self.deadline_ms is not None:
            require_positive("deadline_ms", self.deadline_ms)
        if not isinstance(self.freeze_gc, bool):
            raise ValueError(f"freeze_gc: expected True or False, got {self.freeze_gc!r}")
        if not isinstance(self.solver, SolverOptions):
            raise ValueError(f"solver: expected SolverOptions, got {type(self.solver).__name__}")
        if self.solver.second_order:
            raise ValueError("solver: second_order=True is not available in the receding-horizon step, whose "
                             "real-time iteration linearises the dynamics to first order; use it with solve()")
