"""The paper's tracking paths on the translational model: the attitude and thrust as the inputs.

The figure-eight and inclined circle of `torch_gtddp.models.figure8`, tracked by a vehicle
whose attitude loop is fast next to its position loop, as the paper's AR.Drone of Sec. V.C
(which took roll, pitch, yaw rate and climb rate): state [pos, vel], input [s - g, phi,
theta, psi] (`torch_gtddp.models.translational`). The model is the analytic translational
one, or a learned translational model trained on logs without rotor speeds
(`torch_gtddp.training.translational`); a 16-state model is refused by name.

`translational_tracking_task` is the same game as a receding-horizon task
(`torch_gtddp.mpc.Task`), for the MPC that flies the model in closed loop
(`torch_gtddp.flight.cases`): its offset-free estimate acts on the accelerations (rows 3-5)
and holds the position (rows 0-2) on the path.

The target is exact on the analytic model: with yaw 0, ``f = r_ddot + g e3`` gives the
specific thrust |f| and the attitude whose body z axis is f / |f|. The cost is
`torch_gtddp.models.figure8`'s, quadratic in the deviation from the target state and input.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.func import jacfwd, vmap

from torch_gtddp.core.checks import require_choice, require_positive
from torch_gtddp.core.problem import Problem
from torch_gtddp.models.adversary import WithoutAdversary, model_m_v
from torch_gtddp.models.figure8 import (
    PATHS,
    TABLE_SUBDIVISIONS,
    ReferenceTable,
    ReferenceTerminalCost,
    TrackingRunningCost,
    TrackingTerminalCost,
    registered_path,
    resolve_path,
    start_errors_on_a_line,
)
from torch_gtddp.models.paths import Path
from torch_gtddp.models.translational import CONTROL_DIM, GRAVITY, KIND, STATE_DIM, TranslationalDynamics
from torch_gtddp.mpc.task import Task

# The game's weight in units of R_u: at 20 and 100 the game on 2 s of the eight has a knot
# without a saddle point; at 500 it converges.
DEFAULT_R_V = 500.0
POSITION_ROWS = (0, 1, 2)
VELOCITY_ROWS = (3, 4, 5)


def translational_reference(position_fn, times: Tensor, gravity: float = GRAVITY) -> tuple[Tensor, Tensor]:
    """The state (T, 6) and input (T, 4) that fly a smooth path exactly on the translational model, yaw 0.

    Args:
        position_fn: per-sample t () -> position (3,), twice differentiable.
        times: (T,) times [s].
    """
    up = torch.tensor((0.0, 0.0, gravity), dtype=times.dtype)

    def state_and_input(t):
        velocity = jacfwd(position_fn)(t)
        f = jacfwd(jacfwd(position_fn))(t) + up
        thrust = torch.linalg.vector_norm(f)
        b3 = f / thrust
        # With psi = 0, R e3 = (sin theta, -cos theta sin phi, cos phi cos theta).
        phi = torch.atan2(-b3[1], b3[2])
        theta = torch.atan2(b3[0], torch.sqrt(b3[1] ** 2 + b3[2] ** 2))
        x = torch.cat((position_fn(t), velocity))
        u = torch.stack((thrust - gravity, phi, theta, torch.zeros_like(phi)))
        return x, u

    return vmap(state_and_input)(times)


def tracking_weights(dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> tuple[Tensor, Tensor]:
    """diag(Q) (6,) and diag(R_u) (4,); Q_f = 10 Q.

    Position 100 and velocity 10 as the 16-state tracking game; the thrust deviation [m/s^2]
    weighs 0.05 and the angles [rad] 1: for x'' = g theta under 100 x^2 + theta^2 the loop's
    bandwidth is (100 / g^2)^(1/4) = 1.0 rad/s, a few times slower than the eight's
    1.26 rad/s would need alone, the rest carried by the feedforward.
    """
    q = torch.tensor((100.0, 100.0, 100.0, 10.0, 10.0, 10.0), dtype=dtype, device=device)
    r = torch.tensor((0.05, 1.0, 1.0, 1.0), dtype=dtype, device=device)
    return q, r


def translational_tracking_problem(
    *,
    dt: float = 0.02,
    t_f: float | None = None,
    R_u: float = 1.0,
    R_v: float = DEFAULT_R_V,
    adversary: bool = True,
    batch: int = 1,
    spread: float = 0.2,
    start_errors: Tensor | None = None,
    omega: float | None = None,
    path: str = "figure8",
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
    model: nn.Module | None = None,
) -> Problem:
    """A tracking game on the translational model (state [pos, vel], input [s - g, phi, theta, psi]).

    Args:
        dt: knot spacing [s]; the model has no motors, so 0.02 s is well inside RK4's range.
        t_f: horizon [s]; None: one period of the path, a whole number of dt.
        R_u: multiplies the input weights of `tracking_weights`.
        R_v: the maximiser's weight, R_v * R_u's (v adds to u). At 20 and 100 the game on 2 s of
            the eight has a knot without a saddle point; at 500 it converges.
        adversary: False removes the maximiser (m_v = 0): DDP.
        batch, spread, start_errors: the members' initial position errors, as `figure8_problem`.
        omega: the path's w [rad/s]; None: the paper's.
        path: "figure8" or "inclined_circle".
        dtype, device: of the problem's tensors.
        model: a translational dynamics module (``kind == "translational"``, state_dim 6), e.g.
            a learned one from ``training.checkpoint.load_model``; None: the analytic one.

    Returns:
        a Problem with n = 6, m_u = 4, m_v = 4 (or 0), ``u_init`` the target's input.

    Raises:
        ValueError: a model that is not translational (a 16-state model), by name.
    """
    require_positive("dt", dt)
    require_positive("R_u", R_u)
    require_positive("R_v", R_v)
    require_choice("path", path, PATHS)
    model = translational_model(model, "translational_tracking_problem")
    reference_path = registered_path(path, omega)
    if t_f is None:
        t_f = dt * math.floor(reference_path.period / dt + 1e-9)
    require_positive("t_f", t_f)
    factory = dict(dtype=dtype, device=device)
    model = model.to(**factory) if isinstance(model, nn.Module) else model
    gravity = model_gravity(model)

    if start_errors is None:
        start_errors = start_errors_on_a_line(batch, spread, **factory)
    start_errors = torch.as_tensor(start_errors, **factory)
    if start_errors.ndim == 1:
        start_errors = start_errors.unsqueeze(0)
    if start_errors.ndim != 2 or start_errors.shape[1] != 3:
        raise ValueError(f"start_errors: expected shape (B, 3), got {tuple(start_errors.shape)}")

    spacing = dt / TABLE_SUBDIVISIONS
    count = int(math.ceil(t_f / spacing - 1e-9)) + 1
    table_times = spacing * torch.arange(count, dtype=torch.float64)
    x_table, u_table = translational_reference(reference_path.position_fn, table_times, gravity)
    reference = ReferenceTable(x_table.to(**factory), u_table.to(**factory), spacing)

    q, r = tracking_weights(**factory)
    R_u_matrix = R_u * torch.diag(r)
    m_v_model = model_m_v(model)
    m_v = m_v_model if adversary else 0
    running = TrackingRunningCost(reference, torch.diag(q), R_u_matrix, (R_v * R_u_matrix)[:m_v, :m_v])
    x_goal, _ = reference(torch.tensor(t_f, **factory))
    terminal = TrackingTerminalCost(10.0 * torch.diag(q), x_goal)

    num_steps = int(round(t_f / dt))
    knots = dt * torch.arange(num_steps + 1, **factory)
    x_knots, u_knots = reference(knots)
    B = start_errors.shape[0]
    x0 = x_knots[0].expand(B, STATE_DIM).clone()
    x0[:, :3] += start_errors
    u_init = u_knots[:-1].expand(B, num_steps, CONTROL_DIM).clone()
    return Problem(
        dynamics=model if adversary else WithoutAdversary(model, m_v_model),
        running_cost=running,
        terminal_cost=terminal,
        n=STATE_DIM,
        m_u=CONTROL_DIM,
        m_v=m_v,
        t_f=t_f,
        dt=dt,
        x0=x0,
        u_init=u_init,
        batched=bool(getattr(model, "batched", False)),
    )


def translational_model(model: nn.Module | None, caller: str) -> nn.Module:
    """``model``, checked to be a translational one, or the analytic model for None.

    Raises:
        ValueError: a model that is not translational (a 16-state model), by name.
    """
    if model is None:
        return TranslationalDynamics()
    if getattr(model, "kind", None) != KIND or getattr(model, "state_dim", None) != STATE_DIM:
        raise ValueError(
            f"model: {caller} needs a translational model (state_dim 6: pos, vel; inputs "
            f"specific thrust, roll, pitch, yaw), got {type(model).__name__} with state_dim "
            f"{getattr(model, 'state_dim', '?')}; a 16-state model flies figure8_problem"
        )
    return model


def model_gravity(model: nn.Module) -> float:
    """g [m/s^2] of a translational model: a learned one's config, the analytic one's own."""
    return float(getattr(getattr(model, "config", None), "gravity", getattr(model, "gravity", GRAVITY)))


def translational_tracking_task(
    *,
    duration: float,
    dt: float = 0.01,
    R_u: float = 1.0,
    R_v: float = DEFAULT_R_V,
    adversary: bool = True,
    path: str | Path = "figure8",
    omega: float | None = None,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device = "cpu",
    model: nn.Module | None = None,
) -> Task:
    """The tracking game of `translational_tracking_problem` as a receding-horizon task.

    The same model, weights and target (exact on the analytic model), tabulated over
    [0, duration] at dt / 4: a flight of length T under a horizon H needs duration >= T + H
    (beyond it the target holds its last value). The terminal cost of a horizon ending at t is
    1/2 (x - x_ref(t))' Q_f (x - x_ref(t)), Q_f = 10 Q. The generic disturbance estimate acts
    on the accelerations (rows 3-5, where drag and a thrust map's error act), and its target
    holds the position (rows 0-2) on the path. ``path`` and ``omega`` are as in
    `torch_gtddp.models.figure8.figure8_task`: a registered name at a rate, or a user's `Path`.

    Raises:
        ValueError: a model that is not translational, by name; a bad number, by its name.
    """
    require_positive("duration", duration)
    require_positive("dt", dt)
    require_positive("R_u", R_u)
    require_positive("R_v", R_v)
    model = translational_model(model, "translational_tracking_task")
    factory = dict(dtype=dtype, device=device)
    model = model.to(**factory) if isinstance(model, nn.Module) else model
    reference_path = resolve_path(path, omega)
    spacing = dt / TABLE_SUBDIVISIONS
    count = int(math.ceil(duration / spacing - 1e-9)) + 1
    table_times = spacing * torch.arange(count, dtype=torch.float64)
    x_table, u_table = translational_reference(reference_path.position_fn, table_times, model_gravity(model))
    reference = ReferenceTable(x_table.to(**factory), u_table.to(**factory), spacing)

    q, r = tracking_weights(**factory)
    R_u_matrix = R_u * torch.diag(r)
    m_v_model = model_m_v(model)
    m_v = m_v_model if adversary else 0
    return Task(
        dynamics=model if adversary else WithoutAdversary(model, m_v_model),
        running_cost=TrackingRunningCost(reference, torch.diag(q), R_u_matrix, (R_v * R_u_matrix)[:m_v, :m_v]),
        terminal_cost=ReferenceTerminalCost(reference, 10.0 * torch.diag(q)),
        n=STATE_DIM,
        m_u=CONTROL_DIM,
        m_v=m_v,
        dt=dt,
        reference=reference,
        batched=bool(getattr(model, "batched", False)),
        disturbance_rows=VELOCITY_ROWS,
        tracked_rows=POSITION_ROWS,
    )
