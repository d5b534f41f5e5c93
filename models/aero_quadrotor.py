"""The analytic quadrotor with rotorpy's aerodynamics, written with the wind as an input.

`QuadrotorDynamics` (models/quadrotor.py, eq. 44) is the rigid body driven by its rotors; this
model adds the aerodynamic wrench of rotorpy's ``Multirotor.compute_body_wrench`` (rotorpy
3.0.0, rotorpy/vehicles/multirotor.py, ``aero=True``), the same law term by term, on the body-frame
airspeed ``v_a = R' (r_dot - w)`` with the wind w (3,) [m/s, world frame] an explicit input:

    v_i   = v_a + omega x r_i                      (the local airspeed of rotor i, hub r_i)
    D     = -|v_a| diag(c_Dx, c_Dy, c_Dz) v_a       parasitic (frame) drag, at the centre of mass
    H_i   = -w_i diag(k_d, k_d, k_z) v_i            rotor drag (H force) and induced inflow, at hub i
    L_i   = k_h (v_i,x^2 + v_i,y^2) e3              translational lift, at hub i
    M_f,i = -k_flap w_i (v_i x e3)                  blade flapping moment
    F_aero = D + sum_i (H_i + L_i),   M_aero = sum_i [r_i x (H_i + L_i) + M_f,i]   (body frame)

    r_ddot    += R F_aero / m,        omega_dot += I^-1 M_aero.

The rotor speeds w_i are the model's own states (rows 12:16, the first-order motors), which
is what rotorpy reads too: no hover-speed approximation is needed for the rotor-drag factor.
The coefficients are the vehicle's (`QuadrotorParams.parasitic_drag`, ``rotor_drag_coefficient``,
``induced_inflow_coefficient``, ``translational_lift_coefficient``, ``flapping_coefficient``;
models/vehicles.py); with all of them zero the model is `QuadrotorDynamics` exactly. The
aerodynamics do not depend on the input, so F_u = G as for the analytic model.

The model has the interface of a learned wind-input model (`training.model.LearnedQuadrotorDynamics`)
that the wind pipeline reads: ``config`` with ``vehicle``, ``adversary`` and ``wind_input``,
``state_derivative(x, u_in, wind)``, ``input_jacobians``, a fixed ``wind`` buffer, ``m_v``, and
``forward(x, u, v, t)`` with v (4,) added to u ("control") or v (3,) the wind ("wind"), so that
`models.adversary.with_adversary_kind`, `wind_input_dynamics`, `figure8_task(model=...)` and the
wind estimate (`torch_gtddp.mpc.wind_estimator`) take it as they take a learned one.

Jacobians in closed form (``jacobians``, ``input_jacobians``): the rigid body's from
`quadrotor_jacobians`, the aerodynamic part's by the chain rule, with
``dR/dPhi_k = R hat(W_k)`` (W_k the k-th column of W, ``omega = W Phi_dot``, for
R = Rz(psi) Rx(phi) Ry(theta)), hence ``d v_a/dPhi_k = v_a x W_k``. The norm in D is taken so
that its derivative at ``v_a = 0`` is the true one, zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from torch_gtddp.models.adversary import with_fixed_wind
from torch_gtddp.models.quadrotor import (
    BODY_RATES,
    CONTROL_DIM,
    EULER,
    MOTOR_SPEEDS,
    STATE_DIM,
    VELOCITY,
    QuadrotorDynamics,
    QuadrotorParams,
    rotation_matrix,
)
from torch_gtddp.models.quadrotor_jacobians import quadrotor_jacobians
from torch_gtddp.models.vehicles import vehicle_params

WIND_DIM = 3
ADVERSARIES = ("control", "wind")


@dataclass(frozen=True)
class AeroModelConfig:
    """What `AeroQuadrotorDynamics` is: the vehicle and where its maximiser acts.

    Attributes:
        vehicle: a name of ``torch_gtddp.models.vehicles.VEHICLES``; its `QuadrotorParams`
            give the rigid body and the aerodynamic coefficients.
        adversary: "control" (v (4,) adds to u, eq. 44) or "wind" (v (3,) is the wind [m/s, world]).
    """

    vehicle: str = "rotorpy-hummingbird"
    adversary: str = "control"

    def __post_init__(self) -> None:
        if self.adversary not in ADVERSARIES:
            raise ValueError(f"adversary: expected one of {ADVERSARIES}, got {self.adversary!r}")
        vehicle_params(self.vehicle)  # raises ValueError naming an unknown vehicle

    @property
    def wind_input(self) -> bool:
        """Always True: the model sees the airspeed R' (r_dot - w) (what the wind pipeline asks of a model)."""
        return True


class AeroQuadrotorDynamics(nn.Module):
    """``dx/dt = F(x, u, v, t)``: `QuadrotorDynamics` plus rotorpy's aerodynamic wrench in the wind.

    Inputs broadcast over leading dims (one sample, or a batch: ``batched`` is True); constants
    follow the state's dtype and device.

    Args:
        config: the vehicle and the maximiser's channel.
        params: the vehicle's constants; None: ``vehicle_params(config.vehicle)``. Another
            `QuadrotorParams` (e.g. with some aerodynamic coefficients zeroed) for a study.

    Attributes:
        analytic: the rigid body, `QuadrotorDynamics` (wrench input).
        wind: (3,) buffer, the fixed wind [m/s, world] the "control" channel flies in (still
            air unless set with `with_wind`).
        m_v: 4 ("control") or 3 ("wind").
    """

    state_dim = STATE_DIM
    control_dim = CONTROL_DIM
    time_invariant = True  # t is ignored
    batched = True  # takes leading batch dims (figure8's problems read this)

    def __init__(self, config: AeroModelConfig = AeroModelConfig(), params: QuadrotorParams | None = None) -> None:
        super().__init__()
        if not isinstance(config, AeroModelConfig):
            raise ValueError(f"config: expected an AeroModelConfig, got {type(config).__name__}")
        params = vehicle_params(config.vehicle) if params is None else params
        if not isinstance(params, QuadrotorParams):
            raise ValueError(f"params: expected a QuadrotorParams or None, got {type(params).__name__}")
        self.config, self.params = config, params
        self.analytic = QuadrotorDynamics(params)
        hubs = torch.tensor([(x, y, 0.0) for x, y in params.rotor_positions], dtype=torch.float64)
        self.register_buffer("rotor_hubs", hubs, persistent=False)  # r_i (4, 3), body frame
        self.register_buffer("rotor_hub_cross", _hat(hubs), persistent=False)  # hat(r_i) (4, 3, 3)
        self.register_buffer("wind", torch.zeros(WIND_DIM, dtype=torch.float64), persistent=False)
        self._frame_drag = tuple(params.parasitic_drag)
        self._rotor_drag = (params.rotor_drag_coefficient,) * 2 + (params.induced_inflow_coefficient,)
        self._lift = params.translational_lift_coefficient
        self._flap = params.flapping_coefficient
        self._inertia = (params.inertia_xx, params.inertia_yy, params.inertia_zz)

    @property
    def m_v(self) -> int:
        """Size of the maximiser's input: 4 in the control channel, 3 for the wind."""
        return CONTROL_DIM if self.config.adversary == "control" else WIND_DIM

    def with_wind(self, wind: Tensor | tuple[float, float, float]) -> AeroQuadrotorDynamics:
        """A copy that flies in this fixed wind [m/s, world] in the "control" channel. (3,)."""
        return with_fixed_wind(self, wind)

    # ------------------------------------------------------------------ aerodynamics
    def _airspeed(self, x: Tensor, wind: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """R (..., 3, 3), the body-frame airspeed v_a = R' (r_dot - w) (..., 3) and the rotors'
        local airspeeds v_i = v_a + omega x r_i (..., 4, 3)."""
        R = rotation_matrix(x[..., EULER])
        air = x[..., VELOCITY] - wind
        v_a = (R * air.unsqueeze(-1)).sum(-2)  # R' air
        hubs = self.rotor_hubs.to(x)
        omega = x[..., BODY_RATES].unsqueeze(-2)
        local = v_a.unsqueeze(-2) + torch.linalg.cross(omega.expand(*omega.shape[:-2], 4, 3), hubs.expand(
            *omega.shape[:-2], 4, 3), dim=-1)
        return R, v_a, local

    def _hub_forces(self, local: Tensor, speeds: Tensor) -> tuple[Tensor, Tensor]:
        """H_i + L_i (..., 4, 3) and the flapping moments M_f,i (..., 4, 3)."""
        k = torch.tensor(self._rotor_drag, dtype=local.dtype, device=local.device)
        lx, ly = local[..., 0], local[..., 1]
        lift = self._lift * (lx * lx + ly * ly)
        drag = -speeds.unsqueeze(-1) * k * local
        forces = torch.cat((drag[..., :2], drag[..., 2:] + lift.unsqueeze(-1)), dim=-1)
        flap = (-self._flap * speeds).unsqueeze(-1) * torch.stack((ly, -lx, torch.zeros_like(lx)), dim=-1)
        return forces, flap

    def aero_wrench(self, x: Tensor, wind: Tensor) -> tuple[Tensor, Tensor]:
        """rotorpy's aerodynamic force and moment on the body, in the body frame.

        Args:
            x: (..., 16) state; wind: (..., 3) wind velocity [m/s, world].

        Returns:
            F_aero (..., 3) [N] and M_aero (..., 3) [N m]: ``compute_body_wrench``'s with aero on,
            less its rotor thrusts and yaw moments (the rigid body's own).
        """
        _check_last_dim("x", x, STATE_DIM)
        _check_last_dim("wind", wind, WIND_DIM)
        _, v_a, local = self._airspeed(x, wind)
        forces, flap = self._hub_forces(local, x[..., MOTOR_SPEEDS])
        frame = _frame_force(v_a, _norm(v_a), torch.tensor(self._frame_drag, dtype=x.dtype, device=x.device))
        hubs = self.rotor_hubs.to(x).expand_as(forces)
        moment = torch.linalg.cross(hubs, forces, dim=-1).sum(-2) + flap.sum(-2)
        return frame + forces.sum(-2), moment

    def aero_accelerations(self, x: Tensor, wind: Tensor) -> Tensor:
        """The aerodynamic part of (r_ddot [world], omega_dot [body]): (R F_aero / m, I^-1 M_aero), (..., 6)."""
        force, moment = self.aero_wrench(x, wind)
        R = rotation_matrix(x[..., EULER])
        inertia = torch.tensor(self._inertia, dtype=x.dtype, device=x.device)
        return torch.cat(((R * force.unsqueeze(-2)).sum(-1) / self.params.mass, moment / inertia), dim=-1)

    # ------------------------------------------------------------------ dynamics
    def state_derivative(self, x: Tensor, u_in: Tensor, wind: Tensor) -> Tensor:
        """dx/dt for an input entering the vehicle and an explicit wind.

        Args:
            x: (..., 16) state.
            u_in: (..., 4) wrench deviation from hover that reaches the vehicle (u, or u + v).
            wind: (..., 3) wind velocity [m/s], world frame.

        Returns:
            (..., 16) state derivative; leading dims broadcast.
        """
        _check_last_dim("u", u_in, CONTROL_DIM)
        base = self.analytic(x, u_in, torch.zeros_like(u_in))
        aero = self.aero_accelerations(x, wind)
        lead = torch.broadcast_shapes(base.shape[:-1], aero.shape[:-1])
        base = base.expand(*lead, STATE_DIM)
        return torch.cat((base[..., :6], base[..., 6:12] + aero.expand(*lead, 6), base[..., 12:]), dim=-1)

    def _inputs(self, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        _check_last_dim("v", v, self.m_v)
        if self.config.adversary == "control":
            return u + v, self.wind.to(u)
        return u, v

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | float | None = None) -> Tensor:
        """``F(x, u, v, t)``; time-invariant, ``t`` is ignored.

        Args:
            x: (..., 16) state.
            u: (..., 4) minimiser input, wrench deviation from hover.
            v: (..., m_v) maximiser input: (..., 4) added to u ("control", in the fixed ``wind``),
                or (..., 3) the wind velocity [m/s], world frame ("wind").
            t: time (unused).

        Returns:
            (..., 16) state derivative.
        """
        return self.state_derivative(x, *self._inputs(u, v))

    def jacobians(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | float | None = None
                  ) -> tuple[Tensor, Tensor, Tensor]:
        """F_x (..., 16, 16), F_u (..., 16, 4), F_v (..., 16, m_v) in closed form."""
        F_x, F_u, F_w = self.input_jacobians(x, *self._inputs(u, v))
        return F_x, F_u, (F_u if self.config.adversary == "control" else F_w)

    def input_jacobians(self, x: Tensor, u_in: Tensor, wind: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The Jacobians of `state_derivative` by x (..., 16, 16), by u_in (..., 16, 4) and by the
        wind (..., 16, 3), in closed form (see the module docstring)."""
        _check_last_dim("x", x, STATE_DIM)
        _check_last_dim("u", u_in, CONTROL_DIM)
        _check_last_dim("wind", wind, WIND_DIM)
        lead = torch.broadcast_shapes(x.shape[:-1], u_in.shape[:-1], wind.shape[:-1])
        x, wind = x.expand(*lead, STATE_DIM), wind.expand(*lead, WIND_DIM)
        F_x, F_u, _ = quadrotor_jacobians(self.analytic, x, u_in.expand(*lead, CONTROL_DIM), u_in)
        aero_x, aero_w = self._aero_jacobians(x, wind)
        F_x = torch.cat((F_x[..., :6, :], F_x[..., 6:12, :] + aero_x, F_x[..., 12:, :]), dim=-2)
        zeros = x.new_zeros(*lead, 6, WIND_DIM)
        F_w = torch.cat((zeros, aero_w, zeros[..., :4, :]), dim=-2)
        return F_x, F_u, F_w

    def _aero_jacobians(self, x: Tensor, wind: Tensor) -> tuple[Tensor, Tensor]:
        """d(aero_accelerations)/dx (..., 6, 16) and /dwind (..., 6, 3)."""
        R, v_a, local = self._airspeed(x, wind)
        speeds = x[..., MOTOR_SPEEDS]
        forces, _ = self._hub_forces(local, speeds)
        factory = dict(dtype=x.dtype, device=x.device)
        hat_r = self.rotor_hub_cross.to(x)  # (4, 3, 3)

        # Per rotor: dP_i/dv_i = -w_i diag(k) + 2 k_h e3 (v_x, v_y, 0)'; dP_i/dw_i = -diag(k) v_i.
        k = torch.tensor(self._rotor_drag, **factory)
        dP_dv = torch.diag_embed(-speeds.unsqueeze(-1) * k)  # (..., 4, 3, 3)
        lift_row = 2.0 * self._lift * torch.cat((local[..., :2], torch.zeros_like(local[..., 2:])), dim=-1)
        dP_dv = torch.cat((dP_dv[..., :2, :], dP_dv[..., 2:, :] + lift_row.unsqueeze(-2)), dim=-2)
        dP_dw = -k * local  # (..., 4, 3)
        # Flapping: M_f,i = -k_flap w_i (v_y, -v_x, 0).
        swap = torch.tensor(((0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 0.0)), **factory)
        dflap_dv = (-self._flap * speeds)[..., None, None] * swap  # (..., 4, 3, 3)
        dflap_dw = -self._flap * (local @ swap.mT)  # (..., 4, 3)
        dM_dv = hat_r @ dP_dv + dflap_dv  # (..., 4, 3, 3): d(r_i x P_i + M_f,i)/dv_i

        # Frame drag D = -|v_a| C v_a: dD/dv_a = -C (|v_a| I + v_a v_a' / |v_a|), zero at v_a = 0.
        c = torch.tensor(self._frame_drag, **factory)
        norm = _norm(v_a)
        unit = v_a / torch.where(norm > 0, norm, torch.ones_like(norm)).unsqueeze(-1)
        eye = torch.eye(3, **factory)
        dD = -c.unsqueeze(-1) * (norm[..., None, None] * eye + v_a.unsqueeze(-1) * unit.unsqueeze(-2))

        # v_i = v_a + omega x r_i: dv_i/dv_a = I, dv_i/domega = -hat(r_i).
        JF_a = dD + dP_dv.sum(-3)
        JF_omega = -(dP_dv @ hat_r).sum(-3)
        JF_speeds = dP_dw.mT  # (..., 3, 4)
        JM_a = dM_dv.sum(-3)
        JM_omega = -(dM_dv @ hat_r).sum(-3)
        JM_speeds = ((hat_r @ dP_dw.unsqueeze(-1)).squeeze(-1) + dflap_dw).mT

        # d v_a/dPhi_k = v_a x W_k; d(R F)/dPhi_k = R (W_k x F + JF_a (v_a x W_k)).
        force = _frame_force(v_a, norm, c) + forces.sum(-2)
        W = _euler_rate_columns(x[..., EULER])  # (..., 3, 3), columns W_k
        W_k = W.mT  # (..., 3 [k], 3)
        da_dPhi = torch.linalg.cross(v_a.unsqueeze(-2).expand_as(W_k), W_k, dim=-1).mT  # (..., 3, 3 [k])
        dF_dPhi = torch.linalg.cross(W_k, force.unsqueeze(-2).expand_as(W_k), dim=-1).mT + JF_a @ da_dPhi
        R_t = R.mT
        m = self.params.mass
        inertia = torch.tensor(self._inertia, **factory).unsqueeze(-1)
        accel = torch.cat((R @ dF_dPhi, R @ JF_a @ R_t, R @ JF_omega, R @ JF_speeds), dim=-1) / m
        angular = torch.cat((JM_a @ da_dPhi, JM_a @ R_t, JM_omega, JM_speeds), dim=-1) / inertia
        rows = torch.cat((accel, angular), dim=-2)  # (..., 6, 13): columns euler, velocity, rates, rotors
        aero_x = torch.cat((torch.zeros_like(rows[..., :3]), rows), dim=-1)
        return aero_x, -rows[..., 3:6]


def _frame_force(v_a: Tensor, norm: Tensor, c: Tensor) -> Tensor:
    """D = -|v_a| diag(c) v_a (..., 3), from v_a (..., 3) and its norm (...)."""
    return -norm.unsqueeze(-1) * c * v_a


def _norm(a: Tensor) -> Tensor:
    """|a| over the last dim (...), with the derivative zero (not NaN) at a = 0."""
    squared = (a * a).sum(-1)
    positive = squared > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, squared, torch.ones_like(squared))),
                       torch.zeros_like(squared))


def _euler_rate_columns(euler: Tensor) -> Tensor:
    """W (..., 3, 3) of ``omega = W Phi_dot`` (models/quadrotor.py): its columns are the body axes
    of the three Euler rotations, so that dR/dPhi_k = R hat(W[:, k])."""
    phi, theta = euler[..., 0], euler[..., 1]
    c_phi, s_phi, c_theta, s_theta = torch.cos(phi), torch.sin(phi), torch.cos(theta), torch.sin(theta)
    zero, one = torch.zeros_like(phi), torch.ones_like(phi)
    return torch.stack((torch.stack((c_theta, zero, -c_phi * s_theta), -1),
                        torch.stack((zero, one, s_phi), -1),
                        torch.stack((s_theta, zero, c_phi * c_theta), -1)), -2)


def _hat(vectors: Tensor) -> Tensor:
    """hat(a) (..., 3, 3) with hat(a) b = a x b, for a (..., 3)."""
    a1, a2, a3 = vectors.unbind(-1)
    zero = torch.zeros_like(a1)
    return torch.stack((torch.stack((zero, -a3, a2), -1), torch.stack((a3, zero, -a1), -1),
                        torch.stack((-a2, a1, zero), -1)), -2)


def _check_last_dim(name: str, tensor: Tensor, size: int) -> None:
    if tensor.shape[-1:] != (size,):
        raise ValueError(f"{name} must have shape (..., {size}), got {tuple(tensor.shape)}")
