"""A sweep's description: `SweepSpec` and its axes, read from TOML or built in Python, checked before anything runs.

A spec names a task (a registered problem, or a closed-loop flight case), the task's settings
held for every point, the axes that vary, the Monte Carlo draws, the solver options and the
metrics to record. Its points are the product of the grid axes' values times ``draws``
draws; a random axis takes one value per draw, from a generator seeded by the spec's seed
and the axis's name, so every grid point sees the same draws (paired comparisons).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package
    import tomli as tomllib

from torch_gtddp.core.checks import require_int

DISTRIBUTIONS = {"uniform": ("low", "high"), "normal": ("mean", "std")}
SPEC_KEYS = ("name", "task", "problem", "fixed", "solver", "axes", "draws", "seed", "metrics", "chunk", "retries",
             "threads")
AXIS_KEYS = ("values", "bundles", "random", "low", "high", "mean", "std")


@dataclass(frozen=True)
class Axis:
    """One dimension of a sweep.

    Exactly one of:
        values: the grid's values, each set as the setting ``name``;
        bundles: label -> settings: the grid's values are the labels, and each sets every
            setting of its table (``{"payload +21 %": {"mass_scale": 1.21}}``);
        random: "uniform" (``low``, ``high``) or "normal" (``mean``, ``std``): one value per draw.
    """

    name: str
    values: tuple | None = None
    bundles: dict | None = None
    random: str | None = None
    params: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        where = f"axes.{self.name}"
        given = [key for key in ("values", "bundles", "random") if getattr(self, key) is not None]
        if len(given) != 1:
            raise ValueError(f"{where}: expected exactly one of values, bundles or random, got {given or 'none'}")
        if self.values is not None:
            if not isinstance(self.values, (tuple, list)) or len(self.values) == 0:
                raise ValueError(f"{where}.values: expected a non-empty list, got {self.values!r}")
            if len(set(map(_canonical, self.values))) != len(self.values):
                raise ValueError(f"{where}.values: expected distinct values, got {list(self.values)!r}")
            object.__setattr__(self, "values", tuple(self.values))
        if self.bundles is not None:
            if not isinstance(self.bundles, dict) or not self.bundles:
                raise ValueError(f"{where}.bundles: expected a non-empty table of label = {{settings}}, "
                                 f"got {self.bundles!r}")
            for label, settings in self.bundles.items():
                if not isinstance(settings, dict) or not settings:
                    raise ValueError(f"{where}.bundles.{label}: expected a non-empty table of settings, "
                                     f"got {settings!r}")
        if self.random is not None:
            if self.random not in DISTRIBUTIONS:
                raise ValueError(f"{where}.random: expected one of {tuple(DISTRIBUTIONS)}, got {self.random!r}")
            names = DISTRIBUTIONS[self.random]
            if self.params is None or len(self.params) != 2 or not all(
                isinstance(p, (int, float)) and not isinstance(p, bool) and math.isfinite(p) for p in self.params
            ):
                raise ValueError(f"{where}: a {self.random} axis needs finite {names[0]} and {names[1]}, "
                                 f"got {self.params!r}")
            a, b = (float(p) for p in self.params)
            if (self.random == "uniform" and not a < b) or (self.random == "normal" and not b >= 0):
                raise ValueError(f"{where}: expected {'low < high' if self.random == 'uniform' else 'std >= 0'}, "
                                 f"got {names[0]} = {a!r}, {names[1]} = {b!r}")
            object.__setattr__(self, "params", (a, b))

    @property
    def is_random(self) -> bool:
        return self.random is not None

    @property
    def labels(self) -> tuple:
        """The grid's values as they appear in the results table (a bundle's labels)."""
        return tuple(self.bundles) if self.bundles is not None else self.values

    def settings_at(self, label) -> dict:
        """The settings one grid value sets."""
        return dict(self.bundles[label]) if self.bundles is not None else {self.name: label}

    def draw(self, count: int, seed: int) -> np.ndarray:
        """The random axis's values for draws 0..count-1 (count,): the same for any chunking."""
        stream = int.from_bytes(hashlib.sha256(self.name.encode()).digest()[:8], "little")
        rng = np.random.default_rng([seed, stream])
        a, b = self.params
        return rng.uniform(a, b, count) if self.random == "uniform" else rng.normal(a, b, count)

    def as_dict(self) -> dict:
        if self.random is not None:
            keys = DISTRIBUTIONS[self.random]
            return {"random": self.random, keys[0]: self.params[0], keys[1]: self.params[1]}
        return {"values": list(self.values)} if self.values is not None else {"bundles": self.bundles}


@dataclass(frozen=True)
class SweepSpec:
    """A sweep.

    Attributes:
        name: a label for tables and plots.
        task: "problem" (a registered problem, solved in batches) or "flight" (closed-loop
            runs of a `torch_gtddp.flight.cases.FlightCase`).
        problem: the registered problem's name (task "problem").
        fixed: the task's settings held for every point (the problem factory's keywords, or
            the flight case's fields).
        solver: `SolverOptions` fields (task "problem").
        axes: the dimensions that vary, in table order.
        draws: Monte Carlo draws per grid point (a flight task's runs); 1 without any.
        seed: seeds every random axis and a flight case's start errors and gusts.
        metrics: what to record per point (the task lists what it can).
        chunk: points per batched call; None: the task's default.
        retries: attempts after a chunk's first that fails before it is reported.
        threads: torch threads per chunk (1: results independent of the backend).
    """

    name: str
    task: str
    axes: tuple[Axis, ...] = ()
    problem: str | None = None
    fixed: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)
    draws: int = 1
    seed: int = 0
    metrics: tuple[str, ...] = ()
    chunk: int | None = None
    retries: int = 2
    threads: int = 1

    def __post_init__(self) -> None:
        from torch_gtddp.sweeps.tasks import task_named

        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name: expected a non-empty string, got {self.name!r}")
        require_int("draws", self.draws, 1)
        require_int("seed", self.seed, 0)
        require_int("retries", self.retries, 0)
        require_int("threads", self.threads, 1)
        if self.chunk is not None:
            require_int("chunk", self.chunk, 1)
        for name in ("fixed", "solver"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name}: expected a table of settings, got {getattr(self, name)!r}")
        axes = tuple(self.axes)
        if not all(isinstance(a, Axis) for a in axes):
            raise ValueError("axes: expected Axis values")
        names = [a.name for a in axes]
        if len(set(names)) != len(names):
            raise ValueError(f"axes: expected distinct names, got {names}")
        object.__setattr__(self, "axes", axes)
        if isinstance(self.metrics, str) or not self.metrics:
            raise ValueError(f"metrics: expected a non-empty list of names, got {self.metrics!r}")
        object.__setattr__(self, "metrics", tuple(self.metrics))
        for name, data in (("fixed", self.fixed), ("solver", self.solver),
                           ("axes", {a.name: a.as_dict() for a in axes})):
            try:
                json.dumps(data, allow_nan=False)
            except (TypeError, ValueError) as error:
                raise ValueError(f"{name}: expected plain values (numbers, strings, booleans, lists, tables), "
                                 f"as in a TOML file: {error}") from error
        if any(a.is_random for a in axes) and self.draws < 2:
            raise ValueError(f"draws: random axes need draws >= 2, got {self.draws}")
        task_named(self.task).validate(self)

    @property
    def grid_axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if not a.is_random)

    @property
    def random_axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if a.is_random)

    @property
    def points(self) -> int:
        return self.draws * math.prod(len(a.labels) for a in self.grid_axes)

    def as_dict(self) -> dict:
        """The spec as plain data (what `spec_from_dict` reads)."""
        return {"name": self.name, "task": self.task, "problem": self.problem, "fixed": self.fixed,
                "solver": self.solver, "axes": {a.name: a.as_dict() for a in self.axes}, "draws": self.draws,
                "seed": self.seed, "metrics": list(self.metrics), "chunk": self.chunk, "retries": self.retries,
                "threads": self.threads}

    def results_fingerprint(self) -> dict:
        """What every chunk's results depend on, whatever its grid point: the task, its settings,
        the random axes, the draws' seed, the metrics and the threads."""
        return {"task": self.task, "problem": self.problem, "fixed": self.fixed, "solver": self.solver,
                "random": {a.name: a.as_dict() for a in self.random_axes}, "seed": self.seed,
                "metrics": list(self.metrics), "threads": self.threads}


def _canonical(value) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def digest(data) -> str:
    """A short stable hash of JSON-able ``data``."""
    return hashlib.sha256(_canonical(data).encode()).hexdigest()[:20]


def _axis_from_table(name: str, table) -> Axis:
    if not isinstance(table, dict):
        raise ValueError(f"axes.{name}: expected a table (values = [...], bundles, or random = ...), got {table!r}")
    unknown = sorted(set(table) - set(AXIS_KEYS))
    if unknown:
        raise ValueError(f"axes.{name}.{unknown[0]}: unknown key; expected some of {AXIS_KEYS}")
    random = table.get("random")
    params = None
    if random in DISTRIBUTIONS:
        a, b = DISTRIBUTIONS[random]
        params = (table.get(a), table.get(b))
    elif random is None and any(key in table for key in ("low", "high", "mean", "std")):
        raise ValueError(f"axes.{name}: low/high/mean/std belong to a random axis; add random = \"uniform\" or "
                         f"\"normal\"")
    values = table.get("values")
    return Axis(name=name, values=tuple(values) if isinstance(values, list) else values,
                bundles=table.get("bundles"), random=random, params=params)


def spec_from_dict(data: dict) -> SweepSpec:
    """A `SweepSpec` from plain data (a parsed TOML file); a bad field is refused by name."""
    if not isinstance(data, dict):
        raise ValueError(f"spec: expected a table, got {type(data).__name__}")
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown field; expected some of {SPEC_KEYS}")
    for required in ("name", "task", "metrics"):
        if required not in data:
            raise ValueError(f"{required}: missing (a spec needs name, task and metrics)")
    axes = data.get("axes", {})
    if not isinstance(axes, dict):
        raise ValueError(f"axes: expected a table of axis tables, got {axes!r}")
    metrics = data["metrics"]
    return SweepSpec(name=data["name"], task=data["task"], problem=data.get("problem"),
                     fixed=data.get("fixed", {}), solver=data.get("solver", {}),
                     axes=tuple(_axis_from_table(n, t) for n, t in axes.items()),
                     draws=data.get("draws", 1), seed=data.get("seed", 0),
                     metrics=tuple(metrics) if isinstance(metrics, list) else metrics,
                     chunk=data.get("chunk"), retries=data.get("retries", 2), threads=data.get("threads", 1))


def load_spec(path: str | Path) -> SweepSpec:
    """Read a TOML sweep spec; a parse error or a bad field is a ValueError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"spec: no such file {str(path)!r}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"spec: {path} is not valid TOML: {error}") from error
    try:
        return spec_from_dict(data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error
