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

The R_v sweep (`run_rv_sweep`) solves GT-DDP at each ``rv_sweep`` value (at the default
value it takes the main table's policy and runs) for one path and case (fixed here: the
figure-eight in the 4.4 m/s wind, the paper's fan) and flies it with the same runs, DDP
being the R_v -> infinity limit. A solve that does not converge is flown all the same (its
last accepted iterate is a feasible trajectory with gains) and its
status is reported beside it. Every case is a `torch_gtddp.flight.cases.FlightCase` of the
offline policy: rotorpy's batched simulator (aero on, 100 Hz, dopri5), the sling load our
own model (RK4, 5 substeps a step); each policy is solved once and flown in every case.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import torch
from torch import Tensor
from tqdm import tqdm

from torch_gtddp.core.result import SolveResult
from torch_gtddp.flight.cases import FlightCase, fly_case, solved_policy
from torch_gtddp.flight.rotorpy_bridge import Wind
from torch_gtddp.models.figure8 import PATHS
from torch_gtddp.models.registry import PROBLEMS
from torch_gtddp.robustness.statistics import mean_confidence_interval

VEHICLE = "rotorpy-hummingbird"
POLICIES = ("DDP", "GT-DDP")
CASES = ("wind 4.4 m/s", "dryden", "payload +21 %", "sling load")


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


def case_of(path: str, case: str, adversary: bool, settings: QuadrotorRobustnessSettings,
            R_v: float | None = None) -> FlightCase:
    """The flight case of one path, case and policy (``R_v``: the game's weight over R_u; None:
    the path's default): the offline policy, the same runs (start errors and gusts) for every
    policy, in rotorpy (batched) or, for the sling load, our own model."""
    common = dict(path=path, controller="policy", adversary=adversary, R_v=R_v, runs=settings.runs,
                  seed=settings.seed, start_error=settings.initial_error_std, duration=settings.horizon,
                  max_iter=settings.max_iter)
    if case == "wind 4.4 m/s":
        return FlightCase(**common, wind=Wind.constant((0.0, settings.wind_speed, 0.0)))
    if case == "dryden":
        return FlightCase(**common, wind=Wind.dryden(settings.dryden_mean, settings.dryden_intensity))
    if case == "payload +21 %":
        return FlightCase(**common, mass_scale=1.0 + settings.payload_ratio)
    return FlightCase(**common, sling=True, sling_ratio=settings.payload_ratio, sling_length=settings.sling_length)


def solve_path(path: str, adversary: bool, settings: QuadrotorRobustnessSettings,
               R_v: float | None = None) -> SolveResult:
    """The path's DDP or GT-DDP solution from on the path, with the registry's defaults (the one
    its flight cases fly: `torch_gtddp.flight.cases.solved_policy`)."""
    case = case_of(path, settings.cases[0], adversary, settings, R_v)
    weight = PROBLEMS[path].defaults["R_v"] if R_v is None else R_v
    return solved_policy(path, adversary, weight, None, case.dt, case.flight_time, settings.max_iter)


def fly_policy_case(path: str, case: str, adversary: bool, settings: QuadrotorRobustnessSettings,
                    R_v: float | None = None) -> tuple[Tensor, Tensor]:
    """Position RMSE [m] (R,) of a policy's runs in ``case`` (NaN for a run that crashed), and run
    0's flown positions (T, 3)."""
    flight = fly_case(case_of(path, case, adversary, settings, R_v))
    return torch.where(flight.crashed, torch.nan, flight.rmse), flight.x[0, :, :3]


def _solve_summary(result: SolveResult) -> dict:
    return {"status": result.status[0].value, "iterations": int(result.iterations[0]), "cost": float(result.cost[0]),
            "wall_time_s": result.wall_time_s}


def _positions(run: Tensor) -> list:
    """Every fifth sample of a flown path (T, 3), JSON-ready."""
    return run[::5].tolist()


def run_quadrotor_experiment(settings: QuadrotorRobustnessSettings = QuadrotorRobustnessSettings()) -> dict:
    """Solve both policies per path, fly every case, summarise (a JSON-ready dict).

    ``table[path][case][policy]``: the position RMSE's mean and 95 % CI over the runs that did
    not crash, their count, and ``vs_ddp``: the paired difference GT-DDP - DDP.
    ``flown[path][case][policy]``: run 0's positions, every fifth sample. ``rv_sweep``: see
    `run_rv_sweep` (absent when ``settings.rv_sweep`` is empty). ``timing``: seconds spent
    solving and flying.
    """
    report: dict = {"settings": dataclasses.asdict(settings), "solves": {}, "table": {}, "flown": {},
                    "timing": {"solve_s": 0.0, "fly_s": 0.0}}
    steps = len(settings.paths) * len(settings.cases) * len(POLICIES) + len(settings.rv_sweep)
    bar = tqdm(total=steps, desc="robustness quadrotor", unit="flight set")
    ddp_rmse, known = {}, {}
    for path in settings.paths:
        started = time.perf_counter()
        solved = {name: solve_path(path, name == "GT-DDP", settings) for name in POLICIES}
        report["timing"]["solve_s"] += time.perf_counter() - started
        report["solves"][path] = {name: _solve_summary(r) for name, r in solved.items()}
        report["table"][path], report["flown"][path] = {}, {}
        for case in settings.cases:
            rmse, flown = {}, {}
            for name in solved:
                started = time.perf_counter()
                rmse[name], run = fly_policy_case(path, case, name == "GT-DDP", settings)
                report["timing"]["fly_s"] += time.perf_counter() - started
                flown[name] = _positions(run)
                bar.update()
            report["table"][path][case] = _summarise(rmse)
            report["flown"][path][case] = flown
            ddp_rmse[path, case] = rmse["DDP"]
            if (path, case) == (settings.rv_sweep_path, settings.rv_sweep_case):
                known[float(PROBLEMS[path].defaults["R_v"])] = (solved["GT-DDP"], rmse["GT-DDP"])
    if settings.rv_sweep:
        report["rv_sweep"] = run_rv_sweep(settings, ddp_rmse, bar, report["timing"], known)
    bar.close()
    return report


def run_rv_sweep(settings: QuadrotorRobustnessSettings, ddp_rmse: dict | None = None, bar=None,
                 timing: dict | None = None, known: dict | None = None) -> dict:
    """GT-DDP at each ``settings.rv_sweep`` weight on one path and case, against DDP.

    Returns ``{"path", "case", "DDP": cell, "points": [{"R_v", "solve", "rmse", "vs_ddp", "crashed"}]}``
    with cells as in the main table (``vs_ddp``: paired GT-DDP - DDP over the same runs).
    ``ddp_rmse[(path, case)]`` reuses DDP's runs from the main table when given, and
    ``known[R_v]`` = (solve, RMSE (R,)) a GT-DDP policy already flown in this case (the main
    table's, at the problem's default R_v).
    """
    path, case = settings.rv_sweep_path, settings.rv_sweep_case
    timing = {"solve_s": 0.0, "fly_s": 0.0} if timing is None else timing
    ddp = (ddp_rmse or {}).get((path, case))
    if ddp is None:
        started = time.perf_counter()
        result = solve_path(path, False, settings)
        timing["solve_s"] += time.perf_counter() - started
        started = time.perf_counter()
        ddp, _ = fly_policy_case(path, case, False, settings)
        timing["fly_s"] += time.perf_counter() - started
    sweep = {"path": path, "case": case, "DDP": _rmse_cell(ddp), "points": []}
    for weight in settings.rv_sweep:
        if float(weight) in (known or {}):
            result, rmse = known[float(weight)]
        else:
            started = time.perf_counter()
            result = solve_path(path, True, settings, R_v=float(weight))
            timing["solve_s"] += time.perf_counter() - started
            started = time.perf_counter()
            rmse, _ = fly_policy_case(path, case, True, settings, float(weight))
            timing["fly_s"] += time.perf_counter() - started
        row = _summarise({"DDP": ddp, "GT-DDP": rmse})["GT-DDP"]
        sweep["points"].append({"R_v": float(weight), "solve": _solve_summary(result), **row})
        if bar is not None:
            bar.update()
    return sweep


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


