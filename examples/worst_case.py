"""Nominal against worst-case performance: DDP, GT-DDP over R_v and (quadrotor) rotorpy's SE3.

    python examples/worst_case.py --out out/worst_case                       # both studies
    python examples/worst_case.py --out out/worst_case --only pendulum
    python examples/worst_case.py --out out/worst_case --only quadrotor --duration 4

The pendulum: `torch_gtddp.attack.pendulum` (its settings fixed there): every policy's worst
torque in |d| <= 5 N m from 8 starts, the degradation paired with DDP's. The quadrotor: the
figure-eight in rotorpy's batched vehicle in a mean wind of 4.4 m/s on y, the wind's deviation
inside +-2 m/s per axis as 20 pieces over the flight; for each controller the still-air RMSE,
the RMSE in the mean wind, the mean and worst of random draws inside the box, and the worst
case the cross-entropy search finds (seeded with the draws' worst). The controllers: SE3, the
offline DDP and GT-DDP policies, DDP-MPC and GT-DDP-MPC over R_v with the generic estimate,
and DDP-MPC and the budgeted wind game (in the attack's box) with the wind estimate. Writes pendulum.json,
quadrotor.json, pendulum_pareto.png and quadrotor_pareto.png, and prints the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torch_gtddp.attack.pendulum import PendulumAttackSettings, format_table, run_pendulum_worst_case  # noqa: E402
from torch_gtddp.attack.run import AttackOptions, run_attack  # noqa: E402
from torch_gtddp.attack.search import SearchOptions  # noqa: E402
from torch_gtddp.flight.attack import FlightCaseTarget, flight_box  # noqa: E402
from torch_gtddp.flight.cases import FlightCase  # noqa: E402
from torch_gtddp.simulator.wind import Wind  # noqa: E402
from torch_gtddp.statistics import mean_confidence_interval  # noqa: E402

MEAN_WIND = (0.0, 4.4, 0.0)
BUDGET = 2.0
PIECES = 20
MPC_R_V = (20.0, 10.0, 5.0)  # the control-channel game's R_v in units of R_u (20: the path's default)
WIND_GAME_R_V = (10.0,)  # the wind game's R_v [per (m/s)^2], its box the attack's


def quadrotor_cases(duration: float) -> dict[str, FlightCase]:
    """The controllers of the quadrotor study, by label, in the mean wind from on the path."""
    common = dict(path="figure8", wind=Wind("constant", MEAN_WIND), duration=duration, start_error=0.0)
    cases = {"SE3": FlightCase(controller="se3", **common),
             "DDP policy": FlightCase(controller="policy", adversary=False, **common),
             "GT-DDP policy": FlightCase(controller="policy", adversary=True, **common),
             "DDP-MPC": FlightCase(controller="mpc", adversary=False, **common)}
    for R_v in MPC_R_V:
        cases[f"GT-DDP-MPC R_v={R_v:g}"] = FlightCase(controller="mpc", adversary=True, R_v=R_v, **common)
    # The game in the attack's own channel: the wind, estimated through the analytic model with
    # rotorpy's drag, the maximiser the wind's deviation from the estimate in the attack's box.
    # (R_v on the wind; at R_v = 1 one real-time iteration a step is not safe: docs/limitations.md.)
    cases["DDP-MPC (wind estimate)"] = FlightCase(controller="mpc", adversary=False, estimator="wind", **common)
    for R_v in WIND_GAME_R_V:
        cases[f"GT-DDP-MPC wind game R_v={R_v:g}"] = FlightCase(controller="mpc", adversary=True, R_v=R_v,
                                                               estimator="wind", wind_budget=BUDGET, **common)
    return cases


def run_quadrotor(duration: float, options: AttackOptions, only: list[str] | None, path: Path) -> dict:
    """Each controller's attack in turn; the report rewritten to ``path`` after each, so that a
    long study keeps what it has measured."""
    report = {"settings": {"mean_wind": MEAN_WIND, "budget": BUDGET, "pieces": PIECES, "duration": duration,
                           "attack": dataclasses.asdict(options)}, "controllers": {}}
    for label, case in quadrotor_cases(duration).items():
        if only and label not in only:
            continue
        started = time.perf_counter()
        target = FlightCaseTarget(case, flight_box(case, BUDGET, PIECES))
        still = target.fly_winds(torch.zeros(1, target.box.samples + 1, 3, dtype=torch.float64))
        attack = run_attack(target, options, progress=True)
        draws = attack["random"]
        report["controllers"][label] = {
            "case": dataclasses.asdict(case) | {"wind": case.wind.settings()},
            "still_air_rmse": None if bool(still.crashed[0]) else float(still.rmse[0]),
            "mean_wind_rmse": attack["nominal_cost"], "random_mean_rmse": draws["mean_cost"],
            "random_mean_ci": mean_confidence_interval(
                torch.tensor([c for c in draws["costs"] if c is not None], dtype=torch.float64)).as_dict(),
            "random_worst_rmse": draws["worst_cost"], "random_crashed": draws["crashed"],
            "worst_rmse": attack["worst_cost"], "worst_crashed": attack["crashed"], "worst_z": attack["worst_z"],
            "cross_entropy": {k: attack["cross_entropy"][k] for k in ("best", "mean", "evaluations")},
            "failures": target.failures, "fallbacks": target.fallbacks, "wall_time_s": time.perf_counter() - started}
        path.write_text(json.dumps(report, indent=2))
        print(f"{label}: {json.dumps({k: v for k, v in report['controllers'][label].items() if k.endswith('rmse')})}",
              flush=True)
    return report


def quadrotor_table(report: dict) -> str:
    lines = [f"{'controller':<34}{'still air':>11}{'mean wind':>11}{'random mean':>13}{'random worst':>14}"
             f"{'worst case':>12}{'fallbacks':>11}"]

    def cm(value):
        return "crashed" if value is None else f"{100 * value:.2f} cm"

    for label, row in report["controllers"].items():
        lines.append(f"{label:<34}{cm(row['still_air_rmse']):>11}{cm(row['mean_wind_rmse']):>11}"
                     f"{cm(row['random_mean_rmse']):>13}{cm(row['random_worst_rmse']):>14}"
                     f"{cm(row['worst_rmse']):>12}{row['fallbacks']:>11}")
    return "\n".join(lines)


def pareto(points: dict[str, tuple[float, float]], xlabel: str, ylabel: str, path: Path) -> None:
    """One point per controller; GT-DDP's families (free, boxed, MPC) joined in R_v order."""
    fig, ax = plt.subplots(figsize=(7, 5))
    families: dict[str, list] = {}
    for label, (x, y) in points.items():
        family = "GT-DDP, box" if label.endswith(", box") else label.split(" R_v=")[0]
        families.setdefault(family, []).append((label, x, y))
    for i, (family, members) in enumerate(families.items()):
        xs, ys = [m[1] for m in members], [m[2] for m in members]
        ax.plot(xs, ys, "o-" if len(members) > 1 else "s", color=f"C{i % 10}", label=family)
        for label, x, y in members:
            if " R_v=" in label:
                ax.annotate(label.split(" R_v=")[1].replace(", box", ""), (x, y), fontsize=7,
                            textcoords="offset points", xytext=(4, 3))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title("labels: R_v", fontsize=8)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--only", choices=("pendulum", "quadrotor"), default=None)
    parser.add_argument("--duration", type=float, default=10.0, help="quadrotor flight time [s]")
    parser.add_argument("--population", type=int, default=32, help="quadrotor: cross-entropy candidates a generation")
    parser.add_argument("--generations", type=int, default=10, help="quadrotor: generations at most")
    parser.add_argument("--draws", type=int, default=64, help="quadrotor: random draws in the box")
    parser.add_argument("--controllers", nargs="+", default=None, help="quadrotor: only these labels")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in ("pendulum", "quadrotor"):
        if args.only not in (None, name):
            continue
        path = args.out / f"{name}.json"
        if path.exists() and not args.overwrite:
            print(f"error: would overwrite {path}; pass --overwrite", file=sys.stderr)
            return 2
        if name == "pendulum":
            report = run_pendulum_worst_case(PendulumAttackSettings())
            print(format_table(report))
            points = {p: (e["nominal_cost"]["mean"], e["degradation"]["mean"]) for p, e in report["policies"].items()}
            pareto(points, "nominal cost (mean over starts)", "worst-case degradation (mean over starts)",
                   args.out / "pendulum_pareto.png")
        else:
            options = AttackOptions(search=SearchOptions(population=args.population, generations=args.generations,
                                                         patience=3), draws=args.draws, draw_batch=args.draws,
                                    restarts=0)
            report = run_quadrotor(args.duration, options, args.controllers, path)
            print(quadrotor_table(report))
            points = {c: (100 * r["random_mean_rmse"], 100 * r["worst_rmse"]) for c, r in report["controllers"].items()
                      if r["worst_rmse"] is not None and r["random_mean_rmse"] is not None}
            pareto(points, "RMSE under random winds in the box [cm]", "worst-case RMSE in the box [cm]",
                   args.out / "quadrotor_pareto.png")
        path.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
