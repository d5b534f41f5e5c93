"""GT-DDP against DDP on the pendulum under torque noise and bias, Monte Carlo.

    python examples/robustness_pendulum.py --out out/robustness_pendulum [--runs 1000] [--seed 0]

The same experiment as ``python -m torch_gtddp robustness pendulum``: the settings are
`PendulumRobustnessSettings`' defaults, fixed before the outcome was seen. Writes
robustness.json, noise.png and bias.png into --out and prints the tables.
"""

from __future__ import annotations

import sys

from torch_gtddp.cli import main

if __name__ == "__main__":
    sys.exit(main(["robustness", "pendulum", *sys.argv[1:]]))
