"""Figures of the robustness experiments (matplotlib's object API: no backend is switched)."""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure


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
    """``rmse.png``: each path's position RMSE per case, DDP beside GT-DDP, with 95 % CIs."""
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
    return [_save(fig, out_dir / "rmse.png")]


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=120)
    return path
