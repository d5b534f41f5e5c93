"""Fit a `LearnedQuadrotorDynamics` to flight logs: one-step plus multi-step loss, AdamW, early stop.

Loss per optimiser step (both terms are dimensionless, about 1 for a model that is as
wrong as the analytic one):

* one-step: the network's body-frame accelerations against the central-difference
  targets (minus the analytic model's, in residual form), each component divided by the
  output scale (its spread over the training samples);
* multi-step: windows of `window_duration` seconds rolled out from the logged state under
  the logged inputs (and wind) held over each step, integrated with torchdiffeq's fixed
  step rk4 (`rollout_substeps` steps per log step), against the logged pose, velocity and
  body rates; each group (pos, euler, vel, body rates) is divided by the analytic model's
  RMS error on the training windows, so no group dominates by its units.

Why rk4 with two substeps per log step: see `training.rollout` (5 ms motors).

AdamW with a cosine learning-rate schedule, early stopping on the validation loss (the
best epoch's weights are returned), everything seeded.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
from matplotlib.figure import Figure
from torch import Tensor
from tqdm.auto import tqdm

from torch_gtddp.models.quadrotor import EULER, QuadrotorDynamics, rotation_matrix
from torch_gtddp.training.dataset import (
    OneStepSamples,
    Windows,
    flight_tensors,
    one_step_samples,
    rollout_windows,
    split_flights,
)
from torch_gtddp.training.features import BASIC_FEATURE_GROUPS
from torch_gtddp.training.logs import FlightLog
from torch_gtddp.training.model import LearnedModelConfig, LearnedQuadrotorDynamics, freeze
from torch_gtddp.training.rollout import analytic_derivative, rollout_held_inputs

DTYPES = {"float32": torch.float32, "float64": torch.float64}
SELECTIONS = ("total", "one_step", "last")
ONE_STEP_LOSSES = ("mse", "huber")
LINEAR_FITS = ("zero", "huber")
HUBER_TUNING = 1.345  # robust standard deviations: 95 % efficiency on Gaussian errors
IRLS_ITERATIONS = 30
# State groups of the rollout loss: (name, slice of the 16-vector). Rotor speeds are left
# out: their rows are analytic and exact in both forms, the network cannot change them.
ROLLOUT_GROUPS = (
    ("position", slice(0, 3)),
    ("euler", slice(3, 6)),
    ("velocity", slice(6, 9)),
    ("body_rates", slice(9, 12)),
)


@dataclass(frozen=True)
class TrainingOptions:
    """How to train; saved in the checkpoint's metadata.

    Attributes:
        epochs: most epochs; each is `steps_per_epoch` optimiser steps.
        steps_per_epoch: optimiser steps per epoch; each takes a 1/steps_per_epoch share
            of the one-step samples, so an epoch sees every sample once.
        rollout_steps_per_epoch: how many of those steps add the multi-step loss on a batch
            of `rollout_batch_size` random windows. Rollouts cost about 100x a one-step
            batch (240 model calls, backpropagated), so they are spread thinly.
        learning_rate: AdamW's initial step.
        final_learning_rate_ratio: the cosine schedule ends at learning_rate times this.
        weight_decay: AdamW's decoupled weight decay (per unit learning rate). Measured on
            held-out rotorpy flights with wind input (translational RMSE cut): 16 flights,
            0 -> 0.5: 88.9 -> 89.6 % (1.0 underfits: 88.0 %); 32 flights, 0 -> 0.5: 88.7 ->
            91.8 %, where without decay the train loss ends 100x below validation.
        gradient_clip: largest gradient norm per step (0: no clipping). A rollout through
            a window that starts to diverge gives a huge gradient that wrecks the network
            in one step (seen: loss 0.14 -> 4.9 within an epoch without clipping).
        rollout_weight: weight of the multi-step loss (0: one-step loss only).
        window_duration: length of the multi-step windows [s] (0.2-0.5 s).
        window_stride: spacing of the window starts [s].
        rollout_batch_size: windows per multi-step batch.
        rollout_substeps: rk4 steps per log step in the rollouts (see the module docstring).
        patience: epochs without a better validation loss before stopping. As many as
            the default epochs: with 2-5 validation flights the validation loss is noisy,
            and 12 stopped 32-flight runs at epoch 30-35, before the cosine schedule's low
            learning rates (held-out translational cut 89.3 %, against 91.8 % run to the end).
            The returned weights are the best validation epoch's either way.
        one_step_loss: "mse" (squared error) or "huber" (squared below ``huber_delta``, linear
            above, in units of each output's spread): samples the model cannot explain, such
            as the central differences across a rotor-saturating transient, pull the fit less.
            Measured (a 64 x 64 network on the fitted head, trained on `simulate`'s default
            flights, scored on the wide envelope's): rotational cut 74 % with Huber, 36 %
            with squared errors; translational 98.0 % and 97.5 %.
        huber_delta: where the Huber loss turns linear, in output spreads.
        linear_fit: how a model's linear head (on the aero products) starts: "zero", or
            "huber", a robust least-squares fit of the one-step targets in closed form
            (iteratively reweighted, Huber weights at 1.345 robust standard deviations) before
            the network trains on what it leaves. Measured on rotorpy flights: trained on the
            default generator's flights and scored on the wide envelope's, the fitted linear
            head alone cuts the translational and rotational errors by 98.3 % and 87.6 %,
            where the same head and network trained by gradient steps from zero reached 94 %
            and 56 %.
        linear_ridge: a ridge penalty on the fitted head's coefficients (per sample, in
            normalised units; 0: none). It shrinks the coefficients of products the training
            flights barely excite. Trained on the wide envelope's gentle flights and scored
            on `simulate`'s default ones (rotor-saturating transients), 1e-4 lifted the cuts
            from 59.8 % / -101.8 % (translational / rotational) to 87.4 % / 25.5 %; the other
            way it kept 98.3 % / 87.8 %; it costs the rotational cut within one distribution
            (default flights 56.8 -> 38.1 %, wide 94.2 -> 86.9 %). Chosen as the best mean
            over the four train / score pairs of 0, 1e-5, 3e-5, 1e-4 and 1e-3
            (docs/results_flight_logs.md).
        train_linear_head: whether the optimiser also moves the linear head after its fit
            (False keeps the closed-form fit, which weight decay would pull toward zero; with
            a 64 x 64 network on top, the rotational cut above was 74 % frozen, 54 % moved).
        selection: which epoch's weights are returned: "total" (the lowest validation loss,
            one-step plus weighted multi-step), "one_step" (the lowest validation one-step
            loss) or "last" (the final epoch; patience is then moot).
        validation_fraction, test_fraction: of the flights, split by flight.
        seed: seeds the split, the initial weights and the batches.
        device: "cpu" or "cuda".
        dtype: "float32" (faster) or "float64" for training; the model is returned in float64.
        threads: torch CPU threads while training (0: leave torch's setting). One is
            fastest here: the ops are small and a shared core hands work off slowly (a
            64x64 layer at batch 128 took 8 ms on 2 busy threads, 0.2 ms on one).
        progress: show a tqdm progress bar.
        time_limit_s: wall-clock seconds the optimiser loop may take (0: no limit). After the
            first epoch the epochs that fit in it are planned from that epoch's time, and the
            cosine schedule is shortened to end with them, so a run cut short still ends at a
            low learning rate; a later epoch that would overrun it is not started. An epoch
            is never cut in two, so the loop may overrun by up to about one epoch. A limited
            run depends on the machine's speed, an unlimited one only on the seed.
    """

    epochs: int = 60
    steps_per_epoch: int = 50
    rollout_steps_per_epoch: int = 1
    learning_rate: float = 3e-3
    final_learning_rate_ratio: float = 0.05
    weight_decay: float = 0.5
    gradient_clip: float = 1.0
    rollout_weight: float = 0.1
    window_duration: float = 0.3
    window_stride: float = 0.1
    rollout_batch_size: int = 64
    rollout_substeps: int = 2
    patience: int = 60
    one_step_loss: str = "huber"
    huber_delta: float = 1.0
    linear_fit: str = "huber"
    linear_ridge: float = 1e-4
    train_linear_head: bool = False
    selection: str = "total"
    validation_fraction: float = 0.15
    test_fraction: float = 0.15
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float32"
    threads: int = 1
    progress: bool = True
    time_limit_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("epochs", "steps_per_epoch", "rollout_batch_size", "rollout_substeps", "patience"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        for name in ("learning_rate", "window_duration", "window_stride"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        for name in ("rollout_weight", "weight_decay", "gradient_clip", "time_limit_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a number >= 0, got {value!r}")
        for name in ("rollout_steps_per_epoch", "threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name}: expected an int >= 0, got {value!r}")
        if self.rollout_steps_per_epoch > self.steps_per_epoch:
            raise ValueError(
                f"rollout_steps_per_epoch: expected at most steps_per_epoch = {self.steps_per_epoch}, "
                f"got {self.rollout_steps_per_epoch}"
            )
        if not 0 < self.final_learning_rate_ratio <= 1:
            raise ValueError(
                f"final_learning_rate_ratio: expected a number in (0, 1], got {self.final_learning_rate_ratio!r}"
            )
        if self.one_step_loss not in ONE_STEP_LOSSES:
            raise ValueError(f"one_step_loss: expected one of {ONE_STEP_LOSSES}, got {self.one_step_loss!r}")
        if not (isinstance(self.huber_delta, (int, float)) and self.huber_delta > 0):
            raise ValueError(f"huber_delta: expected a positive number, got {self.huber_delta!r}")
        if self.linear_fit not in LINEAR_FITS:
            raise ValueError(f"linear_fit: expected one of {LINEAR_FITS}, got {self.linear_fit!r}")
        if not (isinstance(self.linear_ridge, (int, float)) and math.isfinite(self.linear_ridge)
                and self.linear_ridge >= 0):  # fmt: skip
            raise ValueError(f"linear_ridge: expected a number >= 0, got {self.linear_ridge!r}")
        if not isinstance(self.train_linear_head, bool):
            raise ValueError(f"train_linear_head: expected a bool, got {self.train_linear_head!r}")
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection: expected one of {SELECTIONS}, got {self.selection!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype: expected one of {tuple(DTYPES)}, got {self.dtype!r}")
        if not isinstance(self.device, str) or self.device.split(":")[0] not in ("cpu", "cuda"):
            raise ValueError(f"device: expected 'cpu' or 'cuda[:i]', got {self.device!r}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device: {self.device!r} asked for but CUDA is not available")


@dataclass(frozen=True)
class TrainingReport:
    """What a training run did.

    Attributes:
        train_loss, validation_loss: per epoch (total loss).
        validation_one_step, validation_rollout: the two terms of the validation loss.
        best_epoch: 0-based epoch whose weights are returned.
        epochs_run: epochs done before the stop.
        stopped_early: whether patience ran out.
        wall_time_s: training time.
        split: flight indices {"train", "validation", "test"} into the given logs.
        sources: each log's source, in the given order.
        rollout_scales: the analytic model's RMS rollout error per state group.
        options: the `TrainingOptions` as a dict.
        epochs_planned: the epochs the run was to take: ``options.epochs``, or fewer where
            ``options.time_limit_s`` allowed fewer (0 for a model with nothing to train).
        cut_by_time_limit: whether the time limit stopped the run before ``options.epochs``.
    """

    train_loss: tuple[float, ...]
    validation_loss: tuple[float, ...]
    validation_one_step: tuple[float, ...]
    validation_rollout: tuple[float, ...]
    best_epoch: int
    epochs_run: int
    stopped_early: bool
    wall_time_s: float
    split: dict
    sources: tuple[str, ...]
    rollout_scales: dict
    options: dict = field(default_factory=dict)
    epochs_planned: int = 0
    cut_by_time_limit: bool = False


# ------------------------------------------------------------------ normalisation
def body_frame_targets(model: LearnedQuadrotorDynamics, samples: OneStepSamples) -> Tensor:
    """What the network should output at each sample: (S, 6) body-frame (accel, angular accel).

    Residual form: the central-difference accelerations minus the analytic model's; full
    form: the accelerations themselves. The translational part is rotated into the body.
    """
    accel, angular = samples.accel, samples.angular_accel
    if model.config.form == "residual":
        base = model.analytic(samples.x, samples.u, torch.zeros_like(samples.u))
        accel = accel - base[:, 6:9]
        angular = angular - base[:, 9:12]
    rotation = rotation_matrix(samples.x[:, EULER])
    accel_body = (rotation * accel.unsqueeze(-1)).sum(-2)  # R^T a
    return torch.cat((accel_body, angular), dim=-1)


def robust_linear_fit(
    features: Tensor, targets: Tensor, *, ridge: float = 0.0, iterations: int = IRLS_ITERATIONS
) -> tuple[Tensor, Tensor]:
    """Huber regression of each target column on the features, by iteratively reweighted least squares.

    Each iteration weighs a sample by ``min(1, c s / |r|)``, r its residual, s the column's
    robust spread (1.4826 median |r|) and c = `HUBER_TUNING`; samples far off the linear
    trend (a rotor-saturating transient's central differences) count as little as Huber's
    loss gives them. ``ridge`` adds ``ridge * S * |w|^2`` (not on the bias).

    Args:
        features: (S, F) regressors (normalised); targets: (S, k).

    Returns:
        (weight (k, F), bias (k,)) of ``targets ~ features @ weight.T + bias``.
    """
    design = torch.cat((features, torch.ones_like(features[:, :1])), dim=-1)
    penalty = ridge * design.shape[0] * torch.eye(design.shape[1], dtype=design.dtype, device=design.device)
    penalty[-1, -1] = 0.0
    weights = torch.ones_like(targets)
    for _ in range(iterations + 1):
        solution = torch.stack([torch.linalg.solve(design.T @ (design * weights[:, j : j + 1]) + penalty,
                                                   design.T @ (targets[:, j] * weights[:, j]))
                                for j in range(targets.shape[1])], dim=-1)  # fmt: skip
        residual = targets - design @ solution
        spread = 1.4826 * residual.abs().median(dim=0).values.clamp_min(1e-12)
        weights = torch.clamp(HUBER_TUNING * spread / residual.abs().clamp_min(1e-300), max=1.0)
    return solution[:-1].T.contiguous(), solution[-1].contiguous()


@torch.no_grad()
def fit_linear_head(model, features: Tensor, targets: Tensor, ridge: float = 0.0) -> None:
    """Set ``model.linear_head`` to the robust fit of the normalised targets on its normalised inputs.

    Args:
        model: a model with a linear head over the columns ``model.linear_columns`` of its features.
        features: (S, F) the model's features before normalisation; targets: (S, k) network targets.
    """
    normalised = (features - model.feature_mean) / model.feature_scale
    scaled = (targets - model.output_mean) / model.output_scale
    weight, bias = robust_linear_fit(normalised[:, model.linear_columns], scaled, ridge=ridge)
    model.linear_head.weight.copy_(weight)
    model.linear_head.bias.copy_(bias)


def fit_normalization(model: LearnedQuadrotorDynamics, samples: OneStepSamples, targets: Tensor) -> None:
    """Set the model's feature and output buffers from the training samples' mean and spread.

    A feature that never varies (the wind, without wind input, or a constant input) gets
    scale 1, so it passes through unscaled instead of being divided by zero.
    """
    wind = samples.wind if model.config.wind_input else torch.zeros_like(samples.wind)
    features = model.features(samples.x, samples.u, wind)
    feature_scale = features.std(dim=0)
    varies = feature_scale > 1e-8 * (1 + features.abs().amax(0))
    feature_scale = torch.where(varies, feature_scale, torch.ones_like(feature_scale))
    output_scale = targets.std(dim=0).clamp_min(1e-6)
    model.set_normalization(features.mean(0), feature_scale, targets.mean(0), output_scale)


# -------------------------------------------------------------------------- losses
def penalty(errors: Tensor, kind: str = "mse", delta: float = 1.0) -> Tensor:
    """Mean of ``e^2`` ("mse") or of the Huber function (``e^2`` below ``delta``, ``2 delta |e| - delta^2``
    above: "huber") over all entries of scaled errors."""
    if kind == "mse":
        return (errors**2).mean()
    return 2.0 * torch.nn.functional.huber_loss(errors, torch.zeros_like(errors), delta=delta)


def one_step_loss(
    model: LearnedQuadrotorDynamics, samples: OneStepSamples, targets: Tensor, kind: str = "mse", delta: float = 1.0
) -> Tensor:
    """`penalty` of (network output - target) / output_scale over samples and 6 components."""
    predicted = model.learned_accelerations(samples.x, samples.u, samples.wind)
    return penalty((predicted - targets) / model.output_scale, kind, delta)


def rollout_group_errors(predicted: Tensor, logged: Tensor) -> dict[str, Tensor]:
    """Mean squared error per state group over windows and steps. (W, K+1, 16) each -> {group: ()}."""
    return {name: ((predicted[..., s] - logged[..., s]) ** 2).mean() for name, s in ROLLOUT_GROUPS}


def rollout_loss(model, windows: Windows, scales: dict[str, float], substeps: int) -> Tensor:
    """Sum over state groups of MSE / scale^2 of windows rolled out from their logged start."""
    predicted = rollout_held_inputs(
        model.state_derivative, windows.x[:, 0], windows.u, windows.wind, windows.dt, substeps
    )
    errors = rollout_group_errors(predicted, windows.x)
    return sum(errors[name] / scales[name] ** 2 for name, _ in ROLLOUT_GROUPS) / len(ROLLOUT_GROUPS)


def analytic_rollout_scales(dynamics: QuadrotorDynamics, windows: Windows, substeps: int) -> dict[str, float]:
    """RMS error of the analytic model per state group on these windows (floored, > 0)."""
    with torch.no_grad():
        predicted = rollout_held_inputs(
            analytic_derivative(dynamics), windows.x[:, 0], windows.u, windows.wind, windows.dt, substeps
        )
        errors = rollout_group_errors(predicted, windows.x)
    floors = {"position": 1e-4, "euler": 1e-4, "velocity": 1e-3, "body_rates": 1e-3}
    return {name: max(float(errors[name].sqrt()), floors[name]) for name, _ in ROLLOUT_GROUPS}


# ------------------------------------------------------------------------ training
# What `train_model` and the ``train`` command build unless told otherwise: the residual on the
# aero products, a linear head fitted in closed form, no network. Chosen by the error across
# distributions of flights (trained on `simulate`'s default flights, scored on a wider
# envelope's; docs/results_flight_logs.md has the sweep): every network trained on top of the
# fitted head, however small or short-trained, scored worse there than the head alone.
DEFAULT_MODEL_CONFIG = LearnedModelConfig(
    features=BASIC_FEATURE_GROUPS + ("aero_products",), linear_head=True, hidden_sizes=()
)  # frozen, so one shared default instance is safe


def train_model(
    logs: list[FlightLog],
    config: LearnedModelConfig = DEFAULT_MODEL_CONFIG,
    options: TrainingOptions = TrainingOptions(),
) -> tuple[LearnedQuadrotorDynamics, TrainingReport]:
    """Train a learned model on the flights; the test flights are held out (see `report.split`).

    Args:
        logs: flights of one vehicle, one common sampling step; at least 3 flights (one
            each for train, validation and test with the default fractions).
        config: the model to build.
        options: how to train.

    Returns:
        (model, report): the model at its best validation epoch, float64, on the CPU, in
        eval mode with frozen parameters; and the `TrainingReport`.
    """
    check_training_inputs(logs, config, LearnedModelConfig, options)
    with training_threads(options):
        return _train(logs, config, options)


def check_training_inputs(logs: list[FlightLog], config, config_type: type, options: TrainingOptions) -> None:
    """Refuse, by argument, what a training entry point cannot train on."""
    if not isinstance(config, config_type):
        raise ValueError(f"config: expected a {config_type.__name__}, got {type(config).__name__}")
    if not isinstance(options, TrainingOptions):
        raise ValueError(f"options: expected a TrainingOptions, got {type(options).__name__}")
    if not isinstance(logs, (list, tuple)) or not all(isinstance(log, FlightLog) for log in logs):
        raise ValueError("logs: expected a list of FlightLog")
    if config.wind_input and any(log.wind is None for log in logs):
        missing = [log.source for log in logs if log.wind is None][:3]
        raise ValueError(f"logs: wind_input=True needs logged wind, missing in {missing}")


@contextlib.contextmanager
def training_threads(options: TrainingOptions):
    """torch's thread count set to ``options.threads`` (0: left alone) while training, then restored."""
    previous = torch.get_num_threads()
    if options.threads:
        torch.set_num_threads(options.threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@dataclass(frozen=True)
class PreparedData:
    """What the optimiser loop trains on, for any model kind.

    Attributes:
        train_samples, val_samples: one-step sample dataclasses (tensor fields, first dim S).
        train_targets, val_targets: (S, k) network targets.
        train_windows, val_windows: rollout windows (tensor fields, first dim W), or None.
        scales: the rollout loss's per-group scales.
    """

    train_samples: object
    val_samples: object
    train_targets: Tensor
    val_targets: Tensor
    train_windows: object | None
    val_windows: object | None
    scales: dict


@dataclass(frozen=True)
class LossTerms:
    """A model kind's two losses: ``one_step(model, samples, targets)`` and
    ``rollout(model, windows, scales, substeps)`` (None: no multi-step loss)."""

    one_step: Callable
    rollout: Callable | None


def _train(logs: list[FlightLog], config: LearnedModelConfig, options: TrainingOptions):
    start_time = time.perf_counter()
    torch.manual_seed(options.seed)
    split = split_flights(
        len(logs), validation=options.validation_fraction, test=options.test_fraction, seed=options.seed
    )

    model = LearnedQuadrotorDynamics(config)
    flights = [flight_tensors(log, model.analytic) for log in logs]
    train_flights = [flights[i] for i in split.train]
    val_flights = [flights[i] for i in split.validation] or train_flights

    train_samples = one_step_samples(train_flights)
    val_samples = one_step_samples(val_flights)
    train_targets = body_frame_targets(model, train_samples)
    val_targets = body_frame_targets(model, val_samples)
    fit_normalization(model, train_samples, train_targets)
    if options.linear_fit == "huber" and model.linear_head is not None:
        wind = train_samples.wind if config.wind_input else torch.zeros_like(train_samples.wind)
        fit_linear_head(model, model.features(train_samples.x, train_samples.u, wind), train_targets,
                        options.linear_ridge)  # fmt: skip
    train_windows = val_windows = None
    scales: dict = {}
    if options.rollout_weight > 0:
        train_windows = rollout_windows(train_flights, options.window_duration, options.window_stride)
        val_windows = rollout_windows(val_flights, options.window_duration, options.window_stride)
        scales = analytic_rollout_scales(model.analytic, train_windows, options.rollout_substeps)
    data = PreparedData(train_samples, val_samples, train_targets, val_targets, train_windows, val_windows, scales)
    one_step = functools.partial(one_step_loss, kind=options.one_step_loss, delta=options.huber_delta)
    terms = LossTerms(one_step, rollout_loss)
    history, best_epoch, stopped_early = optimise(model, data, terms, options)
    report = training_report(history, best_epoch, stopped_early, start_time, split, logs, scales, options)
    return model, report


def optimise(model, data: PreparedData, terms: LossTerms, options: TrainingOptions) -> tuple[dict, int, bool]:
    """The optimiser loop: AdamW on the network (and the linear head unless its fit is kept), cosine
    schedule, gradient clipping, the
    model's best validation epoch kept (`TrainingOptions.selection`).

    The model is left on the CPU in float64, in eval mode with frozen parameters, holding the
    selected epoch's weights.

    Returns:
        (history {"train", "val", "val_one", "val_roll"}: per-epoch lists, the selected epoch,
        whether patience ran out).
    """
    generator = torch.Generator().manual_seed(options.seed)
    dtype, device = DTYPES[options.dtype], torch.device(options.device)
    model.to(device=device, dtype=dtype)
    train_samples, val_samples = _to(data.train_samples, device, dtype), _to(data.val_samples, device, dtype)
    train_targets, val_targets = data.train_targets.to(device, dtype), data.val_targets.to(device, dtype)
    use_rollout = terms.rollout is not None and options.rollout_weight > 0 and data.train_windows is not None
    if use_rollout:
        train_windows = _to(data.train_windows, device, dtype)
        val_windows = _to(data.val_windows, device, dtype)

    parameters = list(model.network.parameters())
    if getattr(model, "linear_head", None) is not None and options.train_linear_head:
        parameters += list(model.linear_head.parameters())
    if not parameters:
        # Nothing to optimise (no network, the linear head's fit kept): score the model as it is.
        return _score_only(model, data, terms, options, use_rollout)
    # AdamW: decoupled decay pulls every weight toward zero at the same rate whatever its
    # gradient scale; in residual form zero last-layer weights are the analytic model.
    optimizer = torch.optim.AdamW(parameters, lr=options.learning_rate, weight_decay=options.weight_decay)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=options.epochs, eta_min=options.learning_rate * options.final_learning_rate_ratio
    )
    steps = options.steps_per_epoch
    sample_batch = math.ceil(len(train_samples) / steps)
    rollout_count = options.rollout_steps_per_epoch if use_rollout else 0
    # The steps that add the multi-step loss, spread evenly over the epoch.
    rollout_steps = {round(i * steps / rollout_count) for i in range(rollout_count)} if rollout_count else set()

    history = {"train": [], "val": [], "val_one": [], "val_roll": [], "epochs_planned": options.epochs,
               "cut_by_time_limit": False}
    best = (math.inf, -1, None)
    stopped_early = False
    loop_start = time.perf_counter()
    bar = tqdm(range(options.epochs), desc="train", unit="epoch", disable=not options.progress, leave=False)
    for epoch in bar:
        model.train()
        sample_order = torch.randperm(len(train_samples), generator=generator).to(device)
        epoch_loss = 0.0
        for step in range(steps):
            idx = sample_order[step * sample_batch : (step + 1) * sample_batch]
            loss = terms.one_step(model, _take(train_samples, idx), train_targets[idx])
            if step in rollout_steps:
                count = min(options.rollout_batch_size, len(train_windows))
                widx = torch.randperm(len(train_windows), generator=generator)[:count].to(device)
                loss = loss + options.rollout_weight * terms.rollout(
                    model, _take(train_windows, widx), data.scales, options.rollout_substeps
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if options.gradient_clip:
                torch.nn.utils.clip_grad_norm_(parameters, options.gradient_clip)
            optimizer.step()
            epoch_loss += loss.item() / steps
        scheduler.step()

        model.eval()
        with torch.no_grad():
            val_one = float(terms.one_step(model, val_samples, val_targets))
            val_roll = (
                float(terms.rollout(model, val_windows, data.scales, options.rollout_substeps)) if use_rollout else 0.0
            )
        val_total = val_one + options.rollout_weight * val_roll
        for key, value in (("train", epoch_loss), ("val", val_total), ("val_one", val_one), ("val_roll", val_roll)):
            history[key].append(value)
        bar.set_postfix(train=f"{epoch_loss:.3g}", val=f"{val_total:.3g}")
        score = {"total": val_total, "one_step": val_one, "last": -epoch}[options.selection]
        if score < best[0]:
            best = (score, epoch, {k: v.detach().clone() for k, v in model.state_dict().items()})
        elif epoch - best[1] >= options.patience:
            stopped_early = True
            break
        done = epoch + 1
        if options.time_limit_s and done < options.epochs:
            elapsed = time.perf_counter() - loop_start
            if epoch == 0:
                # Planned from the first epoch's time, so the schedule can end within the limit.
                planned = max(1, min(options.epochs, math.floor(options.time_limit_s / elapsed)))
                history["epochs_planned"] = planned
                scheduler.T_max = planned
            if done >= history["epochs_planned"] or elapsed * (done + 1) / done > options.time_limit_s:
                history["cut_by_time_limit"] = True
                break
    bar.close()

    model.load_state_dict(best[2])
    model.to(device="cpu", dtype=torch.float64)
    freeze(model)
    return history, best[1], stopped_early


def _score_only(model, data: PreparedData, terms: LossTerms, options: TrainingOptions, use_rollout: bool):
    """`optimise`'s result for a model with nothing to train: one "epoch" of validation scores."""
    dtype, device = DTYPES[options.dtype], torch.device(options.device)
    model.eval()
    with torch.no_grad():
        train_one = float(terms.one_step(model, _to(data.train_samples, device, dtype),
                                         data.train_targets.to(device, dtype)))  # fmt: skip
        val_one = float(terms.one_step(model, _to(data.val_samples, device, dtype), data.val_targets.to(device, dtype)))
        val_roll = float(terms.rollout(model, _to(data.val_windows, device, dtype), data.scales,
                                       options.rollout_substeps)) if use_rollout else 0.0  # fmt: skip
    model.to(device="cpu", dtype=torch.float64)
    freeze(model)
    total = val_one + options.rollout_weight * val_roll
    history = {"train": [train_one], "val": [total], "val_one": [val_one], "val_roll": [val_roll],
               "epochs_planned": 0, "cut_by_time_limit": False}
    return history, 0, False


def training_report(history, best_epoch, stopped_early, start_time, split, logs, scales, options) -> TrainingReport:
    """The `TrainingReport` of a run of `optimise`."""
    return TrainingReport(
        train_loss=tuple(history["train"]),
        validation_loss=tuple(history["val"]),
        validation_one_step=tuple(history["val_one"]),
        validation_rollout=tuple(history["val_roll"]),
        best_epoch=best_epoch,
        epochs_run=len(history["train"]),
        stopped_early=stopped_early,
        wall_time_s=time.perf_counter() - start_time,
        split={"train": list(split.train), "validation": list(split.validation), "test": list(split.test)},
        sources=tuple(log.source for log in logs),
        rollout_scales=scales,
        options=vars(options).copy(),
        epochs_planned=history.get("epochs_planned", len(history["train"])),
        cut_by_time_limit=history.get("cut_by_time_limit", False),
    )


def _to(data, device: torch.device, dtype: torch.dtype):
    """The same dataclass with every tensor field moved to this device and dtype."""
    return type(data)(**{k: (v.to(device, dtype) if isinstance(v, Tensor) else v) for k, v in vars(data).items()})


def _take(data, idx: Tensor):
    """The same dataclass with every tensor field indexed by idx along dim 0."""
    return type(data)(**{k: (v[idx] if isinstance(v, Tensor) else v) for k, v in vars(data).items()})


# ---------------------------------------------------------------------- loss curve
def loss_curve_figure(report: TrainingReport) -> Figure:
    """Training and validation loss per epoch, log scale, best epoch marked."""
    figure = Figure(figsize=(6.4, 4.0), layout="constrained")
    axes = figure.add_subplot()
    epochs = range(1, report.epochs_run + 1)
    axes.semilogy(epochs, report.train_loss, label="train (total)")
    axes.semilogy(epochs, report.validation_loss, label="validation (total)")
    axes.semilogy(epochs, report.validation_one_step, "--", label="validation one-step")
    if any(report.validation_rollout):
        axes.semilogy(epochs, report.validation_rollout, ":", label="validation multi-step")
    axes.axvline(report.best_epoch + 1, color="0.5", linewidth=0.8, label=f"best epoch {report.best_epoch + 1}")
    axes.set_xlabel("epoch")
    axes.set_ylabel("loss (normalised)")
    axes.legend()
    return figure


def save_loss_curve(report: TrainingReport, path: str | Path, *, overwrite: bool = False) -> Path:
    """Write `loss_curve_figure` as a PNG; refuses to overwrite unless asked."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise ValueError(f"path: {path} exists; pass overwrite=True to replace it")
    loss_curve_figure(report).savefig(path, dpi=120)
    return path
