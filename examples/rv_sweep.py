"""For which maximiser weights R_v do continuous and discrete GT-DDP converge on the pendulum?

The paper (Sec. V.A.1) reports that continuous GT-DDP converges for R_v >= 0.011, discrete
GT-DDP only for R_v >= 0.31 at dt = 0.05, and that R_v = 0.53 diverges at dt = 0.01. This
script sweeps R_v on a log grid (plus those three values) for the continuous method and the
discrete one at dt = 0.05 and 0.01, and records per run: the status, iterations, final cost,
whether Remark 2 clamped Theta_vv during the iterations (``clamped_v``), how many knots of
the returned trajectory have Theta_vv not negative definite (``no_saddle_knots``: no local
saddle point there), and for the continuous method the largest |V_xx| along the returned
trajectory (the game Riccati equation (17c) escapes to infinity when there is no saddle point).

All R_v values of one method run as one batch (R_v is a per-member parameter): members
are solved independently; the continuous method's members share the adaptive step, which
is at least as fine as each would take alone. Convergence means the library's default
tolerances (tol_cost 1e-10, tol_control 1e-7) met within max_iter, gamma = 0.8.

    python examples/rv_sweep.py --out out/rv_sweep [--quick] [--overwrite]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torch_gtddp import Problem, SolveResult, SolverOptions, Status, solve  # noqa: E402
from torch_gtddp.continuous.value_odes import value_path  # noqa: E402
from torch_gtddp.core.trajectory import Trajectory  # noqa: E402
from torch_gtddp.models.pendulum import PendulumDynamics  # noqa: E402

PAPER_VALUES = (0.011, 0.31, 0.53)
RUNS = (("continuous", 0.01), ("discrete", 0.05), ("discrete", 0.01))  # (method, dt)
QUICK_RUNS = (("continuous", 0.02), ("discrete", 0.05), ("discrete", 0.01))


def sweep_problem(R_v: np.ndarray, dt: float, R_u: float = 0.01) -> Problem:
    """The paper's pendulum game (eqs. 42-43), one member per R_v value (params (B, 1))."""
    dynamics = PendulumDynamics()
    Q = torch.diag(torch.tensor([1.0, 0.1], dtype=torch.float64))

    def running_cost(x, u, v, t, p):  # per sample, or batched over leading dims
        return (x * (x @ Q)).sum(-1) + R_u * (u * u).sum(-1) - p[..., 0] * (v * v).sum(-1)

    B = len(R_v)
    return Problem(
        dynamics=lambda x, u, v, t, p: dynamics(x, u, v, t),
        running_cost=running_cost,
        terminal_cost=lambda x, p: 0.0 * (x * x).sum(-1),
        n=2, m_u=1, m_v=1, t_f=1.0, dt=dt,
        x0=torch.tensor([[math.pi, 0.0]] * B, dtype=torch.float64),
        params=torch.tensor(R_v, dtype=torch.float64).reshape(B, 1),
        batched=True,
    )


def largest_V_xx(problem: Problem, result: SolveResult, options: SolverOptions) -> list[float]:
    """max_t |V_xx(t)| along each returned trajectory, from the continuous value ODEs (17c)."""
    returned = Trajectory(result.x, result.u, result.v)
    values = value_path(problem, returned, problem.params, options)
    big = values.V_xx.abs().flatten(1).amax(dim=1)
    return [math.inf if bool(f) else float(b) for f, b in zip(values.failed, big)]


def run(method: str, dt: float, R_v: np.ndarray, max_iter: int) -> list[dict]:
    problem = sweep_problem(R_v, dt)
    options = SolverOptions(method=method, gamma=0.8, max_iter=max_iter)
    tic = time.perf_counter()
    result = solve(problem, options=options)
    wall = time.perf_counter() - tic
    V_xx = largest_V_xx(problem, result, options) if method == "continuous" else [None] * len(R_v)
    rows = []
    for b, r in enumerate(R_v):
        rows.append({
            "method": method,
            "dt": dt,
            "R_v": float(r),
            "status": result.status[b].value,
            "converged": result.status[b] is Status.CONVERGED,
            "iterations": int(result.iterations[b]),
            "final_cost": float(result.cost[b]),
            "clamped_v": int(result.clamped_v[b]),
            "clamped_u": int(result.clamped_u[b]),
            "no_saddle_knots": int(result.no_saddle_knots[b]),
            "max_abs_V_xx": V_xx[b],
            "message": result.messages[b],
            "batch_wall_time_s": wall,
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/rv_sweep"), help="folder for PNG + JSON")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    parser.add_argument("--quick", action="store_true",
                        help="5 grid values, max_iter 20, continuous on a dt = 0.02 grid")
    parser.add_argument("--values", type=int, default=13, help="log-grid points in [0.005, 2]")
    parser.add_argument("--max-iter", type=int, default=60)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads; on small problems one avoids OpenMP contention")
    args = parser.parse_args(argv)
    count, max_iter = (5, 20) if args.quick else (args.values, args.max_iter)
    runs = QUICK_RUNS if args.quick else RUNS
    outputs = [args.out / "rv_sweep.json", args.out / "rv_sweep.png"]
    clash = [str(p) for p in outputs if p.exists()]
    if clash and not args.overwrite:
        print(f"error: would overwrite {', '.join(clash)}; pass --overwrite", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)

    R_v = np.unique(np.concatenate([np.geomspace(0.005, 2.0, count), PAPER_VALUES]))
    rows = []
    for method, dt in runs:
        tic = time.perf_counter()
        rows += run(method, dt, R_v, max_iter)
        print(f"{method} dt={dt}: {time.perf_counter() - tic:.1f} s", file=sys.stderr, flush=True)

    print(table(rows, R_v, runs))
    summary = {"R_v": R_v.tolist(), "max_iter": max_iter, "runs": rows}
    (args.out / "rv_sweep.json").write_text(json.dumps(summary, indent=2))
    plot(rows, runs, args.out / "rv_sweep.png")
    for path in outputs:
        print(f"wrote {path}")
    return 0


def table(rows: list[dict], R_v: np.ndarray, runs: tuple) -> str:
    width = 38
    header = f"{'R_v':>8} | " + " | ".join(f"{m} dt={dt}".ljust(width) for m, dt in runs)
    columns = f"{'status':<10} {'it':>3} {'cost':>10} {'clV':>5} {'nsK':>3}"
    sub = f"{'':>8} | " + " | ".join((columns + (f" {'|Vxx|':>6}" if m == "continuous" else "")).ljust(width)
                                     for m, _ in runs)
    lines = [header, sub, "-" * len(header)]
    for r in R_v:
        cells = []
        for method, dt in runs:
            row = next(x for x in rows if x["method"] == method and x["dt"] == dt and x["R_v"] == float(r))
            cell = (f"{row['status'][:10]:<10} {row['iterations']:>3} {row['final_cost']:>10.4g} "
                    f"{row['clamped_v']:>5} {row['no_saddle_knots']:>3}")
            if method == "continuous":
                cell += f" {row['max_abs_V_xx']:>6.3g}"
            cells.append(cell.ljust(width))
        lines.append(f"{r:8.4f} | " + " | ".join(cells))
    lines.append("it: iterations; clV: knot-iterations where Remark 2 clamped Theta_vv; nsK: knots of the "
                 "returned trajectory with Theta_vv not negative definite; |Vxx|: max_t |V_xx| along it "
                 "(inf: the value ODEs escape, no saddle point)")
    for method, dt in runs:
        ok = [x["R_v"] for x in rows if x["method"] == method and x["dt"] == dt and x["converged"]]
        lines.append(f"{method} dt={dt}: converged for R_v in "
                     f"{', '.join(f'{v:.4g}' for v in ok) if ok else 'none'}")
    return "\n".join(lines)


def plot(rows: list[dict], runs: tuple, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for k, (method, dt) in enumerate(runs):
        mine = [x for x in rows if x["method"] == method and x["dt"] == dt]
        for x in mine:
            marker, color = ("o", "tab:green") if x["converged"] else ("x", "tab:red")
            ax.scatter(x["R_v"], k, marker=marker, color=color)
    ax.set_xscale("log")
    ax.set_yticks(range(len(runs)), [f"{m} dt={dt}" for m, dt in runs])
    ax.set_xlabel("R_v")
    ax.set_title("converged (o) / not converged (x), pendulum, R_u = 0.01")
    for v in PAPER_VALUES:
        ax.axvline(v, color="grey", lw=0.5, ls=":")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
