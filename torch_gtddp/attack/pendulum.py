"""The pendulum's worst case inside a torque budget: DDP against GT-DDP over R_v.

The settings: the paper's swing-up (R_u = 0.01,
t_f = 1) at dt = 0.05 from starts spread over pi +- 0.25, every policy flown in the explicit
Euler rollout of its own model (the step the solver plans with), a disturbance torque d added
to the control torque, one piece per knot, |d| <= ``budget`` N m. The cost is the controller's
realised cost sum_k (x_k'Q x_k + u_k'R_u u_k) dt; the swing-up's own cost dwarfs a
disturbance's effect, so the figure of merit is the degradation: the worst case's cost minus
the same policy's undisturbed cost, paired over the same starts. GT-DDP plays with its
maximiser free (the paper's game) and boxed to the attack's budget (``boxed_R_v_values``: the
game planning for exactly the disturbances it is tested against); docs/results.md says which
R_v were added to the grid after a first run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field

import torch

from torch_gtddp.attack.best_response import best_response
from torch_gtddp.attack.disturbance import DisturbanceBox
from torch_gtddp.attack.run import AttackOptions, run_attack
from torch_gtddp.attack.targets import PolicyRolloutTarget
from torch_gtddp.core.checks import require_int, require_positive
from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.result import SolveResult
from torch_gtddp.feedback_policy import FeedbackPolicy
from torch_gtddp.models.pendulum import pendulum_problem
from torch_gtddp.robustness.pendulum import pendulum_truth, realised_cost
from torch_gtddp.solver.solve import solve
from torch_gtddp.statistics import mean_confidence_interval

DDP = "DDP"


@dataclass(frozen=True)
class PendulumAttackSettings:
    """The experiment: ``budget`` in N m (the pendulum's gravity torque m g l is 4.9 N m)."""

    dt: float = 0.05
    t_f: float = 1.0
    budget: float = 5.0
    R_v_values: tuple[float, ...] = (1.0, 0.1, 0.05, 0.03)
    boxed_R_v_values: tuple[float, ...] = (0.1, 0.05, 0.03, 0.025, 0.02, 0.015, 0.01)
    starts: int = 8
    spread: float = 0.5
    max_iter: int = 200
    attack: AttackOptions = field(default_factory=AttackOptions)

    def __post_init__(self) -> None:
        require_int("starts", self.starts, 1)
        require_int("max_iter", self.max_iter, 1)
        for name in ("dt", "t_f", "budget"):
            require_positive(name, getattr(self, name))
        for name in ("R_v_values", "boxed_R_v_values"):
            for value in getattr(self, name):
                require_positive(name, value)

    def games(self) -> dict[str, tuple[float, bool]]:
        """GT-DDP's policies by name: (R_v, whether the game's maximiser has the attack's box)."""
        games = {f"GT-DDP R_v={r:g}": (r, False) for r in self.R_v_values}
        games.update({f"GT-DDP R_v={r:g}, box": (r, True) for r in self.boxed_R_v_values})
        return games


def solve_policies(settings: PendulumAttackSettings) -> dict[str, SolveResult]:
    """DDP and GT-DDP at each R_v (with and without the box |v| <= budget), one member per start."""
    options = SolverOptions(max_iter=settings.max_iter)
    common = dict(dt=settings.dt, t_f=settings.t_f, batch=settings.starts, spread=settings.spread)
    results = {DDP: solve(pendulum_problem(adversary=False, **common), options=options)}
    b = settings.budget
    for name, (R_v, boxed) in settings.games().items():
        problem = pendulum_problem(R_v=R_v, **common)
        if boxed:
            problem = dataclasses.replace(problem, v_bounds=(-b, b))
        results[name] = solve(problem, options=options)
    return results


def pendulum_target(result: SolveResult, member: int, budget: float, pieces: int | None = None) -> PolicyRolloutTarget:
    """Member ``member``'s policy in the Euler pendulum from its own start, against a torque in
    +- ``budget`` N m held over ``pieces`` pieces (default: one per knot)."""
    N, dt = result.u.shape[1], float(result.times[1] - result.times[0])
    box = DisturbanceBox((0.0,), (float(budget),), pieces=N if pieces is None else pieces, samples=N)
    return PolicyRolloutTarget(pendulum_truth(1, "euler"), FeedbackPolicy.from_result(result, member),
                               result.x[member, 0], box, 1.0 / dt, lambda x, u: realised_cost(x, u, dt))


def model_best_response(result: SolveResult, settings: PendulumAttackSettings,
                        theta0: float | None = None) -> torch.Tensor:
    """(B, N, 1) each member's worst torque by the maximiser's best response on the model (the
    solver's DDP on the closed loop, |d| <= budget, the realised cost without the game's
    -d'R_v d term)."""
    nominal = pendulum_problem(adversary=False).running_cost
    starts = None if theta0 is None else torch.tensor([theta0], dtype=torch.float64)
    problem = pendulum_problem(dt=settings.dt, t_f=settings.t_f, batch=settings.starts, spread=settings.spread,
                               theta0=starts)
    b = settings.budget
    response = best_response(problem, FeedbackPolicy.from_result(result), v_bounds=(-b, b),
                             running_cost=lambda x, u, v, t: nominal(x, u, v[..., :0], t),
                             options=SolverOptions(max_iter=settings.max_iter))
    return response.v


def run_pendulum_worst_case(settings: PendulumAttackSettings = PendulumAttackSettings(),
                            progress: bool = False) -> dict:
    """Attack every policy from every start; a JSON-ready report.

    ``policies[name]`` holds per start the nominal cost, the random draws' mean and worst, the
    worst case found (gradient, cross-entropy, and the model-side best response), and over the
    starts the mean degradation with its 95 % CI and its paired difference from DDP's.
    """
    results = solve_policies(settings)
    report = {"settings": {**asdict(settings), "attack": asdict(settings.attack)}, "policies": {}}
    degradation = {}
    for name, result in results.items():
        rows = []
        responses = model_best_response(result, settings) / settings.budget
        for b in range(settings.starts):
            target = pendulum_target(result, b, settings.budget)
            # The best response on the model, flown in the truth as one more candidate.
            attack = run_attack(target, settings.attack, start=responses[b:b + 1], progress=progress)
            worst = attack["worst_cost"]
            rows.append({"start": float(result.x[b, 0, 0]), "status": result.status[b].value,
                         "nominal_cost": attack["nominal_cost"], "random_mean_cost": attack["random"]["mean_cost"],
                         "random_worst_cost": attack["random"]["worst_cost"],
                         "gradient_cost": attack["gradient"]["cost"],
                         "cross_entropy_cost": attack["cross_entropy"]["cost"],
                         "best_response_cost": attack["given"]["cost"], "worst_cost": worst,
                         "degradation": worst - attack["nominal_cost"], "worst_z": attack["worst_z"]})
        degradation[name] = torch.tensor([r["degradation"] for r in rows], dtype=torch.float64)
        nominal = torch.tensor([r["nominal_cost"] for r in rows], dtype=torch.float64)
        report["policies"][name] = {"runs": rows, "degradation": mean_confidence_interval(degradation[name]).as_dict(),
                                    "nominal_cost": mean_confidence_interval(nominal).as_dict()}
    base = degradation[DDP]
    ddp_nominal = torch.tensor([r["nominal_cost"] for r in report["policies"][DDP]["runs"]], dtype=torch.float64)
    for name, entry in report["policies"].items():
        if name == DDP:
            continue
        nominal = torch.tensor([r["nominal_cost"] for r in entry["runs"]], dtype=torch.float64)
        entry["degradation_vs_ddp"] = mean_confidence_interval(degradation[name] - base).as_dict()
        entry["degradation_reduction"] = float(1 - degradation[name].mean() / base.mean())
        entry["nominal_increase"] = float(nominal.mean() / ddp_nominal.mean() - 1)
    return report


def format_table(report: dict) -> str:
    """One line per policy: nominal cost, degradation [95 % CI], its change from DDP's."""
    width = 2 + max(len("policy"), *(len(name) for name in report["policies"]))
    lines = [f"{'policy':<{width}}{'nominal':>10}{'worst':>10}{'degradation [95 % CI]':>30}"
             f"{'vs DDP':>9}{'nominal +':>11}"]
    for name, entry in report["policies"].items():
        d, runs = entry["degradation"], entry["runs"]
        worst = sum(r["worst_cost"] for r in runs) / len(runs)
        cut = "" if name == DDP else f"{-100 * entry['degradation_reduction']:+.0f} %"
        more = "" if name == DDP else f"{100 * entry['nominal_increase']:+.2f} %"
        lines.append(f"{name:<{width}}{entry['nominal_cost']['mean']:>10.4f}{worst:>10.4f}"
                     f"{d['mean']:>12.4f} [{d['ci_low']:.4f}, {d['ci_high']:.4f}]{cut:>9}{more:>11}")
    return "\n".join(lines)
