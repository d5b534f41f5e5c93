"""The flip with rotor-speed limits: DDP and GT-DDP, with and without the box.

    python examples/quadrotor_flip_limits.py [--dt 0.05] [--max-iter 50] [--gamma 0.5]

Runs the flip of `torch_gtddp.models.quadrotor_flip` in the paper's wrench coordinates and in
rotor-speed coordinates (the same game), the latter also with ``rotor_limits=True`` (rotor
speeds in [0, w_max], GRASP's w_max taken as 2 w_h; the maximiser within +-0.1 w_h), and
prints cost, iterations, pitch and position error, the rotor-speed range, the knots with an
active bound and the time per iteration.
"""

from __future__ import annotations

import argparse
import math

import torch

from torch_gtddp import SolverOptions, solve
from torch_gtddp.models.quadrotor import MOTOR_SPEEDS
from torch_gtddp.models.quadrotor_flip import PITCH, quadrotor_flip_problem


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dt", type=float, default=0.05)
    parser.add_argument("--max-iter", type=int, default=50)
    parser.add_argument("--gamma", type=float, default=0.5)
    args = parser.parse_args()
    options = SolverOptions(max_iter=args.max_iter, gamma=args.gamma, step_rule="backtracking",
                            regularization="adaptive")
    print("| run | final cost | iterations | pitch - 2 pi [rad] | position error [mm] | rotor speeds [rad/s] "
          "| active knots u / v | per iteration [s] | status |")
    print("|---|---|---|---|---|---|---|---|---|")
    for adversary in (False, True):
        for label, kwargs in (("wrench", {}), ("rotor_speeds", dict(input="rotor_speeds")),
                              ("rotor_speeds, limits", dict(input="rotor_speeds", rotor_limits=True))):
            problem = quadrotor_flip_problem(dt=args.dt, adversary=adversary, **kwargs)
            result = solve(problem, options=options)
            x = result.x[0]
            pitch = float(x[-1, PITCH] - 2 * math.pi)
            position = 1e3 * float(x[-1, :3].norm())
            speeds = x[:, MOTOR_SPEEDS]
            model = problem.dynamics if adversary else problem.dynamics.model
            command = model.motor_command_for_input(result.u[0] + (result.v[0] if adversary else 0.0))
            low = min(float(speeds.min()), float(command.min()))
            high = max(float(speeds.max()), float(command.max()))
            active = "-" if result.active_u is None else (
                f"{int(result.active_u[0])} / {int(result.active_v[0])}")
            per = sum(result.stats["iteration_time_s"]) / max(1, len(result.stats["iteration_time_s"]))
            name = ("GT-DDP" if adversary else "DDP") + f", {label}"
            print(f"| {name} | {float(result.cost[0]):.4g} | {int(result.iterations[0])} | {pitch:.4f} | "
                  f"{position:.1f} | {low:.0f} to {high:.0f} | {active} | {per:.3f} | {result.status[0].value} |",
                  flush=True)
    torch.set_printoptions()


if __name__ == "__main__":
    main()
