"""`python -m torch_gtddp sweep SPEC --out DIR`: a TOML sweep run in batched chunks, stored as it goes, resumable."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torch_gtddp.sweeps.backends import BACKENDS


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``sweep`` command to the command line's subcommands."""
    s = commands.add_parser("sweep", help="a Monte Carlo or parameter sweep from a TOML spec, in batched chunks",
                            description=__doc__)
    s.add_argument("spec", type=Path, help="the sweep's TOML file (examples/sweeps/)")
    s.add_argument("--out", type=Path, required=True,
                   help="the sweep's folder: chunks, results.parquet, summary, plots")
    s.add_argument("--backend", choices=BACKENDS, default="local",
                   help="local: this process, chunk after chunk; ray: Ray tasks (pip install 'torch-gtddp[ray]')")
    s.add_argument("--address", default=None,
                   help="ray: the cluster to join (auto, ray://HOST:10001); default: start a local Ray")
    s.add_argument("--workers", type=int, default=None, help="ray without --address: CPUs of the local Ray")
    s.add_argument("--chunk", type=int, default=None, help="points per batched call (default: the spec's or task's)")
    s.add_argument("--resume", action="store_true", help="continue the sweep in --out (an error if there is none)")
    s.add_argument("--overwrite", action="store_true",
                   help="replace the spec, table and plots of another sweep in --out (its finished chunks are kept)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from torch_gtddp.sweeps.report import format_summary, summarise, write_report
    from torch_gtddp.sweeps.run import run_sweep
    from torch_gtddp.sweeps.spec import load_spec

    try:
        spec = load_spec(args.spec)
        result = run_sweep(spec, args.out, backend=args.backend, address=args.address, workers=args.workers,
                           chunk=args.chunk, resume=args.resume, overwrite=args.overwrite, progress=not args.quiet)
    except (ValueError, ImportError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        done = len(list((args.out / "chunks").glob("*.parquet")))
        print(f"\ninterrupted: {done} finished chunks are kept in {args.out}/chunks; run the same command again "
              "(or with --resume) to go on", file=sys.stderr)
        return 130
    t = result.timings
    print(format_summary(spec, summarise(spec, result.table)))
    print(f"\n{result.table.num_rows} of {spec.points} points in {result.chunks} chunks: {result.computed} computed, "
          f"{result.reused} found finished, {len(result.failed)} failed; {t['wall_s']:.1f} s "
          f"({t['backend_start_s']:.1f} s {args.backend} start-up), {t['points_per_s']:.1f} points/s")
    for path in [result.folder / "results.parquet", *write_report(spec, result.table, result.folder)]:
        print(f"wrote {path}")
    if result.failed:
        for failure in result.failed:
            last = failure.error.strip().splitlines()[-1] if failure.error.strip() else "?"
            print(f"error: chunk {failure.key} failed {failure.attempts} times: {last}", file=sys.stderr)
        print("error: run the same command again to retry the failed chunks", file=sys.stderr)
        return 1
    return 0
