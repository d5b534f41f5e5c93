"""GT-DDP against DDP on the paper's two tracking paths under wind, gusts, payload and a sling load.

    python examples/robustness_quadrotor.py --out out/robustness_quadrotor [--runs 100] [--seed 0]
        [--paths figure8 inclined_circle]

The same experiment as ``python -m torch_gtddp robustness quadrotor``: the settings are
`QuadrotorRobustnessSettings`' defaults, fixed before the outcome was seen. Needs rotorpy
(``pip install -e '.[sim]'``). Writes robustness.json and rmse.png into --out.
"""

from __future__ import annotations

import sys

from torch_gtddp.cli import main

if __name__ == "__main__":
    sys.exit(main(["robustness", "quadrotor", *sys.argv[1:]]))
