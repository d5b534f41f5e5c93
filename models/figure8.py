"""The paper's tracking games (Sec. V.B): a quadrotor following a figure-eight or an inclined circle.

The figure-eight is [0.8 cos(w t / 2), 0.6 sin(w t), 1.0], w = 1.256 rad/s, and the inclined
circle [0.9 cos(w t), 0.8 sin(w t), 0.45 cos(w t) + 2], w = 0.98.

The target is a full state and input trajectory, not only a path: the path is a flat output
of the quadrotor (position and yaw, Mellinger and Kumar; the paper's ref. [38] uses the same
map for its initial trajectory), so with yaw held at 0 its derivatives give every other state
and the input that flies it exactly on the analytic model (`flat_reference`):

    f = r_ddot + g e3,   thrust m |f| along b3 = f / |f|   ->  (phi, theta) from b3 (psi = 0)
    omega = W(phi, theta) Phi_dot,  M = I omega_dot + omega x I omega
    rotor speeds w = sqrt(A^-1 [m |f|, M]),  command w_cmd = w + w_dot / k_m  ->  u = u(w_cmd)

All the time derivatives (up to the fifth of the position, for w_dot) come from nested
``torch.func.jacfwd`` on the scalar time, so any smooth path works: the paper's, by name
(`PATHS`), or a user's `torch_gtddp.models.paths.Path` (a function of t, a rotorpy
trajectory, timed waypoints through a minimum-snap fit).

The cost is quadratic in the deviation from that target,

    J = 1/2 int_0^t_f [e' Q e + (u - u_ref)' R_u (u - u_ref) - v' R_v v] dt + 1/2 e(t_f)' Q_f e(t_f),
    e = x - x_ref(t),

penalising the input's departure from the feedforward u_ref rather than from hover: the
feedforward the path needs is free, so the solution does not cut the corners of the eight.
The paper states no weights for its tracking tests; the defaults are this library's choice
(`tracking_weights`). The target is tabulated at dt/4 and interpolated linearly in t, exact at
the knots and smooth enough for the continuous method's intermediate times.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple

import torch
from torch import Tensor, nn
from torch.func import jacfwd, vmap

from torch_gtddp.core.checks import require_choice, require_positive
from torch_gtddp.core.problem import Problem
from torch_gtddp.models.adversary import WithoutAdversary, model_m_v, quadrotor_dynamics, wind_input_dynamics
from torch_gtddp.models.paths import Path
from torch_gtddp.models.quadrotor import (
    BODY_RATES,
    CONTROL_DIM,
    POSITION,
    STATE_DIM,
    VELOCITY,
    QuadrotorDynamics,
    QuadrotorParams,
    wrapped_difference,
)
from torch_gtddp.models.starts import evenly_spread
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.mpc.task import Task, WindInput

OMEGA = 1.256  # rad/s, the paper's
AMPLITUDE_X = 0.8  # m, alpha
AMPLITUDE_Y = 0.6  # m, beta
HEIGHT = 1.0  # m, gamma
CIRCLE_OMEGA = 0.98  # rad/s, the paper's inclined circle
WIND_DIM = 3
TABLE_SUBDIVISIONS = 4


def figure8_period(omega: float = OMEGA) -> float:
    """One period of the eight [s]: x has frequency w / 2, so 4 pi / w (10.005 s at w = 1.256)."""
    return 4.0 * math.pi / omega


def figure8_position(
    t: Tensor, *, omega: float = OMEGA, a: float = AMPLITUDE_X, b: float = AMPLITUDE_Y, height: float = HEIGHT
) -> Tensor:
    """The paper's figure-eight [a cos(w t / 2), b sin(w t), height] [m].

    Args:
        t: (...) times [s].

    Returns:
        (..., 3) positions, world frame, z up.
    """
    return torch.stack((a * torch.cos(0.5 * omega * t), b * torch.sin(omega * t), torch.full_like(t, height)), dim=-1)


def inclined_circle_position(t: Tensor, *, omega: float = CIRCLE_OMEGA) -> Tensor:
    """The paper's inclined circle [0.9 cos(w t), 0.8 sin(w t), 0.45 cos(w t) + 2] [m], (..., 3)."""
    return torch.stack((0.9 * torch.cos(omega * t), 0.8 * torch.sin(omega * t), 0.45 * torch.cos(omega * t) + 2.0),
                       dim=-1)


def hover_position(t: Tensor, *, omega: float = 1.0) -> Tensor:
    """Hover at [0, 0, HEIGHT] [m], (..., 3); ``omega`` only sets the nominal length 10 / omega s."""
    return torch.stack((0.0 * t, 0.0 * t, 0.0 * t + HEIGHT), dim=-1)


# The paper's paths as families in the rate omega: position function of (t, omega), its period
# in omega, the paper's omega.
_PAPER_PATHS: dict[str, tuple[Callable[..., Tensor], Callable[[float], float], float]] = {
    "figure8": (figure8_position, figure8_period, OMEGA),
    "inclined_circle": (inclined_circle_position, lambda omega: 2.0 * math.pi / omega, CIRCLE_OMEGA),
    "hover": (hover_position, lambda omega: 10.0 / omega, 1.0),
}


def registered_path(name: str, omega: float | None = None) -> Path:
    """The paper's path ``name`` (a key of `PATHS`) at the rate ``omega`` [rad/s] (None: the paper's)."""
    require_choice("path", name, _PAPER_PATHS)
    position, period, paper_omega = _PAPER_PATHS[name]
    omega = paper_omega if omega is None else omega
    require_positive("omega", omega)
    return Path(functools.partial(position, omega=omega), period(omega), name)


# The registered paths, by name, at the paper's rates.
PATHS: dict[str, Path] = {name: registered_path(name) for name in _PAPER_PATHS}


def resolve_path(path: str | Path, omega: float | None = None) -> Path:
    """A path given by name (a key of `PATHS`, at ``omega``) or as a `Path` (``omega`` then None)."""
    if isinstance(path, Path):
        if omega is not None:
            raise ValueError(f"omega: sets the rate of a registered path; {path.name!r} is a Path, got omega={omega!r}")
        return path
    if not isinstance(path, str):
        raise ValueError(f"path: expected one of {tuple(PATHS)} or a torch_gtddp.models.paths.Path, "
                         f"got {type(path).__name__}")
    return registered_path(path, omega)


def _derivative(fn: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    return jacfwd(fn)


def _euler_from_thrust_direction(b3: Tensor) -> Tensor:
    """(phi, theta, psi = 0) whose body z axis is b3 (3,), for R = Rx(phi) Ry(theta).

    With psi = 0, R e3 = (sin theta, -cos theta sin phi, cos phi cos theta).
    """
    horizontal = torch.sqrt(b3[1] ** 2 + b3[2] ** 2)
    phi = torch.atan2(-b3[1], b3[2])
    theta = torch.atan2(b3[0], horizontal)
    return torch.stack((phi, theta, torch.zeros_like(phi)))


def _body_rates(euler: Tensor, euler_rate: Tensor) -> Tensor:
    """omega = W(phi, theta) Phi_dot (models/quadrotor.py's W). (3,)."""
    phi, theta = euler[0], euler[1]
    c_phi, s_phi, c_theta, s_theta = torch.cos(phi), torch.sin(phi), torch.cos(theta), torch.sin(theta)
    d_phi, d_theta, d_psi = euler_rate.unbind(-1)
    return torch.stack(
        (c_theta * d_phi - c_phi * s_theta * d_psi, d_theta + s_phi * d_psi, s_theta * d_phi + c_phi * c_theta * d_psi)
    )


def flat_reference(
    position_fn: Callable[[Tensor], Tensor], times: Tensor, params: QuadrotorParams
) -> tuple[Tensor, Tensor]:
    """The state and input that fly a smooth path exactly on the analytic model, yaw 0.

    Args:
        position_fn: per-sample t () -> position (3,), differentiable five times.
        times: (T,) times [s].
        params: the vehicle.

    Returns:
        x_ref (T, 16) [pos, euler ZXY, vel, body rates, rotor speeds] and u_ref (T, 4), the
        input whose motor command (the model's linearised mixer) gives those rotor speeds:
        ``QuadrotorDynamics(params)(x_ref, u_ref, 0)`` equals d x_ref / dt.
    """
    model = QuadrotorDynamics(params)
    inertia = torch.tensor((params.inertia_xx, params.inertia_yy, params.inertia_zz), dtype=times.dtype)
    gravity = torch.tensor((0.0, 0.0, params.gravity), dtype=times.dtype)

    def acceleration(t):
        return _derivative(_derivative(position_fn))(t)

    def attitude(t):
        f = acceleration(t) + gravity
        return _euler_from_thrust_direction(f / torch.linalg.vector_norm(f))

    def body_rates(t):
        return _body_rates(attitude(t), _derivative(attitude)(t))

    def rotor_speeds(t):
        omega = body_rates(t)
        moments = inertia * _derivative(body_rates)(t) + torch.linalg.cross(omega, inertia * omega)
        thrust = params.mass * torch.linalg.vector_norm(acceleration(t) + gravity)
        return model.motor_speeds_for_wrench(torch.cat((thrust[None], moments)))

    def state_and_input(t):
        speeds = rotor_speeds(t)
        command = speeds + _derivative(rotor_speeds)(t) / params.motor_gain
        x = torch.cat((position_fn(t), attitude(t), _derivative(position_fn)(t), body_rates(t), speeds))
        return x, model.input_from_motor_command(command)

    x_ref, u_ref = vmap(state_and_input)(times)
    if not (torch.isfinite(x_ref).all() and torch.isfinite(u_ref).all()):
        raise ValueError("position_fn: the path needs a reversed rotor or free fall somewhere (non-finite reference)")
    return x_ref, u_ref


class ReferenceTable(nn.Module):
    """A tabulated x_ref(t), u_ref(t), interpolated linearly in t (held beyond its ends).

    Args:
        x_ref: (K, n) states, u_ref: (K, m) inputs at times ``spacing * k``.
        spacing: the table's step [s].
    """

    def __init__(self, x_ref: Tensor, u_ref: Tensor, spacing: float) -> None:
        super().__init__()
        require_positive("spacing", spacing)
        if x_ref.ndim != 2 or u_ref.ndim != 2 or x_ref.shape[0] != u_ref.shape[0] or x_ref.shape[0] < 2:
            raise ValueError(f"x_ref, u_ref: expected (K, n) and (K, m) with K >= 2, "
                             f"got {tuple(x_ref.shape)}, {tuple(u_ref.shape)}")
        self.register_buffer("x_ref", x_ref)
        self.register_buffer("u_ref", u_ref)
        self.spacing = float(spacing)

    def forward(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """(x_ref(t) (..., n), u_ref(t) (..., m)) at times t (...)."""
        s = torch.as_tensor(t, dtype=self.x_ref.dtype, device=self.x_ref.device) / self.spacing
        last = self.x_ref.shape[0] - 1
        s = torch.clamp(s, 0.0, float(last))
        k = torch.clamp(torch.floor(s), 0.0, float(last - 1))
        w = (s - k).unsqueeze(-1)
        k = k.long()
        x = _rows(self.x_ref, k) * (1.0 - w) + _rows(self.x_ref, k + 1) * w
        u = _rows(self.u_ref, k) * (1.0 - w) + _rows(self.u_ref, k + 1) * w
        return x, u


def _rows(table: Tensor, k: Tensor) -> Tensor:
    """table[k] (..., n) for integer k (...); index_select because plain indexing with a 0-d
    tensor reads it as a Python int, which vmap (the solver's derivatives) cannot do."""
    return torch.index_select(table, 0, k.reshape(-1)).reshape(*k.shape, table.shape[-1])


def _quadratic(e: Tensor, W: Tensor) -> Tensor:
    return (e * (e @ W)).sum(-1)  # e'We as (eW)e, W untransposed: see models/costs.py


def _symmetric_half(W: Tensor) -> Tensor:
    # d(e'We / 2)/de = (W + W')e / 2: the weights need not be given symmetric.
    return 0.5 * (W + W.mT)


class TrackingRunningCost(nn.Module):
    """L = 1/2 [e' Q e + (u - u_ref)' R_u (u - u_ref) - v' R_v v], e = x - x_ref(t).

    Args:
        reference: the `ReferenceTable` of the target.
        Q: (n, n); R_u: (m_u, m_u) > 0; R_v: (m_v, m_v) > 0 or (0, 0) for DDP.
    """

    def __init__(self, reference: ReferenceTable, Q: Tensor, R_u: Tensor, R_v: Tensor) -> None:
        super().__init__()
        self.reference = reference
        self.register_buffer("Q", Q)
        self.register_buffer("R_u", R_u)
        self.register_buffer("R_v", R_v)

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> Tensor:
        x_ref, u_ref = self.reference(t)
        return 0.5 * (_quadratic(x - x_ref, self.Q) + _quadratic(u - u_ref, self.R_u) - _quadratic(v, self.R_v))

    def expansion(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """L (M,), its gradient (M, nz) and its constant Hessian (nz, nz) in z = [x, u, v] at
        x (M, n), u (M, m_u), v (M, m_v), t (M,), in closed form (the target depends on t only)."""
        Q, R_u, R_v = (_symmetric_half(W) for W in (self.Q, self.R_u, self.R_v))
        x_ref, u_ref = self.reference(t)
        e, du = x - x_ref, u - u_ref
        e_Q, du_R, v_R = e @ Q, du @ R_u, v @ R_v  # Q, R symmetric: e'Qe = (eQ)e
        value = 0.5 * ((e * e_Q).sum(-1) + (du * du_R).sum(-1) - (v * v_R).sum(-1))
        return value, torch.cat([e_Q, du_R, -v_R], dim=-1), torch.block_diag(Q, R_u, -R_v).to(x.dtype)


class TrackingTerminalCost(nn.Module):
    """phi = 1/2 (x - x_goal)' Q_f (x - x_goal)."""

    def __init__(self, Q_f: Tensor, x_goal: Tensor) -> None:
        super().__init__()
        self.register_buffer("Q_f", Q_f)
        self.register_buffer("x_goal", x_goal)

    def forward(self, x: Tensor) -> Tensor:
        return 0.5 * _quadratic(x - self.x_goal, self.Q_f)

    def expansion(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """phi (B,), its gradient (B, n) and its constant Hessian (n, n), in closed form."""
        Q_f = _symmetric_half(self.Q_f)
        return self.forward(x), (x - self.x_goal) @ Q_f, Q_f.to(x.dtype)


class ReferenceTerminalCost(nn.Module):
    """phi(x, t) = 1/2 (x - x_ref(t))' Q_f (x - x_ref(t)): the terminal cost of a horizon that
    ends at t, for a receding-horizon controller (`torch_gtddp.mpc.Task`)."""

    def __init__(self, reference: ReferenceTable, Q_f: Tensor) -> None:
        super().__init__()
        self.reference = reference
        self.register_buffer("Q_f", Q_f)

    def forward(self, x: Tensor, t: Tensor) -> Tensor:
        return 0.5 * _quadratic(x - self.reference(t)[0], self.Q_f)

    def expansion(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """phi (B,), its gradient (B, n) and its constant Hessian (n, n) at the horizon's end t."""
        Q_f = _symmetric_half(self.Q_f)
        e = x - self.reference(t)[0]
        e_Q = e @ Q_f
        return 0.5 * (e * e_Q).sum(-1), e_Q, Q_f.to(x.dtype)


def tracking_weights(dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> tuple[Tensor, Tensor]:
    """diag(Q) (16,) and diag(R_u) (4,) of the tracking cost; Q_f = 10 Q.

    Chosen so that the time-varying LQR about the target has a position loop of a few rad/s
    on the hummingbird (m = 0.5 kg, I ~ 3.7e-3 kg m^2): a double integrator z'' = u_1 / m
    under q z^2 + r u_1^2 has bandwidth (q / (r m^2))^(1/4) = 5.6 rad/s for q = 100, r = 0.1;
    the moment weights 10 (on N m, ~1e-2 at most here) keep the attitude loop below the
    10 ms step's Nyquist rate. The rotor speeds are left free (weight 0), as in eq. (46).
    """
    q = torch.zeros(STATE_DIM, dtype=dtype, device=device)
    q[0:3] = 100.0  # position [m]
    q[3:6] = 1.0  # Euler angles [rad]
    q[6:9] = 10.0  # velocity [m/s]
    q[9:12] = 0.01  # body rates [rad/s]
    r = torch.tensor((0.1, 10.0, 10.0, 10.0), dtype=dtype, device=device)
    return q, r


def start_errors_on_a_line(
    batch: int, spread: float, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
) -> Tensor:
    """B initial position errors (B, 3) [m], evenly spaced on the y axis over [-spread/2, spread/2]
    (y: across the eight at its start, t = 0, where it flies along +y); B = 1 starts on the path."""
    errors = torch.zeros(batch, 3, dtype=dtype, device=device)
    errors[:, 1] = evenly_spread(batch, spread, dtype=dtype, device=device)
    return errors


def figure8_problem(
    *,
    dt: float = 0.01,
    t_f: float | None = None,
    R_u: float = 1.0,
    R_v: float | None = None,
    adversary: bool = True,
    adversary_kind: str = "control",
    batch: int = 1,
    spread: float = 0.2,
    start_errors: Tensor | None = None,
    omega: float | None = None,
    path: str | Path = "figure8",
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
    vehicle: str = "rotorpy-hummingbird",
    model: nn.Module | None = None,
    v_bounds: tuple | None = None,
) -> Problem:
    """The figure-eight tracking game on a vehicle's analytic model or on a given (learned) model.

    Args:
        dt: knot spacing [s]. On rotorpy-hummingbird (5 ms motors) solve with
            ``integrator="rk4"`` and dt <= 0.0125 (``vehicle_params(vehicle).stable_integrator(dt)``).
        t_f: horizon [s]; None: one period of the path rounded down to a whole number of dt
            (the eight: 4 pi / omega, 10.00 s at dt = 0.01; the circle: 2 pi / omega, 6.41 s).
        R_u: multiplies the input weights of `tracking_weights` (R_u = R_u * diag(0.1, 10, 10, 10)).
        R_v: the maximiser's weight. Control channel: R_v * diag(R_u's) (v is a wrench
            deviation like u), default 20: at 5 and 10 (the paper's flip has R_v = 5 R_u) the
            discrete game on 2 s of the eight has a knot without a saddle point and does
            not settle in 25 iterations; at 20 it converges in cost. Wind channel:
            R_v * I_3 on the wind [m/s], default 1 (at 0.1 the game on a
            learned hummingbird model has no saddle point at some knots; at 1 the
            worst-case wind over 2 s is ~0.03 m/s).
        adversary: False removes the maximiser (m_v = 0): DDP.
        adversary_kind: "control" (v (4,) adds to u, eq. 44) or "wind" (v (3,) is the wind
            velocity; a model with a wind input only: a learned one trained with it, or
            ``models.aero_quadrotor.AeroQuadrotorDynamics``).
        batch: B members starting on the path with position errors evenly spaced on the y
            axis over [-spread/2, spread/2] m (B = 1: no error).
        spread: width of that line [m].
        start_errors: explicit initial position errors (B, 3) [m], overriding batch and spread.
        omega: the path's w [rad/s]; None: the paper's (1.256 for the eight, 0.98 for the circle).
            A registered path's only.
        path: "figure8", or "inclined_circle", the paper's other tracking path, or "hover"
            (`PATHS`); or a user's `torch_gtddp.models.paths.Path` (t_f None: its period).
        dtype, device: of the problem's tensors.
        vehicle: a name of ``torch_gtddp.models.vehicles.VEHICLES``; the target and, without
            ``model``, the dynamics come from its analytic model.
        model: the dynamics ``F(x, u, v, t)`` to solve on, e.g. a loaded learned model
            (``training.checkpoint.load_model``) or the analytic model with rotorpy's drag
            (``AeroQuadrotorDynamics``); None: ``QuadrotorDynamics`` of the vehicle.
        v_bounds: the maximiser's box (lower, upper), in its channel's units: (thrust [N],
            three moments [N m]) in the control channel, the wind [m/s] in the wind channel;
            None: unbounded (the quadratic penalty R_v alone).

    Returns:
        a Problem with n = 16, m_u = 4, m_v = 4 (control), 3 (wind) or 0 (no adversary),
        ``u_init`` the flatness feedforward u_ref at the knots.
    """
    path = resolve_path(path, omega)
    if t_f is None:
        t_f = dt * math.floor(path.period / dt + 1e-9)
    require_positive("t_f", t_f)
    game = _tracking_game(path, t_f, dt, R_u, R_v, adversary, adversary_kind, vehicle, model, dtype, device)
    factory = dict(dtype=dtype, device=device)
    if start_errors is None:
        start_errors = start_errors_on_a_line(batch, spread, **factory)
    start_errors = torch.as_tensor(start_errors, **factory)
    if start_errors.ndim == 1:
        start_errors = start_errors.unsqueeze(0)
    if start_errors.ndim != 2 or start_errors.shape[1] != 3:
        raise ValueError(f"start_errors: expected shape (B, 3), got {tuple(start_errors.shape)}")

    x_goal, _ = game.reference(torch.tensor(t_f, **factory))
    terminal = TrackingTerminalCost(game.Q_f, x_goal)
    num_steps = int(round(t_f / dt))
    knots = dt * torch.arange(num_steps + 1, **factory)
    x_knots, u_knots = game.reference(knots)
    B = start_errors.shape[0]
    x0 = x_knots[0].expand(B, STATE_DIM).clone()
    x0[:, :3] += start_errors
    u_init = u_knots[:-1].expand(B, num_steps, CONTROL_DIM).clone()
    return Problem(
        dynamics=game.dynamics,
        running_cost=game.running_cost,
        terminal_cost=terminal,
        n=STATE_DIM,
        m_u=CONTROL_DIM,
        m_v=game.m_v,
        t_f=t_f,
        dt=dt,
        x0=x0,
        u_init=u_init,
        batched=game.batched,
        v_bounds=v_bounds,
    )


def figure8_task(
    *,
    duration: float,
    dt: float = 0.01,
    R_u: float = 1.0,
    R_v: float | None = None,
    adversary: bool = True,
    adversary_kind: str = "control",
    omega: float | None = None,
    path: str | Path = "figure8",
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
    vehicle: str = "rotorpy-hummingbird",
    model: nn.Module | None = None,
    v_bounds: tuple | None = None,
) -> Task:
    """The tracking game of `figure8_problem` as a receding-horizon task (`torch_gtddp.mpc.Task`).

    The same dynamics, weights and flatness target; the terminal cost of a horizon ending at
    t is 1/2 (x - x_ref(t))' Q_f (x - x_ref(t)), Q_f = 10 Q. The target is tabulated over
    [0, duration]: a flight of length T under a horizon H needs duration >= T + H (beyond
    it the target holds its last value). Euler-angle errors are wrapped to [-pi, pi); the
    generic disturbance estimate acts on the translational and angular accelerations (rows
    6-11), and its target holds the position (rows 0-2) on the path. A model with a wind input
    also gives the task its ``wind`` (the model with the wind as an input, fitted to the
    velocity rows 6-8), for an estimate of the wind itself; with ``adversary_kind="wind"`` the
    maximiser is then the wind's deviation from that estimate, and ``v_bounds`` (lower, upper)
    its box (a budget of b m/s per axis: ``((-b,) * 3, (b,) * 3)``). In the control channel
    ``v_bounds`` boxes v in the input's units: f N of thrust and m N m of each moment is
    ``((-f, -m, -m, -m), (f, m, m, m))``. ``path`` and ``omega`` are as in `figure8_problem`: a
    registered name at a rate, or a user's `torch_gtddp.models.paths.Path`.
    """
    require_positive("duration", duration)
    game = _tracking_game(resolve_path(path, omega), duration, dt, R_u, R_v, adversary, adversary_kind, vehicle,
                          model, dtype, device)
    wind = None if game.wind is None else WindInput(game.wind, rows=tuple(range(VELOCITY.start, VELOCITY.stop)))
    return Task(
        dynamics=game.dynamics,
        running_cost=game.running_cost,
        terminal_cost=ReferenceTerminalCost(game.reference, game.Q_f),
        n=STATE_DIM,
        m_u=CONTROL_DIM,
        m_v=game.m_v,
        dt=dt,
        reference=game.reference,
        batched=game.batched,
        state_difference=wrapped_difference,
        disturbance_rows=tuple(range(VELOCITY.start, BODY_RATES.stop)),
        tracked_rows=tuple(range(POSITION.start, POSITION.stop)),
        v_bounds=v_bounds,
        wind=wind,
    )


class _TrackingGame(NamedTuple):
    dynamics: nn.Module
    running_cost: TrackingRunningCost
    reference: ReferenceTable
    Q_f: Tensor
    m_v: int
    batched: bool
    wind: nn.Module | None


def _tracking_game(path: Path, span, dt, R_u, R_v, adversary, adversary_kind, vehicle, model, dtype,
                   device) -> _TrackingGame:
    """What `figure8_problem` and `figure8_task` share: the dynamics, the running cost, the
    flatness target of ``path`` tabulated over [0, span] at dt / 4, and Q_f."""
    require_positive("dt", dt)
    require_positive("R_u", R_u)
    if R_v is None:
        R_v = 20.0 if adversary_kind == "control" else 1.0
    require_positive("R_v", R_v)
    params = vehicle_params(vehicle)
    factory = dict(dtype=dtype, device=device)

    model = quadrotor_dynamics(model, vehicle, adversary_kind, task=f"figure8_problem(path={str(path)!r}, model=...)",
                               **factory)
    m_v_model = model_m_v(model)
    m_v = m_v_model if adversary else 0

    spacing = dt / TABLE_SUBDIVISIONS
    count = int(math.ceil(span / spacing - 1e-9)) + 1
    table_times = spacing * torch.arange(count, dtype=torch.float64)
    x_table, u_table = flat_reference(path.position_fn, table_times, params)
    reference = ReferenceTable(x_table.to(**factory), u_table.to(**factory), spacing)

    q, r = tracking_weights(**factory)
    R_u_matrix = R_u * torch.diag(r)
    if adversary_kind == "control":
        R_v_matrix = R_v * R_u_matrix
    else:
        R_v_matrix = R_v * torch.eye(WIND_DIM, **factory)
    running = TrackingRunningCost(reference, torch.diag(q), R_u_matrix, R_v_matrix[:m_v, :m_v])
    dynamics = model if adversary else WithoutAdversary(model, m_v_model)
    return _TrackingGame(dynamics, running, reference, 10.0 * torch.diag(q), m_v, _broadcasts(model),
                         wind_input_dynamics(model, adversary))


def _broadcasts(model) -> bool:
    """Whether the model takes leading batch dims: ours do (the analytic and learned models say
    so in their docstrings); a user's plain function is called per sample."""
    if isinstance(model, QuadrotorDynamics):
        return True
    return type(model).__name__ == "LearnedQuadrotorDynamics" or bool(getattr(model, "batched", False))

