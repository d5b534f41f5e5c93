"""Figures of one attack: the worst disturbance, the attacked and nominal flights, the progress."""

from __future__ import annotations

from pathlib import Path

import torch
from matplotlib.figure import Figure

from torch_gtddp.attack.disturbance import DisturbanceBox
from torch_gtddp.flight.runner import Flight


def _subplots(*grid, figsize, **layout):
    """A figure and its axes, without pyplot: the caller's matplotlib backend is left alone."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*grid, **layout)


def plot_disturbance(box: DisturbanceBox, z: list, rate: float, path: Path, axis_names: tuple[str, ...],
                     unit: str) -> None:
    """The worst disturbance per axis against time, with the box's edges."""
    series = box.series(torch.tensor([z], dtype=torch.float64))[0]
    t = torch.arange(box.samples + 1, dtype=torch.float64) / rate
    fig, axes = _subplots(box.axes, 1, figsize=(7, 1.8 * box.axes + 0.6), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        values = torch.cat([series[:, i], series[-1:, i]])
        ax.step(t, values, where="post", color="C3", label="worst case found")
        for edge in (box.center[i] - box.half_width[i], box.center[i] + box.half_width[i]):
            ax.axhline(edge, color="k", ls="--", lw=0.8)
        ax.axhline(box.center[i], color="0.6", lw=0.8, label="box centre")
        ax.set_ylabel(f"{axis_names[i]} [{unit}]" if unit else axis_names[i])
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_flights(nominal: Flight, attacked: Flight, path: Path, rows: tuple[int, ...], names: tuple[str, ...],
                 reference=None) -> None:
    """The tracked rows of the nominal and the attacked flight against time (and the reference)."""
    fig, axes = _subplots(len(rows), 1, figsize=(7, 1.8 * len(rows) + 0.6), sharex=True, squeeze=False)
    target = None if reference is None else torch.as_tensor(reference(nominal.t), dtype=torch.float64)
    for i, (row, ax) in enumerate(zip(rows, axes[:, 0])):
        if target is not None:
            ax.plot(nominal.t, target[:, i], color="0.5", ls=":", label="reference")
        ax.plot(nominal.t, nominal.x[0, :, row], color="C0", label="nominal (box centre)")
        ax.plot(attacked.t, attacked.x[0, :, row], color="C3", label="worst case")
        ax.set_ylabel(names[i])
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_progress(report: dict, path: Path) -> None:
    """Best cost so far per generation (cross-entropy), per step (gradient), and the random draws' worst."""
    fig, ax = _subplots(figsize=(6, 3.5))
    ce = report["cross_entropy"]
    ax.plot(range(1, len(ce["best"]) + 1), ce["best"], "o-", color="C3", label="cross-entropy (per generation)")
    if "gradient" in report:
        g = report["gradient"]["best"]
        ax.plot([i * len(ce["best"]) / max(len(g) - 1, 1) for i in range(len(g))], g, color="C2",
                label=f"gradient ({len(g) - 1} steps, rescaled)")
    if report.get("random", {}).get("worst_cost") is not None:
        ax.axhline(report["random"]["worst_cost"], color="C0", ls="--",
                   label=f"worst of {report['random']['draws']} random draws")
    if report.get("nominal_cost") is not None:
        ax.axhline(report["nominal_cost"], color="0.5", ls=":", label="nominal (box centre)")
    ax.set_xlabel("generation")
    ax.set_ylabel("cost")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
