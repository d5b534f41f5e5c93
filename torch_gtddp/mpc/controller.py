"""`MPCController`: receding-horizon GT-DDP (DDP with m_v = 0) for R closed-loop runs at once.

At each solve the previous solution is shifted by the knots that elapsed (trajectory,
both players' controls and gains; the tail from the task's reference, or held), the horizon
problem is moved to the measured states (`torch_gtddp.mpc.task.Horizon`, built once), and a
budget of iterations runs from there: by default one real-time iteration
(`torch_gtddp.mpc.rti`) of the discrete method, or `solve` with the shifted solution as its
warm start for the continuous method. Between solves the controller plays the current
solution's u* + K_u (x - x*). With an estimator (on by default) the horizon problem carries
the disturbance estimate as a known input, which makes the tracking offset-free: a generic
one on the task's acceleration rows (`torch_gtddp.mpc.estimator`), or, for a model with a
wind input, the wind itself (`torch_gtddp.mpc.wind_estimator`).

Where the horizon game has no saddle point the step is the DDP step: a run whose game
iteration reports a knot where Theta_vv is not negative definite (Remark 2 clamped it; under
``regularization="adaptive"`` even after mu_v was raised), or is not finite, or leaves
``max_state``, flies instead that step's real-time iteration of the same horizon problem with
the maximiser removed (v held at 0, `torch_gtddp.mpc.rti.ddp_iteration`), and is counted in
``fallbacks``; with `solve` (``iterations=None``, the continuous method), a run whose status is
no saddle point or diverged is solved again as DDP. Only a run whose DDP step fails as well
keeps flying its last policy, shifted, and is counted in ``failures``. The fallbacks are
computed for those runs alone, so the other runs are unaffected.

Each step runs with threads of its own (`torch_gtddp.mpc.threads`: one below
`torch_gtddp.mpc.threads.PARALLEL_FROM` runs, or ``options.threads``), the caller's torch (and
numba) setting restored after it. Each step is timed against a deadline from its measurement
(the control period, or ``options.deadline_ms``) and its miss recorded. Where
``options.deadline_ms`` is given it is enforced: a solve that ends after it is not flown at that
step; the command is the last plan's feedback law u_plan(t) + K (x - x_plan(t)), as a real-time
loop that sends the prepared law when the new plan is late would, and the late plan is flown
from the next step on. Without it every plan is flown, so that a run depends on its start only.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import time

import torch
from torch import Tensor, nn

from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import SolveResult, Status
from torch_gtddp.core.trajectory import Trajectory
from torch_gtddp.mpc.estimator import DisturbanceEstimator, EstimatorOptions
from torch_gtddp.mpc.options import MPCOptions
from torch_gtddp.mpc.rti import MultipleShooting, advance, ddp_iteration, uses_numba
from torch_gtddp.mpc.target import SteadyTarget
from torch_gtddp.mpc.task import Task, horizon_problem
from torch_gtddp.mpc.threads import PARALLEL_FROM, held_threads, step_threads
from torch_gtddp.mpc.wind_estimator import WindEstimator
from torch_gtddp.solver.damping import backward_with_saddle, relax_after_step
from torch_gtddp.solver.solve import solve


class MPCController:
    """Receding-horizon control of R runs of ``task``.

    Call `reset` with the runs' first measured states, then `control` once per control
    step, at the task's rate (t advancing by ``task.dt``).

    Where a run's horizon game has no saddle point at some knot (or its iteration is not
    finite, or leaves max_state), that run's step is the DDP step of the same horizon, the
    maximiser removed (v = 0), counted in ``fallbacks``; the other runs are computed as if it
    did not exist. Only where the DDP step fails too does the run keep its last plan
    (``failures``). See the module docstring.

    ``estimator``: a ready estimate (an object with ``enters`` ("rates" or "wind"),
    ``estimate`` (R, n_d), ``reset(t0)`` and ``update(x_before, u, x_after, t_before)``, such
    as `torch_gtddp.mpc.wind_estimator.KnownWind`) in place of the one ``options.estimator``
    describes.

    Attributes:
        task, options: as given.
        horizon: the `Horizon` solved at every step (its Problem built once).
        nominal: the current solution (x (R, N+1, n), u, v), from the last solve's start.
        gains: (R, S, m_u + m_v, n) its feedback gains K, rows [u, v].
        estimate: (R, n_d) the disturbance estimate (the wind [m/s] for a wind estimate), or
            None without an estimator.
        fallbacks: (R,) solves that flew the DDP step, the maximiser removed, because the
            horizon game had no saddle point (or its iteration was not finite, or left
            max_state).
        fallback_steps: (R,) bool per control step: True where the solution the step
            started to fly (solved at it; for the first step, at `reset`) is such a DDP step.
        failures: (R,) solves that kept the last policy (the game's and the DDP step's pass
            not finite, or their states beyond max_state).
        threads: the torch intra-op (and numba) threads every step runs with
            (`torch_gtddp.mpc.threads.step_threads` of the runs and ``options.threads``).
        deadline_ms: each step's deadline from its measurement [ms] (``options.deadline_ms``,
            enforced, or the control period, timed only).
        deadline_enforced: whether a late solve step flies the last plan's law
            (``options.deadline_ms`` given).
        step_ms: per control step, the time from the measurement to the plan it flies being
            ready: the estimate's update and, at a solve step, the shift and the iterations.
        deadline_missed: per control step, whether ``step_ms`` exceeded ``deadline_ms``; with
            ``options.deadline_ms`` a solve step that did flew the last plan's feedback law (the
            plan before this solve, shifted to the step) instead of the new plan.
        latency_ms: the wall time of each solve step (shift, iterations, first control).
        feedback_ms: the time from a measurement to its control at the solve steps when the
            solution is already there (the feedback law alone): the floor of the latency
            when solves run ahead of the measurement (preparation and feedback phases).
        estimates: the estimate (R, n_d) each control step planned with (empty without one).
        planned_v: the maximiser's planned control (R, m_v) at each control step: the worst
            case the game plans for at the measured state (for a wind game, the wind's
            deviation from the estimate).
    """

    def __init__(self, task: Task, options: MPCOptions = MPCOptions(), *, runs: int = 1,
                 dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu", estimator=None):
        if not isinstance(task, Task):
            raise ValueError(f"task: expected a torch_gtddp.mpc.Task, got {type(task).__name__}")
        if not isinstance(options, MPCOptions):
            raise ValueError(f"options: expected MPCOptions, got {type(options).__name__}")
        steps = options.horizon / task.dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps) or round(steps) < 1:
            raise ValueError(f"horizon: expected a whole multiple of the task's dt = {task.dt!r} s, "
                             f"got {options.horizon!r} s")
        if not isinstance(runs, int) or isinstance(runs, bool) or runs < 1:
            raise ValueError(f"runs: expected an integer >= 1, got {runs!r}")
        self.task, self.options, self.steps = task, options, int(round(steps))
        self.threads = step_threads(runs, options.threads)
        self.deadline_ms = 1e3 * task.dt if options.deadline_ms is None else float(options.deadline_ms)
        self.deadline_enforced = options.deadline_ms is not None
        factory = dict(dtype=dtype, device=device)
        x_start = (torch.zeros(runs, task.n, **factory) if task.reference is None
                   else task.reference(torch.zeros(1, **factory))[0].to(**factory).expand(runs, task.n))
        self._estimator = self._target = None
        if estimator is not None:
            if not all(hasattr(estimator, a) for a in ("enters", "estimate", "reset", "update")):
                raise ValueError(f"estimator: expected an object with enters, estimate, reset and update, "
                                 f"got {type(estimator).__name__}")
            if tuple(estimator.estimate.shape) != (runs, task.disturbance_size(estimator.enters)):
                raise ValueError(f"estimator: expected an estimate of shape (R={runs}, "
                                 f"{task.disturbance_size(estimator.enters)}), got {tuple(estimator.estimate.shape)}")
            self._estimator = estimator
        elif isinstance(options.estimator, EstimatorOptions):
            self._estimator = DisturbanceEstimator(task, options.estimator, runs, task.dt, **factory)
        elif options.estimator is not None:
            self._estimator = WindEstimator(task, options.estimator, runs, task.dt, **factory)
        enters = None if self._estimator is None else self._estimator.enters
        self.horizon = horizon_problem(task, self.steps, x_start, disturbance=enters)
        self.continuous = options.solver.method == "continuous"
        self._numba = not self.continuous and uses_numba(options.kernel, self.horizon.problem, options.solver)
        self._method = MultipleShooting(self._numba)
        # Only where the parallel kernels run does the step change numba's count (and has it to
        # restore): asking numba for its count starts its pool.
        self._numba_pool = self._numba and runs >= PARALLEL_FROM and self.threads >= 2
        if self._estimator is not None and task.tracked_rows:
            self._target = SteadyTarget(task, runs, enters=enters, **factory)
        self.runs = runs
        self.nominal: Trajectory | None = None
        self.gains: Tensor | None = None
        self._result: SolveResult | None = None
        self.failures = torch.zeros(runs, dtype=torch.long)
        self.fallbacks = torch.zeros(runs, dtype=torch.long)
        self.fallback_steps: list[Tensor] = []
        self._fell_back: Tensor | None = None
        self.latency_ms: list[float] = []
        self.feedback_ms: list[float] = []
        self.step_ms: list[float] = []
        self.deadline_missed: list[bool] = []
        self.estimates: list[Tensor] = []
        self.planned_v: list[Tensor] = []
        self._mu = (torch.zeros(runs, **factory), torch.zeros(runs, **factory))

    @property
    def estimate(self) -> Tensor | None:
        return None if self._estimator is None else self._estimator.estimate

    # ------------------------------------------------------------------ the loop
    def reset(self, t0: float, x: Tensor) -> None:
        """Start the runs at time ``t0`` from measured states ``x`` (R, n): the first solve,
        from the task's reference, with ``options.first_iterations``."""
        x = self._states(x)
        with held_threads(self.threads, self._numba_pool):
            self._reset(t0, x)
        if self.options.freeze_gc:
            # The collector's full passes skip what is frozen. Unfrozen and collected first, so that
            # what an earlier controller left behind (its cycles) is freed, not kept for good.
            gc.unfreeze()
            gc.collect()
            gc.freeze()

    def control(self, t: float, x: Tensor) -> Tensor:
        """The controls u (R, m_u) at time ``t`` for the measured states ``x`` (R, n)."""
        if self.nominal is None:
            raise RuntimeError("control: call reset(t0, x0) first")
        x = self._states(x)
        started = time.perf_counter()
        with held_threads(self.threads, self._numba_pool):
            return self._control(t, x, started)

    # ------------------------------------------------------- the loop, on the step's threads
    def _reset(self, t0: float, x: Tensor) -> None:
        self.failures.zero_()
        self.fallbacks.zero_()
        self.fallback_steps.clear()
        self.latency_ms.clear()
        self.feedback_ms.clear()
        self.step_ms.clear()
        self.deadline_missed.clear()
        self.estimates.clear()
        self.planned_v.clear()
        for mu in self._mu:
            mu.fill_(self.options.solver.mu_init if self.options.solver.regularization == "adaptive" else 0.0)
        if self._estimator is not None:
            self._estimator.reset(t0)
        if self._target is not None:
            self._target.reset()
        self.nominal = self._guess(t0, x)
        samples, m = self.nominal.u.shape[1], self.task.m_u + self.task.m_v
        self.gains = torch.zeros(self.runs, samples, m, self.task.n, dtype=x.dtype, device=x.device)
        self._solved_at, self._last, self._result = t0, None, None
        self._solve(t0, x, self.options.first_iterations, first=True)

    def _control(self, t: float, x: Tensor, started: float) -> Tensor:
        """`control` on the step's threads, from the measurement's time ``started``."""
        if self._last is not None and self._estimator is not None:
            t_before, x_before, u_before = self._last
            if abs((t - t_before) - self.task.dt) > 1e-6 * self.task.dt:
                raise ValueError(f"t: the estimator expects a control step every dt = {self.task.dt} s, "
                                 f"got {t - t_before!r} s since the last")
            self._estimator.update(x_before, u_before, x, t_before)
        index = int(round((t - self._solved_at) / self.task.dt))
        if index < 0:
            raise ValueError(f"t: {t!r} lies before the current solution's start {self._solved_at!r}")
        solved = index >= self.options.resolve_every
        if solved:
            self._shift(index)
            prepared = (self.nominal, self.gains)  # the last plan's law at this step, ready before the solve
            self._solve(t, x, self.options.iterations)
            index = 0
        tic = time.perf_counter()
        step_ms = 1e3 * (tic - started)
        missed = step_ms > self.deadline_ms
        flown = prepared if solved and missed and self.deadline_enforced else (self.nominal, self.gains)
        u = self._feedback(index, x, *flown)
        done = time.perf_counter()
        self.step_ms.append(step_ms)
        self.deadline_missed.append(missed)
        if solved:
            self.latency_ms.append(1e3 * (done - started))
            self.feedback_ms.append(1e3 * (done - tic))
        if self._estimator is not None:
            self.estimates.append(self.estimate.clone())
        self.planned_v.append(flown[0].v[:, index].clone())
        fell_back, self._fell_back = self._fell_back, None
        self.fallback_steps.append(torch.zeros(self.runs, dtype=torch.bool) if fell_back is None else fell_back)
        self._last = (t, x, u)
        return u

    # ----------------------------------------------------------------- its parts
    def _states(self, x: Tensor) -> Tensor:
        problem = self.horizon.problem
        x = torch.as_tensor(x, dtype=problem.dtype, device=problem.device)
        if x.shape != (self.runs, self.task.n):
            raise ValueError(f"x: expected measured states of shape (R={self.runs}, n={self.task.n}), "
                             f"got {tuple(x.shape)}")
        return x

    def _feedback(self, index: int, x: Tensor, nominal: Trajectory, gains: Tensor) -> Tensor:
        """The plan's law u*_k + K_u,k (x - x*_k) at its sample ``index`` for the states ``x`` (R, n)."""
        m_u = self.task.m_u
        dx = self.task.difference(x, nominal.x[:, index])
        return nominal.u[:, index] + (gains[:, index, :m_u] @ dx.unsqueeze(-1)).squeeze(-1)

    def _reference(self, times: Tensor, like: Tensor) -> tuple[Tensor, Tensor] | None:
        """The task's x_ref (R, T, n) and u_ref (R, T, m_u) at ``times`` (T,), or None without one."""
        if self.task.reference is None:
            return None
        x_ref, u_ref = self.task.reference(times)
        R, T = self.runs, times.shape[0]
        return (x_ref.to(like)[None].expand(R, T, self.task.n).clone(),
                u_ref.to(like)[None].expand(R, T, self.task.m_u).clone())

    def _guess(self, t0: float, x: Tensor) -> Trajectory:
        """The first nominal: the reference from the measured states ``x`` (R, n) on, or ``x`` held
        with zero controls; v = 0."""
        samples = self.steps + 1 if self.continuous else self.steps
        times = t0 + self.task.dt * torch.arange(self.steps + 1, dtype=x.dtype, device=x.device)
        reference = self._reference(times, x)
        if reference is None:
            x_bar = x[:, None].expand(-1, self.steps + 1, -1).clone()
            u_bar = torch.zeros(self.runs, samples, self.task.m_u, dtype=x.dtype, device=x.device)
        else:
            x_bar, u_bar = reference[0], reference[1][:, :samples]
            x_bar[:, 0] = x
        v_bar = torch.zeros(self.runs, samples, self.task.m_v, dtype=x.dtype, device=x.device)
        return Trajectory(x_bar, u_bar, v_bar, self.horizon.problem.control_bounds())

    def _shift(self, elapsed: int) -> None:
        """Drop ``elapsed`` knots from the front of the solution and append as many at its end:
        the reference's states and controls there (v = 0), or the last knot held; the gains'
        tail holds the last gain."""
        nominal, K, s = self.nominal, self.gains, min(elapsed, self.steps)
        dt, samples = self.task.dt, nominal.u.shape[1]
        t_end = self._solved_at + self.steps * dt
        x_times = t_end + dt * torch.arange(1, s + 1, dtype=nominal.x.dtype, device=nominal.x.device)
        # A discrete control sample k acts over [t_k, t_k+1); the continuous method's N+1 sit on the knots.
        u_times = x_times if samples > self.steps else x_times - dt
        reference = None if self.options.tail == "hold" else self._reference(x_times, nominal.x)
        if reference is None:
            x_tail, u_tail = nominal.x[:, -1:].expand(-1, s, -1), nominal.u[:, -1:].expand(-1, s, -1)
        else:
            x_tail, u_tail = reference[0], self._reference(u_times, nominal.x)[1]
        v_tail = torch.zeros(self.runs, s, self.task.m_v, dtype=nominal.v.dtype, device=nominal.v.device)
        self.nominal = Trajectory(torch.cat([nominal.x[:, s:], x_tail], dim=1),
                                  torch.cat([nominal.u[:, s:], u_tail], dim=1),
                                  torch.cat([nominal.v[:, s:], v_tail], dim=1), nominal.bounds)
        self.gains = torch.cat([K[:, s:], K[:, -1:].expand(-1, s, -1, -1)], dim=1)
        self._solved_at += s * dt

    def _solve(self, t: float, x: Tensor, iterations: int | None, first: bool = False) -> None:
        """Iterate from the (shifted) solution, the horizon moved to start at ``t`` from ``x``:
        ``iterations`` real-time iterations, or (None, and always for the continuous method)
        `solve` to convergence with the solution as its warm start."""
        target = None if self._target is None else self._target.update(t, self.estimate, 3 if first else 1)
        self.horizon.move_to(t, x, self.estimate, target)
        self._solved_at = t
        kept, kept_gains = self.nominal, self.gains
        if self.continuous or iterations is None:
            nominal, gains, ok, fell_back = self._solve_by_solver(iterations, first)
        else:
            nominal, gains, ok, fell_back = self._real_time_iterations(x, iterations)
        self.fallbacks += fell_back.long()
        self._fell_back = fell_back
        # A run whose iteration failed, game and DDP step alike, flies its last policy on.
        keep = ~ok
        self.failures += keep.long()
        if bool(keep.any()):
            nominal = nominal.scatter(keep.nonzero().flatten(), kept.select(keep))
            gains = torch.where(keep[:, None, None, None], kept_gains, gains)
        self.nominal, self.gains = nominal, gains

    def _real_time_iterations(self, x: Tensor, iterations: int) -> tuple[Trajectory, Tensor, Tensor, Tensor]:
        """``iterations`` full steps of `torch_gtddp.mpc.rti` from the solution; the first closes the
        gap to the measured states ``x``. A run whose game lost its saddle point at some knot, or did
        not stay sane, takes the same steps of the DDP problem instead (`_ddp_iterations`).
        Returns the new solution, its gains, which runs stayed sane and which fell back (R,)."""
        problem, options = self.horizon.problem, self.options.solver
        start, ok = self.nominal, torch.ones(self.runs, dtype=torch.bool)
        nominal, gains, saddle = start, self.gains, torch.ones(self.runs, dtype=torch.bool)
        mu_u = self._mu[0].clone()  # the step's, for a fallback
        everyone = torch.arange(self.runs)
        for it in range(iterations):
            if options.regularization == "adaptive":
                policy = backward_with_saddle(self._method, problem, nominal, problem.params, options, everyone,
                                              *self._mu)
            else:
                policy = self._method.backward(problem, nominal, problem.params, options)
            dx0 = self.task.difference(x, nominal.x[:, 0]) if it == 0 else torch.zeros_like(x)
            new = advance(nominal, policy, dx0, options.gamma, self._numba)
            sane = policy.finite & new.is_sane(options.max_state)
            ok &= sane
            saddle &= policy.no_saddle == 0
            if options.regularization == "adaptive":
                relax_after_step(*self._mu, everyone, sane, torch.full_like(self._mu[0], options.gamma), options)
            nominal, gains = new, policy.K
        fell_back = torch.zeros(self.runs, dtype=torch.bool)
        fall = (~(ok & saddle)).nonzero().flatten() if problem.m_v else everyone[:0]
        if fall.numel():
            ddp, ddp_gains, ddp_ok = self._ddp_iterations(start.select(fall), x[fall], iterations, fall, mu_u[fall])
            nominal = nominal.scatter(fall, ddp)
            gains = gains.clone()
            gains[fall] = ddp_gains
            ok[fall], fell_back[fall] = ddp_ok, ddp_ok
        return nominal, gains, ok, fell_back

    def _ddp_iterations(self, start: Trajectory, x: Tensor, iterations: int, members: Tensor,
                        mu_u: Tensor) -> tuple[Trajectory, Tensor, Tensor]:
        """The runs ``members`` (F,): ``iterations`` steps of the horizon's DDP problem
        (`torch_gtddp.mpc.rti.ddp_iteration`) from their shifted solution ``start`` and measured
        states ``x`` (F, n), under the step's mu_u (F,) where the regularisation is adaptive.
        Returns their new solution (v = 0), its gains (v rows 0) and which stayed sane (F,)."""
        problem, options = self.horizon.problem, self.options.solver
        params = None if problem.params is None else problem.params[members]
        damping = (mu_u, torch.zeros_like(mu_u)) if options.regularization == "adaptive" else None
        nominal, ok = start, torch.ones(members.numel(), dtype=torch.bool)
        for it in range(iterations):
            dx0 = self.task.difference(x, nominal.x[:, 0]) if it == 0 else torch.zeros_like(x)
            nominal, gains, finite = ddp_iteration(problem, nominal, params, options, damping, dx0, self._numba)
            ok &= finite & nominal.is_sane(options.max_state)
        return nominal, gains, ok

    def _solve_by_solver(self, iterations: int | None, first: bool) -> tuple[Trajectory, Tensor, Tensor, Tensor]:
        """`solve` on the horizon: from the first guess's controls, or warm-started from the solution
        (tracked from the measured states by its gains). A run whose status is no saddle point or
        diverged, or whose returned trajectory has knots without one (`SolveResult.no_saddle_knots`,
        the game's own, without the adaptive regularisation), is solved again as DDP (`_ddp_solve`).
        Returns as `_real_time_iterations`."""
        problem = self.horizon.problem
        options = dataclasses.replace(self.options.solver, kernel=self.options.kernel)  # one knob for both recursions
        if iterations is not None:
            options = dataclasses.replace(options, max_iter=iterations)
        if first or self._result is None:
            controls = self.nominal.u[:, :self.steps].contiguous()
            result = solve(dataclasses.replace(problem, u_init=controls), options=options)
        else:
            m_u = self.task.m_u
            warm = dataclasses.replace(self._result, x=self.nominal.x, u=self.nominal.u, v=self.nominal.v,
                                       K_u=self.gains[:, :, :m_u], K_v=self.gains[:, :, m_u:])
            result = solve(problem, options=options, warm_start=warm)
        self._result = result
        ok = torch.tensor([s is not Status.DIVERGED for s in result.status])
        nominal = Trajectory(result.x, result.u, result.v, self.nominal.bounds)
        gains = torch.cat([result.K_u, result.K_v], dim=-2)
        fell_back = torch.zeros(self.runs, dtype=torch.bool)
        lost = torch.tensor([s in (Status.NO_SADDLE_POINT, Status.DIVERGED) for s in result.status])
        fall = ((lost | (result.no_saddle_knots.cpu() > 0)) & (problem.m_v > 0)).nonzero().flatten()
        if fall.numel():
            ddp = self._ddp_solve(fall, options)
            part = nominal.select(fall)
            nominal = nominal.scatter(fall, Trajectory(ddp.x, ddp.u, torch.zeros_like(part.v), part.bounds))
            gains = gains.clone()
            gains[fall] = torch.cat([ddp.K_u, torch.zeros_like(gains[fall, :, problem.m_u:])], dim=-2)
            done = torch.tensor([s is not Status.DIVERGED for s in ddp.status])
            ok[fall], fell_back[fall] = done, done
        return nominal, gains, ok, fell_back

    def _ddp_solve(self, members: Tensor, options) -> SolveResult:
        """`solve` of the horizon's DDP problem (the maximiser removed, v held at 0, m_v = 0) for the
        runs ``members``, from the solution's controls u (its v dropped)."""
        problem = self.horizon.problem
        ddp = Problem(
            dynamics=_VHeldAtZero(problem.dynamics, problem.m_v),
            running_cost=_VHeldAtZero(problem.running_cost, problem.m_v), terminal_cost=problem.terminal_cost,
            n=problem.n, m_u=problem.m_u, m_v=0, t_f=problem.t_f, dt=problem.dt, x0=problem.x0[members],
            u_init=self.nominal.u[members, :self.steps].contiguous(),
            params=None if problem.params is None else problem.params[members], batched=problem.batched,
            u_bounds=None if problem.u_bounds is None else tuple(b[members] for b in problem.u_bounds),
        )
        return solve(ddp, options=options)

    @staticmethod
    def _step_size(old: Trajectory, new: Trajectory) -> Tensor:
        """(R,) the step's largest |dc| and |dx|, each relative to the nominal's size (plus 1)."""
        c_old = torch.cat([old.u, old.v], dim=-1).flatten(1)
        c_new = torch.cat([new.u, new.v], dim=-1).flatten(1)
        dc = (c_new - c_old).abs().amax(1) / (1 + c_old.abs().amax(1))
        dx = (new.x - old.x).flatten(1).abs().amax(1) / (1 + old.x.flatten(1).abs().amax(1))
        return torch.nan_to_num(torch.maximum(dc, dx), nan=math.inf)


class _VHeldAtZero(nn.Module):
    """``f(x, u, 0_{m_v}, t, *p)``: a horizon function of the game (dynamics or running cost) as
    the DDP problem's, given an empty v; the dynamics' own Jacobians passed on, F_v empty."""

    def __init__(self, fn, m_v: int):
        super().__init__()
        self.fn, self.m_v = fn, m_v
        self.time_invariant = bool(getattr(fn, "time_invariant", False))
        own = getattr(fn, "jacobians", None)
        if callable(own):
            self.jacobians = lambda x, u, v, t, *p: own(x, u, self._zeros(u), t, *p)[:2] + (v.new_zeros(*x.shape, 0),)

    def _zeros(self, u: Tensor) -> Tensor:
        return torch.zeros(*u.shape[:-1], self.m_v, dtype=u.dtype, device=u.device)

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor, *p: Tensor) -> Tensor:
        return self.fn(x, u, self._zeros(u), t, *p)
