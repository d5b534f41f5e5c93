"""Solver options: one frozen dataclass, every knob with a default."""

from __future__ import annotations

from dataclasses import dataclass

from torch_gtddp.core.checks import require_choice, require_int, require_positive

STEP_RULES = ("fixed", "backtracking", "armijo")
FORWARD_PASSES = ("nonlinear", "linearized")
INTEGRATORS = ("euler", "rk4")
REGULARIZATIONS = ("remark2", "adaptive")
ODE_SOLVERS = ("dopri5", "rosenbrock23", "exponential")
KERNELS = ("auto", "numba", "torch")
# The formulations `solver.methods.METHODS` registers, by name (tests/test_structure.py checks they agree).
METHOD_NAMES = ("discrete", "continuous")

@dataclass(frozen=True)
class SolverOptions:
    """How to solve a `Problem`.

    Attributes:
        method: "discrete" (Sec. III, eqs. 25-37) or "continuous" (Sec. II, eqs. 8-19).
        max_iter: most iterations (backward pass + forward pass) per batch member.
        gamma: step multiplier on the feed-forward terms, in (0, 1]; under "armijo" and
            "backtracking" the first multiplier tried (default 1: the full step). The paper uses a fixed 0.8
            (`SolverOptions.paper`).
        step_rule: "armijo" (the default) halves gamma, up to ``backtracks`` times, until the
            step is acceptable (see `torch_gtddp.solver.step`): for DDP (m_v = 0) until J fell
            by at least ``armijo`` times the decrease the local model predicts, so that the
            cost never rises; for a game (m_v > 0), whose maximiser's step may raise J, until
            the actual change agrees with the model's prediction, as under "backtracking".
            "backtracking" asks that agreement of DDP too, which accepts a predicted rise of
            J (on the cart-pole swing-up of benchmarks/cartpole_swingup.py, 328 rises over
            its 16 members, by up to 690). From gamma = 1 either takes the full step where the model is
            good, and with ``tol_expected`` the pendulum reaches the paper rule's optimum (to
            1e-8) in 4-5 iterations where the paper's fixed gamma = 0.8 takes 14, and
            mpc.pytorch 9. "fixed" takes gamma every iteration (the paper's rule).
        backtracks: most halvings of gamma per iteration under "armijo" and "backtracking".
        model_agreement: accepted |actual - predicted change| relative to the size of the
            predicted terms, under "backtracking" and for a game under "armijo"; a change that
            agrees to J's own accuracy (the continuous method's: rtol |J|) is accepted too.
        armijo: the fraction, in (0, 1), of the predicted decrease a DDP step must achieve
            under "armijo" (0.1, crocoddyl's acceptance threshold).
        forward_pass: "nonlinear" rolls the true dynamics out under
            u = u_bar + gamma*l_u + K_u dx; "linearized" is Algorithm 1: propagate the
            linearised dx under du = l_u + K_u dx, then u_bar += gamma*du.
        integrator: discrete step map, "euler" (the paper, eq. 25) or "rk4".
        tol_cost: convergence needs |J_new - J_old| <= tol_cost * |J_old| ...
        tol_control: ... and max|u_new - u_old| + max|v_new - v_old| <= tol_control times
            the controls' own size (1 + their largest |u|, |v|). Tolerances below 100 machine
            epsilons of the problem's dtype are raised to that. A member whose cost no longer
            changes beyond rounding (a relative change of at most 10 N eps, N the knots: the
            rounding of a sum of N stage costs) has converged whatever its control step.
        tol_expected: a second way to converge, for any step rule (default 1e-10; 0 turns it
            off): after an accepted step whose backward pass predicted a relative change
            |E| <= tol_expected * |J| (E = `Policy.expected_change`, the local model's
            change for a full step) and whose actual relative change was at most
            tol_expected too. Near the optimum the full step of "backtracking" from
            gamma = 1 converges quadratically, so the answer no longer changes after it;
            this stops one or two iterations before ``tol_control`` is met (crocoddyl
            and mpc.pytorch stop alike). For a game E is the sum of both players' terms,
            which can cancel; the test on the actual change guards against that only in
            part, so keep it tight (1e-10 and below).
        xi_u: Remark 2 floor on the eigenvalues of Theta_uu (Q_uu in continuous time).
        xi_v: Remark 2 ceiling -xi_v on the eigenvalues of Theta_vv.
        regularization: "remark2" is the paper's (Remark 2 eigenvalue clamping only);
            "adaptive" adds per-member, per-player regularisation mu_u, mu_v (discrete:
            state-space, `backward.knot_step`; continuous: L_uu + mu_u I and L_vv - mu_v I
            in the value ODEs, `continuous.value_odes.damped`): mu_v is raised (x10, from
            ``mu_min``) and the backward pass redone while Theta_vv is not negative definite;
            mu_u is raised when no step is accepted (needs a step rule other than "fixed" to
            detect), and the step retried. mu_v is halved after an accepted step, mu_u after
            a full one (gamma as given); either drops to 0 below ``mu_min``. A member whose
            mu_u passes ``mu_max`` is stalled. See `torch_gtddp.solver.damping`.
        second_order: the discrete method's backward pass with DDP's second-order terms of
            the dynamics, Theta_zz + V_x' f_zz (the step map's second derivatives by
            torch.func at every knot, `core.derivatives.step_curvature`), where the paper's
            expansion is first order in the dynamics (Gauss-Newton's curvature). Near a
            solution it converges quadratically where the first-order pass converges
            linearly: a cart-pole swing-up converges in 47-68 iterations instead of 102-172
            (docs/results.md). A member whose second-order pass needs Remark 2 (a player's
            block indefinite), is not finite, or whose step no gamma accepts, takes the
            first-order pass's step that iteration. The recursion runs where the first-order
            one does (the numba kernel on the CPU); the second derivatives, by torch.func, cost
            n (n+m)^2 numbers a knot: for small models and hard problems, not for the 16-state
            quadrotor at real-time rates.
        mu_min, mu_max: the smallest non-zero and the largest mu of "adaptive".
        mu_init: the mu_u every member starts with under "adaptive" (0, the default, or
            in [mu_min, mu_max]): for a problem whose first steps are known to need damping
            (the continuous flip from hover holds a step only from mu_u = 10), it saves
            the rejected passes of the climb there.
        max_state: a rollout with any |x| above this, or non-finite, marks the member diverged.
        ode_solver: the continuous method's integrator: "dopri5" (torchdiffeq, explicit) or
            "rosenbrock23" (`torch_gtddp.continuous.rosenbrock`, linearly implicit, for stiff problems
            such as the quadrotor flip, whose value ODEs hold dopri5 to 2e-4 s steps), or
            "exponential": the backward pass by interval exponentials
            (`torch_gtddp.continuous.exponential`: the value Riccati equation by fourth-order
            Magnus interval exponentials, bisected where the midpoint estimate exceeds
            rtol / atol), and the nonlinear forward pass by shooting
            (`torch_gtddp.continuous.shooting`: every grid interval integrated at once by
            dopri5 from the linearised flight's states, corrected by Newton steps until the
            defects at the grid times are within rtol / atol).
        rtol, atol: tolerances of the continuous method's integrations.
        compile: run the discrete method's derivative evaluations, knot recursion and
            rollout knots through torch.compile (`torch_gtddp.discrete.compiled`); same values to
            rounding, faster for large batches after a one-off compile of tens of seconds.
        compile_chunk: with ``compile``, the knots of the recursion and of the rollout per
            compiled call. 1: one call per knot. A compiled call costs tens of microseconds
            whatever it holds, most of a knot's time at small B, so 10 makes the pendulum's
            recursion about 7x faster at B = 1, for a first compile of about 20 s more per
            function and batch size (inductor's on-disk cache keeps it across processes).
        kernel: the discrete method's backward recursion: "auto" (the numba kernel of
            `torch_gtddp.mpc.kernels` on the CPU, for problems without control bounds, where
            nothing is to be differentiated through the pass and ``compile`` is off; PyTorch
            otherwise), "numba" or "torch". Both give the same values to rounding; the kernel
            runs each member's knots as scalar loops, where the PyTorch recursion is a few
            dozen small batched operations per knot (at B = 1024 on the pendulum, 137 ms of a
            207 ms iteration). Its first call compiles it, about 15 s once per installation and
            dtype (numba keeps the machine code on disk). Not "torch" also lets the rollouts of
            dynamics that supply their rate as compiled code (``rate_kernel()``: the pendulum's
            and the analytic quadrotor's; `torch_gtddp.discrete.rollout_kernel`) run as one
            numba kernel, in float64 on the CPU, without params, compile or anything to
            differentiate.
    """

    method: str = "discrete"
    max_iter: int = 100
    gamma: float = 1.0
    step_rule: str = "armijo"
    backtracks: int = 10
    model_agreement: float = 0.5
    armijo: float = 0.1
    forward_pass: str = "nonlinear"
    integrator: str = "euler"
    tol_cost: float = 1e-10
    tol_control: float = 1e-7
    tol_expected: float = 1e-10
    xi_u: float = 1e-8
    xi_v: float = 1e-8
    max_state: float = 1e8
    rtol: float = 1e-8
    atol: float = 1e-10
    ode_solver: str = "dopri5"
    compile: bool = False
    compile_chunk: int = 1
    kernel: str = "auto"
    regularization: str = "remark2"
    second_order: bool = False
    mu_min: float = 1e-2
    mu_max: float = 1e10
    mu_init: float = 0.0

    @classmethod
    def paper(cls, **overrides) -> SolverOptions:
        """The paper's settings: a fixed gamma = 0.8, Remark 2's clamps alone, explicit Euler
        (eq. 25), and no expected-change stop; ``overrides`` over them. They reach the
        defaults' optimum (tested to 1e-8 on the pendulum) in more iterations."""
        return cls(**{"gamma": 0.8, "step_rule": "fixed", "tol_expected": 0.0, "regularization": "remark2",
                      "integrator": "euler", **overrides})

    def __post_init__(self) -> None:
        require_choice("forward_pass", self.forward_pass, FORWARD_PASSES)
        require_choice("integrator", self.integrator, INTEGRATORS)
        require_choice("step_rule", self.step_rule, STEP_RULES)
        require_choice("regularization", self.regularization, REGULARIZATIONS)
        require_choice("ode_solver", self.ode_solver, ODE_SOLVERS)
        require_choice("kernel", self.kernel, KERNELS)
        for name in ("compile", "second_order"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected True or False, got {getattr(self, name)!r}")
        require_int("compile_chunk", self.compile_chunk, 1)
        require_int("backtracks", self.backtracks, 0)
        require_int("max_iter", self.max_iter, 0)
        if not (isinstance(self.gamma, (int, float)) and 0 < self.gamma <= 1):
            raise ValueError(f"gamma: expected a number in (0, 1], got {self.gamma!r}")
        for name in ("tol_cost", "tol_control", "xi_u", "xi_v", "max_state", "rtol", "atol", "model_agreement",
                     "mu_min", "mu_max"):
            require_positive(name, getattr(self, name))
        if not (isinstance(self.armijo, (int, float)) and 0 < self.armijo < 1):
            raise ValueError(f"armijo: expected a number in (0, 1), got {self.armijo!r}")
        if not (isinstance(self.tol_expected, (int, float)) and 0 <= self.tol_expected < 1):
            raise ValueError(f"tol_expected: expected a number in [0, 1) (0: off), got {self.tol_expected!r}")
        if self.mu_max < self.mu_min:
            raise ValueError(f"mu_max: expected >= mu_min = {self.mu_min!r}, got {self.mu_max!r}")
        in_range = isinstance(self.mu_init, (int, float)) and self.mu_min <= self.mu_init <= self.mu_max
        if not (in_range or self.mu_init == 0):
            raise ValueError(f"mu_init: expected 0 or a number in [mu_min, mu_max] = [{self.mu_min!r}, "
                             f"{self.mu_max!r}], got {self.mu_init!r}")
        # The name only: the settings a method supports are checked where options meet a
        # method (`solve` and the command line, by `core.method.require_supported`).
        require_choice("method", self.method, METHOD_NAMES)
