"""A learned quadrotor model: an MLP for the accelerations, a drop-in ``dynamics`` for `Problem`.

Two forms (``LearnedModelConfig.form``), both on the 16-state model of
`torch_gtddp.models.quadrotor` (x = [pos, euler ZXY, vel, body_rates, rotor_speeds]):

* ``"residual"``: ``dx/dt = f_analytic(x, u_in) + S r(features)``. The analytic model keeps
  everything it gets right (kinematics, gravity, rotor thrust and moments, the motors);
  the network r corrects the translational and angular accelerations, the rows S places
  them in (velocity rows 6:9, body-rate rows 9:12).
* ``"full"``: the network gives those 6 accelerations itself; the kinematic rows
  (pos_dot = vel, euler_dot = W^-1 omega) and the motor rows stay analytic.

The network reads the body-frame features of `training.features` and returns the
translational acceleration in the BODY frame (rotated to the world by R here) and the
angular acceleration in the body frame. Body-frame outputs make the learned part
yaw-equivariant, like the aerodynamics it learns; a world-frame output from yaw-free
features could not be.

Where the maximiser acts (``adversary``):

* ``"control"`` (default, the paper's eq. 44): ``v`` (4,) adds to ``u``, ``u_in = u + v``,
  and enters f_analytic's G and the features' input. The wind the features see is the
  fixed `wind` attribute (still air unless set with `with_wind`).
* ``"wind"``: ``v`` (3,) IS the wind velocity [m/s], world frame, seen by the features'
  airspeed; ``u_in = u``. Only for models with ``wind_input=True``.

Feature and output normalisation are buffers, so they move with ``.to(device, dtype)``
and are saved in the state_dict. The model works under torch.func (vmap, jacrev,
hessian) in eval mode; the activations are smooth so Jacobians and Hessians are
continuous.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from torch_gtddp.models.adversary import with_fixed_wind
from torch_gtddp.models.quadrotor import (
    BODY_RATES,
    EULER,
    STATE_DIM,
    VELOCITY,
    QuadrotorDynamics,
    rotation_matrix,
)
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.training.features import (
    AERO_PRODUCT_NAMES,
    ALL_FEATURE_GROUPS,
    BASIC_FEATURE_GROUPS,
    INPUT_DIM,
    WIND_DIM,
    aero_products,
    body_frame_features,
    feature_columns,
)

FORMS = ("residual", "full")
ACTIVATIONS = {"silu": nn.SiLU, "tanh": nn.Tanh, "softplus": nn.Softplus}
ADVERSARIES = ("control", "wind")
OUTPUT_DIM = 6  # translational acceleration (body frame), angular acceleration (body frame)


@dataclass(frozen=True)
class LearnedModelConfig:
    """What the learned model is; saved in every checkpoint.

    Attributes:
        vehicle: preset name for `vehicle_params` ("rotorpy-hummingbird", "grasp"); its
            analytic model is the residual form's base and gives both forms their
            kinematic and motor rows.
        form: "residual" (analytic model plus a learned correction) or "full" (learned
            accelerations).
        hidden_sizes: widths of the MLP's hidden layers; () for no network at all (the linear
            head, if any, is then the whole learned part).
        activation: "silu", "tanh" or "softplus"; smooth, for continuous derivatives.
        wind_input: the features see the airspeed R^T (vel - wind) rather than R^T vel.
        adversary: "control" (v (4,) adds to u) or "wind" (v (3,) is the wind, m/s,
            world frame; needs wind_input).
        features: the feature groups the network reads (`training.features.FEATURE_GROUPS`).
        linear_head: add a linear map of the normalised ``aero_products`` (which must be
            among the features) to the network's output, zero at the start: the drag terms
            are linear in them, and a linear map extrapolates them beyond the airspeeds of
            the training flights. The basic features stay out of it, where a linear trend
            learned from one distribution of flights need not hold in another.
    """

    vehicle: str = "rotorpy-hummingbird"
    form: str = "residual"
    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "silu"
    wind_input: bool = False
    adversary: str = "control"
    features: tuple[str, ...] = BASIC_FEATURE_GROUPS
    linear_head: bool = False

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ValueError(f"form: expected one of {FORMS}, got {self.form!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation: expected one of {tuple(ACTIVATIONS)}, got {self.activation!r}")
        if self.adversary not in ADVERSARIES:
            raise ValueError(f"adversary: expected one of {ADVERSARIES}, got {self.adversary!r}")
        if self.adversary == "wind" and not self.wind_input:
            raise ValueError(
                "adversary: 'wind' needs wind_input=True (the model must see the wind), got wind_input=False"
            )
        sizes = tuple(self.hidden_sizes)
        if not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in sizes):
            raise ValueError(f"hidden_sizes: expected a tuple of positive ints, got {self.hidden_sizes!r}")
        object.__setattr__(self, "hidden_sizes", sizes)
        groups = tuple(self.features)
        feature_columns(groups)  # raises ValueError naming an unknown group
        object.__setattr__(self, "features", tuple(g for g in ALL_FEATURE_GROUPS if g in groups))
        if not isinstance(self.wind_input, bool):
            raise ValueError(f"wind_input: expected a bool, got {self.wind_input!r}")
        if not isinstance(self.linear_head, bool):
            raise ValueError(f"linear_head: expected a bool, got {self.linear_head!r}")
        if self.linear_head and "aero_products" not in self.features:
            raise ValueError("linear_head: the linear head reads the aero_products, which features must include")
        vehicle_params(self.vehicle)  # raises ValueError naming an unknown vehicle

    def to_dict(self) -> dict:
        """JSON-ready dict; `LearnedModelConfig(**d)` rebuilds it."""
        d = asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        d["features"] = list(self.features)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "LearnedModelConfig":
        d = dict(d)
        d["hidden_sizes"] = tuple(d.get("hidden_sizes", ()))
        # Checkpoints written before the feature groups existed read the basic features.
        d["features"] = tuple(d.get("features", BASIC_FEATURE_GROUPS))
        return cls(**d)


class LearnedQuadrotorDynamics(nn.Module):
    """``dx/dt = F(x, u, v, t)`` with learned accelerations; see the module docstring.

    Inputs broadcast over leading dims, so it serves one sample (as the solver's vmap
    calls it) or a batch (``Problem(..., batched=True)``). The state's dtype must be the
    module's (``model.to(torch.float64)``).

    Attributes:
        config: the `LearnedModelConfig`.
        analytic: the vehicle's `QuadrotorDynamics`.
        state_dim: 16; control_dim: 4; m_v: 4 ("control") or 3 ("wind").
        wind: (3,) buffer, the fixed wind [m/s] the features see in "control" mode with
            wind input (zeros = still air); not saved in checkpoints, set with `with_wind`.
    """

    time_invariant = True  # t is ignored

    state_dim = STATE_DIM
    control_dim = INPUT_DIM

    def __init__(self, config: LearnedModelConfig = LearnedModelConfig()) -> None:
        super().__init__()
        if not isinstance(config, LearnedModelConfig):
            raise ValueError(f"config: expected a LearnedModelConfig, got {type(config).__name__}")
        self.config = config
        self.analytic = QuadrotorDynamics(vehicle_params(config.vehicle))
        columns = feature_columns(config.features)
        self.register_buffer("feature_index", torch.tensor(columns, dtype=torch.long), persistent=False)
        feature_dim = len(columns)
        self.network = mlp(feature_dim, config.hidden_sizes, OUTPUT_DIM, ACTIVATIONS[config.activation],
                           zero_last=config.form == "residual")  # fmt: skip
        # The columns of the aero products among the features read (they come last).
        self.linear_columns = slice(feature_dim - len(AERO_PRODUCT_NAMES), feature_dim)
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
        self.register_buffer("wind", torch.zeros(WIND_DIM, dtype=torch.float64), persistent=False)

    @property
    def m_v(self) -> int:
        """Size of the maximiser's input: 4 in the control channel, 3 for the wind."""
        return INPUT_DIM if self.config.adversary == "control" else WIND_DIM

    # ------------------------------------------------------------ normalisation
    @torch.no_grad()
    def set_normalization(
        self, feature_mean: Tensor, feature_scale: Tensor, output_mean: Tensor, output_scale: Tensor
    ) -> None:
        """Set the buffers: network input = (features - mean) / scale, output = net * scale + mean.

        Args:
            feature_mean, feature_scale: (F,), F the number of features read (17 for all); scales > 0.
            output_mean, output_scale: (6,) body-frame (accel, angular accel); scales > 0.
        """
        feature_dim = self.feature_mean.shape[0]
        for name, value, size in (
            ("feature_mean", feature_mean, feature_dim),
            ("feature_scale", feature_scale, feature_dim),
            ("output_mean", output_mean, OUTPUT_DIM),
            ("output_scale", output_scale, OUTPUT_DIM),
        ):
            if not isinstance(value, Tensor) or tuple(value.shape) != (size,) or not torch.isfinite(value).all():
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"{name}: expected a finite tensor of shape ({size},), got {got}")
            if name.endswith("scale") and not (value > 0).all():
                raise ValueError(f"{name}: expected positive entries, got {value.tolist()}")
            buffer = getattr(self, name)
            buffer.copy_(value.to(dtype=buffer.dtype, device=buffer.device))

    def with_wind(self, wind: Tensor | tuple[float, float, float]) -> "LearnedQuadrotorDynamics":
        """A copy whose features see this fixed wind [m/s, world] in "control" mode.

        Args:
            wind: (3,) wind velocity.
        """
        if not self.config.wind_input:
            raise ValueError("wind: this model has no wind input (wind_input=False); a fixed wind would be ignored")
        return with_fixed_wind(self, wind)

    # ------------------------------------------------------------------ dynamics
    def features(self, x: Tensor, u_in: Tensor, wind: Tensor) -> Tensor:
        """The features the network reads (the config's groups), before normalisation. (..., F)."""
        features = body_frame_features(x, u_in, wind)
        if "aero_products" in self.config.features:
            features = torch.cat((features, aero_products(features)), dim=-1)
        if self.feature_index.shape[0] == features.shape[-1]:
            return features
        return features.index_select(-1, self.feature_index)

    def learned_accelerations(self, x: Tensor, u_in: Tensor, wind: Tensor) -> Tensor:
        """The network's output in physical units: (..., 6) = body-frame (accel, angular accel).

        Args:
            x: (..., 16) state; u_in: (..., 4) input entering the vehicle; wind: (..., 3) world.
        """
        if not self.config.wind_input:
            wind = torch.zeros_like(wind)  # the model was built blind to the wind
        features = self.features(x, u_in, wind)
        normalised = (features - self.feature_mean) / self.feature_scale
        raw = self.network(normalised)
        if self.linear_head is not None:
            raw = raw + self.linear_head(normalised[..., self.linear_columns])
        return raw * self.output_scale + self.output_mean

    def state_derivative(self, x: Tensor, u_in: Tensor, wind: Tensor) -> Tensor:
        """dx/dt for an input entering the vehicle and an explicit wind.

        Args:
            x: (..., 16) state.
            u_in: (..., 4) wrench deviation from hover that reaches the vehicle (u, or u + v).
            wind: (..., 3) wind velocity [m/s], world frame (ignored without wind input).

        Returns:
            (..., 16) state derivative; leading dims broadcast.
        """
        _check_last_dim("x", x, STATE_DIM)
        _check_last_dim("u", u_in, INPUT_DIM)
        _check_last_dim("wind", wind, WIND_DIM)
        base = self.analytic(x, u_in, torch.zeros_like(u_in))
        learned = self.learned_accelerations(x, u_in, wind)
        rotation = rotation_matrix(x[..., EULER])
        accel_world = (rotation * learned[..., None, :3]).sum(-1)  # R a_body
        angular = learned[..., 3:]
        if self.config.form == "residual":
            accel_world = base[..., VELOCITY] + accel_world
            angular = base[..., BODY_RATES] + angular
        batch_shape = torch.broadcast_shapes(base.shape[:-1], accel_world.shape[:-1])
        parts = (base[..., :6], accel_world, angular, base[..., 12:])
        return torch.cat([p.expand(*batch_shape, p.shape[-1]) for p in parts], dim=-1)

    def forward(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | float | None = None) -> Tensor:
        """``F(x, u, v, t)`` for `Problem`; time-invariant, ``t`` is ignored.

        Args:
            x: (..., 16) state.
            u: (..., 4) minimiser input, wrench deviation from hover.
            v: (..., m_v) maximiser input: (..., 4) added to u ("control"), or (..., 3)
                the wind velocity [m/s], world frame ("wind").
            t: time (unused).

        Returns:
            (..., 16) state derivative.
        """
        _check_last_dim("v", v, self.m_v)
        if self.config.adversary == "control":
            return self.state_derivative(x, u + v, self.wind)
        return self.state_derivative(x, u, v)

    def jacobians(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | float | None = None
                  ) -> tuple[Tensor, Tensor, Tensor]:
        """F_x (..., 16, 16), F_u (..., 16, 4), F_v (..., 16, m_v) in closed form
        (`training.model_jacobians`), which the solver uses instead of torch.func."""
        from torch_gtddp.training.model_jacobians import learned_jacobians

        return learned_jacobians(self, x, u, v)

    def linearized_step(self, x: Tensor, u: Tensor, v: Tensor, t: Tensor | None = None, *,
                        rate_offset: Tensor | None = None, **step) -> tuple | None:
        """The step map ``step["integrator"]`` of length ``step["dt"]`` and its Jacobians at the knots
        x (M, 16), with ``rate_offset`` (M, 16) added to the rate, in one numba kernel, or None where
        the torch path must run (`input_linearized_step`)."""
        if self.config.adversary == "control":
            return self.input_linearized_step(x, u, v, self.wind, "input", rate_offset=rate_offset, **step)
        return self.input_linearized_step(x, u, v, torch.zeros_like(self.wind), "wind", rate_offset=rate_offset,
                                          **step)

    def input_linearized_step(self, x: Tensor, u: Tensor, v: Tensor, wind: Tensor, v_enters: str, **step
                              ) -> tuple | None:
        """`state_derivative`'s step and its Jacobians (x_next, A, B_u, B_v) at the knots x (M, 16) under
        u (M, 4) and the wind (M, 3) or (3,), v (M, m_v) added to the input ("input"), to the wind
        ("wind") or nowhere ("none"); None where the torch path must run
        (`training.learned_step.linearized_step`, imported at the first call)."""
        from torch_gtddp.training.learned_step import linearized_step

        return linearized_step(self, x, u, v, wind, v_enters, **step)

    def input_jacobians(self, x: Tensor, u_in: Tensor, wind: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The Jacobians of `state_derivative` by x (..., 16, 16), by u_in (..., 16, 4) and by the
        wind (..., 16, 3), in closed form."""
        from torch_gtddp.training.model_jacobians import input_jacobians

        return input_jacobians(self, x, u_in, wind)

    def extra_repr(self) -> str:
        return f"config={self.config}"


class NoNetwork(nn.Module):
    """The network of a model without one: zeros (..., outputs), no parameters."""

    def __init__(self, outputs: int) -> None:
        super().__init__()
        self.outputs = outputs

    def forward(self, features: Tensor) -> Tensor:
        # zeros_like keeps dtype, device and vmap's batching of the input.
        return torch.zeros_like(features[..., :1]).expand(*features.shape[:-1], self.outputs)


def mlp(inputs: int, hidden_sizes: tuple[int, ...], outputs: int, activation, *, zero_last: bool) -> nn.Module:
    """A float64 MLP (a `NoNetwork` for ``hidden_sizes == ()``); a zero last layer starts a residual at 0."""
    if not hidden_sizes:
        return NoNetwork(outputs)
    layers: list[nn.Module] = []
    width = inputs
    for size in hidden_sizes:
        layers += [nn.Linear(width, size, dtype=torch.float64), activation()]
        width = size
    last = nn.Linear(width, outputs, dtype=torch.float64)
    if zero_last:
        # Start as the analytic model (plus the mean residual, through output_mean).
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
    return nn.Sequential(*layers, last)


def freeze(model: LearnedQuadrotorDynamics) -> LearnedQuadrotorDynamics:
    """Eval mode with parameters that need no gradient, as torch.func and the solver want."""
    model.eval()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model


def _check_last_dim(name: str, tensor: Tensor, size: int) -> None:
    if not isinstance(tensor, Tensor) or tensor.shape[-1:] != (size,):
        got = tuple(tensor.shape) if isinstance(tensor, Tensor) else type(tensor).__name__
        raise ValueError(f"{name}: expected shape (..., {size}), got {got}")
