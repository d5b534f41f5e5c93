"""The "problem" sweep task: a registered problem solved in batches, one member per point.

A point's settings are the problem factory's keywords and `SolverOptions` fields; points that
share them form one group, and a group's points differ only in their start: axes named
``dx0_<i>`` move component i of the problem's start (an offset), so they are batch members
of one `solve`. Metrics: the solve's per-member figures.
"""

from __future__ import annotations

import dataclasses
import inspect
import re

import numpy as np
import torch

from torch_gtddp.core.options import SolverOptions
from torch_gtddp.core.problem import Problem
from torch_gtddp.core.result import Status
from torch_gtddp.models.registry import PROBLEMS, SOLVER_FIELDS, problem_spec
from torch_gtddp.solver.methods import METHODS
from torch_gtddp.solver.solve import solve
from torch_gtddp.sweeps.plan import group_settings

# Each metric's column type in the results table.
METRICS = {"cost": "float64", "iterations": "int64", "status": "string", "converged": "bool",
           "final_error": "float64", "no_saddle_knots": "int64"}
# Factory keywords a sweep does not set: the batch and its starts are the sweep's own.
MEMBER_KEYWORDS = ("batch", "spread", "theta0", "start_positions", "start_errors", "dtype", "device")
DTYPES = {"float64": torch.float64, "float32": torch.float32}
START_AXIS = re.compile(r"dx0_(\d+)$")
DEFAULT_CHUNK = {"pendulum": 4096}  # the pendulum's CPU saturates near B = 4096 (benchmarks/batch_scaling.py)


def factory_keywords(name: str) -> dict:
    """The problem's settable factory keywords with their defaults."""
    parameters = inspect.signature(PROBLEMS[name].factory).parameters
    return {k: p.default for k, p in parameters.items() if k not in MEMBER_KEYWORDS}


def _check_value(where: str, value, default) -> None:
    """A setting's value against the type of its default (a bool, a number, a string)."""
    if isinstance(default, bool):
        ok, expected = isinstance(value, bool), "true or false"
    elif isinstance(default, (int, float)):
        ok, expected = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
    elif isinstance(default, str):
        ok, expected = isinstance(value, str), "a string"
    else:
        return
    if not ok:
        raise ValueError(f"{where}: expected {expected}, got {value!r}")


class ProblemTask:
    name = "problem"
    metrics = METRICS

    def member_axes(self, spec) -> tuple[str, ...]:
        return tuple(a.name for a in spec.axes if START_AXIS.match(a.name))

    def default_chunk(self, spec) -> int:
        return DEFAULT_CHUNK.get(spec.problem, 256)

    def validate(self, spec) -> None:
        if spec.problem is None:
            raise ValueError(f"problem: the problem task needs one of {tuple(PROBLEMS)}")
        pspec = problem_spec(spec.problem)
        keywords = factory_keywords(spec.problem)
        n = len(pspec.state_names)
        settable = {**keywords, "dtype": "float64", "device": "cpu"}

        def check_setting(where: str, name: str, value) -> None:
            if name in settable:
                _check_value(where, value, settable[name])
                if name == "dtype" and value not in DTYPES:
                    raise ValueError(f"{where}: expected one of {tuple(DTYPES)}, got {value!r}")
            elif name not in SOLVER_FIELDS:
                raise ValueError(f"{where}: not a setting of the {spec.problem} problem; expected one of "
                                 f"{tuple(settable)}, a SolverOptions field, or dx0_<i> (i < {n})")

        for name, value in spec.fixed.items():
            if name in SOLVER_FIELDS and name not in settable:
                raise ValueError(f"fixed.{name}: a solver option; put it under [solver]")
            check_setting(f"fixed.{name}", name, value)
        for name in spec.solver:
            if name not in SOLVER_FIELDS:
                raise ValueError(f"solver.{name}: not a SolverOptions field; expected one of {SOLVER_FIELDS}")
        for axis in spec.axes:
            match = START_AXIS.match(axis.name)
            if match:
                if int(match.group(1)) >= n:
                    raise ValueError(f"axes.{axis.name}: the {spec.problem} problem's state has {n} components")
                if axis.bundles is not None:
                    raise ValueError(f"axes.{axis.name}: a start offset takes values or random draws, not bundles")
                for value in axis.values or ():
                    _check_value(f"axes.{axis.name}.values", value, 0.0)
                continue
            if axis.is_random:
                raise ValueError(f"axes.{axis.name}: random draws vary the batch members, so they are for "
                                 f"start offsets dx0_<i>; give {axis.name} a list of values")
            for label in axis.labels:
                where = f"axes.{axis.name}" + (f".bundles.{label}" if axis.bundles is not None else ".values")
                for name, value in axis.settings_at(label).items():
                    check_setting(where + ("" if axis.bundles is None else f".{name}"), name, value)
        for metric in spec.metrics:
            if metric not in METRICS:
                raise ValueError(f"metrics: the problem task records {tuple(METRICS)}, got {metric!r}")
        for _, settings in group_settings(spec):
            try:
                self.options(spec, settings)
            except ValueError as error:
                raise ValueError(f"solver: {error}") from error

    def options(self, spec, settings: dict) -> SolverOptions:
        """The solver options of a group: the method's fixed settings over the problem's defaults,
        then the spec's [solver] and the group's own."""
        pspec = PROBLEMS[spec.problem]
        factory = self.factory_settings(spec, settings)
        solver = {**spec.solver, **{k: v for k, v in settings.items() if k in SOLVER_FIELDS}}
        method_name = solver.get("method", "discrete")
        if method_name not in METHODS:
            raise ValueError(f"method: expected one of {tuple(METHODS)}, got {method_name!r}")
        fixed = METHODS[method_name].fixed_settings
        defaults = pspec.solver_defaults(method_name, factory)
        chosen = {k: v for k, v in defaults.items() if k in SOLVER_FIELDS}
        return SolverOptions(**{**chosen, **fixed, **solver, "method": method_name})

    def factory_settings(self, spec, settings: dict) -> dict:
        """The factory's keywords of a group: the problem's defaults, then the group's."""
        keywords = factory_keywords(spec.problem)
        defaults = {k: v for k, v in PROBLEMS[spec.problem].defaults.items() if k in keywords}
        return {**defaults, **{k: v for k, v in settings.items() if k in keywords}}

    def batch_key(self, settings: dict) -> None:
        """Groups differ in what a solve shares (costs, horizon, options): never one batch."""
        return None

    def run(self, spec, parts: list[tuple[dict, dict, np.ndarray]]) -> list[dict]:
        """Solve one chunk: its one part's P points as the members of one batched solve; its
        metric columns (P,) each."""
        (settings, members, draws), = parts
        factory = self.factory_settings(spec, settings)
        dtype = DTYPES[settings.get("dtype", "float64")]
        device = settings.get("device", "cpu")
        if isinstance(factory.get("model"), str):
            from torch_gtddp.training.checkpoint import load_model

            factory["model"] = load_model(factory["model"])
        problem = PROBLEMS[spec.problem].factory(**factory, batch=1, dtype=dtype, device=device)
        x0 = problem.x0.expand(len(draws), problem.n).clone()
        for name, offsets in members.items():
            x0[:, int(START_AXIS.match(name).group(1))] += torch.as_tensor(offsets, dtype=dtype, device=device)
        problem = with_starts(problem, x0)
        result = solve(problem, options=self.options(spec, settings))
        target = PROBLEMS[spec.problem].target(problem)
        final = result.x[:, -1]
        columns = {
            "cost": result.cost,
            "iterations": result.iterations,
            "status": [s.value for s in result.status],
            "converged": [s is Status.CONVERGED for s in result.status],
            "final_error": (final - (0 if target is None else target[-1])).norm(dim=-1),
            "no_saddle_knots": result.no_saddle_knots,
        }
        return [{k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
                 for k, v in columns.items() if k in spec.metrics}]


def with_starts(problem: Problem, x0: torch.Tensor) -> Problem:
    """``problem`` (one member) with the starts ``x0`` (B, n): its initial controls, parameters
    and boxes repeated for every member."""
    B = x0.shape[0]

    def repeat(value):
        return None if value is None else value.expand(B, *value.shape[1:]).clone()

    boxes = {name: None if getattr(problem, name) is None else tuple(repeat(side) for side in getattr(problem, name))
             for name in ("u_bounds", "v_bounds")}
    return dataclasses.replace(problem, x0=x0, u_init=repeat(problem.u_init), v_init=repeat(problem.v_init),
                               params=repeat(problem.params), **boxes)
