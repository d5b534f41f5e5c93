"""rotorpy's winds built from our settings: constant, Dryden gusts, sinusoids, and a run's wind series.

Two facts about rotorpy's ``DrydenGust`` shape its use: its filter is driven by uniform noise
that is not scaled with dt, so ``sig_wind`` is not the standard deviation one gets
(`dryden_unit_std` computes the realised one per unit ``sig_wind`` from the filter's impulse
response); and its horizontal time constant is about 12 s at 2 m, so a gust is pre-run
(`DRYDEN_PRE_RUN`) before a flight, or it would start from zero. It draws from numpy's global
generator: `wind_series` seeds it per run and restores it, so a run's wind depends on its
seed only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

DRYDEN_PRE_RUN = 60.0  # s, five horizontal time constants
DRYDEN_ALTITUDE = 2.0  # m, sets the Dryden length scales
WIND_KINDS = ("none", "constant", "dryden", "sinusoid")


def dryden_unit_std(dt: float, altitude: float = DRYDEN_ALTITUDE) -> np.ndarray:
    """Stationary standard deviation (3,) [m/s] of rotorpy's Dryden gust per unit ``sig_wind`` at step dt.

    rotorpy's filter (rotorpy/wind/dryden_utils.py, ``GustModelBase.run``) is
    ``C1 y_k = C4 u_k + C5 u_k-1 + C6 u_k-2 - C2 y_k-1 - C3 y_k-2`` with u uniform on [-1, 1]
    (variance 1/3); the output variance is 1/3 times the sum of the squared impulse response.
    """
    from rotorpy.wind.dryden_utils import DrydenWind
    from scipy.signal import lfilter

    wind = DrydenWind(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, altitude)
    stds = []
    for gust in (wind.wx_gust, wind.wy_gust, wind.wz_gust):
        if dt > gust.dt:
            raise ValueError(f"rate: the Dryden filter needs a step <= {gust.dt} s, got {dt}")
        c1 = 1.0 + 2 * gust.delta / dt + 4 * gust.gamma / dt**2
        c2 = 2.0 - 8 * gust.gamma / dt**2
        c3 = 1.0 - 2 * gust.delta / dt + 4 * gust.gamma / dt**2
        b = np.array([gust.alpha + 2 * gust.beta / dt, 2 * gust.alpha, gust.alpha - 2 * gust.beta / dt]) / c1
        impulse = np.zeros(int(400.0 / dt))  # 400 s: far beyond the ~12 s time constant
        impulse[0] = 1.0
        response = lfilter(b, [1.0, c2 / c1, c3 / c1], impulse)
        stds.append(math.sqrt(np.sum(response**2) / 3.0))
    return np.array(stds)


def build_wind(wind: dict, dt: float):
    """The rotorpy wind object of a wind's settings (`Wind.settings`, ``simulate``'s draws); a
    Dryden gust comes pre-run. Uses numpy's global generator (as rotorpy's Dryden filter does):
    seed it first."""
    from rotorpy.wind.default_winds import ConstantWind, NoWind, SinusoidWind

    if wind["kind"] == "none":
        return NoWind()
    if wind["kind"] == "constant":
        return ConstantWind(*wind["wind"])
    if wind["kind"] == "sinusoid":
        return _MeanAndSinusoid(np.array(wind["wind"]), SinusoidWind(np.array(wind["amplitude"]),
                                                                      np.array(wind["frequency"]),
                                                                      np.zeros(3)))
    from rotorpy.wind.dryden_winds import DrydenGust

    sig_wind = np.array(wind["gust_std"]) / dryden_unit_std(dt, wind["altitude"])
    gust = DrydenGust(dt=dt, avg_wind=np.array(wind["avg_wind"]), sig_wind=sig_wind, altitude=wind["altitude"])
    for _ in range(round(wind["pre_run_s"] / dt)):
        gust.update(0.0, None)
    return gust


class _MeanAndSinusoid:
    """A mean wind plus rotorpy's ``SinusoidWind`` (which has no mean of its own)."""

    def __init__(self, mean: np.ndarray, sinusoid):
        self.mean, self.sinusoid = mean, sinusoid

    def update(self, t, position):
        return self.mean + self.sinusoid.update(t, position)


@dataclass(frozen=True)
class Wind:
    """A wind for flights in rotorpy (and for truths written in torch that take one).

    Attributes:
        kind: "none", "constant", "dryden" or "sinusoid".
        vector: the constant wind, or the mean of the gusts or of the sinusoid (3,) [m/s, world].
        intensity: the Dryden gusts' realised standard deviation per axis (3,) [m/s], or the
            sinusoid's amplitude per axis.
        frequency: the sinusoid's frequency per axis (3,) [Hz].
        altitude: sets the Dryden length scales [m].
        pre_run_s: the Dryden filter runs this long before the flight.
    """

    kind: str = "none"
    vector: tuple[float, float, float] = (0.0, 0.0, 0.0)
    intensity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    frequency: tuple[float, float, float] = (0.2, 0.2, 0.2)
    altitude: float = DRYDEN_ALTITUDE
    pre_run_s: float = DRYDEN_PRE_RUN

    def __post_init__(self) -> None:
        if self.kind not in WIND_KINDS:
            raise ValueError(f"kind: expected one of {WIND_KINDS}, got {self.kind!r}")
        for name in ("vector", "intensity", "frequency"):
            value = tuple(getattr(self, name))
            if len(value) != 3 or not all(isinstance(c, (int, float)) and math.isfinite(c) for c in value):
                raise ValueError(f"{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(float(c) for c in value))
        if any(c < 0 for c in self.intensity) or any(c < 0 for c in self.frequency):
            raise ValueError(f"intensity, frequency: expected values >= 0, got {self.intensity!r}, {self.frequency!r}")
        if not (math.isfinite(self.altitude) and self.altitude > 0):
            raise ValueError(f"altitude: expected a positive number, got {self.altitude!r}")
        if not (math.isfinite(self.pre_run_s) and self.pre_run_s >= 0):
            raise ValueError(f"pre_run_s: expected a number >= 0, got {self.pre_run_s!r}")

    @classmethod
    def constant(cls, vector: Sequence[float]) -> Wind:
        return cls(kind="constant", vector=tuple(vector))

    @classmethod
    def dryden(cls, mean: Sequence[float], intensity: Sequence[float], **kwargs) -> Wind:
        return cls(kind="dryden", vector=tuple(mean), intensity=tuple(intensity), **kwargs)

    @classmethod
    def sinusoid(cls, mean: Sequence[float], amplitude: Sequence[float], frequency: Sequence[float]) -> Wind:
        return cls(kind="sinusoid", vector=tuple(mean), intensity=tuple(amplitude), frequency=tuple(frequency))

    def settings(self) -> dict:
        """The dict `build_wind` reads (and ``simulate`` writes into its settings)."""
        if self.kind == "none":
            return {"kind": "none"}
        if self.kind == "constant":
            return {"kind": "constant", "wind": list(self.vector)}
        if self.kind == "sinusoid":
            return {"kind": "sinusoid", "wind": list(self.vector), "amplitude": list(self.intensity),
                    "frequency": list(self.frequency)}
        return {"kind": "dryden", "avg_wind": list(self.vector), "gust_std": list(self.intensity),
                "altitude": self.altitude, "pre_run_s": self.pre_run_s}


def wind_series(wind: Wind, times: np.ndarray, seeds: Sequence[int]) -> Tensor:
    """The wind (R, T, 3) [m/s, world] of one run per seed at ``times`` (T,), evenly spaced.

    rotorpy's winds depend on time only (the Dryden gust on its own filter state), so a run's
    wind is drawn before its flight; numpy's global generator is seeded with the run's seed
    for it and restored afterwards, so a run depends on its seed only, not on the runs beside it.
    """
    times = np.asarray(times, dtype=float)
    dt = float(times[1] - times[0]) if times.size > 1 else 0.01
    saved = np.random.get_state()
    series = np.zeros((len(seeds), times.size, 3))
    try:
        for r, seed in enumerate(seeds):
            np.random.seed(int(seed))
            profile = build_wind(wind.settings(), dt)
            for k, t in enumerate(times):
                series[r, k] = np.asarray(profile.update(float(t), np.zeros(3)), dtype=float)
    finally:
        np.random.set_state(saved)
    return torch.from_numpy(series)
