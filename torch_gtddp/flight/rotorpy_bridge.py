"""What connects us to rotorpy: its vehicle parameters, its winds, and its quaternions against our Euler angles.

The closed-loop runner, ``simulate`` and training all read rotorpy through this module, so
that a wind, a vehicle or an attitude means the same in each. rotorpy itself is imported
only where a function needs it (it is the optional ``sim`` extra).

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
from importlib import metadata
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from torch_gtddp.models.vehicles import vehicle_params

DRYDEN_PRE_RUN = 60.0  # s, five horizontal time constants
DRYDEN_ALTITUDE = 2.0  # m, sets the Dryden length scales
WIND_KINDS = ("none", "constant", "dryden", "sinusoid")


# ----------------------------------------------------------------------------- rotorpy
def rotorpy_modules():
    """rotorpy's Multirotor, SE3Control and hummingbird parameters, imported lazily (an optional dependency)."""
    try:
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.vehicles.hummingbird_params import quad_params
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError as error:
        raise ImportError(
            f"flying in rotorpy needs it: pip install 'torch-gtddp[sim]' (or pip install rotorpy) ({error})"
        ) from error
    return Multirotor, SE3Control, quad_params


def rotorpy_version() -> str:
    try:
        return metadata.version("rotorpy")
    except metadata.PackageNotFoundError:
        return "unknown"


def rotorpy_quad_params(vehicle: str, mass_scale: float = 1.0) -> dict:
    """rotorpy's parameter dict for one of our vehicles (``mass_scale``: an unmodelled payload
    rigidly at the centre of mass, 1.21 for +21 %; the rotors are the vehicle's own).

    Starts from rotorpy's hummingbird dict (for the keys we do not model, such as its
    controller gains) and writes our preset's physical numbers over it; for
    ``rotorpy-hummingbird`` the result equals rotorpy's own dict (tests/test_vehicles.py).
    """
    if not (isinstance(mass_scale, (int, float)) and math.isfinite(mass_scale) and mass_scale > 0):
        raise ValueError(f"mass_scale: expected a finite number > 0, got {mass_scale!r}")
    _, _, base = rotorpy_modules()
    p = vehicle_params(vehicle)
    params = dict(base)
    params.update(
        mass=p.mass * mass_scale,
        Ixx=p.inertia_xx,
        Iyy=p.inertia_yy,
        Izz=p.inertia_zz,
        Ixy=0.0,
        Iyz=0.0,
        Ixz=0.0,
        num_rotors=4,
        rotor_pos={f"r{i + 1}": np.array([x, y, 0.0]) for i, (x, y) in enumerate(p.rotor_positions)},
        rotor_directions=np.array(p.rotor_directions),
        c_Dx=p.parasitic_drag[0],
        c_Dy=p.parasitic_drag[1],
        c_Dz=p.parasitic_drag[2],
        k_eta=p.thrust_coefficient,
        k_m=p.moment_coefficient,
        k_d=p.rotor_drag_coefficient,
        k_z=p.induced_inflow_coefficient,
        k_h=p.translational_lift_coefficient,
        k_flap=p.flapping_coefficient,
        tau_m=1.0 / p.motor_gain,
        rotor_speed_min=p.rotor_speed_min,
        rotor_speed_max=p.rotor_speed_max,
        motor_noise_std=0.0,
    )
    return params


# ---------------------------------------------------------------------------- attitude
def _check_last_dim(name: str, tensor: Tensor, size: int) -> None:
    if tensor.shape[-1:] != (size,):
        raise ValueError(f"{name}: expected shape (..., {size}), got {tuple(tensor.shape)}")


def euler_zxy_from_quaternion(quat: Tensor) -> Tensor:
    """Z-X-Y Euler angles of a body-to-world quaternion.

    Matches `torch_gtddp.models.quadrotor.rotation_matrix`: ``R = Rz(psi) Rx(phi) Ry(theta)``,
    whose entries give ``R[2,1] = sin(phi)``, ``R[2,0] = -cos(phi) sin(theta)``,
    ``R[2,2] = cos(phi) cos(theta)``, ``R[0,1] = -cos(phi) sin(psi)``, ``R[1,1] = cos(phi) cos(psi)``.

    Args:
        quat: (..., 4) quaternion (x, y, z, w), any sign; normalised here.

    Returns:
        (..., 3) angles (phi, theta, psi) [rad]: phi in [-pi/2, pi/2], theta and psi in (-pi, pi].
    """
    _check_last_dim("quat", quat, 4)
    q = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    r21 = 2.0 * (y * z + w * x)
    r20 = 2.0 * (x * z - w * y)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    r01 = 2.0 * (x * y - w * z)
    r11 = 1.0 - 2.0 * (x * x + z * z)
    # atan2 rather than asin for phi: accurate near +-90 deg, where asin loses digits.
    phi = torch.atan2(r21, torch.sqrt(r20 * r20 + r22 * r22))
    theta = torch.atan2(-r20, r22)
    psi = torch.atan2(-r01, r11)
    return torch.stack((phi, theta, psi), dim=-1)


def quaternion_from_euler_zxy(euler: Tensor) -> Tensor:
    """Body-to-world quaternion (x, y, z, w) of Z-X-Y Euler angles, ``q = q_z(psi) q_x(phi) q_y(theta)``.

    Args:
        euler: (..., 3) angles (phi, theta, psi) [rad].

    Returns:
        (..., 4) unit quaternion, scalar last; the sign is the product's (w may be negative).
    """
    _check_last_dim("euler", euler, 3)
    half = 0.5 * euler
    c, s = torch.cos(half), torch.sin(half)
    zero = torch.zeros_like(half[..., 0])
    q_x = torch.stack((s[..., 0], zero, zero, c[..., 0]), dim=-1)
    q_y = torch.stack((zero, s[..., 1], zero, c[..., 1]), dim=-1)
    q_z = torch.stack((zero, zero, s[..., 2], c[..., 2]), dim=-1)
    return quaternion_product(quaternion_product(q_z, q_x), q_y)


def quaternion_product(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a b`` of scalar-last quaternions (rotation b first, then a). (..., 4)."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    vector = aw * bv + bw * av + torch.linalg.cross(av, bv, dim=-1)
    scalar = aw * bw - (av * bv).sum(-1, keepdim=True)
    return torch.cat((vector, scalar), dim=-1)


def rotorpy_state(x: Tensor) -> dict[str, Tensor]:
    """rotorpy's state (``x``, ``v``, ``q``, ``w``, ``wind``, ``rotor_speeds``) of our states x (..., 16)."""
    return {"x": x[..., 0:3], "q": quaternion_from_euler_zxy(x[..., 3:6]), "v": x[..., 6:9], "w": x[..., 9:12],
            "wind": torch.zeros_like(x[..., 0:3]), "rotor_speeds": x[..., 12:16]}


def our_state(state: dict) -> Tensor:
    """Our 16-state form (..., 16) of a rotorpy state (numpy arrays or tensors)."""
    parts = {key: torch.as_tensor(np.asarray(state[key]) if not isinstance(state[key], Tensor) else state[key],
                                  dtype=torch.float64) for key in ("x", "q", "v", "w", "rotor_speeds")}
    return torch.cat((parts["x"], euler_zxy_from_quaternion(parts["q"]), parts["v"], parts["w"],
                      parts["rotor_speeds"]), dim=-1)


# -------------------------------------------------------------------------------- wind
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
