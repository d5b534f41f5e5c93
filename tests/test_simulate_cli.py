"""`simulate --wind mixed`, the README's training recipe: its flights draw every wind kind promised, and fly in it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("rotorpy")

from torch_gtddp.cli import main  # noqa: E402
from torch_gtddp.training.logs import load_log  # noqa: E402
from torch_gtddp.training.simulate import draw_wind  # noqa: E402

MIXED_KINDS = {"none", "constant", "dryden"}  # what the option promises: one of these per flight


def test_mixed_draws_each_wind_kind_a_third_of_the_time():
    rng = np.random.default_rng(0)
    draws = 600
    kinds = [draw_wind(rng, "mixed")["kind"] for _ in range(draws)]
    assert set(kinds) == MIXED_KINDS
    # Binomial(600, 1/3): mean 200, standard deviation 11.5; 5 standard deviations either side.
    for kind in MIXED_KINDS:
        assert abs(kinds.count(kind) - draws / 3) < 5 * (draws * (1 / 3) * (2 / 3)) ** 0.5, kind


def test_simulate_wind_mixed_writes_flights_in_each_kind_of_wind(tmp_path):
    out = tmp_path / "mixed"
    # Seed 1's first three flights draw the three kinds (numpy's generator gives the same
    # integers on every machine); a flight's draws do not depend on how many flights follow.
    argv = ["simulate", "--flights", "3", "--out", str(out), "--seed", "1", "--wind", "mixed", "--duration", "0.4",
            "--quiet"]
    assert main(argv) == 0
    settings = json.loads((out / "settings.json").read_text())
    assert settings["wind"] == "mixed"
    flights = settings["flights"]
    assert {f["wind"]["kind"] for f in flights} == MIXED_KINDS
    for flight in flights:
        wind = load_log(out / f"flight_{flight['index']:03d}.npz").wind
        drawn = flight["wind"]
        assert wind is not None and wind.shape == (41, 3)
        if drawn["kind"] == "none":
            assert torch.equal(wind, torch.zeros_like(wind))
        elif drawn["kind"] == "constant":
            expected = torch.tensor(drawn["wind"], dtype=wind.dtype).expand_as(wind)
            torch.testing.assert_close(wind, expected, rtol=0, atol=1e-12)
            assert float(torch.linalg.vector_norm(expected[0, :2])) >= 0.5  # the default 0.5-4 m/s
        else:
            # Gusts about the drawn mean wind: varying in time, within a few gust deviations of it.
            assert float(wind.std(0).max()) > 1e-3
            offset = (wind.mean(0) - torch.tensor(drawn["avg_wind"], dtype=wind.dtype)).abs()
            assert bool((offset < 4 * torch.tensor(drawn["gust_std"], dtype=wind.dtype)).all())
