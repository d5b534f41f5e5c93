"""The wind side of an MPC flight: its wind estimate against the true wind, and the worst case a wind game planned for.

A flight of `torch_gtddp.mpc.MPCController` keeps, per run and control step, the estimate it
planned with (``stats["estimates"]``, the wind [m/s] for a wind estimate) and the maximiser's
first control (``stats["planned_v"]``, for the budgeted wind game the wind's deviation from
the estimate); the flight's ``exogenous`` input is the true wind at each sample, held over
the step that follows it, so the estimate used at step k is compared with the wind of step k.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torch_gtddp.flight.runner import Flight

AXES = ("x", "y", "z")
MAX_LAG_S = 2.0  # the longest estimate lag searched for


def _estimate_and_truth(flight: Flight) -> tuple[np.ndarray, np.ndarray]:
    """The estimates (R, K, 3) and the true wind at the same steps (R, K, 3)."""
    estimates = flight.stats.get("estimates")
    if estimates is None or estimates.shape[-1] != 3 or flight.exogenous.shape[-1] != 3:
        raise ValueError("flight: expected a flight of an MPC with a wind estimate (stats['estimates'] (R, K, 3)) "
                         "in a truth with a wind input")
    estimates = estimates.numpy()
    return estimates, flight.exogenous[:, : estimates.shape[1]].numpy()


def wind_estimate_error(flight: Flight, *, after: float = 1.0) -> dict:
    """The estimate's RMS error [m/s] (the norm over the three axes) after ``after`` seconds of
    flight, per run, with its mean; runs that crashed are left out."""
    estimates, truth = _estimate_and_truth(flight)
    rate = flight.stats.get("rate", 1.0 / float(flight.t[1] - flight.t[0]))
    start = min(int(round(after * rate)), estimates.shape[1] - 1)
    error = np.linalg.norm(estimates[:, start:] - truth[:, start:], axis=-1)
    with np.errstate(all="ignore"):
        per_run = np.sqrt(np.nanmean(error ** 2, axis=1))
    per_run[flight.crashed.numpy()] = np.nan
    finite = per_run[np.isfinite(per_run)]
    return {"after_s": after, "rms_m_s": [None if not math.isfinite(v) else float(v) for v in per_run],
            "rms_mean_m_s": float(finite.mean()) if finite.size else None}


def wind_estimate_lag(flight: Flight) -> dict:
    """The delay [s] at which the estimate best matches the true wind (least squares over shifts
    of whole steps up to `MAX_LAG_S`), per axis whose wind varies, pooled over the runs; a
    constant wind has no lag to measure (None)."""
    estimates, truth = _estimate_and_truth(flight)
    dt = float(flight.t[1] - flight.t[0])
    keep = ~flight.crashed.numpy()
    lags = {}
    for axis, name in enumerate(AXES):
        w, e = truth[keep, :, axis], estimates[keep, :, axis]
        if w.size == 0 or float(np.nanstd(w - np.nanmean(w, axis=1, keepdims=True))) < 1e-3:
            lags[name] = None
            continue
        shifts = range(0, min(int(MAX_LAG_S / dt), w.shape[1] - 2) + 1)
        misfit = [float(np.nanmean((e[:, s:] - w[:, : w.shape[1] - s]) ** 2)) for s in shifts]
        lags[name] = dt * int(np.argmin(misfit))
    return lags


def worst_case_wind(flight: Flight) -> np.ndarray:
    """The wind (R, K, 3) [m/s] a budgeted wind game planned for at each step: the estimate plus
    the maximiser's first control (its deviation from the estimate)."""
    estimates, _ = _estimate_and_truth(flight)
    planned = flight.stats.get("planned_v")
    if planned is None or planned.shape[-1] != 3:
        raise ValueError("flight: expected a wind game's flight (stats['planned_v'] (R, K, 3))")
    return estimates + planned.numpy()


def _deviation_on_box(flight: Flight, budget: float) -> tuple[np.ndarray, np.ndarray]:
    """The wind game's planned deviation's size (R, K) [m/s] and whether a component sits on the
    budget's box (R, K)."""
    deviation = flight.stats.get("planned_v")
    if deviation is None or deviation.shape[-1] != 3:
        raise ValueError("flight: expected a wind game's flight (stats['planned_v'] (R, K, 3))")
    deviation = deviation.numpy()
    on_box = (np.abs(deviation) >= budget * (1 - 1e-6)).any(-1) if budget > 0 else np.zeros(deviation.shape[:2], bool)
    return np.linalg.norm(deviation, axis=-1), on_box


def worst_case_per_run(flight: Flight, budget: float) -> tuple[np.ndarray, np.ndarray]:
    """Per run (R,): the largest planned deviation from the estimate [m/s] and the fraction of steps
    with a component on the budget's box."""
    size, on_box = _deviation_on_box(flight, budget)
    return size.max(axis=1), on_box.mean(axis=1)


def worst_case_summary(flight: Flight, budget: float) -> dict:
    """Size and direction of the wind game's worst case relative to the estimate, over the runs that
    did not crash: the largest and mean |deviation| [m/s], the fraction of steps with a component
    on the budget's box, and the mean direction of the deviation."""
    keep = ~flight.crashed.numpy()
    size, on_box = (a[keep] for a in _deviation_on_box(flight, budget))
    deviation = flight.stats["planned_v"].numpy()[keep]
    mean = deviation.reshape(-1, 3).mean(0) if deviation.size else np.zeros(3)
    norm = float(np.linalg.norm(mean))
    return {"budget_m_s": budget, "max_m_s": float(size.max()) if size.size else None,
            "mean_m_s": float(size.mean()) if size.size else None,
            "on_box_fraction": float(on_box.mean()) if on_box.size else None,
            "mean_direction": (mean / norm).tolist() if norm > 0 else None}


def plot_wind_estimate(flight: Flight, out_dir: Path, title: str = "") -> Path:
    """``wind_estimate.png``: the estimate against the true wind over time, per axis (run 0 and
    the mean over the runs of its error)."""
    estimates, truth = _estimate_and_truth(flight)
    t = flight.t.numpy()[: estimates.shape[1]]
    fig = Figure(figsize=(9, 7), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    for axis, name in enumerate(AXES):
        axes[axis].plot(t, truth[0, :, axis], "k", lw=1.2, label="true wind, run 0")
        axes[axis].plot(t, estimates[0, :, axis], "tab:orange", lw=1.0, label="estimate, run 0")
        axes[axis].set_ylabel(f"w_{name} [m/s]")
    axes[0].legend(fontsize=8, loc="best")
    with np.errstate(all="ignore"):
        error = np.nanmean(np.linalg.norm(estimates - truth, axis=-1), axis=0)
    axes[3].semilogy(t, np.maximum(error, 1e-6), "tab:red", lw=1.0, label=f"mean over {estimates.shape[0]} runs")
    axes[3].set_ylabel("|estimate - wind| [m/s]")
    axes[3].set_xlabel("t [s]")
    axes[3].legend(fontsize=8)
    fig.suptitle(title or f"wind estimate of {flight.controller}")
    path = out_dir / "wind_estimate.png"
    fig.savefig(path, dpi=120)
    return path


def plot_worst_case_wind(flight: Flight, budget: float, out_dir: Path, title: str = "") -> Path:
    """``worst_wind.png``: the wind game's worst case along the flight (run 0): its deviation from
    the estimate per axis against the budget, and the worst wind's size against the true wind's."""
    worst = worst_case_wind(flight)
    deviation = flight.stats["planned_v"].numpy()
    t = flight.t.numpy()[: worst.shape[1]]
    fig = Figure(figsize=(9, 6), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True)
    for axis, name in enumerate(AXES):
        top.plot(t, deviation[0, :, axis], lw=1.0, label=f"v_{name}")
    for sign in (-1, 1):
        top.axhline(sign * budget, color="k", ls="--", lw=0.8)
    top.set_ylabel("worst case - estimate [m/s]")
    top.legend(fontsize=8, ncol=3, title=f"budget +-{budget:g} m/s per axis", title_fontsize=8)
    bottom.plot(t, np.linalg.norm(worst[0], axis=-1), "tab:red", lw=1.0, label="|worst-case wind|")
    bottom.plot(t, np.linalg.norm(flight.exogenous[0, : worst.shape[1]].numpy(), axis=-1), "k", lw=1.0,
                label="|true wind|")
    bottom.set_ylabel("wind speed [m/s]")
    bottom.set_xlabel("t [s]")
    bottom.legend(fontsize=8)
    fig.suptitle(title or f"worst-case wind of {flight.controller}, run 0")
    path = out_dir / "worst_wind.png"
    fig.savefig(path, dpi=120)
    return path
