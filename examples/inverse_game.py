"""An inverse game: the pendulum game's state weights and disturbance weight R_v recovered from
flights of its saddle-point policy, by gradient descent (L-BFGS) through the solver.

The expert is the paper's pendulum game (Q = diag(1, 0.1), R_u = 0.01, R_v = 1; Sec. V.A.1)
solved from 20 starts around the hanging position. Each start is flown with the expert's
saddle-point feedback (both players' gains) under torque noise on the pendulum, and the flown
states and both players' torques are observed with sensor noise. The learner knows the dynamics and R_u
(a game's saddle does not change when every weight is scaled, so one weight fixes the scale),
starts from weights off by factors of 2-3, and fits log q_theta, log q_omega and log R_v to
the observed states and torques through `solve(..., differentiable=True)`, each solve
warm-started from the last.

    python examples/inverse_game.py --out out/inverse_game [--overwrite]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torch_gtddp import SolverOptions, solve  # noqa: E402
from torch_gtddp.models.costs import QuadraticRunningCost  # noqa: E402
from torch_gtddp.models.pendulum import pendulum_problem  # noqa: E402

TRUE = {"q_theta": 1.0, "q_omega": 0.1, "R_v": 1.0}
GUESS = {"q_theta": 0.4, "q_omega": 0.3, "R_v": 3.0}
OPTIONS = SolverOptions(max_iter=100)


def game(weights: dict, x0: torch.Tensor | None = None, batch: int = 20):
    """The pendulum game with state weights diag(q_theta, q_omega) and R_v from ``weights``
    (tensors keep their gradient)."""
    base = pendulum_problem(batch=batch, spread=1.0)
    as_tensor = {k: torch.as_tensor(w, dtype=torch.float64) for k, w in weights.items()}
    Q = torch.diag(torch.stack([as_tensor["q_theta"], as_tensor["q_omega"]]))
    running = QuadraticRunningCost(Q, base.running_cost.R_u, as_tensor["R_v"].reshape(1, 1), base.running_cost.x_goal)
    return dataclasses.replace(base, running_cost=running, x0=base.x0 if x0 is None else x0)


def fly(problem, result, torque_noise: float, generator: torch.Generator):
    """Each member flown from its start by the saddle-point feedback of both players, under
    white torque noise: states (B, N+1, 2) and both players' controls (B, N, 1) each."""
    step = problem.dynamics
    x = problem.x0.clone()
    states, controls, disturbances = [x], [], []
    for k in range(problem.num_steps):
        dx = x - result.x[:, k]
        u = result.u[:, k] + (result.K_u[:, k] @ dx.unsqueeze(-1)).squeeze(-1)
        v = result.v[:, k] + (result.K_v[:, k] @ dx.unsqueeze(-1)).squeeze(-1)
        noise = torque_noise * torch.randn(x.shape[0], 1, dtype=x.dtype, generator=generator)
        x = x + problem.dt * step(x, u, v + noise, problem.times[k])
        states.append(x)
        controls.append(u)
        disturbances.append(v)
    return torch.stack(states, 1), torch.stack(controls, 1), torch.stack(disturbances, 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/inverse_game"))
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--iterations", type=int, default=30, help="L-BFGS iterations at most")
    parser.add_argument("--torque-noise", type=float, default=0.05, help="N m, white, on the pendulum")
    parser.add_argument("--sensor-noise", type=float, default=0.01, help="rad, rad/s and N m on what is observed")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    summary_path = args.out / "inverse_game.json"
    if summary_path.exists() and not args.overwrite:
        print(f"out: {summary_path} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator().manual_seed(args.seed)

    with torch.no_grad():
        expert_problem = game(TRUE)
        expert = solve(expert_problem, options=OPTIONS).raise_if_failed()
        flown = fly(expert_problem, expert, args.torque_noise, generator)
        observed_x, observed_u, observed_v = (
            a + args.sensor_noise * torch.randn(a.shape, dtype=a.dtype, generator=generator) for a in flown)

    logs = {k: torch.tensor(math.log(v), dtype=torch.float64, requires_grad=True) for k, v in GUESS.items()}
    # Three smooth parameters: L-BFGS with a line search converges in tens of solves where
    # Adam's normalised steps wander along the flat directions.
    optimizer = torch.optim.LBFGS(list(logs.values()), lr=1.0, max_iter=args.iterations, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-10, tolerance_change=1e-14)
    history, warm, started = [], [None], time.perf_counter()

    def closure():
        optimizer.zero_grad()
        weights = {k: w.exp() for k, w in logs.items()}
        result = solve(game(weights), options=OPTIONS, warm_start=warm[0], differentiable=True)
        # Scaled so that the terms are of order one: states in rad, controls in N m.
        loss = ((result.x - observed_x).pow(2).mean() + 0.01 * (result.u - observed_u).pow(2).mean()
                + (result.v - observed_v).pow(2).mean())
        loss.backward()
        warm[0] = dataclasses.replace(result, **{k: getattr(result, k).detach() for k in ("x", "u", "v", "K_u", "K_v")})
        history.append({"solve": len(history), "loss": loss.item(), **{k: w.exp().item() for k, w in logs.items()}})
        weights_now = "  ".join(f"{k} {w.exp().item():.4f}" for k, w in logs.items())
        print(f"{len(history):3d} loss {loss.item():.4e}  {weights_now}")
        return loss

    optimizer.step(closure)
    elapsed = time.perf_counter() - started

    recovered = {k: w.detach().exp().item() for k, w in logs.items()}
    errors = {k: abs(recovered[k] - TRUE[k]) / TRUE[k] for k in TRUE}
    print("\nweight      true    guess   recovered  error")
    for k in TRUE:
        print(f"{k:9s} {TRUE[k]:7.3f} {GUESS[k]:7.3f} {recovered[k]:10.4f} {100 * errors[k]:6.2f} %")
    print(f"{len(history)} differentiable solves in {elapsed:.1f} s")

    figure, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for k in TRUE:
        axes[0].plot([h[k] / TRUE[k] for h in history], label=k)
    axes[0].axhline(1.0, color="k", lw=0.5)
    axes[0].set(xlabel="solve", ylabel="weight / true weight", yscale="log")
    axes[0].legend()
    axes[1].semilogy([h["loss"] for h in history])
    axes[1].set(xlabel="solve", ylabel="loss")
    figure.tight_layout()
    figure.savefig(args.out / "inverse_game.png", dpi=120)
    plt.close(figure)
    summary = {"true": TRUE, "guess": GUESS, "recovered": recovered, "relative_error": errors,
               "torque_noise": args.torque_noise, "sensor_noise": args.sensor_noise, "trajectories": 20,
               "solves": len(history), "seconds": elapsed, "history": history}
    summary_path.write_text(json.dumps(summary, indent=1))
    print(f"wrote {summary_path} and {args.out / 'inverse_game.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
