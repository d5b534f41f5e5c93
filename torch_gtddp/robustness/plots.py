"""Figures of the robustness experiments (matplotlib's object API: no backend is switched)."""

from __future__ import annotations

from pathlib import Path

import torch
from matplotlib.figure import Figure

from torch_gtddp.models.figure8 import PATHS


def plot_pendulum_report(report: dict, out_dir: Path) -> list[Path]:
    """``noise.png``: final-state error and realised cost against the noise intensity, with
    95 % CIs; ``bias.png``: the same for each constant bias. Returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    settings, table = report["settings"], report["table"]
    policies = list(report["policies"])
    metrics = (("final_error", "final-state error |x(t_f)|"), ("cost", "realised cost"))
    paths = []

    sigmas = [0.0] + list(settings["noise_std"])
    labels = ["none"] + [f"noise {s:g}" for s in settings["noise_std"]]
    fig = Figure(figsize=(11, 4))
    for ax, (metric, title) in zip(fig.subplots(1, 2), metrics):
        for name in policies:
            cells = [table[label][name][metric] for label in labels]
            means = [c["mean"] for c in cells]
            half = [[c["mean"] - c["ci_low"] for c in cells], [c["ci_high"] - c["mean"] for c in cells]]
            ax.errorbar(sigmas, means, yerr=half, marker="o", ms=3, capsize=3, label=name,
                        ls="--" if name == "DDP" else "-")
        ax.set_xlabel("torque noise sigma [N m] per knot")
        ax.set_title(f"{title}, mean and 95 % CI")
    fig.axes[0].legend(fontsize=7)
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "noise.png"))

    biases = [f"bias {b:+g}" for b in settings["biases"]]
    fig = Figure(figsize=(11, 4))
    width = 0.8 / len(policies)
    for ax, (metric, title) in zip(fig.subplots(1, 2), metrics):
        for i, name in enumerate(policies):
            values = [table[label][name][metric]["mean"] for label in biases]
            ax.bar([j + i * width for j in range(len(biases))], values, width, label=name)
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(biases))], biases)
        ax.set_title(f"{title} under a constant torque bias")
    fig.axes[0].legend(fontsize=7)
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "bias.png"))
    return paths


def plot_quadrotor_report(report: dict, out_dir: Path) -> list[Path]:
    """``rmse.png``: each path's position RMSE per case, DDP beside GT-DDP, with 95 % CIs;
    ``paths.png`` (flown paths against the target) and ``rv_sweep.png`` (when swept)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    table = report["table"]
    fig = Figure(figsize=(6 * len(table), 4))
    axes = fig.subplots(1, len(table), squeeze=False)[0]
    for ax, (path, cases) in zip(axes, table.items()):
        names = list(cases)
        for i, policy in enumerate(("DDP", "GT-DDP")):
            cells = [cases[c][policy]["rmse"] for c in names]
            means = [float("nan") if c is None else c["mean"] for c in cells]
            half = [[0 if c is None else c["mean"] - c["ci_low"] for c in cells],
                    [0 if c is None else c["ci_high"] - c["mean"] for c in cells]]
            ax.bar([j + 0.4 * i for j in range(len(names))], means, 0.4, yerr=half, capsize=3, label=policy)
        ax.set_xticks([j + 0.2 for j in range(len(names))], names, fontsize=8)
        ax.set_ylabel("position RMSE [m]")
        ax.set_title(f"{path}: mean and 95 % CI")
    axes[0].legend()
    fig.tight_layout()
    written = [_save(fig, out_dir / "rmse.png"), _plot_flown(report, out_dir / "paths.png")]
    if report.get("rv_sweep"):
        written.append(_plot_rv_sweep(report["rv_sweep"], out_dir / "rv_sweep.png"))
    return written


def _plot_flown(report: dict, path_png: Path) -> Path:
    """``paths.png``: run 0 of each case flown by DDP and GT-DDP against the target path (the
    paper's Figs. 9-10), one row per path, one column per case, seen from above."""
    flown = report["flown"]
    cases = list(next(iter(flown.values())))
    fig = Figure(figsize=(3.6 * len(cases), 3.4 * len(flown)))
    axes = fig.subplots(len(flown), len(cases), squeeze=False)
    for row, (name, by_case) in zip(axes, flown.items()):
        times = torch.linspace(0.0, PATHS[name].period, 400, dtype=torch.float64)
        target = PATHS[name].position(times).numpy()
        for ax, case in zip(row, cases):
            ax.plot(target[:, 0], target[:, 1], "k--", lw=1, label="target")
            for policy, style in (("DDP", "C0"), ("GT-DDP", "C1")):
                xy = by_case[case][policy]
                ax.plot([p[0] for p in xy], [p[1] for p in xy], style, lw=1, label=policy)
            ax.set_title(f"{name}: {case}", fontsize=8)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x [m]", fontsize=7)
            ax.set_ylabel("y [m]", fontsize=7)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    return _save(fig, path_png)


def _plot_rv_sweep(sweep: dict, path_png: Path) -> Path:
    """``rv_sweep.png``: GT-DDP's position RMSE against R_v, with DDP (R_v -> infinity) as a line."""
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    points = [p for p in sweep["points"] if p.get("rmse")]
    weights = [p["R_v"] for p in points]
    means = [p["rmse"]["mean"] for p in points]
    half = [[p["rmse"]["mean"] - p["rmse"]["ci_low"] for p in points],
            [p["rmse"]["ci_high"] - p["rmse"]["mean"] for p in points]]
    ax.errorbar(weights, means, yerr=half, marker="o", capsize=3, label="GT-DDP")
    for p in points:
        if p["solve"]["status"] != "converged":
            ax.annotate(p["solve"]["status"], (p["R_v"], p["rmse"]["mean"]), fontsize=6)
    ddp = sweep["DDP"]["rmse"]
    ax.axhline(ddp["mean"], color="k", ls="--", lw=1, label="DDP (R_v -> infinity)")
    ax.axhspan(ddp["ci_low"], ddp["ci_high"], color="k", alpha=0.1)
    ax.set_xscale("log")
    ax.set_xlabel("R_v / R_u")
    ax.set_ylabel("position RMSE [m]")
    ax.set_title(f"{sweep['path']}, {sweep['case']}: mean and 95 % CI")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path_png)


def plot_rmse_by_case(table: dict, rows: list[str], path_png: Path) -> Path:
    """Grouped bars, one panel a path: each row's position RMSE per case, mean and 95 % CI, log
    scale. ``table[path][case]["rows"][row]["rmse"]`` is ``{"mean", "ci_low", "ci_high"}`` (or
    None, or the row absent: not drawn)."""
    paths = list(table)
    fig = Figure(figsize=(15, 4.8 * len(paths)), layout="constrained")
    axes = fig.subplots(len(paths), 1, squeeze=False)
    width = 0.8 / max(len(rows), 1)
    for ax, path in zip(axes[:, 0], paths):
        cases = list(table[path])
        for i, row in enumerate(rows):
            xs, means, errors = [], [], [[], []]
            for j, case in enumerate(cases):
                entry = table[path][case]["rows"].get(row)
                if entry is None or entry["rmse"] is None:
                    continue
                r = entry["rmse"]
                xs.append(j + (i - len(rows) / 2 + 0.5) * width)
                means.append(r["mean"])
                errors[0].append(r["mean"] - r["ci_low"])
                errors[1].append(r["ci_high"] - r["mean"])
            ax.bar(xs, means, width, yerr=errors, capsize=2, label=row)
        ax.set_xticks(range(len(cases)), cases, fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel("position RMSE [m]")
        ax.set_title(f"{path}: mean and 95 % CI over the runs")
        ax.legend(fontsize=7, ncol=4)
    return _save(fig, path_png)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=120)
    return path
