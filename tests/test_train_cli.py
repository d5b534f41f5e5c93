"""The train command's options on logs it has to be told how to read, and `identify_thrust_map` for every command form.

The flights are built backwards from a known thrust map: a smooth path gives the
acceleration, the acceleration the specific thrust and the thrust axis, and the map's
inverse the command that would give that thrust, so the map the code identifies can be
compared with the one the data were made from.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torch_gtddp.cli import main
from torch_gtddp.training.checkpoint import load_checkpoint
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.thrust_map import identify_thrust_map
from torch_gtddp.training.vehicle_description import VehicleDescription

GRAVITY = 9.81
RATE = 50.0  # Hz
PER_MOTOR_QUADRATIC = (20.0, 1.5, 0.2)  # s = sum_i (c2 x_i^2 + c1 x_i + c0) m/s^2
PER_MOTOR_AFFINE = (3.5, 0.1)  # s = sum_i (c1 x_i + c0)
COLLECTIVE_AFFINE = (14.0, 1.0)  # s = c1 x + c0
COLLECTIVE_QUADRATIC = (12.0, 3.0, 0.5)  # s = c2 x^2 + c1 x + c0
PWM_RANGE = (1100.0, 1900.0)  # us of zero and full command; not the default (1000, 2000)
MASS = 1.2  # kg


def motor_offsets(t: np.ndarray) -> np.ndarray:
    """(T, 4) small per-motor differences that sum to zero (a yaw torque, no net thrust change)."""
    wobble = 0.01 * np.sin(2.3 * t)
    return wobble[:, None] * np.array([1.0, -1.0, 1.0, -1.0])


def per_motor_commands(s: np.ndarray, t: np.ndarray, form: str, c: tuple) -> np.ndarray:
    """(T, 4) commands x_i = x + offset_i whose map sums to s: solved for the common x."""
    offsets = motor_offsets(t)
    if form == "affine":
        return ((s - 4 * c[1]) / (4 * c[0]))[:, None] + offsets
    # sum_i c2 (x + o_i)^2 + c1 (x + o_i) + c0 = 4 c2 x^2 + 4 c1 x + c2 sum_i o_i^2 + 4 c0, as sum_i o_i = 0.
    a, b, k = 4 * c[0], 4 * c[1], c[0] * (offsets**2).sum(-1) + 4 * c[2] - s
    return ((-b + np.sqrt(b * b - 4 * a * k)) / (2 * a))[:, None] + offsets


def collective_command(s: np.ndarray, form: str, c: tuple) -> np.ndarray:
    if form == "affine":
        return (s - c[1]) / c[0]
    return (-c[1] + np.sqrt(c[1] ** 2 - 4 * c[0] * (c[2] - s))) / (2 * c[0])


def synthetic_flight(seed: int, duration: float = 6.0) -> dict:
    """A smooth 3-D flight in our frames (ENU, FLU), its attitude the one that points the thrust
    along the acceleration plus gravity, and its specific thrust s (T,) [m/s^2]."""
    rng = np.random.default_rng(seed)
    t = np.arange(round(duration * RATE) + 1) / RATE
    amplitude = np.array([1.0, 0.8, 0.8]) * rng.uniform(0.8, 1.2, 3)
    omega = rng.uniform(1.2, 1.8, 3)
    phase = rng.uniform(0.0, 2 * math.pi, 3)
    pos = amplitude * np.sin(omega * t[:, None] + phase) + np.array([0.0, 0.0, 2.0])
    vel = amplitude * omega * np.cos(omega * t[:, None] + phase)
    accel = -amplitude * omega**2 * np.sin(omega * t[:, None] + phase)
    thrust = accel + np.array([0.0, 0.0, GRAVITY])
    s = np.linalg.norm(thrust, axis=-1)
    b3 = thrust / s[:, None]
    yaw = 0.3 * np.sin(0.5 * t + phase[0])
    heading = np.column_stack((np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)))
    b2 = np.cross(b3, heading)
    b2 /= np.linalg.norm(b2, axis=-1, keepdims=True)
    R = np.stack((np.cross(b2, b3), b2, b3), axis=-1)  # body-to-world, columns b1 b2 b3
    R_dot = np.gradient(R, t, axis=0)
    rates = np.einsum("tji,tjk->tik", R, R_dot)  # R^T R_dot = [omega]_x
    body_rates = np.column_stack((rates[:, 2, 1], rates[:, 0, 2], rates[:, 1, 0]))
    return {"t": t, "pos": pos, "vel": vel, "quat": Rotation.from_matrix(R).as_quat(), "body_rates": body_rates,
            "s": s}


def as_log(flight: dict, **commands: np.ndarray) -> FlightLog:
    tensor = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    return FlightLog(t=tensor(flight["t"]), pos=tensor(flight["pos"]), vel=tensor(flight["vel"]),
                     quat=tensor(flight["quat"]), body_rates=tensor(flight["body_rates"]), rotor_speeds=None,
                     rotor_speeds_cmd=None, wind=None, source="synthetic",
                     **{name: tensor(value) for name, value in commands.items()})


def assert_map_is(fitted, truth: tuple, form: str, x_low: float, x_high: float, rtol: float = 2e-3):
    """The fitted map against the true one over the commands flown, on the same normalised x."""
    motors = 4 if fitted.per_motor else 1
    x = torch.linspace(x_low, x_high, 25, dtype=torch.float64).unsqueeze(-1).expand(25, motors)
    true = (truth[0] * x**2 + truth[1] * x + truth[2]) if form == "quadratic" else truth[0] * x + truth[1]
    torch.testing.assert_close(fitted.specific_thrust(x), true.sum(-1), rtol=rtol, atol=0.0)


# --------------------------------------------------------------- identify_thrust_map
@pytest.mark.parametrize("command, form, truth", [
    ("pwm", "quadratic", PER_MOTOR_QUADRATIC),
    ("pwm", "affine", PER_MOTOR_AFFINE),
    ("collective", "affine", COLLECTIVE_AFFINE),
    ("collective", "quadratic", COLLECTIVE_QUADRATIC),
])
def test_the_thrust_map_of_each_command_and_form_is_recovered(command, form, truth):
    flights = [synthetic_flight(seed) for seed in (0, 1)]
    logs = []
    for flight in flights:
        if command == "pwm":
            x = per_motor_commands(flight["s"], flight["t"], form, truth)
            logs.append(as_log(flight, motor_pwm=PWM_RANGE[0] + (PWM_RANGE[1] - PWM_RANGE[0]) * x))
        else:
            logs.append(as_log(flight, thrust_cmd=collective_command(flight["s"], form, truth)))
    description = VehicleDescription(command=command, thrust_map=form, pwm_range=PWM_RANGE)
    fit = identify_thrust_map(logs, description)
    assert fit.map.command == command and fit.map.form == form and fit.map.pwm_range == PWM_RANGE
    assert fit.method == "least squares" and fit.r2 > 0.999
    xs = [fit.map.normalised_command(log) for log in logs]
    x_low, x_high = float(min(x.min() for x in xs)), float(max(x.max() for x in xs))
    assert_map_is(fit.map, truth, form, x_low, x_high)
    # The hover command: where the true map gives g (every motor alike).
    motors = 4 if command == "pwm" else 1
    hover = collective_command(np.array([GRAVITY / motors]), form, truth)[0]
    assert fit.map_hover_command == pytest.approx(hover, rel=2e-3)

    with_mass = identify_thrust_map(logs, VehicleDescription(command=command, thrust_map=form, pwm_range=PWM_RANGE,
                                                             mass=MASS))
    # The mass names the thrust in newtons; the map in m/s^2 is the same.
    assert with_mass.map.mass == MASS
    assert with_mass.map.coefficients == pytest.approx(fit.map.coefficients, rel=1e-9)
    assert with_mass.map.describe().endswith(f"; thrust = {MASS:g} kg * s")


def collective_logs(form: str, truth: tuple, hover_thrust: float | None = None) -> list[FlightLog]:
    """Two flights whose collective command gives their specific thrust through the map ``truth``,
    with a constant logged hover throttle where given."""
    logs = []
    for flight in (synthetic_flight(seed) for seed in (0, 1)):
        extra = {} if hover_thrust is None else {"hover_thrust": np.full_like(flight["t"], hover_thrust)}
        logs.append(as_log(flight, thrust_cmd=collective_command(flight["s"], form, truth), **extra))
    return logs


def test_a_logged_hover_throttle_holds_the_map_to_it_unless_that_costs_more_than_the_stated_r2():
    from torch_gtddp.training.thrust_map import HOVER_PRIOR_MARGIN

    true_hover = (GRAVITY - COLLECTIVE_AFFINE[1]) / COLLECTIVE_AFFINE[0]
    description = VehicleDescription(command="collective", thrust_map="affine")
    agreeing = identify_thrust_map(collective_logs("affine", COLLECTIVE_AFFINE, true_hover), description)
    assert agreeing.method == "least squares with the logged hover thrust"
    assert agreeing.map.hover_command() == pytest.approx(true_hover, rel=1e-9)
    np.testing.assert_allclose(agreeing.map.coefficients, COLLECTIVE_AFFINE, rtol=2e-3)
    assert "held to the flight controller's hover throttle" in agreeing.reason
    taken = [line for line in agreeing.lines() if line.endswith("<- taken")]
    assert len(taken) == 1 and taken[0].lstrip().startswith("affine (hover throttle)")

    # A throttle 20 % low is not what these flights hover at: holding the map to it costs more
    # R^2 than the margin, and the free fit, the true map, is taken.
    disagreeing = identify_thrust_map(collective_logs("affine", COLLECTIVE_AFFINE, 0.8 * true_hover), description)
    r2 = {c.name: c.r2 for c in disagreeing.candidates}
    assert max(r for n, r in r2.items() if n.endswith("(hover throttle)")) < r2["affine"] - HOVER_PRIOR_MARGIN
    assert disagreeing.method == "least squares" and disagreeing.map.form == "affine"
    np.testing.assert_allclose(disagreeing.map.coefficients, COLLECTIVE_AFFINE, rtol=2e-3)
    assert f"costs more than {HOVER_PRIOR_MARGIN:g} of R^2" in disagreeing.reason


def test_a_concave_quadratic_fit_gives_way_to_the_best_physical_form():
    concave = (-4.0, 20.0, 0.5)  # s = c2 x^2 + c1 x + c0, increasing for x < 2.5
    logs = []
    for flight in (synthetic_flight(seed) for seed in (0, 1)):
        c2, c1, c0 = concave
        # The root on the increasing branch of the concave parabola.
        x = (-c1 + np.sqrt(c1**2 - 4 * c2 * (c0 - flight["s"]))) / (2 * c2)
        logs.append(as_log(flight, thrust_cmd=x))
    fit = identify_thrust_map(logs, VehicleDescription(command="collective", thrust_map="quadratic"))
    quadratic = next(c for c in fit.candidates if c.name == "quadratic")
    # The free quadratic fit recovers the concave truth, which is not a rotor's.
    np.testing.assert_allclose(quadratic.map.coefficients, concave, rtol=5e-3)
    assert quadratic.why_not == "not convex"
    assert fit.map.form == "affine" and fit.method == "least squares"
    assert "the quadratic fit is not convex; affine has the best R^2 of the physical forms" in fit.reason
    assert "thrust map (collective command, affine, by least squares)" in fit.lines()[0]
    # The affine map taken is the least-squares line through the generating map over the commands flown.
    x = np.concatenate([log.thrust_cmd.numpy()[1:-1] for log in logs])
    line = np.polyfit(x, concave[0] * x**2 + concave[1] * x + concave[2], 1)
    np.testing.assert_allclose(fit.map.coefficients, line, rtol=2e-2)


# --------------------------------------------------------------- the train command
MAPPING = """
time = { column = "time_ms", unit = "ms" }
frames = { world = "ENU", body = "FLU", quaternion = "xyzw" }

[fields]
pos = { columns = ["x_cm", "y_cm", "z_cm"], unit = "cm" }
vel = { columns = ["vx", "vy", "vz"], unit = "m/s" }
quat = { columns = ["qx", "qy", "qz", "qw"] }
body_rates = { columns = ["p", "q", "r"], unit = "rad/s" }
motor_pwm = { columns = ["pwm1", "pwm2", "pwm3", "pwm4"], unit = "us" }
thrust_cmd = { column = "throttle_percent", unit = "percent" }
"""


def write_csv(path, flight: dict) -> None:
    """Per-motor PWM from the quadratic map (on PWM_RANGE) and a collective throttle from the affine one."""
    pwm = PWM_RANGE[0] + (PWM_RANGE[1] - PWM_RANGE[0]) * per_motor_commands(flight["s"], flight["t"], "quadratic",
                                                                              PER_MOTOR_QUADRATIC)
    throttle = 100.0 * collective_command(flight["s"], "affine", COLLECTIVE_AFFINE)
    header = ["time_ms", "x_cm", "y_cm", "z_cm", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "p", "q", "r",
              "pwm1", "pwm2", "pwm3", "pwm4", "throttle_percent"]
    columns = np.column_stack((1e3 * flight["t"], 100.0 * flight["pos"], flight["vel"], flight["quat"],
                               flight["body_rates"], pwm, throttle))
    rows = [",".join(repr(float(v)) for v in row) for row in columns]
    path.write_text("\n".join([",".join(header), *rows]) + "\n")


@pytest.fixture(scope="module")
def csv_logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("csv")
    flights = folder / "flights"
    flights.mkdir()
    for seed in range(4):
        write_csv(flights / f"flight_{seed}.csv", synthetic_flight(seed, duration=4.0))
    (folder / "map.toml").write_text(MAPPING)
    return flights, folder / "map.toml"


def train(csv_logs, out, *options) -> int:
    flights, mapping = csv_logs
    return main(["train", "--logs", str(flights), "--mapping", str(mapping), "--out", str(out), "--quiet",
                 *(options if {"--budget", "--family", "--hidden-sizes", "--full"} & set(options)
                   else ("--family", "head", *options))])  # the candidate table has its own tests


def fitted_map(checkpoint):
    """The identified map the checkpoint records, and the one the model flies with."""
    model, metadata = load_checkpoint(checkpoint)
    return metadata["training"]["thrust_map_fit"], model.thrust_map


def commands_flown(fit: dict) -> tuple[float, float]:
    return tuple(fit["command_range"])


def test_train_reads_pwm_on_the_given_range_and_the_mass(csv_logs, tmp_path, capsys):
    out = tmp_path / "pwm.pt"
    argv = ["--command", "pwm", "--pwm-range", *map(str, PWM_RANGE), "--mass", str(MASS)]
    assert train(csv_logs, out, *argv) == 0
    printed = capsys.readouterr().out
    assert "thrust map (pwm command, quadratic, by least squares)" in printed
    assert f"thrust = {MASS:g} kg * s" in printed
    fit, thrust_map = fitted_map(out)
    assert thrust_map.command == "pwm" and thrust_map.pwm_range == PWM_RANGE and thrust_map.mass == MASS
    # The commands flown, per motor, are near the RMS-equivalent range the fit reports.
    low, high = commands_flown(fit)
    assert_map_is(thrust_map, PER_MOTOR_QUADRATIC, "quadratic", low, high, rtol=5e-3)
    assert fit["map"]["coefficients"] == list(thrust_map.coefficients)


def test_train_reads_the_collective_command_with_an_affine_map(csv_logs, tmp_path, capsys):
    out = tmp_path / "collective.pt"
    assert train(csv_logs, out, "--command", "collective", "--thrust-map", "affine") == 0
    assert "thrust map (collective command, affine, by least squares)" in capsys.readouterr().out
    fit, thrust_map = fitted_map(out)
    assert thrust_map.command == "collective" and thrust_map.form == "affine" and thrust_map.mass is None
    np.testing.assert_allclose(thrust_map.coefficients, COLLECTIVE_AFFINE, rtol=5e-3)


def test_hidden_sizes_put_a_network_of_those_widths_on_the_linear_head(csv_logs, tmp_path, capsys):
    out = tmp_path / "network.pt"
    assert train(csv_logs, out, "--command", "pwm", "--pwm-range", *map(str, PWM_RANGE), "--hidden-sizes", "5", "3",
                 "--epochs", "1") == 0
    assert "1 epochs in" in capsys.readouterr().out
    model, metadata = load_checkpoint(out)
    layers = [m for m in model.network.modules() if isinstance(m, torch.nn.Linear)]
    assert [layer.out_features for layer in layers][:-1] == [5, 3]
    assert metadata["model"]["config"]["hidden_sizes"] == [5, 3]


def test_full_is_refused_on_logs_that_train_the_translational_model(csv_logs, tmp_path, capsys):
    assert train(csv_logs, tmp_path / "full.pt", "--command", "pwm", "--full") == 2
    assert "--full and --adversary wind apply to the 16-state model" in capsys.readouterr().err
    assert not (tmp_path / "full.pt").exists()


def test_full_trains_the_16_state_model_with_learned_accelerations(tmp_path, capsys):
    from tests.test_evaluate import VEHICLE, make_synthetic_logs
    from torch_gtddp.training.logs import save_log

    logs = tmp_path / "logs"
    logs.mkdir()
    for seed, log in enumerate(make_synthetic_logs(range(3), duration=1.5)):
        save_log(log, logs / f"flight_{seed}.npz")
    argv = ["train", "--logs", str(logs), "--vehicle", VEHICLE, "--quiet", "--hidden-sizes", "4", "--epochs", "1"]
    assert main([*argv, "--out", str(tmp_path / "full.pt"), "--full"]) == 0
    assert "trained full 16-state model" in capsys.readouterr().out
    assert load_checkpoint(tmp_path / "full.pt")[0].config.form == "full"
