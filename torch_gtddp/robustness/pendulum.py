"""The pendulum game against DDP under torque disturbances: Monte Carlo over noise and bias.

Settings are fixed here, before any outcome was looked at (docs/results.md): the paper's swing-up
(x0 = [pi, 0], R_u = 0.01, t_f = 1, dt = 0.01), GT-DDP at the paper's R_v = 1 and at smaller
R_v down to the discrete convergence limit (0.011), each against DDP. Every policy flies
the same draws (common random numbers), through the continuous pendulum integrated by RK4
with 10 substeps per knot, the disturbance torque d added to the control torque and held
over each knot interval:
- white noise: d_k ~ N(0, sigma^2), independent per knot and run;
- bias: d_k = b for the whole horizon.
Scored per run: the final-state error |x(t_f)| (the goal is upright at rest) and the realised
cost of the controller, sum_k (x_k'Q x_k + u_k'R_u u_k) dt (eq. 43 without the maximiser's
term, the same functional for every policy).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_int, require_positive
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.result import SolveResult
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.flight.controllers import PolicyController
from torch_gtddp.flight.runner import fly
from torch_gtddp.flight.truths import TorchTruth
from torch_gtddp.models.pendulum import PendulumDynamics, pendulum_problem
from torch_gtddp.solver.solve import solve
from torch_gtddp.statistics import mean_confidence_interval

DDP = "DDP"


@dataclass(frozen=True)
class PendulumRobustnessSettings:
    """The experiment. ``noise_std`` and ``biases`` in N m, the scale of the pendulum's
    gravity torque m g l = 4.9 N m."""

    dt: float = 0.01
    t_f: float = 1.0
    R_v_values: tuple[float, ...] = (1.0, 0.1, 0.03, 0.015, 0.011)
    noise_std: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    biases: tuple[float, ...] = (-1.0, 1.0)
    runs: int = 1000
    seed: int = 0
    substeps: int = 10
    max_iter: int = 200
    solver: dict = field(default_factory=dict)  # extra SolverOptions fields

    def __post_init__(self) -> None:
        # Two runs at least: a confidence interval needs a spread.
        require_int("runs", self.runs, 2)
        for name in ("substeps", "max_iter"):
            require_int(name, getattr(self, name), 1)
        for name in ("dt", "t_f"):
            require_positive(name, getattr(self, name))
        for name in ("R_v_values", "noise_std"):
            for value in getattr(self, name):
                require_positive(name, value)

    def cases(self) -> list[tuple[str, str, float]]:
        """(label, kind, size) of each disturbance case, the undisturbed one first."""
        return ([("none", "none", 0.0)]
                + [(f"noise {s:g}", "noise", s) for s in self.noise_std]
                + [(f"bias {b:+g}", "bias", b) for b in self.biases])


def policy_names(settings: PendulumRobustnessSettings) -> list[str]:
    return [DDP] + [f"GT-DDP R_v={r:g}" for r in settings.R_v_values]


def solve_policies(settings: PendulumRobustnessSettings) -> dict[str, SolveResult]:
    """DDP and GT-DDP at each R_v, one member each from x0 = [pi, 0]."""
    options = SolverOptions(max_iter=settings.max_iter, **settings.solver)
    results = {DDP: solve(pendulum_problem(dt=settings.dt, t_f=settings.t_f, adversary=False), options=options)}
    for R_v, name in zip(settings.R_v_values, policy_names(settings)[1:]):
        problem = pendulum_problem(dt=settings.dt, t_f=settings.t_f, R_v=R_v)
        results[name] = solve(problem, options=options)
    return results


def disturbances(settings: PendulumRobustnessSettings, kind: str, size: float, num_steps: int) -> Tensor:
    """The (R, N, 1) torques of one case; noise from a generator seeded by ``settings.seed``
    (the same draws for every policy and every sigma, scaled)."""
    shape = (settings.runs, num_steps, 1)
    if kind == "none":
        return torch.zeros(shape, dtype=torch.float64)
    if kind == "bias":
        return torch.full(shape, float(size), dtype=torch.float64)
    generator = torch.Generator().manual_seed(settings.seed)
    return size * torch.randn(shape, generator=generator, dtype=torch.float64)


def pendulum_truth(substeps: int, integrator: str = "rk4") -> TorchTruth:
    """The continuous pendulum as the truth: the command a torque, the exogenous input a
    disturbance torque added to it (the maximiser's channel)."""
    dynamics = PendulumDynamics()
    return TorchTruth(lambda s, u, d, t: dynamics(s, u, d, t), substeps=substeps, integrator=integrator,
                      name=f"pendulum ({substeps} {integrator} substeps)")


def realised_cost(x: Tensor, u: Tensor, dt: float) -> Tensor:
    """sum_k (x_k'Q x_k + u_k'R_u u_k) dt of runs x (R, N+1, 2), u (R, N, 1): (R,)."""
    running = pendulum_problem(adversary=False).running_cost
    empty = u.new_zeros(*u.shape[:-1], 0)
    return running(x[:, :-1], u, empty, torch.zeros((), dtype=x.dtype)).sum(dim=1) * dt


def run_pendulum_experiment(
    settings: PendulumRobustnessSettings = PendulumRobustnessSettings(), progress: bool = False
) -> dict:
    """Solve every policy, fly it in every case, and summarise (a JSON-ready dict).

    All policies and cases are one batched rollout of P * C * R runs. ``table[case][policy]``
    holds ``final_error`` and ``cost`` as mean and 95 % CI, and ``final_error_vs_ddp``: the
    paired difference (this policy minus DDP) over the same draws.
    """
    results = solve_policies(settings)
    names, cases, R = list(results), settings.cases(), settings.runs
    N = results[DDP].u.shape[1]
    # Rows ordered (policy, case, run): each policy flies every case's draws.
    d = torch.cat([disturbances(settings, kind, size, N) for _, kind, size in cases]).repeat(len(names), 1, 1)
    policy = FeedbackPolicy.concatenate([FeedbackPolicy.from_result(results[n]) for n in names])
    rows = torch.arange(len(names)).repeat_interleave(len(cases) * R)
    x0 = torch.tensor([[math.pi, 0.0]], dtype=torch.float64).expand(d.shape[0], 2)
    runs = fly(PolicyController(policy.take(rows)), pendulum_truth(settings.substeps), x0, duration=settings.t_f,
               rate=1.0 / settings.dt, exogenous=torch.cat([d, d[:, -1:]], dim=1), progress=progress)
    error = runs.x[:, -1].norm(dim=-1).reshape(len(names), len(cases), R)
    cost = realised_cost(runs.x, runs.command, settings.dt).reshape(len(names), len(cases), R)
    table = {}
    for c, (label, _, _) in enumerate(cases):
        table[label] = {
            name: {
                "final_error": mean_confidence_interval(error[p, c]).as_dict(),
                "cost": mean_confidence_interval(cost[p, c]).as_dict(),
                "final_error_vs_ddp": None if p == 0 else mean_confidence_interval(error[p, c] - error[0, c]).as_dict(),
            }
            for p, name in enumerate(names)
        }
    return {
        "settings": asdict(settings),
        "policies": {name: {"status": r.status[0].value, "iterations": int(r.iterations[0]),
                            "nominal_cost": float(r.cost[0])} for name, r in results.items()},
        "table": table,
    }


def format_table(report: dict, metric: str = "final_error") -> str:
    """A text table of ``metric``'s mean [95 % CI] per case (rows) and policy (columns)."""
    policies = list(report["policies"])
    lines = [f"{metric}: mean [95 % CI] over {report['settings']['runs']} runs",
             f"{'case':<11}" + "".join(f"{p:>28}" for p in policies)]
    for case, row in report["table"].items():
        cells = [f"{row[p][metric]['mean']:.4f} [{row[p][metric]['ci_low']:.4f}, {row[p][metric]['ci_high']:.4f}]"
                 for p in policies]
        lines.append(f"{case:<11}" + "".join(f"{c:>28}" for c in cells))
    return "\n".join(lines)
