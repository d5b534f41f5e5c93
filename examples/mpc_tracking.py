"""The paper's flight tests redone in receding horizon: the figure-eight and the inclined circle in rotorpy.

    python examples/mpc_tracking.py --out out/mpc_tracking [--runs 100] [--paths figure8,inclined_circle]
        [--cases ...] [--rows ...] [--no-rv-sweep] [--report-only]

Settings, fixed here before any outcome was seen: rotorpy's hummingbird (aero on, its batched
simulator, dopri5) at 100 Hz over one period of each path; every run starts off the path by
N(0, 0.05^2) m per axis, the same start errors and gust seeds for every row of a case
(paired differences). The MPC rows re-solve at every step over a 1 s horizon with one
real-time iteration from the shifted solution (`torch_gtddp.mpc`), with or without the
disturbance estimate (corner 4 rad/s, with its steady target); the GT-DDP rows play the
control-channel game at R_v = 20 R_u, the path's default. Cases:

- still air;
- a constant 4.4 m/s wind along +y (the paper's fan, 9.8 mph);
- Dryden gusts, mean 2 m/s along +y, realised intensity (1, 1, 0.3) m/s;
- the vehicle 21 % heavier than modelled;
- 21 % of the vehicle's mass on a 0.57 m sling (our own model: rotorpy has none; no aerodynamics).

Rows: rotorpy's SE3 controller, the offline DDP and GT-DDP policies (solved once per path,
flown with their gains), DDP-MPC and GT-DDP-MPC each with and without the estimate. The R_v
sweep flies GT-DDP-MPC with the estimate in the constant wind on the figure-eight.

Each (path, case, row) is written to ``--out``/cells/ as soon as it is flown, and a rerun
skips the cells already there, so the study can be split across processes (disjoint
``--cases`` or ``--rows``) and resumed. Writes ``mpc_tracking.json`` (mean position RMSE and
95 % CI per row, paired differences, the time each case took) and ``rmse.png``, and prints
the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import torch

from torch_gtddp.flight.cases import FlightCase, fly_case
from torch_gtddp.robustness.plots import plot_rmse_by_case
from torch_gtddp.simulator.wind import Wind
from torch_gtddp.statistics import mean_confidence_interval

PATHS = ("figure8", "inclined_circle")
CASES = {
    "still air": {},
    "wind 4.4 m/s": {"wind": Wind.constant((0.0, 4.4, 0.0))},
    "dryden": {"wind": Wind.dryden((0.0, 2.0, 0.0), (1.0, 1.0, 0.3))},
    "mass +21 %": {"mass_scale": 1.21},
    "sling load": {"sling": True},
}
ROWS = {
    "SE3": {"controller": "se3"},
    "DDP policy": {"controller": "policy", "adversary": False},
    "GT-DDP policy": {"controller": "policy", "adversary": True},
    "DDP-MPC": {"controller": "mpc", "adversary": False, "estimator": False},
    "DDP-MPC + estimate": {"controller": "mpc", "adversary": False, "estimator": True},
    "GT-DDP-MPC": {"controller": "mpc", "adversary": True, "estimator": False},
    "GT-DDP-MPC + estimate": {"controller": "mpc", "adversary": True, "estimator": True},
}
# Paired comparisons reported for each case: (row, against).
PAIRS = (("GT-DDP-MPC + estimate", "DDP-MPC + estimate"), ("GT-DDP-MPC", "DDP-MPC"),
         ("DDP-MPC + estimate", "DDP-MPC"), ("GT-DDP-MPC + estimate", "GT-DDP-MPC"),
         ("DDP-MPC + estimate", "DDP policy"), ("GT-DDP-MPC + estimate", "GT-DDP policy"),
         ("DDP-MPC + estimate", "SE3"), ("GT-DDP policy", "DDP policy"))
RV_SWEEP = (5.0, 10.0, 50.0, 200.0)  # R_v / R_u beside the default 20, GT-DDP-MPC + estimate
SWEEP_PATH, SWEEP_CASE = "figure8", "wind 4.4 m/s"


DURATION: float | None = None  # None: one period of each path; --duration for a short check


def flight_case(path: str, case: str, row: str, runs: int, seed: int, R_v: float | None = None) -> FlightCase:
    return FlightCase(path=path, runs=runs, seed=seed, R_v=R_v, duration=DURATION, **CASES[case], **ROWS[row])


def cell_path(out: Path, path: str, case: str, row: str, R_v: float | None = None) -> Path:
    name = f"{path}__{case}__{row}" + ("" if R_v is None else f"__Rv{R_v:g}")
    return out / "cells" / (name.replace(" ", "_").replace("%", "pct").replace("+", "plus").replace("/", "_") + ".json")


def fly_cell(out: Path, path: str, case: str, row: str, runs: int, seed: int, R_v: float | None = None) -> dict:
    """The cell's runs, from its file if it was flown before."""
    target = cell_path(out, path, case, row, R_v)
    if target.exists():
        return json.loads(target.read_text())
    started = time.perf_counter()
    flight = fly_case(flight_case(path, case, row, runs, seed, R_v), progress=True)
    cell = {"path": path, "case": case, "row": row, "R_v": R_v, "runs": runs,
            "rmse_m": [v if math.isfinite(v) else None for v in torch.where(flight.crashed, math.nan,
                                                                            flight.rmse).tolist()],
            "crashed": int(flight.crashed.sum()), "wall_time_s": time.perf_counter() - started,
            "latency_ms": flight.stats.get("latency_ms"), "solve_failures": flight.stats.get("failures")}
    if cell["latency_ms"]:
        values = torch.tensor(cell["latency_ms"])
        cell["latency_p50_ms"], cell["latency_p99_ms"] = float(values.median()), float(values.quantile(0.99))
        cell["latency_ms"] = None  # the percentiles are kept; the per-step list is large
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(cell))
    return cell


def _values(cell: dict) -> torch.Tensor:
    return torch.tensor([math.nan if v is None else v for v in cell["rmse_m"]], dtype=torch.float64)


def summarise(cells: dict) -> dict:
    """Per path and case: each row's mean RMSE and CI, and the paired differences of `PAIRS`."""
    table: dict = {}
    for (path, case, row), cell in cells.items():
        values = _values(cell)
        flown = values[torch.isfinite(values)]
        entry = {"crashed": cell["crashed"], "wall_time_s": cell["wall_time_s"],
                 "rmse": mean_confidence_interval(flown).as_dict() if flown.numel() >= 2 else None}
        for key in ("latency_p50_ms", "latency_p99_ms"):
            if key in cell:
                entry[key] = cell[key]
        table.setdefault(path, {}).setdefault(case, {"rows": {}, "pairs": {}})["rows"][row] = entry
    for (path, case, _), _cell in cells.items():
        block = table[path][case]
        for a, b in PAIRS:
            if (path, case, a) in cells and (path, case, b) in cells:
                va, vb = _values(cells[path, case, a]), _values(cells[path, case, b])
                both = torch.isfinite(va) & torch.isfinite(vb)
                if int(both.sum()) >= 2:
                    block["pairs"][f"{a} - {b}"] = mean_confidence_interval(va[both] - vb[both]).as_dict()
    return table


def _cell_text(c: dict | None) -> str:
    return "-" if c is None else f"{c['mean']:.4f} [{c['ci_low']:.4f}, {c['ci_high']:.4f}]"


def format_tables(table: dict, sweep: dict | None) -> str:
    lines = []
    for path, cases in table.items():
        rows = list(ROWS)
        lines.append(f"\n{path}: position RMSE [m], mean [95 % CI]")
        lines.append(f"{'row':<24}" + "".join(f"{case:>30}" for case in cases))
        for row in rows:
            cells = [cases[c]["rows"].get(row) for c in cases]
            lines.append(f"{row:<24}" + "".join(f"{_cell_text(None if e is None else e['rmse']):>30}" for e in cells))
        lines.append(f"\n{path}: paired differences [m], mean [95 % CI]")
        for a, b in PAIRS:
            key = f"{a} - {b}"
            lines.append(f"{key:<48}" + "".join(f"{_cell_text(cases[c]['pairs'].get(key)):>30}" for c in cases))
    if sweep:
        lines.append(f"\nR_v sweep, GT-DDP-MPC + estimate, {SWEEP_PATH}, {SWEEP_CASE}")
        for point in sweep["points"]:
            lines.append(f"R_v = {point['R_v']:>6g} R_u: {_cell_text(point['rmse'])}   vs DDP-MPC + estimate: "
                         f"{_cell_text(point['vs_ddp'])}")
    return "\n".join(lines)


def plot(table: dict, out: Path) -> Path:
    return plot_rmse_by_case(table, list(ROWS), out / "rmse.png")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--paths", default=",".join(PATHS))
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    parser.add_argument("--rows", default=",".join(ROWS), help="comma-separated row names")
    parser.add_argument("--duration", type=float, default=None, help="flight time [s] (default: one period; "
                                                                        "shorter ones are checks, not the study)")
    parser.add_argument("--no-rv-sweep", action="store_true")
    parser.add_argument("--report-only", action="store_true", help="assemble the tables from the cells flown")
    parser.add_argument("--overwrite", action="store_true", help="replace mpc_tracking.json and rmse.png")
    args = parser.parse_args(argv)
    global DURATION
    DURATION = args.duration
    torch.set_num_threads(1)  # small matrices: one thread per process; split the study across processes
    paths, cases, rows = args.paths.split(","), args.cases.split(","), args.rows.split(",")
    for name, chosen, known in (("paths", paths, PATHS), ("cases", cases, CASES), ("rows", rows, ROWS)):
        unknown = [c for c in chosen if c not in known]
        if unknown:
            print(f"error: --{name}: unknown {unknown}; expected from {list(known)}", file=sys.stderr)
            return 2
    outputs = [args.out / "mpc_tracking.json", args.out / "rmse.png"]
    if any(p.exists() for p in outputs) and not args.overwrite and not args.report_only:
        print(f"error: would overwrite {[str(p) for p in outputs if p.exists()]}; pass --overwrite", file=sys.stderr)
        return 2
    cells = {}
    for path in paths:
        for case in cases:
            for row in rows:
                if args.report_only:
                    target = cell_path(args.out, path, case, row)
                    if not target.exists():
                        continue
                cells[path, case, row] = fly_cell(args.out, path, case, row, args.runs, args.seed)
                print(f"{path} | {case} | {row}: {cells[path, case, row]['wall_time_s']:.0f} s", flush=True)
    sweep = None
    if not args.no_rv_sweep and SWEEP_PATH in paths and SWEEP_CASE in cases:
        reference = cells.get((SWEEP_PATH, SWEEP_CASE, "DDP-MPC + estimate"))
        sweep = {"points": []}
        for weight in RV_SWEEP:
            if args.report_only and not cell_path(args.out, SWEEP_PATH, SWEEP_CASE, "GT-DDP-MPC + estimate",
                                                  weight).exists():
                continue
            cell = fly_cell(args.out, SWEEP_PATH, SWEEP_CASE, "GT-DDP-MPC + estimate", args.runs, args.seed, weight)
            values = _values(cell)
            point = {"R_v": weight, "rmse": mean_confidence_interval(values[torch.isfinite(values)]).as_dict(),
                     "crashed": cell["crashed"], "vs_ddp": None}
            if reference is not None:
                vd = _values(reference)
                both = torch.isfinite(values) & torch.isfinite(vd)
                point["vs_ddp"] = mean_confidence_interval(values[both] - vd[both]).as_dict()
            sweep["points"].append(point)
    table = summarise(cells)
    report = {"settings": {"runs": args.runs, "seed": args.seed, "duration": args.duration, "rows": ROWS,
                           "rv_sweep": RV_SWEEP,
                           "case_fields": {k: {f: (v.settings() if isinstance(v, Wind) else v) for f, v in c.items()}
                                           for k, c in CASES.items()},
                           "flight_case_defaults": {f.name: (f.default.settings() if isinstance(f.default, Wind)
                                                             else f.default)
                                                    for f in dataclasses.fields(FlightCase)
                                                    if f.default is not dataclasses.MISSING}},
              "table": table, "rv_sweep": sweep}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mpc_tracking.json").write_text(json.dumps(report, indent=2))
    print(format_tables(table, sweep))
    if table:
        print(f"wrote {plot(table, args.out)}")
    print(f"wrote {args.out / 'mpc_tracking.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
