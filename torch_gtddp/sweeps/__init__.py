"""Sweeps: Monte Carlo and parameter studies of solves and flights, in batched chunks, stored and resumable."""

from torch_gtddp.sweeps.run import SweepResult, run_sweep
from torch_gtddp.sweeps.spec import Axis, SweepSpec, load_spec, spec_from_dict
from torch_gtddp.sweeps.store import read_results

__all__ = ["Axis", "SweepResult", "SweepSpec", "load_spec", "read_results", "run_sweep", "spec_from_dict"]
