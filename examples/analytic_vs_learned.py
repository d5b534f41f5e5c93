"""GT-DDP on the analytic against a learned model: the paper's figure-eight flown in rotorpy.

    python examples/analytic_vs_learned.py --out out/analytic_vs_learned --model model.pt [--quick] [--overwrite]
    python examples/analytic_vs_learned.py --out DIR --logs LOGS   # trains a model on LOGS first

One period of [0.8 cos(w t / 2), 0.6 sin(w t), 1.0], w = 1.256 rad/s, on rotorpy-hummingbird.
Policies (each u = u*(t) + K_u(t)(x - x*(t)), flown at 100 Hz by torch_gtddp.flight):

* ``analytic GT-DDP``: the control-channel game on the analytic model;
* ``learned GT-DDP``: the same game on the learned model;
* ``learned DDP``: no maximiser, on the learned model;
* ``learned wind-game``: the maximiser is the wind velocity (m_v = 3), for a model with wind input.

Each flies in rotorpy (aero on) in still air, a constant 4.4 m/s wind (the paper's 9.8 mph fan)
along +y, and Dryden gusts (mean 2 m/s along +y, 1 m/s horizontal and 0.3 m/s vertical
intensity, several seeds). Writes ``table.json``, ``paths.png`` and, for the wind game,
``worst_wind.png`` to --out, and prints the table.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.flight.solutions import fly_solution, realized_cost
from torch_gtddp.models.figure8 import figure8_position, figure8_problem
from torch_gtddp.simulator.wind import Wind

VEHICLE = "rotorpy-hummingbird"
WIND_SPEED = 4.4  # m/s, the paper's 9.8 mph
OUTPUTS = ("table.json", "paths.png", "worst_wind.png")


def reference(t: np.ndarray) -> np.ndarray:
    return figure8_position(torch.as_tensor(t, dtype=torch.float64)).numpy()


def get_model(args):
    from torch_gtddp.training.checkpoint import load_model, save_model

    if args.model is not None:
        return load_model(args.model)
    from torch_gtddp.training.fit import TrainingOptions, train_model
    from torch_gtddp.training.logs import load_logs
    from torch_gtddp.training.model import LearnedModelConfig

    model, _ = train_model(load_logs(args.logs), LearnedModelConfig(vehicle=VEHICLE, wind_input=True),
                           TrainingOptions(epochs=10 if args.quick else 60, progress=True))
    save_model(model, args.out / "model.pt", overwrite=args.overwrite)
    return model


def solve_policies(model, t_f: float, options: SolverOptions, *, wind_game: bool = True, wind_R_v=None) -> dict:
    """name -> (problem, result, seconds per iteration)."""
    setups = {
        "analytic GT-DDP": dict(),
        "learned GT-DDP": dict(model=model),
        "learned DDP": dict(model=model, adversary=False),
    }
    if wind_game and getattr(model.config, "wind_input", False):
        setups["learned wind-game"] = dict(model=model, adversary_kind="wind", R_v=wind_R_v)
    solved = {}
    for name, kw in setups.items():
        problem = figure8_problem(t_f=t_f, vehicle=VEHICLE, **kw)
        result = solve(problem, options=options)
        per_iteration = result.wall_time_s / max(int(result.iterations.max()), 1)
        print(f"{name:>18}: {result.status[0].value}, {int(result.iterations[0])} iterations, cost "
              f"{float(result.cost[0]):.5g}, {result.wall_time_s:.1f} s ({per_iteration:.2f} s/iteration)", flush=True)
        solved[name] = (problem, result, per_iteration)
    return solved


def winds(quick: bool) -> dict:
    seeds = (0,) if quick else (0, 1, 2)
    return {
        "still air": (Wind(), (0,)),
        f"constant {WIND_SPEED} m/s +y": (Wind.constant((0.0, WIND_SPEED, 0.0)), (0,)),
        "Dryden 2 m/s +y": (Wind.dryden((0.0, 2.0, 0.0), (1.0, 1.0, 0.3)), seeds),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", type=Path, help="a learned model checkpoint")
    source.add_argument("--logs", type=Path, help="flight logs to train one on")
    parser.add_argument("--quick", action="store_true", help="2 s of the eight, fewer iterations and seeds")
    parser.add_argument("--max-iter", type=int, default=None)
    parser.add_argument("--no-wind-game", action="store_true",
                        help="skip the wind-channel game (its solve is the slowest)")
    parser.add_argument("--wind-Rv", type=float, default=None,
                        help="R_v of the wind game (times I_3 on the wind in m/s); default: figure8_problem's")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    clash = [args.out / f for f in OUTPUTS if (args.out / f).exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(map(str, clash))}; pass --overwrite", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # small matrices: one thread is faster than two shared ones

    model = get_model(args)
    t_f = 2.0 if args.quick else 10.0
    max_iter = args.max_iter or (8 if args.quick else 20)
    options = SolverOptions(integrator="rk4", max_iter=max_iter, gamma=1.0, step_rule="backtracking",
                            regularization="adaptive")
    solved = solve_policies(model, t_f, options, wind_game=not args.no_wind_game, wind_R_v=args.wind_Rv)
    scoring = figure8_problem(t_f=t_f, vehicle=VEHICLE, adversary=False)  # the analytic tracking cost, v = 0

    rows, flights = [], {}
    for policy_name, (_, result, per_iteration) in solved.items():
        for wind_name, (wind, seeds) in winds(args.quick).items():
            start = time.perf_counter()
            flight = fly_solution(result, vehicle=VEHICLE, wind=wind, seeds=seeds, reference=reference)
            cost = realized_cost(scoring, flight)
            flights[(policy_name, wind_name)] = flight
            rows.append({
                "policy": policy_name, "wind": wind_name, "runs": len(seeds),
                "rmse_reference_m": float(flight.rmse.mean()),
                "cost": float(cost.mean()), "crashed": int(flight.crashed.sum()),
                "solve_cost": float(result.cost[0]), "solve_status": result.status[0].value,
                "solve_iterations": int(result.iterations[0]), "solve_s_per_iteration": per_iteration,
                "flight_s": time.perf_counter() - start,
            })
            print(f"{policy_name:>18} | {wind_name:<22} | RMSE {rows[-1]['rmse_reference_m']:.4f} m | "
                  f"cost {rows[-1]['cost']:.5g}", flush=True)

    report = {"t_f": t_f, "vehicle": VEHICLE, "max_iter": max_iter, "rows": rows}
    if "learned wind-game" in solved:
        report["worst_wind"] = worst_wind_study(solved["learned wind-game"][1], args.quick)
    (args.out / "table.json").write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(rows))
    save_paths_figure(flights, args.out / "paths.png", t_f)
    if "learned wind-game" in solved:
        save_wind_figure(solved["learned wind-game"][1], args.out / "worst_wind.png")
    print(f"wrote {args.out}")
    return 0


def worst_wind_study(result, quick: bool) -> dict:
    """The wind the adversary picked, and the wind-game policy against that size from other directions."""
    v = result.v[0].numpy()  # (N, 3) m/s
    speed = np.linalg.norm(v, axis=-1)
    heading = np.degrees(np.arctan2(v[:, 1], v[:, 0]))
    size = float(speed.mean())
    study = {"mean_speed_m_s": size, "max_speed_m_s": float(speed.max()),
             "mean_vector_m_s": v.mean(0).tolist(),
             "heading_deg_quartiles": np.percentile(heading, [25, 50, 75]).tolist(), "directions": []}
    for angle in range(0, 360, 90 if quick else 45):
        direction = (math.cos(math.radians(angle)), math.sin(math.radians(angle)), 0.0)
        flight = fly_solution(result, vehicle=VEHICLE, wind=Wind.constant([size * c for c in direction]),
                              reference=reference)
        study["directions"].append({"heading_deg": angle, "rmse_reference_m": float(flight.rmse[0])})
    print(f"worst-case wind: mean {size:.3f} m/s, max {float(speed.max()):.3f} m/s, mean vector "
          f"{np.round(v.mean(0), 3).tolist()}; against that size from each heading: "
          + ", ".join(f"{d['heading_deg']}: {d['rmse_reference_m']:.4f}" for d in study["directions"]), flush=True)
    return study


def format_table(rows: list[dict]) -> str:
    winds_ = list(dict.fromkeys(r["wind"] for r in rows))
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    header = f"{'policy':>18} | " + " | ".join(f"{w:^26}" for w in winds_)
    lines = ["position RMSE to the target [m] (realised cost)", header]
    for p in policies:
        cells = []
        for w in winds_:
            r = next(r for r in rows if r["policy"] == p and r["wind"] == w)
            cells.append(f"{r['rmse_reference_m']:.4f} ({r['cost']:.4g})".center(26))
        lines.append(f"{p:>18} | " + " | ".join(cells))
    return "\n".join(lines)


def save_paths_figure(flights: dict, path: Path, t_f: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    winds_ = list(dict.fromkeys(w for _, w in flights))
    policies = list(dict.fromkeys(p for p, _ in flights))
    fig, axes = plt.subplots(1, len(winds_), figsize=(5 * len(winds_), 4.5), squeeze=False)
    target = reference(np.linspace(0.0, t_f, 500))
    for ax, w in zip(axes[0], winds_):
        ax.plot(target[:, 0], target[:, 1], "k--", label="target")
        for p in policies:
            x = flights[(p, w)].x[0].numpy()
            ax.plot(x[:, 0], x[:, 1], label=p)
        ax.set_title(w)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_wind_figure(result, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.times[:-1].numpy()
    v = result.v[0].numpy()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i, name in enumerate("xyz"):
        ax.plot(t, v[:, i], label=f"wind {name}")
    ax.plot(t, np.linalg.norm(v, axis=-1), "k", label="|wind|")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("worst-case wind [m/s]")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
