"""Flight sweeps: cases batched into one rotorpy flight fly as alone; a case cut into chunks keeps its runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gtddp.sweeps import run_sweep, spec_from_dict

pytest.importorskip("rotorpy")
from torch_gtddp.flight.cases import FlightCase, fly_case, policy_solve  # noqa: E402
from torch_gtddp.simulator.wind import Wind  # noqa: E402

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
    assert not any(rows["crashed"])
    for i, (adversary, label) in enumerate(zip(rows["adversary"][::3], rows["case"][::3])):
        case = FlightCase(path="figure8", controller="policy", adversary=adversary, duration=0.2, max_iter=2,
                          runs=3, seed=5, wind=Wind.constant((0.0, 4.4, 0.0)) if label == "wind" else Wind(),
                          mass_scale=1.21 if label == "heavy" else 1.0)
        alone = fly_case(case)
        # The batch shares dopri5's adaptive step: equal to within its tolerance, not bit for bit.
        np.testing.assert_allclose(rows["rmse"][3 * i:3 * i + 3], alone.rmse.numpy(), rtol=1e-5)
        # Each row reports the solve of the policy its case flies (max_iter = 2, from [fixed]).
        policy = policy_solve(case)
        assert rows["policy_iterations"][3 * i:3 * i + 3] == [int(policy.iterations[0])] * 3
        assert rows["policy_status"][3 * i:3 * i + 3] == [policy.status[0].value] * 3
    # The payload and the wind each move the runs: the cases did not fly the same vehicle.
    assert abs(rows["final_error"][0] - rows["final_error"][3]) > 1e-4


def test_a_case_cut_into_chunks_flies_the_runs_of_the_whole(tmp_path):
    # In gusts, run 2 flown alone in the second chunk has run 2's start error and gusts: the
    # chunked flight's trajectories are the whole case's, flown in one batch. The gusts move
    # the runs by millimetres in 0.1 s; the batches' shared dopri5 steps (rtol 1e-7) by ~1e-9 m.
    gusts = {"kind": "dryden", "vector": [1.0, 0.0, 0.0], "intensity": [1.0, 1.0, 0.3], "pre_run_s": 1.0}
    fixed = {"path": "figure8", "controller": "se3", "duration": 0.1, "wind": gusts}
    spec = spec_from_dict({**SPEC, "fixed": fixed, "axes": {}, "metrics": ["positions"]})
    cut = run_sweep(spec, tmp_path / "cut", chunk=2)
    assert cut.chunks == 2
    whole = fly_case(FlightCase(path="figure8", controller="se3", duration=0.1, runs=3, seed=5,
                                wind=Wind.dryden((1.0, 0.0, 0.0), (1.0, 1.0, 0.3), pre_run_s=1.0)))
    flown = torch.tensor(cut.table.column("positions").to_pylist(), dtype=torch.float64).reshape(3, -1, 3)
    assert flown.shape == (3, 3, 3)  # every 5th of the 11 samples
    torch.testing.assert_close(flown, whole.x[:, ::5, :3], rtol=0, atol=1e-6)
    # Each run drew its own gusts (the check above sees them).
    assert float((whole.exogenous[1] - whole.exogenous[2]).abs().max()) > 0.1
