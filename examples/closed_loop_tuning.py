"""Closed-loop tuning of a learned model: a short closed-loop tracking loss, flown by
`DifferentiableMPC` on a torch truth, backpropagated to the model's parameters, against the
same model fitted to one-step error on the same data.

The truth is the rotorpy hummingbird with rotorpy's aerodynamics (`AeroQuadrotorDynamics`:
rotor drag, induced inflow, translational lift, frame drag; 16 states, first-order motors),
flown through thrust and attitude commands by an attitude loop of its own (PD on the Euler
angles at ATTITUDE_BANDWIDTH rad/s, motor commands clipped to the rotor limits), integrated by
RK4 at 0.01 s. The MPC (GT-DDP, the maximiser in the control channel) plans on a reduced
translational model (`ReducedTranslationalModel`: state [pos, vel], input [s - g, phi, theta,
psi], learnable tilt and thrust gains, a linear drag and a constant force). The model is
misspecified: it has no attitude lag and no quadratic drag, so what fits one step best is
not what tracks best. The exploratory data are white command noise on top of the nominal
MPC, faster than the attitude loop, whose attenuated response the one-step fit reads as a
weak tilt: the MPC on that model then over-tilts on the tracking's slow manoeuvres.

1. Data: flights of the MPC on the nominal model (all gains 1, no drag) with the command
   noise EXPLORATION, on the training references (Lissajous curves, starts off the path).
2. One-step fit: the coefficients minimising the data's one-step velocity error (L-BFGS).
3. Closed-loop tuning: from the one-step fit, Adam on the mean squared position error of
   flights of the MPC on the truth from the same starts on the same references (no noise),
   the gradient through every MPC step (the implicit gradient of each horizon's saddle) and
   every truth step.
4. Score: the nominal, one-step-fit and tuned models fly the same MPC (plain solves) on the
   truth on held-out references and starts; the position RMS over those flights.

    python examples/closed_loop_tuning.py --out out/closed_loop_tuning [--overwrite]
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torch import Tensor, nn  # noqa: E402

from torch_gtddp import Problem, SolverOptions, solve  # noqa: E402
from torch_gtddp.differentiable import DifferentiableMPC  # noqa: E402
from torch_gtddp.differentiable.receding import shifted  # noqa: E402
from torch_gtddp.models.aero_quadrotor import AeroQuadrotorDynamics  # noqa: E402
from torch_gtddp.models.quadrotor import BODY_RATES, EULER  # noqa: E402
from torch_gtddp.models.translational import GRAVITY, translational_derivative  # noqa: E402
from torch_gtddp.models.translational_tracking import DEFAULT_R_V, tracking_weights  # noqa: E402

DT = 0.05  # the MPC's step and the model's knot spacing [s]
HORIZON_KNOTS = 15  # 0.75 s
TERMINAL_FACTOR = 1.0  # Q_f = Q
INPUT_WEIGHT = 100.0  # R_u = INPUT_WEIGHT diag(0.05, 1, 1, 1)
TRUTH_SUBSTEPS = 5  # RK4 at 0.01 s: the hummingbird's motors (200 1/s) need k_m h < 2.785
ATTITUDE_BANDWIDTH = 10.0  # rad/s, the truth's attitude loop
ATTITUDE_DAMPING = 0.7
TRANSLATIONAL_ROWS = (0, 1, 2, 6, 7, 8)
OPTIONS = SolverOptions(max_iter=50)
R_V_SCALE = DEFAULT_R_V
# Lissajous references: [a_x, a_y, w_x, w_y, phase_x, phase_y, height] (p = a sin(w t + phase)).
TRAINING_REFERENCES = (
    (1.2, 1.2, 1.8, 1.8, math.pi / 2, 0.0, 1.0),  # a circle at 2.2 m/s
    (1.4, 0.7, 1.0, 2.0, 0.0, 0.0, 1.0),  # a figure-eight
    (0.8, 0.8, 2.4, 2.4, 0.0, math.pi / 2, 1.0),  # the other way round, tighter
)
TRAINING_START_ERRORS = ((0.12, -0.08, 0.05), (-0.12, 0.08, -0.05), (0.0, 0.0, 0.0))
HELD_OUT_REFERENCES = (
    (1.0, 1.0, 2.0, 2.0, math.pi / 2, 0.0, 1.0),
    (1.2, 0.9, 1.1, 2.2, 0.3, 0.0, 1.2),
    (1.5, 1.0, 1.5, 1.5, 0.0, math.pi / 2, 1.0),
    (0.9, 0.6, 1.3, 2.6, 0.0, 0.5, 0.8),
)
HELD_OUT_START_ERRORS = ((0.1, 0.1, -0.05), (-0.15, 0.0, 0.05), (0.05, -0.15, 0.0), (0.0, 0.1, 0.1))
# The exploratory flights' command noise: [s - g [m/s^2], phi, theta, psi [rad]] standard deviations.
EXPLORATION = torch.tensor((1.0, 0.1, 0.1, 0.0), dtype=torch.float64)
ONE_STEP_ITERATIONS = 200  # L-BFGS, full batch


# ---------------------------------------------------------------------------- references
def lissajous(params: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Position, velocity and acceleration (..., 3) of the references ``params`` (..., 7) at t (...)."""
    amplitude, rate, phase = params[..., 0:2], params[..., 2:4], params[..., 4:6]
    angle = rate * t.unsqueeze(-1) + phase
    zeros = torch.zeros_like(angle[..., :1])
    position = torch.cat((amplitude * torch.sin(angle), params[..., 6:7].expand_as(zeros)), -1)
    velocity = torch.cat((amplitude * rate * torch.cos(angle), zeros), -1)
    acceleration = torch.cat((-amplitude * rate * rate * torch.sin(angle), zeros), -1)
    return position, velocity, acceleration


def reference_state_input(params: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """The translational target state (..., 6) and input (..., 4) that fly the reference
    exactly on the analytic translational model (yaw 0), as `translational_reference`."""
    position, velocity, acceleration = lissajous(params, t)
    f = acceleration + torch.tensor((0.0, 0.0, GRAVITY), dtype=params.dtype)
    thrust = torch.linalg.vector_norm(f, dim=-1)
    b3 = f / thrust.unsqueeze(-1)
    phi = torch.atan2(-b3[..., 1], b3[..., 2])
    theta = torch.atan2(b3[..., 0], torch.sqrt(b3[..., 1] ** 2 + b3[..., 2] ** 2))
    u = torch.stack((thrust - GRAVITY, phi, theta, torch.zeros_like(phi)), -1)
    return torch.cat((position, velocity), -1), u


# ---------------------------------------------------------------------------- the horizon game
class _ParamFree(nn.Module):
    """The model, which reads no member params (they carry the reference and the clock)."""

    batched = True

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x, u, v, t, params):
        return self.model(x, u, v, t)


class _ReferenceRunningCost(nn.Module):
    """1/2 [e' Q e + (u - u_ref)' R_u (u - u_ref) - v' R_v v] on each member's reference,
    params = [reference (7), clock (1)]."""

    def __init__(self, Q: Tensor, R_u: Tensor, R_v: Tensor):
        super().__init__()
        self.Q, self.R_u, self.R_v = Q, R_u, R_v

    def forward(self, x, u, v, t, params):
        x_ref, u_ref = reference_state_input(params[..., :7], t + params[..., 7])
        e, du = x - x_ref, u - u_ref
        return 0.5 * ((e * (e @ self.Q)).sum(-1) + (du * (du @ self.R_u)).sum(-1) - (v * (v @ self.R_v)).sum(-1))

    def expansion(self, x, u, v, t, params):
        x_ref, u_ref = reference_state_input(params[..., :7], t + params[..., 7])
        e_Q, du_R, v_R = (x - x_ref) @ self.Q, (u - u_ref) @ self.R_u, v @ self.R_v
        value = 0.5 * (((x - x_ref) * e_Q).sum(-1) + ((u - u_ref) * du_R).sum(-1) - (v * v_R).sum(-1))
        return value, torch.cat((e_Q, du_R, -v_R), -1), torch.block_diag(self.Q, self.R_u, -self.R_v)


class _ReferenceTerminalCost(nn.Module):
    """1/2 e' Q_f e at the horizon's end on each member's reference."""

    def __init__(self, Q_f: Tensor, span: float):
        super().__init__()
        self.Q_f, self.span = Q_f, span

    def forward(self, x, params):
        e = x - reference_state_input(params[..., :7], params[..., 7] + self.span)[0]
        return 0.5 * (e * (e @ self.Q_f)).sum(-1)

    def expansion(self, x, params):
        e = x - reference_state_input(params[..., :7], params[..., 7] + self.span)[0]
        e_Q = e @ self.Q_f
        return 0.5 * (e * e_Q).sum(-1), e_Q, self.Q_f


def horizon_builder(model: nn.Module, references: Tensor):
    """``(x (B, 6), t) -> Problem``: the MPC's horizon game on ``model`` from the measured
    states x at time t, member b on reference ``references[b]``."""
    q, r = tracking_weights()
    Q, R_u = torch.diag(q), INPUT_WEIGHT * torch.diag(r)
    running = _ReferenceRunningCost(Q, R_u, R_V_SCALE * R_u)
    span = HORIZON_KNOTS * DT
    terminal = _ReferenceTerminalCost(TERMINAL_FACTOR * Q, span)
    dynamics = _ParamFree(model)
    offsets = DT * torch.arange(HORIZON_KNOTS, dtype=torch.float64)

    def build(x: Tensor, t: float) -> Problem:
        clock = torch.full((x.shape[0], 1), float(t), dtype=torch.float64)
        _, u_ref = reference_state_input(references[:, None], t + offsets)
        return Problem(dynamics, running, terminal, n=6, m_u=4, m_v=4, t_f=span, dt=DT, x0=x,
                       u_init=u_ref.detach().clone(), params=torch.cat((references, clock), -1), batched=True)

    return build


# ---------------------------------------------------------------------------- the truth
@dataclass(frozen=True)
class AttitudeThrustTruth:
    """The aerodynamic hummingbird flown through [s - g, phi, theta, psi] commands by a PD
    attitude loop, integrated by RK4 (differentiable in the state and the command)."""

    vehicle: AeroQuadrotorDynamics

    def rates(self, s: Tensor, command: Tensor) -> Tensor:
        p = self.vehicle.params
        inertia = torch.tensor((p.inertia_xx, p.inertia_yy, p.inertia_zz), dtype=s.dtype)
        kp, kd = ATTITUDE_BANDWIDTH**2, 2.0 * ATTITUDE_DAMPING * ATTITUDE_BANDWIDTH
        moments = inertia * (kp * (command[..., 1:4] - s[..., EULER]) - kd * s[..., BODY_RATES])
        wrench = torch.cat((p.mass * command[..., :1], moments), -1)
        # The rotors cannot reverse or pass their limit: the wrench as the clipped motor commands make it.
        analytic = self.vehicle.analytic
        motors = analytic.motor_command_for_input(wrench).clamp(p.rotor_speed_min, p.rotor_speed_max)
        wrench = analytic.input_from_motor_command(motors)
        return self.vehicle(s, wrench, torch.zeros_like(wrench))

    def step(self, s: Tensor, command: Tensor) -> Tensor:
        h = DT / TRUTH_SUBSTEPS
        for _ in range(TRUTH_SUBSTEPS):
            k1 = self.rates(s, command)
            k2 = self.rates(s + h / 2 * k1, command)
            k3 = self.rates(s + h / 2 * k2, command)
            k4 = self.rates(s + h * k3, command)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return s

    def start(self, x: Tensor, command: Tensor) -> Tensor:
        """The 16-state start at translational state x (B, 6), at the attitude of ``command``
        (B, 4), at rest in rotation, motors at hover."""
        s = torch.zeros(x.shape[0], 16, dtype=x.dtype)
        s[:, list(TRANSLATIONAL_ROWS)] = x
        s[:, EULER] = command[:, 1:4]
        s[:, 12:] = self.vehicle.params.hover_motor_speed
        return s


def measured(s: Tensor) -> Tensor:
    return s[..., list(TRANSLATIONAL_ROWS)]


class _RecedingSolve:
    """Receding-horizon GT-DDP without gradients (the data and scoring flights): the same
    horizon game and warm start as `DifferentiableMPC`, solved by the plain solver."""

    def __init__(self, horizon_problem):
        self.horizon_problem, self.last_result = horizon_problem, None

    def __call__(self, x: Tensor, t: float) -> Tensor:
        warm = None if self.last_result is None else shifted(self.last_result)
        self.last_result = solve(self.horizon_problem(x, t), options=OPTIONS, warm_start=warm)
        return self.last_result.u[:, 0]


@dataclass(frozen=True)
class Flight:
    """A closed-loop flight: measured states (B, K+1, 6), commands (B, K, 4), position errors
    (B, K+1, 3) and the number of horizon solves that did not converge."""

    states: Tensor
    commands: Tensor
    errors: Tensor
    unconverged: int


def fly(truth: AttitudeThrustTruth, model: nn.Module, references: Tensor, start_errors: Tensor, steps: int, *,
        differentiable: bool, noise: Tensor | None = None) -> Flight:
    """The MPC on ``model`` flying the truth from the reference's start plus ``start_errors``
    (B, 3) for ``steps`` steps; ``noise`` (B, K, 4) is added to the commands (the exploratory
    flights). With ``differentiable`` the errors carry gradients to the model's parameters (a
    horizon that did not converge is detached from them, and counted)."""
    x_ref0, u_ref0 = reference_state_input(references, torch.zeros(references.shape[0], dtype=torch.float64))
    x0 = x_ref0.clone()
    x0[:, :3] += start_errors
    s = truth.start(x0, u_ref0)
    build = horizon_builder(model, references)
    if differentiable:
        mpc = DifferentiableMPC(build, options=OPTIONS, on_unconverged="detach")
    else:
        mpc = _RecedingSolve(build)
    states, commands, unconverged = [measured(s)], [], 0
    for k in range(steps):
        u = mpc(measured(s), k * DT)
        unconverged += sum(status.value != "converged" for status in mpc.last_result.status)
        if noise is not None:
            u = u + noise[:, k]
        commands.append(u)
        s = truth.step(s, u)
        states.append(measured(s))
    states = torch.stack(states, 1)
    times = DT * torch.arange(steps + 1, dtype=torch.float64)
    x_ref, _ = reference_state_input(references[:, None], times)
    return Flight(states, torch.stack(commands, 1), states[..., :3] - x_ref[..., :3], unconverged)


def training_set() -> tuple[Tensor, Tensor]:
    """Every training reference with every training start error: references (B, 7), errors (B, 3)."""
    references = torch.tensor(TRAINING_REFERENCES, dtype=torch.float64)
    errors = torch.tensor(TRAINING_START_ERRORS, dtype=torch.float64)
    return (references.repeat_interleave(len(TRAINING_START_ERRORS), 0), errors.repeat(len(TRAINING_REFERENCES), 1))


def rms(errors: Tensor) -> float:
    return errors.pow(2).sum(-1).mean().sqrt().item()


# ---------------------------------------------------------------------------- the learned model
class ReducedTranslationalModel(nn.Module):
    """The translational model with a reduced drag law and learnable input effectiveness:

    ``accel = R(k_tilt [phi, theta], psi) e3 (g + k_thrust u_1) - g e3 - diag(d) vel + b``,
    with d (3,) a linear drag, b (3,) a constant force per mass, k_tilt and k_thrust scalars;
    at k = 1, d = b = 0 it is `TranslationalDynamics`. ``v`` adds to ``u`` (the control channel).
    """

    state_dim, control_dim, m_v, batched = 6, 4, 4, True

    def __init__(self):
        super().__init__()
        self.tilt_gain = nn.Parameter(torch.tensor(1.0, dtype=torch.float64))
        self.thrust_gain = nn.Parameter(torch.tensor(1.0, dtype=torch.float64))
        self.drag = nn.Parameter(torch.zeros(3, dtype=torch.float64))
        self.bias = nn.Parameter(torch.zeros(3, dtype=torch.float64))

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t=None) -> Tensor:
        w = u + v
        angles = torch.cat((self.tilt_gain * w[..., 1:3], w[..., 3:4]), -1)
        effective = torch.cat((self.thrust_gain * w[..., :1], angles), -1)
        accel = translational_derivative(x, effective)[..., 3:] - self.drag * x[..., 3:] + self.bias
        return torch.cat((x[..., 3:], accel), -1)

    def coefficients(self) -> dict:
        return {"tilt_gain": self.tilt_gain.item(), "thrust_gain": self.thrust_gain.item(),
                "drag": self.drag.tolist(), "bias": self.bias.tolist()}


def one_step_loss(model: nn.Module, states: Tensor, commands: Tensor) -> Tensor:
    """Mean squared one-step velocity error [m^2/s^2] of the model's Euler step (the MPC's)."""
    x, u = states[:, :-1].reshape(-1, 6), commands.reshape(-1, 4)
    predicted = x[:, 3:] + DT * model(x, u, torch.zeros_like(u))[:, 3:]
    return (predicted - states[:, 1:, 3:].reshape(-1, 3)).pow(2).sum(-1).mean()


def fit_one_step(model: nn.Module, states: Tensor, commands: Tensor, iterations: int) -> list[float]:
    optimizer = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-12, tolerance_change=1e-14)
    history = []

    def closure():
        optimizer.zero_grad()
        loss = one_step_loss(model, states, commands)
        loss.backward()
        history.append(loss.item())
        return loss

    optimizer.step(closure)
    return history


def tune_closed_loop(model: nn.Module, truth: AttitudeThrustTruth, references: Tensor, start_errors: Tensor,
                     steps: int, iterations: int, lr: float) -> list[dict]:
    """Adam on the mean squared position error of differentiable closed-loop flights; the
    history of (loss, unconverged horizons, seconds) per iteration."""
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    history = []
    for i in range(iterations):
        started = time.perf_counter()
        optimizer.zero_grad()
        flight = fly(truth, model, references, start_errors, steps, differentiable=True)
        loss = flight.errors.pow(2).sum(-1).mean()
        loss.backward()
        optimizer.step()
        history.append({"iteration": i, "rms": loss.sqrt().item(), "unconverged": flight.unconverged,
                        "seconds": time.perf_counter() - started})
        print(f"{i:3d} closed-loop RMS {history[-1]['rms']:.4f} m  unconverged {flight.unconverged}  "
              f"{history[-1]['seconds']:.1f} s", flush=True)
    return history


def plot(flights: dict, references: Tensor, history: list[dict], path: Path) -> None:
    """The held-out flights' paths and position errors, and the closed-loop loss over tuning."""
    figure, axes = plt.subplots(1, 3, figsize=(15, 4))
    times = DT * torch.arange(flights["one_step"].states.shape[1], dtype=torch.float64)
    x_ref, _ = reference_state_input(references[:, None], times)
    styles = {"nominal": ":", "one_step": "--", "closed_loop": "-"}
    for b in range(references.shape[0]):
        axes[0].plot(x_ref[b, :, 0], x_ref[b, :, 1], color="0.7", lw=3)
        for name, flight in flights.items():
            axes[0].plot(flight.states[b, :, 0], flight.states[b, :, 1], styles[name], color=f"C{b}", lw=1)
            axes[1].plot(times, flight.errors[b].norm(dim=-1), styles[name], color=f"C{b}", lw=1)
    axes[0].set(xlabel="x [m]", ylabel="y [m]", title="held-out flights (grey: references)", aspect="equal")
    axes[1].set(xlabel="t [s]", ylabel="position error [m]",
                title="nominal dotted, one-step fit dashed, closed-loop tuned solid")
    axes[2].plot([h["rms"] for h in history], "o-")
    axes[2].set(xlabel="Adam step", ylabel="training closed-loop RMS [m]", title="closed-loop tuning")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/closed_loop_tuning"))
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--data-steps", type=int, default=40, help="MPC steps per exploratory flight (dt = 0.05 s)")
    parser.add_argument("--tune-steps", type=int, default=20, help="MPC steps per closed-loop tuning flight")
    parser.add_argument("--score-steps", type=int, default=60, help="MPC steps per held-out flight")
    parser.add_argument("--iterations", type=int, default=6, help="Adam steps on the closed-loop loss")
    parser.add_argument("--lr", type=float, default=0.03, help="Adam's learning rate")
    parser.add_argument("--seed", type=int, default=0, help="of the exploratory noise")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (small tensors: one is fastest)")
    args = parser.parse_args(argv)
    for name in ("data_steps", "tune_steps", "score_steps", "iterations", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}: expected a positive integer, got {getattr(args, name)}")
    if not args.lr > 0:
        parser.error(f"--lr: expected a positive number, got {args.lr}")
    summary_path, plot_path = args.out / "closed_loop_tuning.json", args.out / "closed_loop_tuning.png"
    if (summary_path.exists() or plot_path.exists()) and not args.overwrite:
        print(f"--out: {summary_path} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)

    truth = AttitudeThrustTruth(AeroQuadrotorDynamics())
    train_refs, train_starts = training_set()
    held_refs = torch.tensor(HELD_OUT_REFERENCES, dtype=torch.float64)
    held_starts = torch.tensor(HELD_OUT_START_ERRORS, dtype=torch.float64)
    nominal = ReducedTranslationalModel()

    started = time.perf_counter()
    noise = torch.randn(train_refs.shape[0], args.data_steps, 4, dtype=torch.float64) * EXPLORATION
    with torch.no_grad():
        data = fly(truth, nominal, train_refs, train_starts, args.data_steps, differentiable=False, noise=noise)
    seconds_data = time.perf_counter() - started
    print(f"data: {train_refs.shape[0]} flights of {args.data_steps} steps in {seconds_data:.1f} s")

    started = time.perf_counter()
    baseline = ReducedTranslationalModel()
    one_step_history = fit_one_step(baseline, data.states, data.commands, ONE_STEP_ITERATIONS)
    seconds_fit = time.perf_counter() - started
    print(f"one-step fit: velocity error {one_step_history[0]:.3e} -> {one_step_history[-1]:.3e} m^2/s^2 "
          f"in {seconds_fit:.1f} s")

    tuned = copy.deepcopy(baseline)
    started = time.perf_counter()
    history = tune_closed_loop(tuned, truth, train_refs, train_starts, args.tune_steps, args.iterations, args.lr)
    seconds_tune = time.perf_counter() - started

    scores, flights = {}, {}
    with torch.no_grad():
        for name, model in (("nominal", nominal), ("one_step", baseline), ("closed_loop", tuned)):
            flights[name] = fly(truth, model, held_refs, held_starts, args.score_steps, differentiable=False)
            scores[name] = {"tracking_rms_m": rms(flights[name].errors),
                            "one_step_velocity_mse": one_step_loss(model, data.states, data.commands).item(),
                            "unconverged": flights[name].unconverged}
    improvement = 1.0 - scores["closed_loop"]["tracking_rms_m"] / scores["one_step"]["tracking_rms_m"]
    print("\nheld-out flights     tracking RMS [m]   one-step velocity MSE on the data [m^2/s^2]")
    for name, score in scores.items():
        print(f"{name:12s} {score['tracking_rms_m']:18.4f} {score['one_step_velocity_mse']:18.3e}")
    print(f"closed-loop tuned vs one-step fit: {100 * improvement:.1f} % lower tracking RMS")

    plot(flights, held_refs, history, plot_path)
    coefficients = {name: model.coefficients() for name, model in
                    (("one_step", baseline), ("closed_loop", tuned))}
    summary = {"scores": scores, "coefficients": coefficients, "improvement": improvement, "history": history,
               "one_step_history": one_step_history, "settings": {
                   "dt": DT, "horizon_knots": HORIZON_KNOTS, "truth_substeps": TRUTH_SUBSTEPS,
                   "attitude_bandwidth": ATTITUDE_BANDWIDTH, "attitude_damping": ATTITUDE_DAMPING,
                   "R_v_scale": R_V_SCALE, "input_weight": INPUT_WEIGHT,
                   "terminal_factor": TERMINAL_FACTOR, **{k: v for k, v in vars(args).items() if k != "out"}},
               "seconds": {"data": seconds_data, "one_step_fit": seconds_fit, "closed_loop_tuning": seconds_tune}}
    summary["settings"]["overwrite"] = bool(args.overwrite)
    summary_path.write_text(json.dumps(summary, indent=1))
    print(f"wrote {summary_path} and {plot_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
