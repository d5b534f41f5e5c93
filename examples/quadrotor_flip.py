"""The paper's quadrotor flip (Sec. V.A.2, Figs. 4-5): GT-DDP discrete, GT-DDP continuous, DDP.

Solves the 2 pi pitch loop of `torch_gtddp.models.quadrotor_flip` (eqs. 44-46, hover start,
zero initial controls) three ways: discrete GT-DDP, continuous GT-DDP and standard DDP (the
same problem without the maximiser). Writes into ``--out``:

* ``cost.png``      cost per iteration of the three (Fig. 4a);
* ``snapshots.png`` the body as a "+" of its two arms, at 8 times along the path (Fig. 4b);
* ``states.png``    the 16 states against their goals (Fig. 5);
* ``results.json``  the table below, plus each run's cost history and status messages;

and prints a table: final cost, position and attitude errors, iterations, wall time.

    python examples/quadrotor_flip.py [--out out/quadrotor_flip] [--quick] [--overwrite]
                                      [--dt 0.01] [--tf 2.0] [--max-iter 50] [--gamma 0.5]
                                      [--continuous-max-iter 50] [--continuous-start hover]
                                      [--ode-solver rosenbrock23] [--rtol 1e-4] [--paper-steps]

The discrete runs use ``step_rule="backtracking"`` and ``regularization="adaptive"``: with
the paper's fixed gamma and Remark 2 alone (``--paper-steps``) both diverge at iteration 2.
The continuous run integrates with the stiff ``rosenbrock23`` (its value ODEs hold dopri5 to
2e-4 s steps), with backtracking and adaptive regularisation in the value ODEs and the
registry's continuous settings for the flip (3 halvings before mu is raised, escapes called
at |x| > 1e4), from hover like the others; ``--continuous-start discrete`` starts it from the
discrete GT-DDP flip instead, tracked in continuous time by its gains
(``solve(..., warm_start=...)``). It also reports the feed-forward terms of its last
backward pass over the final 5 % of the horizon and before, and every run's rotor speeds.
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
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torch_gtddp import SolverOptions, solve  # noqa: E402
from torch_gtddp.continuous import method as continuous  # noqa: E402
from torch_gtddp.continuous.value_odes import value_path  # noqa: E402
from torch_gtddp.core.options import ODE_SOLVERS  # noqa: E402
from torch_gtddp.discrete import method as discrete  # noqa: E402
from torch_gtddp.models.quadrotor import QuadrotorParams, rotation_matrix  # noqa: E402
from torch_gtddp.models.quadrotor_flip import STATE_NAMES, quadrotor_flip_problem  # noqa: E402
from torch_gtddp.models.registry import PROBLEMS  # noqa: E402
from torch_gtddp.solver.methods import METHODS  # noqa: E402

OUTPUTS = ("cost.png", "snapshots.png", "states.png", "results.json")
SNAPSHOTS = 8


def runs(methods: tuple[str, ...]) -> list[tuple[str, str, bool]]:
    """(label, method, adversary) of each solve; continuous only where it is registered."""
    plan = [("GT-DDP discrete", "discrete", True)]
    if "continuous" in methods:
        plan.append(("GT-DDP continuous", "continuous", True))
    plan.append(("DDP", "discrete", False))
    return plan


def summarise(label: str, result, problem) -> dict:
    """One table row: final cost, errors to the goal, iterations and wall time (member 0)."""
    x_final = result.x[0, -1]
    goal = problem.terminal_cost.x_goal
    attitude = x_final[3:6] - goal[3:6]
    iterations = int(result.iterations[0])
    return {
        "method": label,
        "solver_method": result.method,
        "status": result.status[0].value,
        "message": result.messages[0],
        "final_cost": float(result.cost[0]),
        "initial_cost": float(result.cost_history[0, 0]),
        "position_error_m": float((x_final[:3] - goal[:3]).norm()),
        "attitude_error_rad": float(attitude.norm()),
        "roll_error_rad": float(attitude[0]),
        "pitch_error_rad": float(attitude[1]),
        "yaw_error_rad": float(attitude[2]),
        "final_pitch_rad": float(x_final[4]),
        "iterations": iterations,
        "wall_time_s": result.wall_time_s,
        "wall_time_per_iteration_s": result.wall_time_s / max(iterations, 1),
        "clamped_u": int(result.clamped_u[0]),
        "clamped_v": int(result.clamped_v[0]),
        "no_saddle_knots": int(result.no_saddle_knots[0]),
        "rotor_speed_min": float(result.x[0, :, 12:16].min()),  # rad/s; hover is 469
        "rotor_speed_max": float(result.x[0, :, 12:16].max()),
        # The players share one channel (eq. 44): u + v is the wrench that acts (DDP: v is empty).
        "max_abs_u": float(result.u[0].abs().max()),
        "max_abs_v": float(result.v[0].abs().max()) if result.v.numel() else 0.0,
        "max_abs_u_plus_v": float((result.u[0] + result.v[0]).abs().max()) if result.v.numel()
        else float(result.u[0].abs().max()),
        "mu_u": (result.stats.get("mu_u") or [None])[0],
        "mu_v": (result.stats.get("mu_v") or [None])[0],
        "cost_history": result.cost_history[0].tolist(),
    }


def feedforward_profile(result, tail: float = 0.05) -> dict:
    """Largest |l_u| of the returned gains over the last ``tail`` of the horizon and before it."""
    t = result.times
    late = t >= t[-1] * (1 - tail)
    size = result.l_u[0].norm(dim=-1)
    backward, forward = result.stats.get("nfe_backward"), result.stats.get("nfe_forward")
    return {"max_l_u_final_5pct": float(size[late].max()), "max_l_u_before": float(size[~late].max()),
            "nfe_backward_per_iteration": backward, "nfe_forward_per_iteration": forward,
            "nfe_median_per_iteration": float(np.median(np.add(backward, forward))) if backward else None}


def hover_local_models(problem, continuous_options: SolverOptions) -> dict:
    """Both methods' first backward pass from hover, and how far dt = ``problem.dt`` is from
    the continuous limit.

    Discrete time: Theta_uu / dt = R_u + dt G'V_xx G; continuous: Q_uu = R_u. Reports the
    eigenvalues of dt G'V_xx G along the continuous value path before t_f (against R_u,
    R_v) and the size of each policy's |l_u| over the first 95 % of the horizon and the last 5 %.
    """
    out = {}
    discrete_options = dataclasses.replace(continuous_options, method="discrete")
    for name, module, options in (("discrete", discrete, discrete_options),
                                  ("continuous", continuous, continuous_options)):
        nominal, _ = module.initial(problem, options)
        started = time.perf_counter()
        policy = module.backward(problem, nominal, None, options)
        seconds = time.perf_counter() - started
        size = policy.l[0, :, : problem.m_u].norm(dim=-1)
        cut = int(0.95 * size.shape[0])
        out[name] = {"expected_change": float(policy.expected_change[0]), "median_l_u": float(size.median()),
                     "max_l_u_first_95pct": float(size[:cut].max()), "max_l_u_last_5pct": float(size[cut:].max()),
                     "max_K_u": float(policy.K[0, :, : problem.m_u].flatten(1).norm(dim=-1).max()),
                     "backward_s": seconds, "nfe_backward": policy.stats.get("nfe_backward")}
        if name == "continuous":
            # Before t_f: there V_xx = Q_f, which weighs no motor speed, so G'V_xx G = 0.
            V_xx = value_path(problem, nominal, None, options).V_xx[0, :-1]  # (N, n, n)
            G = problem.dynamics.input_matrix(V_xx.dtype, V_xx.device)
            M = problem.dt * G.T @ V_xx @ G
            eigenvalues = torch.linalg.eigvalsh(0.5 * (M + M.mT))
            out["dt_GT_Vxx_G_eigenvalues"] = [float(eigenvalues.min()), float(eigenvalues.max())]
    return out


def format_table(rows: list[dict]) -> str:
    head = (f"{'method':<18} {'final cost':>12} {'pos err [m]':>12} {'att err [rad]':>13} "
            f"{'pitch-2pi':>10} {'rotors [rad/s]':>15} {'iters':>5} {'wall [s]':>9} {'s/iter':>8}  status")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['method']:<18} {r['final_cost']:>12.5g} {r['position_error_m']:>12.4g} "
            f"{r['attitude_error_rad']:>13.4g} {r['pitch_error_rad']:>10.4g} "
            f"{r['rotor_speed_min']:>7.0f}..{r['rotor_speed_max']:<6.0f} {r['iterations']:>5d} "
            f"{r['wall_time_s']:>9.2f} {r['wall_time_per_iteration_s']:>8.3f}  {r['status']}"
        )
    return "\n".join(lines)


def plot_cost(rows: list[dict], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for r in rows:
        history = np.asarray(r["cost_history"])
        ax.semilogy(range(len(history)), history, marker="o", ms=3, lw=1, label=r["method"])
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost J")
    ax.set_title("cost per iteration (paper Fig. 4a)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def body_arms(position: np.ndarray, euler: np.ndarray, arm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World end points (2, 3) of the body-x arm and of the body-y arm, and the thrust axis."""
    R = rotation_matrix(torch.as_tensor(euler, dtype=torch.float64)).numpy()
    ends = np.array([[-arm, 0.0, 0.0], [arm, 0.0, 0.0], [0.0, -arm, 0.0], [0.0, arm, 0.0]]) @ R.T + position
    thrust = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.6 * arm]]) @ R.T + position
    return ends[:2], ends[2:], thrust


def plot_snapshots(results: list[tuple[str, object]], path: Path, arm: float) -> None:
    """One row per method: the path and the "+" body at SNAPSHOTS evenly spaced times."""
    fig = plt.figure(figsize=(2.4 * SNAPSHOTS, 2.6 * len(results)))
    for row, (label, result) in enumerate(results):
        t = result.times.cpu().numpy()
        x = result.x[0].detach().cpu().numpy()
        r = x[:, :3]
        centre = 0.5 * (r.max(0) + r.min(0))
        half = 0.5 * float((r.max(0) - r.min(0)).max()) + 1.2 * arm
        for j, k in enumerate(np.linspace(0, len(t) - 1, SNAPSHOTS).round().astype(int)):
            ax = fig.add_subplot(len(results), SNAPSHOTS, row * SNAPSHOTS + j + 1, projection="3d")
            ax.plot(r[:, 0], r[:, 1], r[:, 2], color="0.6", lw=0.8)
            arm_x, arm_y, thrust = body_arms(r[k], x[k, 3:6], arm)
            ax.plot(*arm_x.T, color="tab:red", lw=2)  # forward arm (body x)
            ax.plot(*arm_y.T, color="tab:blue", lw=2)
            ax.plot(*thrust.T, color="k", lw=1)  # body z: the thrust direction
            ax.set_xlim(centre[0] - half, centre[0] + half)
            ax.set_ylim(centre[1] - half, centre[1] + half)
            ax.set_zlim(centre[2] - half, centre[2] + half)
            ax.view_init(elev=10, azim=-90)  # look along y: the loop is in the x-z plane
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_zticks([])
            title = f"t = {t[k]:.2f} s\ntheta = {x[k, 4]:.2f}"
            ax.set_title(f"{label}\n{title}" if j == 0 else title, fontsize=8)
    fig.suptitle("snapshots along the path (paper Fig. 4b); red: body x arm, black: thrust axis")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_states(results: list[tuple[str, object]], goal: np.ndarray, path: Path) -> None:
    fig, axes = plt.subplots(4, 4, figsize=(15, 10))
    for i, ax in enumerate(axes.flat):
        for label, result in results:
            ax.plot(result.times.cpu().numpy(), result.x[0, :, i].detach().cpu().numpy(), lw=1, label=label)
        ax.axhline(goal[i], color="k", ls="--", lw=1, label="goal" if i == 0 else None)
        ax.set_title(STATE_NAMES[i], fontsize=9)
        ax.set_xlabel("t [s]", fontsize=8)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("states and their goals (paper Fig. 5)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/quadrotor_flip"))
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--quick", action="store_true",
                        help="reduced run: dt = 0.05 s, 30 iterations, no continuous run")
    parser.add_argument("--dt", type=float, default=None, help="knot spacing [s] (default 0.01; quick 0.05)")
    parser.add_argument("--tf", type=float, default=2.0, help="final time [s]")
    parser.add_argument("--max-iter", type=int, default=None, help="iterations (default 50, the paper's; quick 30)")
    parser.add_argument("--gamma", type=float, default=0.5, help="step multiplier (the paper: 0.5)")
    parser.add_argument("--continuous-max-iter", type=int, default=None,
                        help="iterations of the continuous method (default --max-iter; quick 0, which skips it)")
    parser.add_argument("--continuous-start", choices=("discrete", "hover"), default="hover",
                        help="the continuous run's first nominal: the discrete GT-DDP flip tracked by its "
                             "gains, or the hover guess")
    parser.add_argument("--ode-solver", choices=ODE_SOLVERS, default="rosenbrock23",
                        help="the continuous method's integrator")
    parser.add_argument("--rtol", type=float, default=1e-4,
                        help="relative tolerance of the continuous method (atol = rtol / 100)")
    parser.add_argument("--paper-steps", action="store_true",
                        help="discrete runs with the paper's fixed gamma and Remark 2 only (they diverge at "
                             "iteration 2) instead of backtracking with adaptive state-space regularisation")
    args = parser.parse_args(argv)
    dt = args.dt if args.dt is not None else (0.05 if args.quick else 0.01)
    max_iter = args.max_iter if args.max_iter is not None else (30 if args.quick else 50)
    if args.continuous_max_iter is None:
        args.continuous_max_iter = 0 if args.quick else max_iter

    paths = [args.out / name for name in OUTPUTS]
    clash = [p for p in paths if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(map(str, clash))}; pass --overwrite", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)

    methods = tuple(METHODS)
    if "continuous" not in methods:
        print(f"note: continuous GT-DDP is not registered (have {methods}); skipped")
    results, rows, solved = [], [], {}
    for label, method, adversary in runs(methods):
        if method == "continuous" and args.continuous_max_iter == 0:
            print(f"note: {label} skipped (--continuous-max-iter 0)")
            continue
        problem = quadrotor_flip_problem(dt=dt, t_f=args.tf, adversary=adversary)
        iterations = args.continuous_max_iter if method == "continuous" else max_iter
        robust = method == "continuous" or not args.paper_steps
        options = PROBLEMS["quadrotor"].solver_options(
            method, {"dt": dt}, max_iter=iterations, gamma=args.gamma, rtol=args.rtol, atol=args.rtol * 1e-2,
            ode_solver=args.ode_solver, step_rule="backtracking" if robust else "fixed",
            regularization="adaptive" if robust else "remark2")
        tracked = method == "continuous" and args.continuous_start == "discrete"
        warm = solved.get("GT-DDP discrete") if tracked else None
        start = "from the discrete flip" if warm is not None else "from hover"
        print(f"solving: {label} (dt={dt:g}, t_f={args.tf:g}, N={problem.num_steps}, {iterations} iterations, "
              f"{start}) ...", flush=True)
        result = solve(problem, options=options, warm_start=warm)
        solved[label] = result
        results.append((label, result))
        rows.append({**summarise(label, result, problem), "start": start,
                     **(feedforward_profile(result) if method == "continuous" else {})})
    hover = None
    if args.continuous_max_iter:
        hover = hover_local_models(quadrotor_flip_problem(dt=dt, t_f=args.tf),
                                   SolverOptions(method="continuous", rtol=args.rtol, atol=args.rtol * 1e-2,
                                                 ode_solver=args.ode_solver))
    goal = problem.terminal_cost.x_goal.cpu().numpy()

    plot_cost(rows, paths[0])
    plot_snapshots(results, paths[1], QuadrotorParams().arm_length)
    plot_states(results, goal, paths[2])
    settings = {"dt": dt, "t_f": args.tf, "max_iter": max_iter, "gamma": args.gamma,
                "continuous": {"max_iter": args.continuous_max_iter, "start": args.continuous_start,
                               "ode_solver": args.ode_solver, "rtol": args.rtol, "atol": args.rtol * 1e-2},
                "discrete_steps": "fixed gamma, Remark 2" if args.paper_steps else "backtracking, adaptive",
                "dtype": "float64", "device": "cpu", "torch_threads": torch.get_num_threads()}
    paths[3].write_text(json.dumps({"settings": settings, "runs": rows, "hover_local_models": hover}, indent=2))

    print(format_table(rows))
    for r in rows:
        if r["status"] != "converged":
            print(f"{r['method']}: {r['message']}")
        print(f"{r['method']}: largest |u| {r['max_abs_u']:.3g}, |v| {r['max_abs_v']:.3g}, |u + v| (the wrench "
              f"that acts) {r['max_abs_u_plus_v']:.3g}; mu_u {r['mu_u']}, mu_v {r['mu_v']} at the end")
        if "max_l_u_final_5pct" in r:
            print(f"{r['method']} ({r['start']}): largest |l_u| {r['max_l_u_final_5pct']:.3g} over the final 5 % "
                  f"of the horizon, {r['max_l_u_before']:.3g} before; right-hand-side evaluations per "
                  f"iteration (backward + forward passes), median {r['nfe_median_per_iteration']}")
    if hover is not None:
        low, high = hover["dt_GT_Vxx_G_eigenvalues"]
        print(f"first backward pass from hover: dt G'V_xx G has eigenvalues {low:.3g} to {high:.3g} along the "
              f"value path before t_f, against R_u = 1e-4 and R_v = 5e-4 (dt = {dt:g})")
        for name in ("discrete", "continuous"):
            h = hover[name]
            evaluations = "" if h["nfe_backward"] is None else f", {h['nfe_backward']} evaluations"
            print(f"  {name:<10}: expected change {h['expected_change']:.4g}, |l_u| median {h['median_l_u']:.3g}, "
                  f"largest {h['max_l_u_first_95pct']:.3g} (first 95 %) and {h['max_l_u_last_5pct']:.3g} (last 5 %), "
                  f"largest |K_u| {h['max_K_u']:.3g}; backward pass {h['backward_s']:.1f} s{evaluations}")
    for p in paths:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
