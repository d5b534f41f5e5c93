"""Truth flights from the rotorpy simulator: seeded SE3-controller flights along varied paths, in wind.

Each flight is rotorpy's ``Multirotor`` (aero on, ``control_abstraction="cmd_motor_speeds"``)
flown by its stock ``SE3Control`` along a reference path drawn from the seed:

* ``circle``: ``ThreeDCircularTraj``, radius 0.5-2 m, speed 0.5-3 m/s, a slow vertical wave;
* ``figure_eight``: ``TwoDLissajous`` with y at twice the frequency of x, peak speed <= 3 m/s;
* ``minsnap``: ``MinSnap`` through 3-5 random waypoints in a 4 x 4 x 2 m box, 0.5-2 m/s average;
* ``hover``: ``HoverTraj`` at a point, started 0.1-0.5 m off it with a random velocity.

Wind (``rotorpy.wind``): ``none``; ``constant`` (0.5-4 m/s horizontal, random direction,
+-0.3 m/s vertical); ``dryden`` (``DrydenGust``: mean 0-3 m/s horizontal, gust standard
deviation 0.3-1.5 m/s horizontal and 0.1-0.5 m/s vertical); ``mixed`` draws one of the three
per flight, ``windy`` one of constant and dryden.

`SimulationEnvelope` widens these draws for a user's envelope: faster paths (``max_speed``,
then a path's top speed, minimum-snap paths included), other constant-wind speeds
(``wind_speed``, any heading) and MIL-F-8785C light, moderate or severe gusts on a mean wind
of that speed range (``gusts``); its defaults draw exactly the flights above.

Two facts about ``DrydenGust`` shape its use here: its filter is driven by
uniform noise that is not scaled with dt, so ``sig_wind`` is not the standard deviation one
gets; `dryden_unit_std` computes the realised standard deviation per unit ``sig_wind`` at the
simulation step from the filter's impulse response, and ``sig_wind`` is scaled by it. And its
horizontal time constant is about 12 s at 2 m altitude, so the filter is run for
`DRYDEN_PRE_RUN` seconds before the flight starts, or every gust would start from zero.

The loop is ours, not ``Environment.run``: at each sample t_k it takes the wind at t_k, the
controller's command, clips it to the rotor limits as rotorpy does, records state, command
and wind, and calls ``vehicle.step`` (rotorpy's own RK45 over [t_k, t_k+1) with that command
and wind held). So ``rotor_speeds_cmd[k]`` is exactly the command applied over the step.

Crashes: a flight whose state turns non-finite or exceeds rotorpy's own safety limits
(|v| > 20 m/s or |omega| > 100 rad/s on any axis, ``rotorpy.simulate.safety_exit``) is
thrown away and redrawn from the same seeded generator (``attempt`` in its settings counts
the draws), up to `MAX_ATTEMPTS`.

Determinism: each flight has its own ``numpy.random.Generator`` from
``SeedSequence(seed).spawn``; rotorpy's Dryden filter draws from numpy's global generator,
which is seeded from the flight's generator before the flight (and restored after).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torch_gtddp.models.vehicles import VEHICLES
from torch_gtddp.simulator.vehicle import rotorpy_modules, rotorpy_quad_params, rotorpy_version
from torch_gtddp.simulator.wind import DRYDEN_ALTITUDE, DRYDEN_PRE_RUN, build_wind
from torch_gtddp.training.logs import FlightLog, log_from_arrays, save_log

WIND_KINDS = ("none", "constant", "dryden", "mixed", "windy")
PATH_KINDS = ("circle", "figure_eight", "minsnap", "hover")
FILE_FORMATS = ("npz", "csv")
MAX_ATTEMPTS = 10
SPEED_LIMIT = 20.0  # m/s per axis, rotorpy's safety_exit
SPIN_LIMIT = 100.0  # rad/s per axis, rotorpy's safety_exit
SETTINGS_FILE = "settings.json"
GUST_KINDS = ("default", "light", "moderate", "severe", "light-moderate")
# MIL-F-8785C (MIL-HDBK-1797) low-altitude turbulence: the wind speed at 20 ft, W20, per
# intensity [knots]; sigma_w = 0.1 W20 and sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4,
# h the altitude in feet. rotorpy's DrydenWind takes the same spec's length scales.
MIL_W20_KNOTS = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
KNOT = 0.514444  # m/s
FOOT = 0.3048  # m


@dataclass(frozen=True)
class SimulationEnvelope:
    """What a run's flights may do: path speeds, wind speeds and gust intensities.

    The defaults draw exactly what `simulate` drew before these options existed (the same
    seed gives the same flights); any other value widens or moves the envelope.

    Attributes:
        max_speed: None: circles 0.5-3 m/s, eights' peak 0.5-3 m/s, minimum-snap average
            0.5-2 m/s (peaks well above: through close waypoints such paths saturate the
            hummingbird's rotors); a number: every path's top speed drawn in [0.5, max_speed]
            m/s, a minimum-snap path's average speed set so that its peak is the one drawn.
        wind_speed: (low, high) [m/s] of the constant wind's horizontal speed, and of the
            Dryden mean wind's when ``gusts`` names a MIL-F-8785C intensity. The default
            Dryden mean stays 0-3 m/s.
        gusts: "default" (gust standard deviation 0.3-1.5 m/s horizontal, 0.1-0.5 m/s vertical,
            drawn per flight), or a MIL-F-8785C intensity at the flight altitude ("light",
            "moderate", "severe"), or "light-moderate" (one of the two per flight).
        settle: seconds flown before the log starts [s]. A flight starts mid-air, level, at
            hover rotor speeds, off its path and moving, in a wind that acts at once; the
            controller's answer can saturate the rotors for half a second, a transient no
            real log holds (real logs are cut after take-off). 0 records from the start.
    """

    max_speed: float | None = None
    wind_speed: tuple[float, float] = (0.5, 4.0)
    gusts: str = "default"
    settle: float = 0.0

    def __post_init__(self) -> None:
        if self.max_speed is not None and not (
            isinstance(self.max_speed, (int, float)) and math.isfinite(self.max_speed) and 0.5 < self.max_speed <= 15.0
        ):
            raise ValueError(f"max_speed: expected a speed in (0.5, 15] m/s or None, got {self.max_speed!r}")
        speeds = tuple(self.wind_speed)
        if not (
            len(speeds) == 2
            and all(isinstance(v, (int, float)) and math.isfinite(v) for v in speeds)
            and 0.0 <= speeds[0] <= speeds[1] <= 20.0
        ):
            raise ValueError(
                f"wind_speed: expected (low, high) with 0 <= low <= high <= 20 m/s, got {self.wind_speed!r}"
            )
        object.__setattr__(self, "wind_speed", (float(speeds[0]), float(speeds[1])))
        if self.gusts not in GUST_KINDS:
            raise ValueError(f"gusts: expected one of {', '.join(GUST_KINDS)}, got {self.gusts!r}")
        if not (isinstance(self.settle, (int, float)) and math.isfinite(self.settle) and self.settle >= 0):
            raise ValueError(f"settle: expected a number of seconds >= 0, got {self.settle!r}")

    def to_dict(self) -> dict:
        return {"max_speed": self.max_speed, "wind_speed": list(self.wind_speed), "gusts": self.gusts,
                "settle": self.settle}  # fmt: skip


DEFAULT_ENVELOPE = SimulationEnvelope()


def mil_gust_std(intensity: str, altitude: float = DRYDEN_ALTITUDE) -> list[float]:
    """MIL-F-8785C low-altitude gust standard deviations (u, v, w) [m/s] at ``altitude`` [m].

    Light at 2 m: 0.77 m/s vertical, 1.52 m/s horizontal; moderate: twice that.
    """
    sigma_w = 0.1 * MIL_W20_KNOTS[intensity] * KNOT
    sigma_horizontal = sigma_w / (0.177 + 0.000823 * altitude / FOOT) ** 0.4
    return [sigma_horizontal, sigma_horizontal, sigma_w]


# ------------------------------------------------------------------ drawing settings
def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


def draw_path(rng: np.random.Generator, envelope: SimulationEnvelope = DEFAULT_ENVELOPE) -> dict:
    """A reference path's settings (JSON-able), kind uniform over `PATH_KINDS`."""
    top = 3.0 if envelope.max_speed is None else envelope.max_speed
    kind = PATH_KINDS[int(rng.integers(len(PATH_KINDS)))]
    centre = [_uniform(rng, -2.0, 2.0), _uniform(rng, -2.0, 2.0), _uniform(rng, 1.0, 3.0)]
    if kind == "circle":
        radius = _uniform(rng, 0.5, 2.0)
        speed = _uniform(rng, 0.5, top)
        return {
            "kind": kind,
            "center": centre,
            "radius": [radius, radius, _uniform(rng, 0.0, 0.5)],
            "freq": [speed / (2 * math.pi * radius)] * 2 + [_uniform(rng, 0.0, 0.3)],
        }
    if kind == "figure_eight":
        A, B = _uniform(rng, 0.5, 2.0), _uniform(rng, 0.3, 1.5)
        peak_speed = _uniform(rng, 0.5, top)
        omega = peak_speed / math.hypot(A, 2 * B)  # speed bound of (A w cos, 2 B w cos)
        return {
            "kind": kind, "A": A, "B": B, "a": omega, "b": 2 * omega, "delta": 0.0,
            "x_offset": centre[0], "y_offset": centre[1], "height": centre[2],
        }  # fmt: skip
    if kind == "minsnap":
        count = int(rng.integers(3, 6))
        points = np.column_stack(
            (rng.uniform(-2.0, 2.0, count), rng.uniform(-2.0, 2.0, count), rng.uniform(0.5, 2.5, count))
        )
        if envelope.max_speed is None:
            return {"kind": kind, "points": points.tolist(), "v_avg": _uniform(rng, 0.5, 2.0)}
        peak = _uniform(rng, 0.5, envelope.max_speed)
        return {"kind": kind, "points": points.tolist(), "v_avg": minsnap_average_for_peak(points, peak),
                "peak_speed": peak}
    offset = rng.normal(size=3)
    offset *= _uniform(rng, 0.1, 0.5) / np.linalg.norm(offset)
    return {
        "kind": kind,
        "x0": centre,
        "start_offset": offset.tolist(),
        "start_velocity": rng.uniform(-0.5, 0.5, size=3).tolist(),
    }


def minsnap_peak_speed(points: np.ndarray, v_avg: float) -> float:
    """The largest speed [m/s] of rotorpy's minimum-snap path through ``points`` at ``v_avg``, on a
    grid of 400 times (the speed is smooth: the grid's own error is far below 0.1 %)."""
    from rotorpy.trajectories.minsnap import MinSnap

    path = MinSnap(np.asarray(points, dtype=float), v_avg=v_avg, verbose=False)
    times = np.linspace(0.0, float(path.t_keyframes[-1]), 400)
    return max(float(np.linalg.norm(path.update(t)["x_dot"])) for t in times)


def minsnap_average_for_peak(points: np.ndarray, peak: float) -> float:
    """The ``v_avg`` whose minimum-snap path through ``points`` peaks at ``peak`` m/s.

    Segment times are distance / v_avg, so the path's speeds scale with v_avg while the QP's
    midpoint speed bound stays inactive; a second evaluation corrects for when it does not.
    """
    v_avg = peak / minsnap_peak_speed(points, 1.0)
    return v_avg * peak / minsnap_peak_speed(points, v_avg)


def draw_wind(rng: np.random.Generator, wind: str, envelope: SimulationEnvelope = DEFAULT_ENVELOPE) -> dict:
    """A wind's settings (JSON-able); ``mixed`` draws none, constant or dryden, ``windy`` constant or dryden."""
    if wind == "mixed":
        kind = ("none", "constant", "dryden")[int(rng.integers(3))]
    elif wind == "windy":
        kind = ("constant", "dryden")[int(rng.integers(2))]
    else:
        kind = wind
    if kind == "none":
        return {"kind": kind}
    heading = _uniform(rng, -math.pi, math.pi)
    if kind == "constant":
        speed = _uniform(rng, *envelope.wind_speed)
        return {"kind": kind, "wind": [speed * math.cos(heading), speed * math.sin(heading), _uniform(rng, -0.3, 0.3)]}
    if envelope.gusts == "default":
        mean = _uniform(rng, 0.0, 3.0)
        gust_std = [_uniform(rng, 0.3, 1.5)] * 2 + [_uniform(rng, 0.1, 0.5)]
        intensity = None
    else:
        mean = _uniform(rng, *envelope.wind_speed)
        intensity = envelope.gusts
        if intensity == "light-moderate":
            intensity = ("light", "moderate")[int(rng.integers(2))]
        gust_std = mil_gust_std(intensity)
    settings = {
        "kind": kind,
        "avg_wind": [mean * math.cos(heading), mean * math.sin(heading), 0.0],
        "gust_std": gust_std,
        "altitude": DRYDEN_ALTITUDE,
        "pre_run_s": DRYDEN_PRE_RUN,
    }
    if intensity is not None:
        settings["intensity"] = intensity
    return settings


# ------------------------------------------------------------------ building rotorpy objects
def build_trajectory(path: dict):
    """The rotorpy trajectory object of `draw_path`'s settings."""
    from rotorpy.trajectories.circular_traj import ThreeDCircularTraj
    from rotorpy.trajectories.hover_traj import HoverTraj
    from rotorpy.trajectories.lissajous_traj import TwoDLissajous
    from rotorpy.trajectories.minsnap import MinSnap

    kind = path["kind"]
    if kind == "circle":
        return ThreeDCircularTraj(
            center=np.array(path["center"]), radius=np.array(path["radius"]), freq=np.array(path["freq"])
        )
    if kind == "figure_eight":
        keys = ("A", "B", "a", "b", "delta", "x_offset", "y_offset", "height")
        return TwoDLissajous(**{key: path[key] for key in keys})
    if kind == "minsnap":
        return MinSnap(np.array(path["points"]), v_avg=path["v_avg"], verbose=False)
    return HoverTraj(x0=np.array(path["x0"]))


# ------------------------------------------------------------------ flying
def fly(
    path: dict, wind: dict, *, quad_params: dict, duration: float, rate: float, source: str, settle: float = 0.0
) -> FlightLog | None:
    """One flight; None if it crashed (non-finite, or past rotorpy's speed or spin limits).

    Args:
        settle: seconds flown before the log starts (`SimulationEnvelope.settle`).

    Returns:
        the log, ``round(duration * rate) + 1`` samples at t_k = k / rate, counted from the
        end of the settling.
    """
    Multirotor, SE3Control, _ = rotorpy_modules()
    dt = 1.0 / rate
    skip = round(settle * rate)
    count = round(duration * rate) + 1 + skip
    trajectory = build_trajectory(path)
    wind_profile = build_wind(wind, dt)
    vehicle = Multirotor(quad_params, aero=True, control_abstraction="cmd_motor_speeds")
    controller = SE3Control(quad_params)

    flat = trajectory.update(0.0)
    position, velocity = np.array(flat["x"], dtype=float), np.array(flat["x_dot"], dtype=float)
    if path["kind"] == "hover":
        position = position + np.array(path["start_offset"])
        velocity = np.array(path["start_velocity"])
    hover_speed = math.sqrt(quad_params["mass"] * 9.81 / (4 * quad_params["k_eta"]))
    state = {
        "x": position,
        "v": velocity,
        "q": np.array([0.0, 0.0, 0.0, 1.0]),
        "w": np.zeros(3),
        "wind": np.zeros(3),
        "rotor_speeds": np.full(4, hover_speed),
    }
    low, high = quad_params["rotor_speed_min"], quad_params["rotor_speed_max"]
    rows = {key: [] for key in ("pos", "vel", "quat", "body_rates", "rotor_speeds", "rotor_speeds_cmd", "wind")}
    for k in range(count):
        t = k * dt
        state["wind"] = np.asarray(wind_profile.update(t, state["x"]), dtype=float)
        command = controller.update(t, state, trajectory.update(t))["cmd_motor_speeds"]
        command = np.clip(command, low, high)  # as Multirotor.step does
        recorded = (
            ("pos", state["x"]), ("vel", state["v"]), ("quat", state["q"]), ("body_rates", state["w"]),
            ("rotor_speeds", state["rotor_speeds"]), ("rotor_speeds_cmd", command), ("wind", state["wind"]),
        )  # fmt: skip
        for key, value in recorded if k >= skip else ():
            rows[key].append(np.array(value, dtype=float))
        if not _sane(state):
            return None
        if k + 1 < count:
            state = vehicle.step(state, {"cmd_motor_speeds": command}, dt)
    arrays = {key: np.stack(value) for key, value in rows.items()}
    arrays["t"] = dt * np.arange(count - skip)
    return log_from_arrays(arrays, source)


def _sane(state: dict) -> bool:
    values = np.concatenate([np.ravel(state[key]) for key in ("x", "v", "q", "w", "rotor_speeds")])
    return bool(
        np.isfinite(values).all()
        and np.all(np.abs(state["v"]) <= SPEED_LIMIT)
        and np.all(np.abs(state["w"]) <= SPIN_LIMIT)
    )


def _check_options(num_flights, seed, wind, duration, rate, vehicle, envelope=DEFAULT_ENVELOPE) -> None:
    if not isinstance(envelope, SimulationEnvelope):
        raise ValueError(f"envelope: expected a SimulationEnvelope, got {type(envelope).__name__}")
    if not isinstance(num_flights, int) or isinstance(num_flights, bool) or num_flights < 1:
        raise ValueError(f"num_flights: expected an integer >= 1, got {num_flights!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    if wind not in WIND_KINDS:
        raise ValueError(f"wind: expected one of {', '.join(WIND_KINDS)}, got {wind!r}")
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 20.0 <= rate <= 10000.0):
        raise ValueError(f"rate: expected a number of samples per second in [20, 10000], got {rate!r}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration * rate >= 1):
        raise ValueError(f"duration: expected a positive number of seconds of at least one step, got {duration!r}")
    if vehicle not in VEHICLES:
        raise ValueError(f"vehicle: expected one of {', '.join(VEHICLES)}, got {vehicle!r}")


def simulate_flights(
    num_flights: int,
    *,
    seed: int,
    wind: str = "none",
    duration: float = 12.0,
    rate: float = 100.0,
    vehicle: str = "rotorpy-hummingbird",
    envelope: SimulationEnvelope = DEFAULT_ENVELOPE,
    progress: bool = True,
) -> list[tuple[FlightLog, dict]]:
    """Seeded rotorpy flights (see the module docstring for what is drawn).

    Args:
        num_flights: how many flights.
        seed: the run's seed; flight i draws from ``SeedSequence(seed).spawn(num_flights)[i]``.
        wind: one of `WIND_KINDS`.
        duration: seconds per flight; rate: samples (and controller steps) per second.
        vehicle: one of ``torch_gtddp.models.vehicles.VEHICLES``.
        envelope: path speeds, wind speeds and gust intensities (`SimulationEnvelope`).
        progress: show a tqdm progress bar.

    Returns:
        (log, settings) per flight; settings is JSON-able: ``index``, ``seed`` (the flight's
        own integer seed), ``attempt``, ``path`` and ``wind`` as drawn, ``wall_time_s``.

    Raises:
        ValueError: a bad argument. RuntimeError: a flight crashed `MAX_ATTEMPTS` times.
    """
    _check_options(num_flights, seed, wind, duration, rate, vehicle, envelope)
    quad_params = rotorpy_quad_params(vehicle)
    from tqdm.auto import tqdm

    flights = []
    children = np.random.SeedSequence(seed).spawn(num_flights)
    saved_global_state = np.random.get_state()
    try:
        for index in tqdm(range(num_flights), desc="flights", unit="flight", disable=not progress):
            rng = np.random.default_rng(children[index])
            flight_seed = int(children[index].generate_state(1)[0])
            for attempt in range(1, MAX_ATTEMPTS + 1):  # noqa: B007 (recorded below)
                path, wind_settings = draw_path(rng, envelope), draw_wind(rng, wind, envelope)
                np.random.seed(int(rng.integers(2**32)))  # rotorpy's Dryden filter uses the global generator
                start = time.perf_counter()
                log = fly(path, wind_settings, quad_params=quad_params, duration=duration, rate=rate,
                          source=f"flight {index} (seed {seed})", settle=envelope.settle)  # fmt: skip
                if log is not None:
                    break
            else:
                raise RuntimeError(f"flight {index} (seed {seed}) crashed in all {MAX_ATTEMPTS} draws")
            settings = {
                "index": index,
                "seed": flight_seed,
                "attempt": attempt,
                "path": path,
                "wind": wind_settings,
                "wall_time_s": time.perf_counter() - start,
            }
            flights.append((log, settings))
    finally:
        np.random.set_state(saved_global_state)
    return flights


def flight_file_name(index: int, file_format: str) -> str:
    return f"flight_{index:03d}.{file_format}"


def check_output_folder(out: str | Path, num_flights: int, file_format: str, *, overwrite: bool) -> Path:
    """Refuse (FileExistsError naming the file) a folder that holds logs or settings, unless ``overwrite``."""
    if file_format not in FILE_FORMATS:
        raise ValueError(f"file_format: expected one of {', '.join(FILE_FORMATS)}, got {file_format!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} exists and is not a folder")
    if not overwrite and out.is_dir():
        existing = sorted(out.glob("flight_*.npz")) + sorted(out.glob("flight_*.csv")) + sorted(out.glob(SETTINGS_FILE))
        if existing:
            raise FileExistsError(
                f"{existing[0]} exists; pass overwrite=True (--overwrite) to replace the run in {out}"
            )
    return out


def write_flights(
    flights: list[tuple[FlightLog, dict]],
    out: str | Path,
    *,
    run_settings: dict,
    file_format: str = "npz",
    overwrite: bool = False,
) -> list[Path]:
    """Write ``flight_000.<format>``, ... and ``settings.json`` into ``out``.

    With ``overwrite``, the folder's earlier ``flight_*`` logs are removed first, so that a
    smaller run does not leave stale flights behind.

    Args:
        flights: from `simulate_flights`.
        out: the folder (created if needed).
        run_settings: run-wide entries for settings.json (seed, duration, rate, vehicle, wind...);
            the per-flight settings go under ``flights``.

    Returns:
        the log paths written.
    """
    out = check_output_folder(out, len(flights), file_format, overwrite=overwrite)
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        for old in sorted(out.glob("flight_*.npz")) + sorted(out.glob("flight_*.csv")):
            old.unlink()
    paths = []
    for log, settings in flights:
        paths.append(save_log(log, out / flight_file_name(settings["index"], file_format), overwrite=overwrite))
    document = dict(run_settings)
    document.update(rotorpy_version=rotorpy_version(), flights=[settings for _, settings in flights])
    (out / SETTINGS_FILE).write_text(json.dumps(document, indent=2) + "\n")
    return paths


def simulate_to_folder(
    out: str | Path,
    num_flights: int,
    *,
    seed: int,
    wind: str = "none",
    duration: float = 12.0,
    rate: float = 100.0,
    vehicle: str = "rotorpy-hummingbird",
    envelope: SimulationEnvelope = DEFAULT_ENVELOPE,
    file_format: str = "npz",
    overwrite: bool = False,
    progress: bool = True,
) -> list[Path]:
    """`simulate_flights` then `write_flights`; the folder is checked before any flight is flown."""
    _check_options(num_flights, seed, wind, duration, rate, vehicle, envelope)
    check_output_folder(out, num_flights, file_format, overwrite=overwrite)
    flights = simulate_flights(
        num_flights, seed=seed, wind=wind, duration=duration, rate=rate, vehicle=vehicle, envelope=envelope,
        progress=progress,
    )
    run_settings = {
        "seed": seed,
        "num_flights": num_flights,
        "wind": wind,
        "duration": duration,
        "rate": rate,
        "vehicle": vehicle,
        "envelope": envelope.to_dict(),
        "file_format": file_format,
    }
    return write_flights(flights, out, run_settings=run_settings, file_format=file_format, overwrite=overwrite)
