"""The paper's quadrotor flip game (Sec. V.A.2, eqs. 44-46): a 2 pi pitch loop back to hover.

The dynamics are `QuadrotorDynamics` (models/quadrotor.py, eq. 44): the minimiser ``u``
and the maximiser ``v`` both enter as deviations of (thrust, roll, pitch, yaw moment)
from hover through the same input matrix G. The cost is eq. (45),

    J = 1/2 int_0^t_f [(x - x_f)' Q (x - x_f) + u' R_u u - v' R_v v] dt
        + 1/2 (x(t_f) - x_f)' Q_f (x(t_f) - x_f),

with Q_f from eq. (46) and Q = 0.01 Q_f. The goal x_f is hover at the origin with the
pitch theta (the paper's x_5, our index 4) at 2 pi: one full loop about the body y axis.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_positive
from torch_gtddp.core.problem import Problem
from torch_gtddp.models.adversary import WithoutAdversary, model_m_v, quadrotor_dynamics
from torch_gtddp.models.costs import QuadraticRunningCost, QuadraticTerminalCost
from torch_gtddp.models.quadrotor import CONTROL_DIM, INPUTS, STATE_DIM, QuadrotorDynamics
from torch_gtddp.models.starts import evenly_spread
from torch_gtddp.models.vehicles import vehicle_params

PITCH = 4  # 0-based index of theta; the paper's x_5

# GRASP's rotor_speed_max is unknown (inf): the rotor limits then take twice the hover speed,
# a thrust-to-weight ratio of 4 (k_F w^2 law), typical of such vehicles.
DEFAULT_MAX_OVER_HOVER = 2.0
# The maximiser's default budget with rotor limits: +-10 % of the hover speed per rotor.
DEFAULT_BUDGET_OVER_HOVER = 0.1

STATE_NAMES = (
    "x [m]", "y [m]", "z [m]",
    "roll phi [rad]", "pitch theta [rad]", "yaw psi [rad]",
    "x_dot [m/s]", "y_dot [m/s]", "z_dot [m/s]",
    "p [rad/s]", "q [rad/s]", "r [rad/s]",
    "w1 [rad/s]", "w2 [rad/s]", "w3 [rad/s]", "w4 [rad/s]",
)


def terminal_weights() -> Tensor:
    """diag(Q_f) of eq. (46), (16,), in 0-based state order.

    The paper's 1-based indices 1, 2, 3, 5 (x, y, z, theta) get 1e7; 4, 6, 7, 8, 9 (phi,
    psi, velocities) 1e6; 10, 11, 12 (body rates) 1e5; the motor speeds 0.
    """
    w = torch.zeros(STATE_DIM, dtype=torch.float64)
    w[[0, 1, 2, 4]] = 1e7
    w[[3, 5, 6, 7, 8]] = 1e6
    w[[9, 10, 11]] = 1e5
    return w


def flip_goal(model: QuadrotorDynamics, dtype: torch.dtype = torch.float64, device="cpu") -> Tensor:
    """x_f (16,): hover at the origin with pitch 2 pi (motor speeds at hover; weight 0)."""
    goal = model.hover_state(dtype=dtype, device=device)
    goal[PITCH] = 2.0 * math.pi
    return goal


def spread_positions(
    batch: int, spread: float, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
) -> Tensor:
    """B start positions (B, 3): evenly spaced on the x axis over [-spread/2, spread/2] m.

    x lies in the plane of the loop, so every member flies a different flip; B = 1 starts
    at the origin.
    """
    offsets = evenly_spread(batch, spread, dtype=dtype, device=device)
    positions = torch.zeros(batch, 3, dtype=dtype, device=device)
    positions[:, 0] = offsets
    return positions


def quadrotor_flip_problem(
    *,
    dt: float = 0.01,
    t_f: float = 2.0,
    R_u: float = 1e-4,
    R_v: float | None = None,
    adversary: bool = True,
    batch: int = 1,
    spread: float = 0.5,
    start_positions: Tensor | None = None,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
    vehicle: str = "grasp",
    input: str = "wrench",
    rotor_limits: bool = False,
    rotor_speed_max: float | None = None,
    disturbance_budget: float | None = None,
    model: torch.nn.Module | None = None,
    adversary_kind: str = "control",
) -> Problem:
    """The flip game of Sec. V.A.2: from hover, loop 2 pi in pitch and return to hover.

    The paper states neither t_f nor dt; the defaults t_f = 2 s and dt = 0.01 s (N = 200
    knots) are this library's choice. The weights are the paper's: Q_f of eq. (46),
    Q = 0.01 Q_f, R_u = 1e-4 I, R_v = 5e-4 I, with the 1/2 of eq. (45) on both terms. The
    initial controls are zero (hover) for both players.

    Args:
        dt, t_f: knot spacing and horizon [s].
        R_u, R_v: scalar control weights (times I_4; R_v times I_3 for a wind adversary).
            R_v None: the paper's 5e-4 in the control channel, 1 (m/s)^-2 for a wind.
        adversary: False removes the maximiser (m_v = 0), giving the DDP problem.
        batch: B members starting in hover at B positions evenly spaced on the x axis
            over [-spread/2, spread/2] m (B = 1: the origin). The goal is the origin for all.
        spread: width of that line of starts [m].
        start_positions: explicit start positions (B, 3) [m], overriding batch and spread.
        dtype, device: of every tensor of the problem.
        vehicle: the quadrotor, a name of ``torch_gtddp.models.vehicles.VEHICLES`` ("grasp",
            the paper's, by default). Pick the step rule with
            ``vehicle_params(vehicle).stable_integrator(dt)``: "rotorpy-hummingbird" needs
            rk4 at dt = 0.01.
        input: the players' input coordinates (`QuadrotorDynamics`): "wrench", the paper's,
            or "rotor_speeds", w_des - w_h per rotor [rad/s]. In the latter the weights are
            carried over, R -> M'R M with M = 2 w_h A (``wrench_input_map``), so that
            without limits it is the same game in other coordinates.
        rotor_limits: with "rotor_speeds", bound both players: v by the disturbance budget
            |v_i| <= b, and u to the vehicle's [w_min, w_max] less that budget,
            [w_min - w_h + b, w_max - w_h - b], so that the command w_h + u + v, and with it
            every rotor speed, stays in [w_min, w_max] whatever the maximiser does.
        rotor_speed_max: w_max [rad/s] for the limits; default the vehicle's, or
            ``DEFAULT_MAX_OVER_HOVER`` w_h where the vehicle has none (GRASP: 938.3 rad/s).
        disturbance_budget: b [rad/s]; default ``DEFAULT_BUDGET_OVER_HOVER`` w_h with the
            adversary (46.9 rad/s for GRASP), 0 without.
        model: the dynamics to solve on, e.g. a learned model
            (``torch_gtddp.training.checkpoint.load_model(path)``); None: the vehicle's
            analytic ``QuadrotorDynamics``. Goal and start are the vehicle's hover either way.
        adversary_kind: "control" (v (4,) adds to u) or "wind" (v (3,) is the wind; a model
            trained with wind input only), `torch_gtddp.models.adversary`.

    Returns:
        a Problem with n = 16, m_u = 4, m_v = 4 (0 without the adversary).
    """
    require_positive("R_u", R_u)
    if R_v is None:  # the paper's, in the control channel; 1 (m/s)^-2 for a wind
        R_v = 5e-4 if adversary_kind == "control" else 1.0
    require_positive("R_v", R_v)
    if start_positions is None:
        start_positions = spread_positions(batch, spread, dtype, device)
    start_positions = torch.as_tensor(start_positions, dtype=dtype, device=device)
    if start_positions.ndim == 1:
        start_positions = start_positions.unsqueeze(0)
    if start_positions.ndim != 2 or start_positions.shape[1] != 3:
        raise ValueError(f"start_positions: expected shape (B, 3), got {tuple(start_positions.shape)}")

    if input not in INPUTS:
        raise ValueError(f"input: expected one of {INPUTS}, got {input!r}")
    if rotor_limits and input != "rotor_speeds":
        raise ValueError("rotor_limits: rotor-speed limits are a box only with input='rotor_speeds'")
    dynamics = quadrotor_dynamics(model, vehicle, adversary_kind, dtype=dtype, device=device,
                                  task="quadrotor_flip_problem(model=...)",
                                  **({} if input == "wrench" else {"input": input}))
    model = QuadrotorDynamics(vehicle_params(vehicle), input=input)  # hover, goal and rotor box
    x0 = model.hover_state(dtype=dtype, device=device).expand(start_positions.shape[0], STATE_DIM).clone()
    x0[:, :3] = start_positions
    factory = dict(dtype=dtype, device=device)
    Q_f = torch.diag(terminal_weights().to(**factory))
    goal = flip_goal(model, **factory)
    m_v = model_m_v(dynamics) if adversary else 0
    W_u, W_v = R_u * torch.eye(CONTROL_DIM, **factory), R_v * torch.eye(m_v, **factory)
    if input == "rotor_speeds":
        M = model.wrench_input_map(**factory)
        W_u, W_v = M.mT @ W_u @ M, (M.mT @ W_v @ M if m_v else W_v)
    bounds = _rotor_bounds(model, adversary, rotor_speed_max, disturbance_budget) if rotor_limits else {}
    running = QuadraticRunningCost(
        Q=0.01 * Q_f,
        R_u=W_u,
        R_v=W_v,
        x_goal=goal,
        scale=0.5,
    )
    terminal = QuadraticTerminalCost(Q_f, goal, scale=0.5)
    return Problem(
        dynamics=dynamics if adversary else WithoutAdversary(dynamics, model_m_v(dynamics)),
        running_cost=running,
        terminal_cost=terminal,
        n=STATE_DIM,
        m_u=CONTROL_DIM,
        m_v=m_v,
        t_f=t_f,
        dt=dt,
        x0=x0,
        batched=True,
        **bounds,
    )


def _rotor_bounds(
    model: QuadrotorDynamics, adversary: bool, rotor_speed_max: float | None, budget: float | None
) -> dict:
    """u_bounds (and v_bounds) for `quadrotor_flip_problem`'s rotor limits."""
    w_h = model.hover_motor_speed
    if rotor_speed_max is None and not math.isfinite(model.params.rotor_speed_max):
        rotor_speed_max = DEFAULT_MAX_OVER_HOVER * w_h
    lo, hi = model.rotor_speed_box(rotor_speed_max)
    if budget is None:
        budget = DEFAULT_BUDGET_OVER_HOVER * w_h if adversary else 0.0
    budget = require_positive("disturbance_budget", budget, allow_zero=True)
    if lo + budget > 0 or hi - budget < 0:
        raise ValueError(
            f"disturbance_budget: {budget!r} rad/s leaves hover outside the rotor limits "
            f"[{lo + w_h:.1f}, {hi + w_h:.1f}] rad/s"
        )
    bounds = {"u_bounds": (lo + budget, hi - budget)}
    if adversary:
        bounds["v_bounds"] = (-budget, budget)
    return bounds
