"""PNG figures of a `SolveResult`: states, both players' controls, and cost per iteration."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

# Figures are built with the object API, not pyplot: importing this module leaves the
# user's matplotlib backend (a notebook's, say) as it is.
from matplotlib.figure import Figure

from torch_gtddp.core.result import SolveResult

MAX_LINES = 16  # beyond this many members a plot shows an evenly spaced subset


def _members(batch: int) -> range:
    return range(0, batch, max(1, -(-batch // MAX_LINES)))


def plot_result(result: SolveResult, out_dir: Path, state_names: Sequence[str], prefix: str = "",
                target=None, control_names: Sequence[str] | None = None) -> list[Path]:
    """Write ``states.png``, ``controls.png`` and ``cost.png`` into ``out_dir``.

    Args:
        target: the target states (N+1, n) at the knots (a tracking problem's reference, or a
            goal), drawn dashed; None: none.
        control_names: labels of the control components (u and v share them); None: u[i], v[i].

    Returns the paths written.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    t = result.times.cpu().numpy()
    x, u, v = (a.detach().cpu().numpy() for a in (result.x, result.u, result.v))
    members = _members(x.shape[0])
    paths = []

    n = x.shape[-1]
    cols = 2 if n <= 4 else 4
    rows = -(-n // cols)
    # A constrained layout keeps room for the members' legend above the axes ("outside"):
    # drawn inside the figure's top strip it would cover the subplots' titles.
    fig = Figure(figsize=(4 * cols, 2.6 * rows + 0.4), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= n:
            ax.axis("off")
            continue
        for b in members:
            ax.plot(t, x[b, :, i], lw=1, label=f"member {b}")
        if target is not None:
            ax.plot(t, target[:, i], "k--", lw=1, label="target")
        ax.set_title(state_names[i] if i < len(state_names) else f"x[{i}]")
        ax.set_xlabel("t [s]")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", fontsize=7, ncol=min(len(labels), 6))
    paths.append(_save(fig, out_dir / f"{prefix}states.png"))

    players = [("u (minimiser)", u)] + ([("v (maximiser)", v)] if v.shape[-1] else [])
    fig = Figure(figsize=(5 * len(players), 3.2))
    axes = fig.subplots(1, len(players), squeeze=False)
    styles = ("-", "--", ":", "-.")
    for ax, (name, c) in zip(axes.flat, players):
        tc = t[: c.shape[1]]
        letter = name[0]
        for k, b in enumerate(members):
            for j in range(c.shape[-1]):
                component = control_names[j] if control_names is not None and j < len(control_names) \
                    else f"{letter}[{j}]"
                ax.plot(tc, c[b, :, j], lw=1, ls=styles[j % len(styles)], color=f"C{k % 10}",
                        drawstyle="steps-post" if c.shape[1] < len(t) else "default",
                        label=f"{component}, member {b}" if len(members) > 1 else component)
        ax.set_title(name)
        ax.set_xlabel("t [s]")
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    paths.append(_save(fig, out_dir / f"{prefix}controls.png"))

    history = result.cost_history.detach().cpu().numpy()
    fig = Figure(figsize=(5, 3.2))
    ax = fig.subplots()
    for b in members:
        ax.plot(range(history.shape[1]), history[b], marker="o", ms=3, lw=1, label=f"member {b}")
    ax.legend(fontsize=7)
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost J")
    ax.set_title(f"cost per iteration ({result.method})")
    fig.tight_layout()
    paths.append(_save(fig, out_dir / f"{prefix}cost.png"))
    return paths


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=120)
    return path
