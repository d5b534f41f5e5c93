"""PNG figures of a closed-loop `Flight`: paths against the target, tracking error, rotor speeds, solve latency."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torch_gtddp.flight.runner import Flight

MAX_RUNS = 12  # beyond this many runs a plot draws an evenly spaced subset


def _runs(R: int) -> range:
    return range(0, R, max(1, -(-R // MAX_RUNS)))


def plot_flight(flight: Flight, target: np.ndarray, out_dir: Path, title: str = "") -> list[Path]:
    """Write ``paths.png`` (top view and 3D against the target), ``tracking_error.png``,
    ``rotor_speeds.png`` and, for a controller that re-solves, ``latency.png`` into ``out_dir``.

    Args:
        target: (T, 3) the path's positions at the flight's samples.

    Returns the paths written.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    t, x = flight.t.numpy(), flight.x.numpy()
    runs = _runs(x.shape[0])
    paths = []

    fig = Figure(figsize=(12, 5))
    top = fig.add_subplot(1, 2, 1)
    space = fig.add_subplot(1, 2, 2, projection="3d")
    top.plot(target[:, 0], target[:, 1], "k--", lw=1.5, label="target")
    space.plot(target[:, 0], target[:, 1], target[:, 2], "k--", lw=1.5, label="target")
    for r in runs:
        label = f"run {r}" + (" (crashed)" if bool(flight.crashed[r]) else "")
        top.plot(x[r, :, 0], x[r, :, 1], lw=0.9, label=label)
        space.plot(x[r, :, 0], x[r, :, 1], x[r, :, 2], lw=0.9)
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.set_title("top view")
    top.legend(fontsize=7, loc="best")
    space.set_xlabel("x [m]")
    space.set_ylabel("y [m]")
    space.set_zlabel("z [m]")
    space.set_title("3D")
    fig.suptitle(title or flight.controller)
    paths.append(out_dir / "paths.png")
    fig.savefig(paths[-1], dpi=120)

    error = np.linalg.norm(x[..., :3] - target[None], axis=-1)
    fig = Figure(figsize=(8, 4))
    ax = fig.subplots()
    for r in runs:
        ax.plot(t, error[r], lw=0.8, alpha=0.6, label=f"run {r}")
    with warnings.catch_warnings():  # where every run has crashed the mean is NaN, not an error
        warnings.simplefilter("ignore", RuntimeWarning)
        ax.plot(t, np.nanmean(error, axis=0), "k", lw=2, label=f"mean over {x.shape[0]} runs")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error |p - p_target| [m]")
    ax.set_title(f"{flight.controller} in {flight.truth}")
    ax.legend(fontsize=7, ncol=2)
    paths.append(out_dir / "tracking_error.png")
    fig.savefig(paths[-1], dpi=120)

    command = flight.command.numpy()
    # Thrust and attitude commands (cmd_ctatt, 5 columns) leave the rotors to rotorpy's attitude
    # loop: their speeds are the measured ones.
    ctatt = command.shape[-1] == 5
    speeds = x[0, :, 12:16] if ctatt else command[0]
    fig = Figure(figsize=(8, 4))
    ax = fig.subplots()
    for i in range(speeds.shape[-1]):
        ax.plot(t if ctatt else t[:-1], speeds[:, i], lw=0.9, label=f"rotor {i + 1}, run 0")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("rotor speed [rad/s]" if ctatt else "rotor-speed command [rad/s]")
    ax.set_title("rotor speeds under thrust and attitude commands" if ctatt else
                 "rotor-speed commands (before the vehicle's limits)")
    ax.legend(fontsize=7)
    paths.append(out_dir / "rotor_speeds.png")
    fig.savefig(paths[-1], dpi=120)

    latency = flight.stats.get("latency_ms")
    if latency:
        fig = Figure(figsize=(7, 4))
        ax = fig.subplots()
        values = np.asarray(latency)
        ax.hist(values, bins=50, color="tab:blue")
        p50, p99 = np.percentile(values, [50, 99])
        ax.axvline(p50, color="k", ls="--", label=f"median {p50:.2f} ms")
        ax.axvline(p99, color="tab:red", ls="--", label=f"p99 {p99:.2f} ms")
        ax.set_xlabel(f"solve step for all {x.shape[0]} runs [ms]")
        ax.set_ylabel("steps")
        ax.set_title("MPC latency: shift, iterations and first control")
        ax.legend()
        paths.append(out_dir / "latency.png")
        fig.savefig(paths[-1], dpi=120)
    return paths
