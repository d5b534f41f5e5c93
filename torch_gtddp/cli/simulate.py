"""``python -m torch_gtddp simulate``: seeded rotorpy truth flights written as flight logs."""

from __future__ import annotations

import argparse
import sys
import time

from torch_gtddp.models.vehicles import VEHICLES
from torch_gtddp.training.simulate import FILE_FORMATS, GUST_KINDS, WIND_KINDS


def register(commands) -> None:
    """Add the ``simulate`` command to an argparse subparsers object."""
    p = commands.add_parser(
        "simulate",
        help="fly seeded rotorpy SE3-controller flights (aero on) and write them as flight logs",
        description="Seeded rotorpy flights along circles, figure-eights, minimum-snap paths and hovers, "
        "in the chosen wind; one log per flight plus settings.json with what was drawn.",
    )
    p.add_argument("--flights", type=int, required=True, help="number of flights")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, required=True, help="seed of the run")
    p.add_argument("--wind", default="none", help=f"wind: {' | '.join(WIND_KINDS)} (default none)")
    p.add_argument("--duration", type=float, default=12.0, help="seconds per flight (default 12)")
    p.add_argument("--rate", type=float, default=100.0, help="samples per second (default 100)")
    p.add_argument("--vehicle", default="rotorpy-hummingbird", help=f"one of {', '.join(VEHICLES)}")
    p.add_argument("--max-speed", type=float, default=None,
                   help="every path's top speed drawn in [0.5, MAX] m/s (default: circles and eights up to 3, "
                   "minimum-snap paths up to 2 m/s on average)")
    p.add_argument("--wind-speed", type=float, nargs=2, default=(0.5, 4.0), metavar=("LOW", "HIGH"),
                   help="constant wind speed range [m/s], any heading (default 0.5 4); also the mean wind "
                   "under MIL-F-8785C gusts")
    p.add_argument("--gusts", default="default",
                   help=f"Dryden gust intensity: {' | '.join(GUST_KINDS)} (default: 0.3-1.5 m/s horizontal "
                   "standard deviation; light/moderate/severe: MIL-F-8785C at 2 m)")
    p.add_argument("--settle", type=float, default=0.0, metavar="SECONDS",
                   help="fly this long before the log starts, off the record: the start transient of a flight "
                   "begun mid-air, level and moving (default 0)")
    p.add_argument("--format", dest="file_format", default="npz", help=f"log format: {' | '.join(FILE_FORMATS)}")
    p.add_argument("--overwrite", action="store_true", help="replace the logs and settings.json already in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Simulate and write; 0 on success, 2 on bad input (message on stderr)."""
    from torch_gtddp.training.simulate import SimulationEnvelope, simulate_to_folder

    start = time.perf_counter()
    try:
        envelope = SimulationEnvelope(max_speed=args.max_speed, wind_speed=tuple(args.wind_speed), gusts=args.gusts,
                                      settle=args.settle)
        paths = simulate_to_folder(
            args.out,
            args.flights,
            seed=args.seed,
            wind=args.wind,
            duration=args.duration,
            rate=args.rate,
            vehicle=args.vehicle,
            envelope=envelope,
            file_format=args.file_format,
            overwrite=args.overwrite,
            progress=not args.quiet,
        )
    except (ValueError, FileExistsError, ImportError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if not args.quiet:
        elapsed = time.perf_counter() - start
        print(f"wrote {len(paths)} flights and settings.json to {args.out} in {elapsed:.1f} s")
    return 0
