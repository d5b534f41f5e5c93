"""Analytic against learned dynamics in closed loop: MPC in rotorpy's wind, the wind estimated through the model.

    python examples/learned_mpc.py --model model.pt --out out/learned_mpc [--runs 100] [--rows ...]
        [--paths figure8,inclined_circle] [--logs logs/train] [--duration S] [--report-only]

Settings, fixed here before any outcome was seen: rotorpy's hummingbird (aero on, its batched
simulator, dopri5) at 100 Hz over one period of each path; every run starts off the path by
N(0, 0.05^2) m per axis, the same start errors and gust seeds in every row of a case (paired
differences). Every row re-solves at every step over a 1 s horizon with one real-time
iteration from the shifted solution (`torch_gtddp.mpc`). Cases:

- still air;
- a constant wind of 2 m/s along +y, and of 4.4 m/s (the paper's fan) along +y, along +x and
  from the diagonal (-3.11, -3.11, 0);
- Dryden gusts, mean 2 m/s along +y, realised intensity (1, 1, 0.3) m/s;
- a sinusoidal gust: mean 2 m/s along +y, amplitude (1.5, 1.5, 0.3) m/s at (0.5, 0.3, 0.2) Hz.

Rows (DDP, and GT-DDP's control-channel game at R_v = 20 R_u, the path's default):

- analytic MPC with the generic disturbance estimate (on the accelerations, corner 4 rad/s);
- learned MPC with the generic estimate;
- learned MPC with the wind estimated through the model (`torch_gtddp.mpc.wind_estimator`,
  its defaults);
- learned GT-DDP-MPC against the budgeted wind: the maximiser is the wind's deviation from the
  estimate in a box of 2 m/s per axis, R_v = 1 (m/s)^-2;
- learned DDP-MPC told the true wind (the reference: what a perfect estimate gives).

Each row is a flight sweep (`torch_gtddp.sweeps`) in ``--out``/sweeps/ROW, its cases flown as
one batched flight a path; a rerun computes only what is missing, and rows can be flown by
separate processes (disjoint ``--rows``). Also flown: one run of the wind game and of the wind
estimate in gusts, for ``worst_wind.png`` and ``wind_estimate.png``. Writes
``learned_mpc.json`` (per path, case and row the position RMSE's mean and 95 % CI, the paired
differences, the wind estimate's error, the wind game's worst case and the learned model's
errors on the flights flown against its training logs) and ``rmse.png``, and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from torch_gtddp.flight.cases import FlightCase, fly_case
from torch_gtddp.flight.wind_figures import (
    plot_wind_estimate,
    plot_worst_case_wind,
    wind_estimate_error,
    wind_estimate_lag,
    worst_case_summary,
)
from torch_gtddp.robustness.plots import plot_rmse_by_case
from torch_gtddp.simulator.wind import Wind
from torch_gtddp.statistics import mean_confidence_interval
from torch_gtddp.sweeps import Axis, SweepSpec, run_sweep

PATHS = ("figure8", "inclined_circle")
CASES = {
    "still air": {"kind": "none"},
    "wind 2 m/s": {"kind": "constant", "vector": [0.0, 2.0, 0.0]},
    "wind 4.4 m/s": {"kind": "constant", "vector": [0.0, 4.4, 0.0]},
    "wind 4.4 m/s along x": {"kind": "constant", "vector": [4.4, 0.0, 0.0]},
    "wind 4.4 m/s diagonal": {"kind": "constant", "vector": [-3.11, -3.11, 0.0]},
    "dryden": {"kind": "dryden", "vector": [0.0, 2.0, 0.0], "intensity": [1.0, 1.0, 0.3]},
    "sinusoid": {"kind": "sinusoid", "vector": [0.0, 2.0, 0.0], "intensity": [1.5, 1.5, 0.3],
                 "frequency": [0.5, 0.3, 0.2]},
}
CONSTANT = ("wind 2 m/s", "wind 4.4 m/s", "wind 4.4 m/s along x", "wind 4.4 m/s diagonal")
GUSTS = ("dryden", "sinusoid")
WIND_BUDGET = 2.0  # m/s per axis
LEARNED = object()  # stands for the --model checkpoint in ROWS
ROWS = {
    "analytic DDP-MPC": {"adversary": False, "estimator": "generic", "model": None},
    "analytic GT-DDP-MPC": {"adversary": True, "estimator": "generic", "model": None},
    "learned DDP-MPC": {"adversary": False, "estimator": "generic", "model": LEARNED},
    "learned GT-DDP-MPC": {"adversary": True, "estimator": "generic", "model": LEARNED},
    "learned DDP-MPC + wind estimate": {"adversary": False, "estimator": "wind", "model": LEARNED},
    "learned GT-DDP-MPC + wind estimate": {"adversary": True, "estimator": "wind", "model": LEARNED},
    "learned GT-DDP-MPC + wind budget": {"adversary": True, "estimator": "wind", "model": LEARNED,
                                         "wind_budget": WIND_BUDGET},
    "learned DDP-MPC + known wind": {"adversary": False, "estimator": "known-wind", "model": LEARNED},
}
# Paired comparisons for each case: (row, against).
PAIRS = (("learned DDP-MPC + wind estimate", "analytic DDP-MPC"),
         ("learned GT-DDP-MPC + wind estimate", "analytic GT-DDP-MPC"),
         ("learned DDP-MPC", "analytic DDP-MPC"),
         ("learned DDP-MPC + wind estimate", "learned DDP-MPC"),
         ("learned GT-DDP-MPC + wind budget", "learned DDP-MPC + wind estimate"),
         ("learned GT-DDP-MPC + wind estimate", "learned DDP-MPC + wind estimate"),
         ("learned GT-DDP-MPC", "learned DDP-MPC"),
         ("analytic GT-DDP-MPC", "analytic DDP-MPC"),
         ("learned DDP-MPC + wind estimate", "learned DDP-MPC + known wind"))
METRICS = ("rmse", "crashed", "mpc_failures", "wind_estimate_rms", "worst_wind_max", "worst_wind_on_box",
           "model_accel_rmse", "model_position_error_1s", "latency_p50_ms")
OFFLINE_LEARNED_POLICY_RMSE = 0.128  # m: the learned GT-DDP policy, figure-eight, 4.4 m/s (docs/results.md)
KNOWN_WIND_OFFLINE_RMSE = 0.0025  # m: the wind-input model's policy solved in the known 3 m/s wind


def slug(row: str) -> str:
    return row.replace(" ", "_").replace("+", "plus").replace("-", "_")


def row_spec(row: str, args) -> SweepSpec:
    """One row as a flight sweep: every path and case, ``runs`` draws each."""
    fields = {k: (str(args.model) if v is LEARNED else v) for k, v in ROWS[row].items() if v is not None}
    fixed = {"controller": "mpc", "start_error": 0.05, **fields}
    if args.duration is not None:
        fixed["duration"] = args.duration
    return SweepSpec(name=f"learned mpc: {row}", task="flight", fixed=fixed, draws=args.runs, seed=args.seed,
                     axes=(Axis("path", values=tuple(args.paths)),
                           Axis("case", bundles={case: {"wind": CASES[case]} for case in args.cases})),
                     metrics=METRICS)


def _column(rows: dict, name: str) -> torch.Tensor:
    values = torch.tensor([math.nan if v is None else float(v) for v in rows[name]], dtype=torch.float64)
    return values


def _select(table: dict, path: str, case: str) -> dict:
    keep = sorted((i for i in range(len(table["draw"])) if table["path"][i] == path and table["case"][i] == case),
                  key=lambda i: table["draw"][i])
    return {name: [values[i] for i in keep] for name, values in table.items()}


def _ci(values: torch.Tensor) -> dict | None:
    values = values[torch.isfinite(values)]
    return mean_confidence_interval(values).as_dict() if values.numel() >= 2 else None


def summarise(tables: dict, args) -> dict:
    """table[path][case]: per row the RMSE, crashes, wind-estimate error, worst case, model errors
    and latency; the paired differences; and the aims' ratios."""
    report: dict = {}
    for path in args.paths:
        report[path] = {}
        for case in args.cases:
            block = {"rows": {}, "pairs": {}}
            rmse = {}
            for row, table in tables.items():
                rows = _select(table, path, case)
                if not rows["draw"]:
                    continue
                values = torch.where(torch.tensor(rows["crashed"]), torch.nan, _column(rows, "rmse"))
                rmse[row] = values
                entry = {"runs": len(values), "crashed": int(sum(rows["crashed"])), "rmse": _ci(values),
                         "mpc_failures": int(sum(rows["mpc_failures"]))}
                for name in METRICS[3:]:
                    cell = _ci(_column(rows, name))
                    if cell is not None:
                        entry[name] = cell
                block["rows"][row] = entry
            for a, b in PAIRS:
                if a in rmse and b in rmse:
                    both = torch.isfinite(rmse[a]) & torch.isfinite(rmse[b])
                    if int(both.sum()) >= 2:
                        pair = mean_confidence_interval(rmse[a][both] - rmse[b][both]).as_dict()
                        pair["ratio_of_means"] = float(rmse[a][both].mean() / rmse[b][both].mean())
                        block["pairs"][f"{a} - {b}"] = pair
            report[path][case] = block
    return report


def aims(table: dict) -> dict:
    """The issue's aims, read off the table (the learned MPC with the wind estimate, DDP)."""
    row, base = "learned DDP-MPC + wind estimate", "analytic DDP-MPC"
    out = {"cut_vs_analytic_constant_wind": {}, "cut_vs_analytic_gusts": {}}
    for path, cases in table.items():
        for case, block in cases.items():
            pair = block["pairs"].get(f"{row} - {base}")
            if pair is None:
                continue
            key = "cut_vs_analytic_constant_wind" if case in CONSTANT else (
                "cut_vs_analytic_gusts" if case in GUSTS else None)
            if key:
                out[key][f"{path} | {case}"] = 100.0 * (1.0 - pair["ratio_of_means"])
    eight = table.get("figure8", {}).get("wind 4.4 m/s", {}).get("rows", {}).get(row)
    if eight and eight["rmse"]:
        out["cut_vs_offline_learned_policy_4.4"] = 100.0 * (1.0 - eight["rmse"]["mean"] / OFFLINE_LEARNED_POLICY_RMSE)
        out["ratio_to_known_wind_offline_2.5mm"] = eight["rmse"]["mean"] / KNOWN_WIND_OFFLINE_RMSE
    return out


def _text(c: dict | None, scale: float = 100.0) -> str:
    return "-" if c is None else f"{scale * c['mean']:.2f} [{scale * c['ci_low']:.2f}, {scale * c['ci_high']:.2f}]"


def _row_text(entry: dict | None) -> str:
    if entry is None:
        return "-"
    return _text(entry["rmse"]) + (f" ({entry['crashed']} crashed)" if entry["crashed"] else "")


def format_tables(table: dict) -> str:
    lines = []
    for path, cases in table.items():
        lines.append(f"\n{path}: position RMSE [cm], mean [95 % CI]")
        lines.append(f"{'row':<36}" + "".join(f"{case:>24}" for case in cases))
        for row in ROWS:
            entries = [cases[c]["rows"].get(row) for c in cases]
            if all(e is None for e in entries):
                continue
            lines.append(f"{row:<36}" + "".join(f"{_row_text(e):>24}" for e in entries))
        lines.append(f"\n{path}: paired differences [cm], mean [95 % CI]")
        for a, b in PAIRS:
            key = f"{a} - {b}"
            if any(key in cases[c]["pairs"] for c in cases):
                lines.append(f"{key:<72}")
                lines.append(f"{'':<36}" + "".join(f"{_text(cases[c]['pairs'].get(key)):>24}" for c in cases))
        lines.append(f"\n{path}: wind estimate RMS error after 1 s [m/s], learned model errors on the flights flown")
        for row in ROWS:
            for name in ("wind_estimate_rms", "worst_wind_max", "model_accel_rmse", "model_position_error_1s",
                         "latency_p50_ms"):
                entries = [cases[c]["rows"].get(row, {}).get(name) for c in cases]
                if any(e is not None for e in entries):
                    lines.append(f"{row + ': ' + name:<60}" + "".join(
                        f"{'-' if e is None else format(e['mean'], '.4g'):>12}" for e in entries))
    return "\n".join(lines)


def plot(table: dict, out: Path) -> Path:
    flown = [r for r in ROWS if any(r in block["rows"] for cases in table.values() for block in cases.values())]
    return plot_rmse_by_case(table, flown, out / "rmse.png")


def wind_flights(args) -> dict:
    """One short study of the wind side: the wind estimate in Dryden gusts (its error and lag,
    ``wind_estimate.png``) and the wind game's worst case in the constant 4.4 m/s wind
    (``worst_wind.png``), on the figure-eight; ``--wind-runs`` runs each."""
    common = dict(path="figure8", controller="mpc", model=str(args.model), runs=args.wind_runs, seed=args.seed,
                  duration=args.duration)
    out = {}
    gusts = FlightCase(adversary=False, estimator="wind", wind=Wind(**_wind_fields(CASES["dryden"])), **common)
    flight = fly_case(gusts, progress=True)
    out["estimate_in_gusts"] = {**wind_estimate_error(flight), "lag_s": wind_estimate_lag(flight)}
    out["estimate_in_gusts"]["png"] = str(plot_wind_estimate(flight, args.out, f"wind estimate, {gusts.label}, "
                                                                              f"Dryden gusts"))
    game = FlightCase(adversary=True, estimator="wind", wind_budget=WIND_BUDGET,
                      wind=Wind(**_wind_fields(CASES["wind 4.4 m/s"])), **common)
    flight = fly_case(game, progress=True)
    out["worst_case"] = worst_case_summary(flight, WIND_BUDGET)
    out["worst_case"]["estimate"] = wind_estimate_error(flight)
    out["worst_case"]["png"] = str(plot_worst_case_wind(flight, WIND_BUDGET, args.out,
                                                        f"worst-case wind, {game.label}, 4.4 m/s"))
    return out


def _wind_fields(fields: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}


def model_on_training_logs(args) -> dict | None:
    if args.logs is None:
        return None
    from torch_gtddp.flight.model_quality import training_errors
    from torch_gtddp.training.checkpoint import load_model
    from torch_gtddp.training.logs import load_logs

    return training_errors(load_logs(args.logs), load_model(args.model))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True, help="a learned model with wind input (train "
                                                                  "--wind-input)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--runs", type=int, default=100, help="runs per path and case")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--paths", default=",".join(PATHS))
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    parser.add_argument("--rows", default=",".join(ROWS), help="comma-separated row names")
    parser.add_argument("--logs", type=Path, default=None, help="the model's training logs: its errors there, "
                                                                "beside those on the flights flown")
    parser.add_argument("--duration", type=float, default=None, help="flight time [s] (default: one period; "
                                                                        "shorter ones are checks, not the study)")
    parser.add_argument("--wind-runs", type=int, default=10, help="runs of the wind estimate and wind game plots "
                                                                  "(0: none)")
    parser.add_argument("--report-only", action="store_true", help="assemble the tables from the rows flown")
    parser.add_argument("--overwrite", action="store_true", help="fly a row again under other settings (its "
                                                                 "finished chunks of the same points are kept)")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # small matrices: one thread per process; split the rows across processes
    args.paths, args.cases, rows = args.paths.split(","), args.cases.split(","), args.rows.split(",")
    for name, chosen, known in (("paths", args.paths, PATHS), ("cases", args.cases, CASES), ("rows", rows, ROWS)):
        unknown = [c for c in chosen if c not in known]
        if unknown:
            print(f"error: --{name}: unknown {unknown}; expected from {list(known)}", file=sys.stderr)
            return 2
    if not args.model.exists():
        print(f"error: --model: {args.model} does not exist", file=sys.stderr)
        return 2
    started = time.perf_counter()
    tables, timing = {}, {}
    for row in rows:
        folder = args.out / "sweeps" / slug(row)
        if args.report_only and not (folder / "results.parquet").exists():
            continue
        tic = time.perf_counter()
        result = run_sweep(row_spec(row, args), folder, progress=not args.quiet, overwrite=args.overwrite)
        result.raise_if_failed()
        tables[row] = result.table.to_pydict()
        timing[row] = {"wall_s": time.perf_counter() - tic, "computed_chunks": result.computed}
        print(f"{row}: {timing[row]['wall_s']:.0f} s", flush=True)
    table = summarise(tables, args)
    report = {"settings": {"runs": args.runs, "seed": args.seed, "duration": args.duration, "model": str(args.model),
                           "paths": args.paths, "cases": {c: CASES[c] for c in args.cases},
                           "rows": {r: {k: ("--model" if v is LEARNED else v) for k, v in ROWS[r].items()}
                                    for r in rows}},
              "table": table, "aims": aims(table), "timing": timing}
    args.out.mkdir(parents=True, exist_ok=True)
    if args.wind_runs > 0 and not args.report_only:
        report["wind"] = wind_flights(args)
    elif (args.out / "learned_mpc.json").exists():
        report["wind"] = json.loads((args.out / "learned_mpc.json").read_text()).get("wind")
    report["model_on_training_logs"] = model_on_training_logs(args)
    report["timing"]["total_s"] = time.perf_counter() - started
    (args.out / "learned_mpc.json").write_text(json.dumps(report, indent=2, default=float))
    print(format_tables(table))
    print("\naims:", json.dumps(report["aims"], indent=1, default=float))
    if report.get("wind"):
        print("wind:", json.dumps(report["wind"], indent=1, default=float))
    if report["model_on_training_logs"]:
        print("model on its training logs:", json.dumps(report["model_on_training_logs"], default=float))
    if table and any(table[p][c]["rows"] for p in table for c in table[p]):
        print(f"wrote {plot(table, args.out)}")
    print(f"wrote {args.out / 'learned_mpc.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
