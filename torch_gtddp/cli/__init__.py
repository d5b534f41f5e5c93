"""The command line, ``python -m torch_gtddp COMMAND``: one module per command."""

from __future__ import annotations

import argparse
from typing import Sequence

from torch_gtddp.cli import attack, evaluate, fly, robustness, simulate, solve, sweep, train


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m torch_gtddp", description="Batched min-max (game-theoretic) DDP in PyTorch."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    for command in (solve, fly, attack, simulate, train, evaluate, robustness, sweep):
        command.register(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.run(args)
