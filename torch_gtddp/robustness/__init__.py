"""Robustness experiments: policies flown against disturbances and model error, Monte Carlo."""
