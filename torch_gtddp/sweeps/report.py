"""A sweep's results summarised: each grid point's metrics, mean and 95 % CI over the draws, as text and plots."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
from matplotlib.figure import Figure

from torch_gtddp.statistics import mean_confidence_interval
from torch_gtddp.sweeps.spec import SweepSpec

MAX_LINES = 12  # lines per plot; more combinations of the other axes are pooled


def _cell(values: np.ndarray, kind: pa.DataType) -> dict:
    """One metric over one grid point's draws: a numeric metric's mean and CI over its finite
    values (and how many were not finite), a flag's fraction, a label's counts."""
    if pa.types.is_boolean(kind):
        flags = np.asarray(values, dtype=bool)
        return {"fraction": float(flags.mean()) if flags.size else None, "n": int(flags.size)}
    if pa.types.is_string(kind):
        labels, counts = np.unique(np.asarray([str(v) for v in values]), return_counts=True)
        return {"counts": {str(k): int(c) for k, c in zip(labels, counts)}}
    numbers = np.asarray(values, dtype=np.float64)
    finite = numbers[np.isfinite(numbers)]
    cell = {"mean": float(finite.mean()) if finite.size else None, "n": int(finite.size),
            "not_finite": int(numbers.size - finite.size)}
    if finite.size >= 2 and finite.std() > 0:
        ci = mean_confidence_interval(torch.from_numpy(finite))
        cell.update(ci_low=ci.low, ci_high=ci.high)
    elif finite.size >= 1:
        cell.update(ci_low=cell["mean"], ci_high=cell["mean"])
    return cell


def summarise(spec: SweepSpec, table: pa.Table) -> list[dict]:
    """One row per grid point (a combination of the grid axes' values) present in ``table``:
    its axis values and each metric's cell over its draws."""
    axes = [a.name for a in spec.grid_axes]
    metrics = [m for m in spec.metrics if not pa.types.is_list(table.schema.field(m).type)]
    columns = {name: table.column(name).to_pylist() for name in axes + metrics}
    order: dict[tuple, list[int]] = {}
    for row in range(table.num_rows):
        order.setdefault(tuple(columns[a][row] for a in axes), []).append(row)
    summary = []
    for key, rows in order.items():
        entry = {"axes": dict(zip(axes, key)), "draws": len(rows), "metrics": {}}
        for m in metrics:
            entry["metrics"][m] = _cell(np.asarray([columns[m][r] for r in rows], dtype=object),
                                        table.schema.field(m).type)
        summary.append(entry)
    return summary


def _text(cell: dict) -> str:
    if "fraction" in cell:
        return "-" if cell["fraction"] is None else f"{cell['fraction']:.3f}"
    if "counts" in cell:
        return ", ".join(f"{k} {v}" for k, v in cell["counts"].items())
    if cell["mean"] is None:
        return f"- ({cell['not_finite']} not finite)"
    text = f"{cell['mean']:.6g} [{cell['ci_low']:.6g}, {cell['ci_high']:.6g}]"
    return text + (f" ({cell['not_finite']} not finite)" if cell["not_finite"] else "")


def format_summary(spec: SweepSpec, summary: list[dict]) -> str:
    """The summary as text: one line per grid point, mean [95 % CI] over its draws."""
    lines = [f"{spec.name}: {len(summary)} grid points x {spec.draws} draws; mean [95 % CI] over the draws, "
             "flags as fractions"]
    for entry in summary:
        head = ", ".join(f"{k}={v}" for k, v in entry["axes"].items()) or "(all points)"
        cells = "; ".join(f"{m} {_text(c)}" for m, c in entry["metrics"].items())
        lines.append(f"  {head}: {cells}")
    return "\n".join(lines)


def plot_summary(spec: SweepSpec, summary: list[dict], folder: Path) -> list[Path]:
    """``plots/METRIC_vs_AXIS.png`` for each numeric metric and each grid axis of two or more
    values: the mean and 95 % CI against the axis, one line per setting of the other grid axes."""
    folder = Path(folder) / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    axes = [a for a in spec.grid_axes if len(a.labels) >= 2]
    numeric = [m for m in (summary[0]["metrics"] if summary else {}) if "mean" in summary[0]["metrics"][m]
               or "fraction" in summary[0]["metrics"][m]]
    for metric, axis in itertools.product(numeric, axes):
        others = [a.name for a in spec.grid_axes if a.name != axis.name]
        lines: dict[tuple, list[dict]] = {}
        for entry in summary:
            lines.setdefault(tuple(entry["axes"][o] for o in others), []).append(entry)
        fig = Figure(figsize=(6.4, 4.2), layout="constrained")
        ax = fig.subplots()
        labels = list(axis.labels)
        numeric_axis = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in labels)
        positions = {json.dumps(v, default=str): (float(v) if numeric_axis else i) for i, v in enumerate(labels)}
        for line_key, entries in list(lines.items())[:MAX_LINES]:
            xs, ys, low, high = [], [], [], []
            for entry in entries:
                cell = entry["metrics"][metric]
                value = cell.get("mean", cell.get("fraction"))
                if value is None:
                    continue
                xs.append(positions[json.dumps(entry["axes"][axis.name], default=str)])
                ys.append(value)
                low.append(value - cell.get("ci_low", value))
                high.append(cell.get("ci_high", value) - value)
            label = ", ".join(f"{o}={v}" for o, v in zip(others, line_key)) or None
            ax.errorbar(xs, ys, yerr=[low, high], marker="o", ms=3, capsize=3, label=label)
        if not numeric_axis:
            ax.set_xticks(range(len(labels)), [str(v) for v in labels], rotation=20, fontsize=8)
        elif all(v > 0 for v in labels) and max(labels) / min(labels) > 20:
            ax.set_xscale("log")
        ax.set_xlabel(axis.name)
        ax.set_ylabel(metric)
        pooled = f" (first {MAX_LINES} of {len(lines)} lines)" if len(lines) > MAX_LINES else ""
        flag = "fraction" in summary[0]["metrics"][metric]
        what = "fraction of the draws" if flag else "mean and 95 % CI"
        ax.set_title(f"{spec.name}: {metric}, {what} over {spec.draws} draws{pooled}", fontsize=9)
        if len(lines) > 1:
            ax.legend(fontsize=7)
        path = folder / f"{metric}_vs_{axis.name}.png"
        fig.savefig(path, dpi=110)
        paths.append(path)
    return paths


def write_report(spec: SweepSpec, table: pa.Table, folder: Path) -> list[Path]:
    """``summary.txt``, ``summary.json`` and the plots of a sweep in its folder; the paths written."""
    folder = Path(folder)
    summary = summarise(spec, table)
    (folder / "summary.txt").write_text(format_summary(spec, summary) + "\n")
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    return [folder / "summary.txt", folder / "summary.json", *plot_summary(spec, summary, folder)]


def _json_default(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)
