"""Flight sweeps: cases batched into one rotorpy flight fly as alone; a case cut into chunks keeps its runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gtddp.sweeps import run_sweep, spec_from_dict

pytest.importorskip("rotorpy")
from torch_gtddp.flight.cases import FlightCase, fly_case, start_states  # noqa: E402
from torch_gtddp.simulator.wind import Wind# noqa: E402

SPEC = {
    "name": "flights", "task": "flight", "draws": 3, "seed": 5,
    "fixed": {"path": "figure8", "controller": "policy", "duration": 0.2, "max_iter": 2},
    "axes": {"adversary": {"values": [False, True]},
             "case": {"bundles": {"wind": {"wind": {"kind": "constant", "vector": [0.0, 4.4, 0.0]}},
                                  "heavy": {"mass_scale": 1.21}}}},
    "metrics": ["rmse", "crashed", "final_error", "positions", "policy_status", "policy_iterations"],
}


def test_cases_batched_into_one_flight_fly_as_they_do_alone(tmp_path):
    result = run_sweep(spec_from_dict(SPEC), tmp_path / "s")
    assert result.chunks == 1  # both policies, both cases: one flight of 12 runs
    rows = result.table.to_pydict()
    assert rows["adversary"] == [False] * 6 + [True] * 6 and rows["case"] == (["wind"] * 3 + ["heavy"] * 3) * 2
    assert not any(rows["crashed"]) and set(rows["policy_iterations"]) <= {1, 2}
    for i, (adversary, case) in enumerate(zip(rows["adversary"][::3], rows["case"][::3])):
        alone = fly_case(FlightCase(path="figure8", controller="policy", adversary=adversary, duration=0.2,
                                    max_iter=2, runs=3, seed=5,
                                    wind=Wind.constant((0.0, 4.4, 0.0)) if case == "wind" else Wind(),
                                    mass_scale=1.21 if case == "heavy" else 1.0))
        # The batch shares dopri5's adaptive step: equal to within its tolerance, not bit for bit.
        np.testing.assert_allclose(rows["rmse"][3 * i:3 * i + 3], alone.rmse.numpy(), rtol=1e-5)
    # The payload and the wind each move the runs: the cases did not fly the same vehicle.
    assert abs(rows["final_error"][0] - rows["final_error"][3]) > 1e-4


def test_a_case_cut_into_chunks_flies_the_runs_of_the_whole(tmp_path):
    spec = spec_from_dict({**SPEC, "axes": {}, "draws": 5, "metrics": ["positions"]})
    cut = run_sweep(spec, tmp_path / "cut", chunk=2)
    assert cut.chunks == 3
    starts = torch.tensor([p[:3] for p in cut.table.column("positions").to_pylist()], dtype=torch.float64)
    whole = start_states(FlightCase(path="figure8", runs=5, seed=5))[:, :3]
    torch.testing.assert_close(starts, whole, rtol=0, atol=0)
