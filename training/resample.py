"""Signals logged at their own rates, put onto one even clock.

Real logs record each signal when it is published (PX4: each topic at its own 10-250 Hz),
with gaps, NaN rows (PX4 writes NaN motor commands while disarmed) and jitter. Training
needs one clock. Three rules, by what a signal is:

* states (position, velocity, body rates, wind): linear interpolation between the
  neighbouring samples;
* attitude: the same on quaternions whose signs are first made continuous (q and -q are one
  attitude), renormalised (nlerp; at the 4-10 ms steps of a log it differs from slerp by far
  less than the logged precision);
* commands, which a controller holds until it publishes the next one: the mean of that
  held signal over the clock's sample interval [t_k - dt/2, t_k + dt/2). A command logged at
  a higher rate than the clock is averaged rather than aliased.

Rows that are not finite are dropped first. A clock time whose neighbouring kept samples
lie more than ``max_gap`` apart cannot be bridged: a `ValueError` names the source, the
signal, the row where the gap starts, its time and its length (a NaN span, or no sample).
"""

from __future__ import annotations

import math

import numpy as np


def check_increasing(t: np.ndarray, source: str, what: str) -> None:
    """Raise ValueError naming ``source``, ``what`` and the row unless ``t`` (N,) strictly increases."""
    if t.ndim != 1:
        raise ValueError(f"{source}: {what}: expected one time per row, got shape {t.shape}")
    finite = np.isfinite(t)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{source}: {what}: row {row}: time is not finite ({t[row]})")
    steps = np.diff(t)
    if (steps <= 0).any():
        row = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise ValueError(
            f"{source}: {what}: row {row}: time does not increase (t = {float(t[row - 1])!r} then {float(t[row])!r})"
        )


def even_clock(start: float, stop: float, rate: float) -> np.ndarray:
    """(M,) times start, start + 1/rate, ... <= stop; M >= 2 or ValueError."""
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate: expected a positive number of samples per second, got {rate!r}")
    count = int(math.floor((stop - start) * rate + 1e-9)) + 1
    if count < 2:
        raise ValueError(f"rate: {rate!r} Hz leaves fewer than 2 samples in [{start!r}, {stop!r}] s")
    return start + np.arange(count) / rate


def _kept(t: np.ndarray, values: np.ndarray, source: str, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finite rows: (t_kept (K,), values_kept (K, d), their row numbers (K,))."""
    values = values.reshape(t.shape[0], -1)
    finite = np.isfinite(values).all(axis=1)
    rows = np.flatnonzero(finite)
    if rows.size < 2:
        raise ValueError(f"{source}: {what}: fewer than 2 finite samples")
    return t[rows], values[rows], rows


def _check_bridgeable(
    t: np.ndarray, rows: np.ndarray, t_all: np.ndarray, clock: np.ndarray, max_gap: float, source: str, what: str
) -> np.ndarray:
    """Index i (M,) of the kept sample at or before each clock time, after checking the gaps."""
    if clock[0] < t[0] - 1e-9 or clock[-1] > t[-1] + 1e-9:
        raise ValueError(
            f"{source}: {what}: finite samples cover [{float(t[0])!r}, {float(t[-1])!r}] s, the clock needs "
            f"[{float(clock[0])!r}, {float(clock[-1])!r}] s"
        )
    index = np.clip(np.searchsorted(t, clock, side="right") - 1, 0, t.shape[0] - 2)
    gaps = t[index + 1] - t[index]
    bad = gaps > max_gap
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        i = int(index[k])
        first, next_kept = int(rows[i]) + 1, int(rows[i + 1])
        if next_kept > first:  # dropped rows in between: a NaN span
            raise ValueError(
                f"{source}: {what}: row {first}: not finite from t = {float(t_all[first])!r} s for "
                f"{float(gaps[k]):.4g} s, longer than the {max_gap:g} s the resampling bridges"
            )
        raise ValueError(
            f"{source}: {what}: row {first}: no sample between t = {float(t[i])!r} and {float(t[i + 1])!r} s, "
            f"a gap of {float(gaps[k]):.4g} s, longer than the {max_gap:g} s the resampling bridges"
        )
    return index


def interpolate_linear(
    t: np.ndarray, values: np.ndarray, clock: np.ndarray, *, max_gap: float, source: str, what: str
) -> np.ndarray:
    """A state signal on the clock by linear interpolation.

    Args:
        t: (N,) strictly increasing sample times [s]; values: (N,) or (N, d).
        clock: (M,) times inside the finite samples' span.
        max_gap: largest spacing of kept samples bridged [s].
        source, what: quoted in messages (the file, the topic and field or column).

    Returns:
        (M, d) values (d = 1 for one-dimensional input).
    """
    tk, vk, rows = _kept(t, values, source, what)
    index = _check_bridgeable(tk, rows, t, clock, max_gap, source, what)
    weight = ((clock - tk[index]) / (tk[index + 1] - tk[index]))[:, None]
    return vk[index] * (1.0 - weight) + vk[index + 1] * weight


def interpolate_quaternion(
    t: np.ndarray, quat: np.ndarray, clock: np.ndarray, *, max_gap: float, source: str, what: str
) -> np.ndarray:
    """Quaternions (N, 4), any component order, on the clock: sign-continuous nlerp, unit norm. (M, 4)."""
    tk, qk, rows = _kept(t, quat, source, what)
    qk = qk / np.linalg.norm(qk, axis=1, keepdims=True)
    # Flip each quaternion onto its predecessor's hemisphere: q and -q are the same attitude.
    signs = np.sign(np.einsum("ij,ij->i", qk[1:], qk[:-1]))
    signs[signs == 0] = 1.0
    qk = qk * np.concatenate(([1.0], np.cumprod(signs)))[:, None]
    index = _check_bridgeable(tk, rows, t, clock, max_gap, source, what)
    weight = ((clock - tk[index]) / (tk[index + 1] - tk[index]))[:, None]
    blended = qk[index] * (1.0 - weight) + qk[index + 1] * weight
    return blended / np.linalg.norm(blended, axis=1, keepdims=True)


def average_held(
    t: np.ndarray, values: np.ndarray, clock: np.ndarray, *, max_gap: float, source: str, what: str
) -> np.ndarray:
    """A held (zero-order-hold) command on the clock: its mean over [c_k - dt/2, c_k + dt/2).

    Each kept sample holds from its time to the next kept sample's. The first interval is cut
    to start at the first sample and the last to end at the last sample where the clock's
    half-steps reach beyond them.

    Args:
        t: (N,) strictly increasing publication times [s]; values: (N,) or (N, d).
        clock: (M,) even times, M >= 2.
        max_gap, source, what: as `interpolate_linear`.

    Returns:
        (M, d) mean values.
    """
    tk, vk, rows = _kept(t, values, source, what)
    _check_bridgeable(tk, rows, t, clock, max_gap, source, what)
    half = 0.5 * (clock[1] - clock[0])
    low = np.clip(clock - half, tk[0], tk[-1])
    high = np.clip(clock + half, tk[0], tk[-1])
    # F(s): the integral of the held signal from tk[0] to s, exact for a step function.
    areas = np.concatenate((np.zeros((1, vk.shape[1])), np.cumsum(vk[:-1] * np.diff(tk)[:, None], axis=0)))

    def integral(s: np.ndarray) -> np.ndarray:
        i = np.clip(np.searchsorted(tk, s, side="right") - 1, 0, tk.shape[0] - 1)
        return areas[i] + vk[i] * (s - tk[i])[:, None]

    width = (high - low)[:, None]
    mean = (integral(high) - integral(low)) / np.where(width > 0, width, 1.0)
    # A zero-width interval (a clock time at the very end) takes the sample there.
    at = vk[np.clip(np.searchsorted(tk, clock, side="right") - 1, 0, tk.shape[0] - 1)]
    return np.where(width > 0, mean, at)


# ------------------------------------------------------------------ whole flights
# The command keys, held by the controller between publications; every other key is a state.
HELD_KEYS = ("rotor_speeds_cmd", "motor_cmd", "motor_pwm", "thrust_cmd", "torque_cmd", "hover_thrust")
# Two flights whose mean steps agree to this relative difference share one clock: over a
# 10-minute flight at 50 Hz it is 0.6 ms of drift, below any log's time-stamp resolution.
CLOCK_TOLERANCE = 1e-6
# A row step within this share of one median step of a whole number of median steps is clock
# jitter (and, over several steps, dropped rows); a mapped CSV with such rows is resampled onto
# its mean rate without being asked.
JITTER_TOLERANCE = 0.25
# A clock within this relative difference of a whole number of hertz is taken at that whole
# number, so that horizons of tenths of a second are whole numbers of its steps.
ROUND_RATE_TOLERANCE = 1e-3


def round_rate(rate: float) -> float:
    """``rate`` [Hz], or the whole number of hertz within `ROUND_RATE_TOLERANCE` of it."""
    whole = float(round(rate))
    return whole if whole > 0 and abs(rate - whole) <= ROUND_RATE_TOLERANCE * rate else float(rate)


def resample_arrays(
    t: np.ndarray, arrays: dict[str, np.ndarray], clock: np.ndarray, *, max_gap: float, source: str,
    labels: dict[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """Every log key of ``arrays`` (shapes (N,) or (N, d)) on ``clock``, by the rules of the module docstring.

    Returns:
        key -> (M,) or (M, d) values, one-dimensional keys kept one-dimensional; "t" is ``clock``.
    """
    out = {"t": clock}
    for key, values in arrays.items():
        if key == "t":
            continue
        common = dict(max_gap=max_gap, source=source, what=labels.get(key, f"'{key}'") if labels else f"'{key}'")
        if key == "quat":
            moved = interpolate_quaternion(t, values, clock, **common)
        elif key in HELD_KEYS:
            moved = average_held(t, values, clock, **common)
        else:
            moved = interpolate_linear(t, values, clock, **common)
        out[key] = moved[:, 0] if values.ndim == 1 else moved
    return out


def uneven_rows_rate(t: np.ndarray, dt_tolerance: float, max_gap: float) -> tuple[float | None, int, float]:
    """Whether rows logged at one nominal rate with jitter and dropped rows can be put on its clock.

    Args:
        t: (N,) strictly increasing row times [s].
        dt_tolerance: relative spread of the step taken as even (`training.logs.check_log_arrays`).
        max_gap: the longest step bridged [s].

    Returns:
        (rate, dropped, jitter): None for rate where the rows are even already or are not one
        jittered clock (then the checks refuse them, naming the flag that resamples them);
        otherwise the mean rate [Hz] of the nominal steps (`round_rate`), how many rows were dropped, and the
        largest distance of a step from its whole number of median steps, in median steps.
    """
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not (np.abs(steps - dt) > dt_tolerance * dt).any():
        return None, 0, 0.0
    multiples = np.round(steps / dt)
    jitter = np.abs(steps - multiples * dt) / dt
    if (multiples < 1).any() or (jitter > JITTER_TOLERANCE).any() or (steps > max(max_gap, 1.5 * dt)).any():
        return None, 0, float(jitter.max())
    return round_rate(float(multiples.sum() / (t[-1] - t[0]))), int((multiples - 1).sum()), float(jitter.max())


def resample_log(log, rate: float, *, max_gap: float, note: str):
    """A `training.logs.FlightLog` on an even clock at ``rate`` [Hz] from its first sample, ``note`` added
    to its provenance; checked again as any log is."""
    from torch_gtddp.training.logs import log_from_arrays

    arrays = log.arrays()
    clock = even_clock(float(log.t[0]), float(log.t[-1]), rate)
    moved = resample_arrays(arrays["t"], arrays, clock, max_gap=max_gap, source=log.source)
    return log_from_arrays(moved, log.source, provenance=(*log.provenance, note))


def on_common_clock(logs: list, rate: float | None = None, *, max_gap: float = 0.2) -> tuple[list, str]:
    """The flights on one clock, and a note saying what was resampled (empty when nothing was).

    Each flight is taken at its mean rate (`FlightLog.dt`); flights whose rate differs from
    the common one by more than `CLOCK_TOLERANCE` are resampled onto it. The common rate is
    ``rate`` where given (a trained model's clock), else the lowest of the flights' rates (so
    that no flight is interpolated onto samples finer than it logged), taken at the whole
    number of hertz within `ROUND_RATE_TOLERANCE` of it where there is one.

    Args:
        logs: `training.logs.FlightLog` flights.
        rate: the clock [Hz], or None.
        max_gap: as `resample_log`.
    """
    rates = [1.0 / log.dt for log in logs]
    target = float(rate) if rate is not None else round_rate(min(rates))
    moved = [not math.isclose(r, target, rel_tol=CLOCK_TOLERANCE) for r in rates]
    if not any(moved):
        return list(logs), ""
    note = f"resampled from its mean rate {{:.6g}} Hz onto the flights' common clock, {target:.6g} Hz"
    out = [resample_log(log, target, max_gap=max_gap, note=note.format(r)) if m else log
           for log, r, m in zip(logs, rates, moved)]  # fmt: skip
    summary = (f"clock: the flights' mean rates span {min(rates):.6g}-{max(rates):.6g} Hz; {sum(moved)} of "
               f"{len(logs)} resampled onto one {target:.6g} Hz clock (states interpolated, commands averaged)")
    return out, summary
