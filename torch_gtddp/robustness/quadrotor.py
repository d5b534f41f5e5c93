"""GT-DDP against DDP on the paper's two tracking paths, flown in rotorpy and with a sling load.

Settings are fixed here, before any outcome was looked at (docs/results.md). Each path (the
figure-eight and the inclined circle, `torch_gtddp.models.figure8`) is solved once with DDP
and once with GT-DDP (the control-channel game at the problem's default R_v) on the analytic
model of rotorpy's hummingbird, by the discrete method (RK4, dt = 0.01, the registry's
defaults). Both policies then fly every case, the same seeds and initial errors for both
(common random numbers):

- "wind 4.4 m/s": a constant lateral wind of 4.4 m/s (the paper's 9.8 mph) along +y, rotorpy;
- "dryden": Dryden gusts, mean 2 m/s along +y, realised intensity (1, 1, 0.3) m/s, rotorpy;
- "payload +21 %": the vehicle 21 % heavier than modelled, rotorpy;
- "sling load": 21 % of the vehicle's mass on a 0.57 m cable, our own 16-state model with
  the cable-suspended mass (`torch_gtddp.models.payload.SlingLoad`: rotorpy has none), so
  without rotorpy's aerodynamics.

A run starts off the path by an initial position error drawn N(0, sigma^2) per axis and is
scored by its position RMSE against the path over one period. Run 0's path is kept, every
fifth sample, for the figures.

The R_v sweep solves GT-DDP at each ``rv_sweep`` value (at the default
value it takes the main table's policy and runs) for one path and case (fixed here: the
figure-eight in the 4.4 m/s wind, the paper's fan) and flies it with the same runs, DDP
being the R_v -> infinity limit. A solve that does not converge is flown all the same (its
last accepted iterate is a feasible trajectory with gains) and its
status is reported beside it. Every case is a `torch_gtddp.flight.cases.FlightCase` of the
offline policy: rotorpy's batched simulator (aero on, 100 Hz, dopri5), the sling load our
own model (RK4, 5 substeps a step); each policy is solved once and flown in every case.

Both tables are flight sweeps (`torch_gtddp.sweeps`, `cases_spec` and `rv_sweep_spec`): the
rotorpy cases of both policies fly as one batched flight of 600 runs a path (the policy and
the vehicle's mass per run), and their chunks are stored as they finish.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from torch_gtddp.models.figure8 import PATHS
from torch_gtddp.models.registry import PROBLEMS
from torch_gtddp.statistics import mean_confidence_interval
from torch_gtddp.sweeps import Axis, SweepSpec, run_sweep

POLICIES = ("DDP", "GT-DDP")
CASES = ("wind 4.4 m/s", "dryden", "payload +21 %", "sling load")
METRICS = ("rmse", "crashed", "positions", "policy_status", "policy_iterations")
CHUNK = 600  # runs per batched flight: the three rotorpy cases of both policies at 100 runs each


@dataclass(frozen=True)
class QuadrotorRobustnessSettings:
    """The experiment."""

    paths: tuple[str, ...] = ("figure8", "inclined_circle")
    cases: tuple[str, ...] = CASES
    runs: int = 100
    seed: int = 0
    initial_error_std: float = 0.05  # m, per axis
    wind_speed: float = 4.4  # m/s, along +y
    dryden_mean: tuple[float, float, float] = (0.0, 2.0, 0.0)
    dryden_intensity: tuple[float, float, float] = (1.0, 1.0, 0.3)
    payload_ratio: float = 0.21
    sling_length: float = 0.57
    max_iter: int | None = None  # None: the registry's default for the path
    horizon: float | None = None  # s; None: one period of each path (short ones are for tests)
    rv_sweep: tuple[float, ...] = (5.0, 10.0, 20.0, 50.0, 200.0, 1000.0)  # R_v / R_u; () skips the sweep
    rv_sweep_path: str = "figure8"
    rv_sweep_case: str = "wind 4.4 m/s"

    def __post_init__(self) -> None:
        for path in self.paths:
            if path not in PATHS:
                raise ValueError(f"paths: expected names from {tuple(PATHS)}, got {path!r}")
        for case in self.cases:
            if case not in CASES:
                raise ValueError(f"cases: expected names from {CASES}, got {case!r}")
        if self.rv_sweep_path not in PATHS:
            raise ValueError(f"rv_sweep_path: expected one of {tuple(PATHS)}, got {self.rv_sweep_path!r}")
        if self.rv_sweep_case not in CASES:
            raise ValueError(f"rv_sweep_case: expected one of {CASES}, got {self.rv_sweep_case!r}")
        if not all(isinstance(r, (int, float)) and 0 < r < float("inf") for r in self.rv_sweep):
            raise ValueError(f"rv_sweep: expected positive finite weights, got {self.rv_sweep!r}")
        if not isinstance(self.runs, int) or self.runs < 2:
            raise ValueError(f"runs: expected an integer >= 2, got {self.runs!r}")


def disturbance_settings(case: str, settings: QuadrotorRobustnessSettings) -> dict:
    """The flight case fields of one disturbance case (rotorpy's batched truth, or for the sling
    load our own model)."""
    if case == "wind 4.4 m/s":
        return {"wind": {"kind": "constant", "vector": [0.0, settings.wind_speed, 0.0]}}
    if case == "dryden":
        return {"wind": {"kind": "dryden", "vector": list(settings.dryden_mean),
                         "intensity": list(settings.dryden_intensity)}}
    if case == "payload +21 %":
        return {"mass_scale": 1.0 + settings.payload_ratio}
    return {"sling": True, "sling_ratio": settings.payload_ratio, "sling_length": settings.sling_length}


def _common(settings: QuadrotorRobustnessSettings) -> dict:
    fixed = {"controller": "policy", "start_error": settings.initial_error_std}
    if settings.horizon is not None:
        fixed["duration"] = settings.horizon
    if settings.max_iter is not None:
        fixed["max_iter"] = settings.max_iter
    return fixed


def cases_spec(settings: QuadrotorRobustnessSettings) -> SweepSpec:
    """The main table as a flight sweep: every path, case and policy, ``runs`` draws each."""
    return SweepSpec(
        name="robustness quadrotor", task="flight", fixed=_common(settings), draws=settings.runs, seed=settings.seed,
        axes=(Axis("path", values=settings.paths),
              Axis("case", bundles={case: disturbance_settings(case, settings) for case in settings.cases}),
              Axis("adversary", values=(False, True))),
        metrics=METRICS, chunk=CHUNK)


def rv_sweep_spec(settings: QuadrotorRobustnessSettings, weights: tuple[float, ...], with_ddp: bool) -> SweepSpec:
    """The R_v sweep as a flight sweep on one path and case: GT-DDP at each weight (labels
    "R_v=W"), and DDP (label "DDP") with ``with_ddp``."""
    fixed = {**_common(settings), "path": settings.rv_sweep_path, "adversary": True,
             **disturbance_settings(settings.rv_sweep_case, settings)}
    bundles = {f"R_v={float(w):g}": {"R_v": float(w)} for w in weights}
    if with_ddp:
        bundles["DDP"] = {"adversary": False}
    return SweepSpec(name="robustness quadrotor R_v sweep", task="flight", fixed=fixed, draws=settings.runs,
                     seed=settings.seed, axes=(Axis("policy", bundles=bundles),), metrics=METRICS, chunk=CHUNK)


def _rows(columns: dict, **match) -> dict:
    """The rows (by draw) of a results table's ``columns`` (name -> values) whose axes equal ``match``."""
    keep = [i for i in range(len(columns["draw"])) if all(columns[k][i] == v for k, v in match.items())]
    keep.sort(key=lambda i: columns["draw"][i])
    return {name: [values[i] for i in keep] for name, values in columns.items()}


def _rmse(rows: dict) -> Tensor:
    """Position RMSE [m] (R,) of a policy's runs, NaN for a run that crashed."""
    rmse = torch.tensor(rows["rmse"], dtype=torch.float64)
    return torch.where(torch.tensor(rows["crashed"]), torch.nan, rmse)


def _solve_summary(rows: dict) -> dict:
    return {"status": rows["policy_status"][0], "iterations": rows["policy_iterations"][0]}


def _positions(rows: dict) -> list:
    """Run 0's flown positions, every fifth sample, JSON-ready (T', 3)."""
    flat = rows["positions"][0]
    return [flat[i:i + 3] for i in range(0, len(flat), 3)]


def run_quadrotor_experiment(settings: QuadrotorRobustnessSettings = QuadrotorRobustnessSettings(),
                             folder: str | Path | None = None, *, progress: bool = False, backend: str = "local",
                             address: str | None = None) -> dict:
    """Fly both policies in every case of every path, and the R_v sweep, as flight sweeps
    (`torch_gtddp.sweeps`), and summarise (a JSON-ready dict).

    ``table[path][case][policy]``: the position RMSE's mean and 95 % CI over the runs that did
    not crash, their count, and ``vs_ddp``: the paired difference GT-DDP - DDP.
    ``flown[path][case][policy]``: run 0's positions, every fifth sample. ``solves[path][policy]``:
    the offline solve's status and iterations. ``rv_sweep``: ``{"path", "case", "DDP": cell,
    "points": [{"R_v", "solve", "rmse", "vs_ddp", "crashed"}]}`` with cells as in ``table``
    (absent when ``settings.rv_sweep`` is empty). ``timing``: the sweeps' seconds.

    ``folder`` keeps the sweeps' chunks (``cases/`` and ``rv_sweep/``), so that an interrupted
    study resumes where it stopped; None: a temporary folder. ``backend`` and ``address`` as
    for `run_sweep`.
    """
    started = time.perf_counter()
    default = float(PROBLEMS[settings.rv_sweep_path].defaults["R_v"])
    in_main = settings.rv_sweep_path in settings.paths and settings.rv_sweep_case in settings.cases
    weights = tuple(w for w in settings.rv_sweep if not (in_main and float(w) == default))
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch if folder is None else folder)
        options = dict(backend=backend, address=address, progress=progress, overwrite=True)
        main = run_sweep(cases_spec(settings), root / "cases", **options).raise_if_failed().table.to_pydict()
        extra = None
        if weights or (settings.rv_sweep and not in_main):
            extra = run_sweep(rv_sweep_spec(settings, weights, with_ddp=not in_main), root / "rv_sweep",
                              **options).raise_if_failed().table.to_pydict()
    report = {"settings": dataclasses.asdict(settings), "solves": {}, "table": {}, "flown": {}}
    for path in settings.paths:
        report["table"][path], report["flown"][path] = {}, {}
        for case in settings.cases:
            rows = {name: _rows(main, path=path, case=case, adversary=name == "GT-DDP") for name in POLICIES}
            report["table"][path][case] = _summarise({name: _rmse(r) for name, r in rows.items()})
            report["flown"][path][case] = {name: _positions(r) for name, r in rows.items()}
        report["solves"][path] = {name: _solve_summary(r) for name, r in rows.items()}
    if settings.rv_sweep:
        path, case = settings.rv_sweep_path, settings.rv_sweep_case
        ddp_rows = _rows(main, path=path, case=case, adversary=False) if in_main else _rows(extra, policy="DDP")
        sweep = {"path": path, "case": case, "DDP": _rmse_cell(_rmse(ddp_rows)), "points": []}
        for weight in settings.rv_sweep:
            if in_main and float(weight) == default:
                rows = _rows(main, path=path, case=case, adversary=True)
            else:
                rows = _rows(extra, policy=f"R_v={float(weight):g}")
            row = _summarise({"DDP": _rmse(ddp_rows), "GT-DDP": _rmse(rows)})["GT-DDP"]
            sweep["points"].append({"R_v": float(weight), "solve": _solve_summary(rows), **row})
        report["rv_sweep"] = sweep
    report["timing"] = {"sweeps_s": time.perf_counter() - started}
    return report


def _rmse_cell(values: Tensor) -> dict:
    """One policy's runs (R,): the RMSE's mean and CI over the runs that did not crash, and their count."""
    flown = values[torch.isfinite(values)]
    return {"rmse": mean_confidence_interval(flown).as_dict() if flown.numel() >= 2 else None,
            "crashed": int((~torch.isfinite(values)).sum())}


def _summarise(rmse: dict[str, Tensor]) -> dict:
    row = {name: _rmse_cell(values) for name, values in rmse.items()}
    both = torch.isfinite(rmse["DDP"]) & torch.isfinite(rmse["GT-DDP"])
    if int(both.sum()) >= 2:
        row["GT-DDP"]["vs_ddp"] = mean_confidence_interval(rmse["GT-DDP"][both] - rmse["DDP"][both]).as_dict()
    return row


def _cell(c: dict | None) -> str:
    return "-" if c is None else f"{c['mean']:.4f} [{c['ci_low']:.4f}, {c['ci_high']:.4f}]"


def format_table(report: dict) -> str:
    """Position RMSE mean [95 % CI] per path, case and policy, with GT-DDP - DDP, and the R_v sweep."""
    lines = [f"position RMSE [m], mean [95 % CI] over {report['settings']['runs']} runs",
             f"{'path':<16}{'case':<16}{'DDP':>28}{'GT-DDP':>28}{'GT-DDP - DDP':>28}"]
    for path, cases in report["table"].items():
        for case, row in cases.items():
            picked = (row["DDP"].get("rmse"), row["GT-DDP"].get("rmse"), row["GT-DDP"].get("vs_ddp"))
            crashed = row["DDP"]["crashed"] + row["GT-DDP"]["crashed"]
            lines.append(f"{path:<16}{case:<16}" + "".join(f"{_cell(c):>28}" for c in picked)
                         + (f"  ({crashed} crashed)" if crashed else ""))
    sweep = report.get("rv_sweep")
    if sweep:
        ddp = _cell(sweep["DDP"]["rmse"])
        lines += ["", f"R_v sweep: {sweep['path']}, {sweep['case']} (R_v in units of R_u; DDP: {ddp})",
                  f"{'R_v':>8}{'solve':>26}{'GT-DDP':>28}{'GT-DDP - DDP':>28}"]
        for point in sweep["points"]:
            solve_text = f"{point['solve']['status']} in {point['solve']['iterations']}"
            crashed = f"  ({point['crashed']} crashed)" if point["crashed"] else ""
            lines.append(f"{point['R_v']:>8g}{solve_text:>26}{_cell(point.get('rmse')):>28}"
                         f"{_cell(point.get('vs_ddp')):>28}{crashed}")
    return "\n".join(lines)


