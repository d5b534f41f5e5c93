"""`python -m torch_gtddp attack pendulum|PATH`: a controller's worst case inside a disturbance budget.

``attack pendulum`` flies a solved swing-up policy (DDP with --no-adversary, GT-DDP at --Rv,
its maximiser boxed with --box) in the Euler pendulum against a torque of at most --budget N m,
one piece per knot; the gradient search runs through the rollout, and the best response on the
model is flown as one more candidate. ``attack figure8`` (or any flight path) flies the case's
controller (MPC, with --estimator and the wind game's --wind-budget, an offline policy or SE3)
in rotorpy in a mean wind (--wind-vector) against the wind's deviation of at most --budget m/s
per axis, as --pieces pieces; with --wrench F M an offline policy (--controller policy) flies
our analytic model instead, against a disturbance wrench of at most F N of thrust and M N m per
moment (the game's own channel), where the gradient search runs through the flight too. All
write attack.json (the worst cost, the disturbance found, every search's progress),
disturbance.png, flight.png and progress.png to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import torch

from torch_gtddp.attack.plots import plot_disturbance, plot_flights, plot_progress
from torch_gtddp.attack.run import AttackOptions, run_attack
from torch_gtddp.attack.search import SearchOptions

OUTPUTS = ("attack.json", "disturbance.png", "flight.png", "progress.png")


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``attack`` command to the command line's subcommands."""
    a = commands.add_parser("attack", help="a controller's worst case inside a disturbance budget",
                            description=__doc__)
    a.add_argument("target", help="pendulum, or a flight path (figure8, inclined_circle, hover)")
    a.add_argument("--out", type=Path, required=True, help="folder for attack.json and the PNGs")
    a.add_argument("--budget", type=float, default=None,
                   help="the disturbance's half-width per axis: N m (pendulum), m/s of wind (flights); not with "
                        "--wrench")
    a.add_argument("--no-adversary", action="store_true", help="attack DDP's controller instead of GT-DDP's")
    a.add_argument("--Rv", type=float, default=None, help="the game's R_v (pendulum default 1; flights: fly's)")
    a.add_argument("--box", action="store_true", help="pendulum: GT-DDP's maximiser boxed to the budget")
    a.add_argument("--dt", type=float, default=None, help="knot / control step [s] (pendulum 0.05, flights 0.01)")
    a.add_argument("--start", type=float, default=math.pi, help="pendulum: the initial angle [rad]")
    a.add_argument("--controller", default="mpc", help="flights: mpc, policy or se3")
    a.add_argument("--truth", default="rotorpy-batched", help="flights: rotorpy-batched, rotorpy or model")
    a.add_argument("--estimator", default="generic", help="flights, --controller mpc: the disturbance estimate "
                   "(generic, wind, known-wind or off; fly's --estimator)")
    a.add_argument("--wind-budget", type=float, default=None, metavar="B",
                   help="flights: GT-DDP-MPC's wind game in a box of B m/s per axis (with --estimator wind)")
    a.add_argument("--wind-vector", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar="V",
                   help="flights: the mean wind X Y Z [m/s], the box's centre")
    a.add_argument("--wrench", type=float, nargs=2, default=None, metavar=("F", "M"),
                   help="flights, --controller policy: attack in the analytic model with a wrench of at most F N "
                        "(thrust) and M N m (each moment) instead of the wind")
    a.add_argument("--duration", type=float, default=None, help="flights: flight time [s] (default one period)")
    a.add_argument("--pieces", type=int, default=None,
                   help="pieces of the disturbance over the flight (pendulum: one per knot; flights: 20)")
    a.add_argument("--population", type=int, default=None, help="cross-entropy candidates a generation")
    a.add_argument("--generations", type=int, default=None, help="cross-entropy generations at most")
    a.add_argument("--draws", type=int, default=None, help="random draws in the box (pendulum 1000, flights 64)")
    a.add_argument("--restarts", type=int, default=8, help="pendulum, --wrench: gradient-search restarts (0: none)")
    a.add_argument("--seed", type=int, default=0, help="seed of the searches")
    a.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    a.set_defaults(run=run)


def _pendulum(args) -> tuple:
    from torch_gtddp.attack.pendulum import PendulumAttackSettings, model_best_response, pendulum_target
    from torch_gtddp.core.options import SolverOptions
    from torch_gtddp.models.pendulum import pendulum_problem
    from torch_gtddp.solver.solve import solve

    dt = 0.05 if args.dt is None else args.dt
    R_v = 1.0 if args.Rv is None else args.Rv
    problem = pendulum_problem(dt=dt, R_v=R_v, adversary=not args.no_adversary,
                               theta0=torch.tensor([args.start], dtype=torch.float64))
    if args.box and not args.no_adversary:
        problem = dataclasses.replace(problem, v_bounds=(-args.budget, args.budget))
    result = solve(problem, options=SolverOptions(max_iter=200))
    target = pendulum_target(result, 0, args.budget, args.pieces)
    settings = PendulumAttackSettings(dt=dt, budget=args.budget, starts=1)
    start = None
    if args.pieces is None:  # the best response's torque is per knot: one piece each
        start = model_best_response(result, dataclasses.replace(settings, spread=0.0), theta0=args.start)
        start = start / args.budget
    options = AttackOptions(search=SearchOptions(population=args.population or 128, generations=args.generations or 30,
                                                 seed=args.seed),
                            draws=1000 if args.draws is None else args.draws, restarts=args.restarts)
    label = "DDP" if args.no_adversary else f"GT-DDP R_v={R_v:g}" + (", box" if args.box else "")
    describe = dict(controller=label, status=result.status[0].value, unit="N m", axes=("torque",),
                    rows=(0, 1), names=("theta [rad]", "theta_dot [rad/s]"), reference=None)
    return target, options, start, describe


def _flight(args) -> tuple:
    from torch_gtddp.flight.attack import FlightCaseTarget, flight_box, wrench_target
    from torch_gtddp.flight.cases import FlightCase, reference_positions
    from torch_gtddp.simulator.wind import Wind

    case = FlightCase(path=args.target, controller=args.controller, adversary=not args.no_adversary, R_v=args.Rv,
                      estimator=args.estimator, wind_budget=args.wind_budget,
                      truth=args.truth, wind=Wind("constant", tuple(args.wind_vector)), duration=args.duration,
                      dt=0.01 if args.dt is None else args.dt, start_error=0.0, seed=args.seed)
    pieces = 20 if args.pieces is None else args.pieces
    if args.wrench is not None:
        target = wrench_target(case, *args.wrench, pieces)
        axes, unit = ("thrust [N]", "roll moment [N m]", "pitch moment [N m]", "yaw moment [N m]"), ""
    else:
        target = FlightCaseTarget(case, flight_box(case, args.budget, pieces))
        axes, unit = ("wind x", "wind y", "wind z"), "m/s"
    options = AttackOptions(search=SearchOptions(population=args.population or 32, generations=args.generations or 10,
                                                 seed=args.seed),
                            draws=64 if args.draws is None else args.draws, draw_batch=64,
                            restarts=args.restarts if args.wrench is not None else 0, steps=40)
    describe = dict(controller=case.label, unit=unit, axes=axes, rows=(0, 1, 2),
                    names=("x [m]", "y [m]", "z [m]"), reference=lambda t: reference_positions(case, t))
    return target, options, None, describe


def run(args: argparse.Namespace) -> int:
    planned = [args.out / name for name in OUTPUTS]
    clash = [p for p in planned if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(map(str, clash))}; pass --overwrite", file=sys.stderr)
        return 2
    if args.target == "pendulum" and args.wrench is not None:
        print("error: --wrench: the pendulum's disturbance is a torque; pass --budget", file=sys.stderr)
        return 2
    if (args.budget is None) == (args.wrench is None or args.target == "pendulum"):
        print("error: --budget: expected a budget (or --wrench F M for a flight's policy), got "
              + ("none" if args.budget is None else "both"), file=sys.stderr)
        return 2
    try:
        target, options, start, describe = (_pendulum if args.target == "pendulum" else _flight)(args)
    except (ValueError, ImportError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    report = run_attack(target, options, start=start, progress=True)
    report["controller"] = describe["controller"]
    args.out.mkdir(parents=True, exist_ok=True)
    zero = torch.zeros(1, *target.box.shape, dtype=torch.float64)
    worst = torch.tensor([report["worst_z"]], dtype=torch.float64)
    rate = target.box.samples / (target.duration if hasattr(target, "duration") else target.case.flight_time)
    plot_disturbance(target.box, report["worst_z"], rate, args.out / "disturbance.png", describe["axes"],
                     describe["unit"])
    plot_flights(target.flight(zero), target.flight(worst), args.out / "flight.png", describe["rows"],
                 describe["names"], describe["reference"])
    plot_progress(report, args.out / "progress.png")
    (args.out / "attack.json").write_text(json.dumps(report, indent=2))
    nominal, worst_cost = report["nominal_cost"], report["worst_cost"]
    print(f"{describe['controller']}: nominal cost {nominal:.6g}, worst case "
          + ("crashed" if worst_cost is None else f"{worst_cost:.6g}") + f" (found by {report['worst_method']}); "
          f"worst of {report.get('random', {}).get('draws', 0)} random draws "
          f"{report.get('random', {}).get('worst_cost')}")
    print(f"wrote {', '.join(str(p) for p in planned)}")
    return 0
