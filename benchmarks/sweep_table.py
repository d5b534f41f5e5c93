"""Markdown table of `training_sweep.py` results.

    python benchmarks/sweep_table.py out/sweep_A [out/sweep_A_v1 ...] [--order name1 name2 ...]

One row per setting and scored folder: the translational and rotational one-step cuts, the
1.0 s open-loop position error (median, analytic and learned, and their ratio), the
training time and the selected epoch.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+")
    parser.add_argument("--order", nargs="+", default=None, help="settings in this order (others after)")
    args = parser.parse_args(argv)
    rows = {}
    for folder in args.folders:
        for path in sorted(Path(folder).glob("*.json")):
            row = json.loads(path.read_text())
            rows.setdefault(row["name"], row)
    names = list(rows)
    if args.order:
        names = [n for n in args.order if n in rows] + [n for n in names if n not in args.order]
    print("| setting | scored on | translational cut | rotational cut | 1 s position, analytic -> learned | ratio | "
          "train time | epoch |")
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        row = rows[name]
        for folder, result in row["scores"].items():
            cut = result["cut_percent"]
            a, b = result["analytic"]["position_error_1.0s"], result["learned"]["position_error_1.0s"]
            print(f"| {name} | {Path(folder).name} | {cut['accel_rmse']:.1f} % | {cut['angular_accel_rmse']:.1f} % | "
                  f"{a:.3f} -> {b:.4f} m | {a / b:.0f}x | {row['train_time_s']:.0f} s | {row['best_epoch'] + 1} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
