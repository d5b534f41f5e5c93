"""A learned translational model, for logs without rotor speeds or a known inertia.

What a real log lets one check, without rotor speeds and without the vehicle's inertia, is
the translational motion: the attitude and body rates are logged, the thrust follows from
the command through the identified thrust map (`training.thrust_map`), and the accelerations
are central differences of the logged velocity. So the state is the translational one and
the attitude is an input, as the AR.Drone of the paper's Sec. V.C took roll, pitch, yaw rate
and climb rate:

    state  x = [pos (3), vel (3)]                       world frame, z up      (6,)
    input  u = [s - g, phi, theta, psi]                 m/s^2, rad (Z-X-Y)     (4,)
    dx/dt = [vel, R(phi, theta, psi) e3 (g + u_1) - g e3 + R r(features)]

with s the specific thrust along the body z axis, ``u = 0`` hover, and r the network's
body-frame correction (drag, induced inflow, translational lift, what the thrust map
misses). The features are the body-frame airspeed ``R^T (vel - wind)``, the gravity direction
in the body ``R^T e3``, the body rates (an exogenous input: logged, not modelled) and s.

As a `Problem`'s dynamics ``F(x, u, v, t)``: ``v`` (4,) adds to ``u`` (the control channel);
the body rates and the wind the features see are the fixed buffers ``body_rates`` and
``wind`` (zeros unless set with `with_exogenous`). A task that needs the rotational dynamics
(the 16-state figure-eight, the flip) cannot use this model and refuses it by name
(`torch_gtddp.models.adversary.quadrotor_dynamics`); the translational tracking problems
(`torch_gtddp.models.translational_tracking`) take it, and `describe_interface` tells a
controller what it takes.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from torch_gtddp.models.quadrotor import rotation_matrix
from torch_gtddp.models.translational import (
    CONTROL_DIM,
    INPUT_NAMES,
    KIND,
    STATE_DIM,
    STATE_NAMES,
    translational_derivative,
)
from torch_gtddp.training.features import smooth_norm
from torch_gtddp.training.model import mlp
from torch_gtddp.training.thrust_map import GRAVITY, ThrustMap

RATES_DIM = 3
WIND_DIM = 3
ROLLOUT_INPUT_DIM = CONTROL_DIM + RATES_DIM  # u and the body rates, as training rolls out
OUTPUT_DIM = 3
FEATURE_NAMES = (
    "airspeed_body_x", "airspeed_body_y", "airspeed_body_z",
    "gravity_body_x", "gravity_body_y", "gravity_body_z",
    "body_rate_p", "body_rate_q", "body_rate_r",
    "specific_thrust",
)  # fmt: skip
FEATURE_DIM = len(FEATURE_NAMES)
# Products in which the aerodynamic forces are linear, with sqrt(s) standing for a rotor speed
# (thrust grows with its square): rotor drag sqrt(s) v_a, frame drag |v_a| v_a, lift, hub motion;
# and s, s^2 themselves, with which a linear head corrects what the identified thrust map misses.
AERO_PRODUCT_NAMES = (
    tuple(f"sqrt_thrust_x_airspeed_{a}" for a in "xyz") + tuple(f"airspeed_norm_x_airspeed_{a}" for a in "xyz")
    + ("airspeed_x_squared", "airspeed_y_squared", "airspeed_x_times_y")
    + tuple(f"sqrt_thrust_x_body_rate_{a}" for a in "pqr")
    + ("specific_thrust", "specific_thrust_squared")
)
ACTIVATIONS = {"silu": nn.SiLU, "tanh": nn.Tanh, "softplus": nn.Softplus}


@dataclass(frozen=True)
class TranslationalConfig:
    """What the translational model is; saved in every checkpoint.

    Attributes:
        hidden_sizes: widths of the MLP's hidden layers; () for no network (the linear head alone).
        activation: "silu", "tanh" or "softplus".
        wind_input: the features see the airspeed R^T (vel - wind) rather than R^T vel.
        rates_input: the features see the body rates (else zeros).
        gravity: g [m/s^2].
        aero_products: add `AERO_PRODUCT_NAMES` to the features.
        linear_head: add a linear map of the normalised aero products (``aero_products`` must be
            on) to the output, zero at the start (see `training.model.LearnedModelConfig`).
    """

    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "silu"
    wind_input: bool = False
    rates_input: bool = True
    gravity: float = GRAVITY
    aero_products: bool = False
    linear_head: bool = False

    def __post_init__(self) -> None:
        sizes = tuple(self.hidden_sizes)
        if not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in sizes):
            raise ValueError(f"hidden_sizes: expected a tuple of positive ints, got {self.hidden_sizes!r}")
        object.__setattr__(self, "hidden_sizes", sizes)
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation: expected one of {tuple(ACTIVATIONS)}, got {self.activation!r}")
        for name in ("wind_input", "rates_input", "aero_products", "linear_head"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected a bool, got {getattr(self, name)!r}")
        if self.linear_head and not self.aero_products:
            raise ValueError("linear_head: the linear head reads the aero products: set aero_products=True")
        if not (isinstance(self.gravity, (int, float)) and self.gravity > 0):
            raise ValueError(f"gravity: expected a positive number, got {self.gravity!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TranslationalConfig":
        return cls(**{**d, "hidden_sizes": tuple(d.get("hidden_sizes", ()))})


def translational_features(x: Tensor, u_in: Tensor, rates: Tensor, wind: Tensor, gravity: float) -> Tensor:
    """(..., 10) features in `FEATURE_NAMES` order.

    Args:
        x: (..., 6) [pos, vel]; u_in: (..., 4) [s - g, euler]; rates: (..., 3) body rates;
        wind: (..., 3) world wind [m/s]. Leading dims broadcast.
    """
    rotation = rotation_matrix(u_in[..., 1:4])
    airspeed_body = (rotation * (x[..., 3:6] - wind).unsqueeze(-1)).sum(-2)  # R^T (vel - wind)
    gravity_body = rotation[..., 2, :]
    thrust = (u_in[..., :1] + gravity)
    parts = (airspeed_body, gravity_body, rates, thrust)
    batch_shape = torch.broadcast_shapes(*(p.shape[:-1] for p in parts))
    return torch.cat([p.expand(*batch_shape, p.shape[-1]) for p in parts], dim=-1)


def translational_aero_products(features: Tensor) -> Tensor:
    """`AERO_PRODUCT_NAMES` (..., 14) from the basic features (..., 10)."""
    airspeed, rates, thrust = features[..., 0:3], features[..., 6:9], features[..., 9:10]
    rotor = thrust.clamp_min(0.0).sqrt()
    lift = torch.stack((airspeed[..., 0] ** 2, airspeed[..., 1] ** 2, airspeed[..., 0] * airspeed[..., 1]), dim=-1)
    frame = smooth_norm(airspeed) * airspeed
    return torch.cat((rotor * airspeed, frame, lift, rotor * rates, thrust, thrust * thrust), dim=-1)


def analytic_translational_derivative(x: Tensor, u_in: Tensor, gravity: float = GRAVITY) -> Tensor:
    """dx/dt of the analytic translational model (`torch_gtddp.models.translational`). (..., 6)."""
    return translational_derivative(x, u_in, gravity)


class LearnedTranslationalDynamics(nn.Module):
    """``dx/dt = F(x, u, v, t)`` on the translational state; see the module docstring.

    Attributes:
        config: the `TranslationalConfig`.
        thrust_map: the identified `ThrustMap` (from log commands to ``s``), or None.
        state_dim: 6; control_dim: 4; m_v: 4 (v adds to u); batched: True (leading dims broadcast).
        body_rates, wind: (3,) buffers the features see in ``forward`` (not saved).
    """

    state_dim = STATE_DIM
    control_dim = CONTROL_DIM
    m_v = CONTROL_DIM
    batched = True
    kind = KIND
    state_names = STATE_NAMES
    input_names = INPUT_NAMES

    def __init__(self, config: TranslationalConfig = TranslationalConfig(), thrust_map: ThrustMap | None = None):
        super().__init__()
        if not isinstance(config, TranslationalConfig):
            raise ValueError(f"config: expected a TranslationalConfig, got {type(config).__name__}")
        self.config = config
        self.thrust_map = thrust_map
        feature_dim = FEATURE_DIM + (len(AERO_PRODUCT_NAMES) if config.aero_products else 0)
        # A zero last layer: start as the analytic model plus the mean residual.
        self.network = mlp(feature_dim, config.hidden_sizes, OUTPUT_DIM, ACTIVATIONS[config.activation],
                           zero_last=True)  # fmt: skip
        self.linear_columns = slice(FEATURE_DIM, feature_dim)
        if config.linear_head:
            self.linear_head = nn.Linear(len(AERO_PRODUCT_NAMES), OUTPUT_DIM, dtype=torch.float64)
            nn.init.zeros_(self.linear_head.weight)
            nn.init.zeros_(self.linear_head.bias)
        else:
            self.linear_head = None
        self.register_buffer("feature_mean", torch.zeros(feature_dim, dtype=torch.float64))
        self.register_buffer("feature_scale", torch.ones(feature_dim, dtype=torch.float64))
        self.register_buffer("output_mean", torch.zeros(OUTPUT_DIM, dtype=torch.float64))
        self.register_buffer("output_scale", torch.ones(OUTPUT_DIM, dtype=torch.float64))
        self.register_buffer("body_rates", torch.zeros(RATES_DIM, dtype=torch.float64), persistent=False)
        self.register_buffer("wind", torch.zeros(WIND_DIM, dtype=torch.float64), persistent=False)

    @torch.no_grad()
    def set_normalization(self, feature_mean: Tensor, feature_scale: Tensor, output_mean: Tensor,
                          output_scale: Tensor) -> None:  # fmt: skip
        """Network input = (features - mean) / scale, output = net * scale + mean; (F,), (F,), (3,), (3,)."""
        feature_dim = self.feature_mean.shape[0]
        for name, value, size in (("feature_mean", feature_mean, feature_dim), ("feature_scale", feature_scale,
                                  feature_dim), ("output_mean", output_mean, OUTPUT_DIM),
                                  ("output_scale", output_scale, OUTPUT_DIM)):  # fmt: skip
            if not isinstance(value, Tensor) or tuple(value.shape) != (size,) or not torch.isfinite(value).all():
                raise ValueError(f"{name}: expected a finite tensor of shape ({size},)")
            if name.endswith("scale") and not (value > 0).all():
                raise ValueError(f"{name}: expected positive entries, got {value.tolist()}")
            getattr(self, name).copy_(value.to(getattr(self, name)))

    def with_exogenous(self, body_rates=None, wind=None) -> "LearnedTranslationalDynamics":
        """A copy whose ``forward`` feeds these fixed body rates [rad/s] and wind [m/s, world] (3,) each."""
        other = copy.deepcopy(self)
        for name, value in (("body_rates", body_rates), ("wind", wind)):
            if value is not None:
                value = torch.as_tensor(value, dtype=other.wind.dtype)
                if tuple(value.shape) != (3,) or not torch.isfinite(value).all():
                    raise ValueError(f"{name}: expected a finite (3,) vector")
                getattr(other, name).copy_(value)
        return other

    def features(self, x: Tensor, u_in: Tensor, rates: Tensor, wind: Tensor) -> Tensor:
        """The network's features before normalisation (rates and wind zeroed where not inputs). (..., F)."""
        if not self.config.rates_input:
            rates = torch.zeros_like(rates)
        if not self.config.wind_input:
            wind = torch.zeros_like(wind)
        features = translational_features(x, u_in, rates, wind, self.config.gravity)
        if self.config.aero_products:
            features = torch.cat((features, translational_aero_products(features)), dim=-1)
        return features

    def learned_accelerations(self, x: Tensor, u_in: Tensor, rates: Tensor, wind: Tensor) -> Tensor:
        """The body-frame correction r in m/s^2. (..., 3)."""
        normalised = (self.features(x, u_in, rates, wind) - self.feature_mean) / self.feature_scale
        raw = self.network(normalised)
        if self.linear_head is not None:
            raw = raw + self.linear_head(normalised[..., self.linear_columns])
        return raw * self.output_scale + self.output_mean

    @property
    def feature_names(self) -> tuple[str, ...]:
        """The names of the features this model reads."""
        return FEATURE_NAMES + (AERO_PRODUCT_NAMES if self.config.aero_products else ())

    def state_derivative(self, x: Tensor, u_in: Tensor, rates: Tensor, wind: Tensor) -> Tensor:
        """dx/dt (..., 6) for x (..., 6), u_in (..., 4), body rates (..., 3), wind (..., 3)."""
        _check_last_dim("x", x, STATE_DIM)
        _check_last_dim("u", u_in, CONTROL_DIM)
        base = analytic_translational_derivative(x, u_in, self.config.gravity)
        rotation = rotation_matrix(u_in[..., 1:4])
        correction = (rotation * self.learned_accelerations(x, u_in, rates, wind)[..., None, :]).sum(-1)
        batch_shape = torch.broadcast_shapes(base.shape[:-1], correction.shape[:-1])
        return torch.cat((base[..., :3].expand(*batch_shape, 3), base[..., 3:] + correction), dim=-1)

    def rollout_derivative(self, x: Tensor, u7: Tensor, wind: Tensor) -> Tensor:
        """``derivative(x, u, wind)`` for held-input rollouts, u7 (..., 7) = [u (4), body rates (3)]."""
        return self.state_derivative(x, u7[..., :CONTROL_DIM], u7[..., CONTROL_DIM:], wind)

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | float | None = None) -> Tensor:
        """``F(x, u, v, t)`` for `Problem`: v (..., 4) adds to u; rates and wind from the buffers."""
        _check_last_dim("v", v, CONTROL_DIM)
        return self.state_derivative(x, u + v, self.body_rates, self.wind)

    def extra_repr(self) -> str:
        return f"config={self.config}"


def analytic_rollout_derivative(gravity: float = GRAVITY):
    """The analytic translational model as ``derivative(x, u7, wind)`` for held-input rollouts."""
    return lambda x, u7, wind: analytic_translational_derivative(x, u7[..., :CONTROL_DIM], gravity)


def _check_last_dim(name: str, tensor: Tensor, size: int) -> None:
    if not isinstance(tensor, Tensor) or tensor.shape[-1:] != (size,):
        got = tuple(tensor.shape) if isinstance(tensor, Tensor) else type(tensor).__name__
        raise ValueError(f"{name}: expected shape (..., {size}), got {got}")
