"""The "flight" sweep task: closed-loop runs of a `FlightCase`, one run per point.

A point's settings are the case's fields (path, controller, truth, wind, ...); a group is one
case, and its draws are the case's runs, flown in chunks of runs by the batched truth. Run
``i`` of a case has the same start error and gusts whatever the chunking (``first_run``).
An MPC case's step runs on the spec's ``threads`` (`FlightCase.threads`), the chunk's own.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from torch_gtddp.flight.cases import FlightCase, batch_key, fly_cases, policy_solve, reference_positions
from torch_gtddp.flight.wind_figures import wind_estimate_error, worst_case_per_run
from torch_gtddp.simulator.wind import Wind
from torch_gtddp.sweeps.plan import group_settings

# Each metric's column type in the results table ("positions": run's positions every
# POSITIONS_EVERY samples, (T', 3) flattened; the policy's: null for other controllers; the
# wind estimate's, the wind game's and the learned model's: NaN where the case has none;
# "latency_p50_ms": the median solve step of the flight the run was in, all its runs together).
METRICS = {"rmse": "float64", "crashed": "bool", "final_error": "float64", "max_error": "float64",
           "mpc_failures": "int64", "policy_status": "string", "policy_iterations": "int64",
           "positions": "list<float64>", "wind_estimate_rms": "float64", "worst_wind_max": "float64",
           "worst_wind_on_box": "float64", "model_accel_rmse": "float64", "model_position_error_1s": "float64",
           "latency_p50_ms": "float64"}
WIND_ESTIMATE_AFTER = 1.0  # s: the wind estimate's error is measured after this much flight
# The spec's own fields: the draws are the runs, and the MPC's threads are the spec's `threads`.
CASE_FIELDS = tuple(f.name for f in dataclasses.fields(FlightCase)
                    if f.name not in ("runs", "seed", "first_run", "threads"))
POSITIONS_EVERY = 5  # samples between the kept positions of the "positions" metric


def case_of(settings: dict, runs: int = 1, seed: int = 0, first_run: int = 0, threads: int | None = None) -> FlightCase:
    """The flight case of a group's settings (a wind given as a table of `Wind` fields), its MPC
    step on ``threads`` (None: the step's own choice)."""
    settings = dict(settings)
    wind = settings.get("wind")
    if isinstance(wind, dict):
        unknown = sorted(set(wind) - {f.name for f in dataclasses.fields(Wind)})
        if unknown:
            raise ValueError(f"wind.{unknown[0]}: not a Wind field; expected kind, vector, intensity, frequency, "
                             f"altitude, pre_run_s")
        settings["wind"] = Wind(**{k: tuple(v) if isinstance(v, list) else v for k, v in wind.items()})
    return FlightCase(**settings, runs=runs, seed=seed, first_run=first_run, threads=threads)


class FlightTask:
    name = "flight"
    metrics = METRICS

    def member_axes(self, spec) -> tuple[str, ...]:
        return ()

    def default_chunk(self, spec) -> int:
        # rotorpy's batched vehicle: 0.24 ms per run and step at 100 runs, 0.11 at 400 (hover,
        # measured), and the policy flights of the robustness study fastest at 600.
        return 600

    def validate(self, spec) -> None:
        if spec.problem is not None:
            raise ValueError("problem: the flight task flies a case (its path under [fixed]); remove problem")
        if spec.solver:
            raise ValueError("solver: the flight task's solver settings are the case's (max_iter, iterations, "
                             "horizon under [fixed]); remove [solver]")
        for name in spec.fixed:
            if name not in CASE_FIELDS:
                raise ValueError(f"fixed.{name}: not a flight case field; expected one of {CASE_FIELDS}")
        for axis in spec.axes:
            if axis.is_random:
                raise ValueError(f"axes.{axis.name}: a flight's Monte Carlo draws are its runs (draws, seed); "
                                 f"a random axis is for the problem task")
            for label in axis.labels:
                for name in axis.settings_at(label):
                    if name not in CASE_FIELDS:
                        where = f"axes.{axis.name}" + (f".bundles.{label}.{name}" if axis.bundles else "")
                        raise ValueError(f"{where}: not a flight case field; expected one of {CASE_FIELDS}")
        for metric in spec.metrics:
            if metric not in METRICS:
                raise ValueError(f"metrics: the flight task records {tuple(METRICS)}, got {metric!r}")
        for where, settings in group_settings(spec):
            try:
                case_of(settings)
            except (ValueError, TypeError) as error:
                raise ValueError(f"{where}: {error}") from error

    def batch_key(self, settings: dict) -> dict:
        """What groups flown in one batched flight share (`torch_gtddp.flight.cases.batch_key`)."""
        return batch_key(case_of(settings))

    def run(self, spec, parts: list[tuple[dict, dict, np.ndarray]]) -> list[dict]:
        """Fly one chunk as one batched flight: per part (settings, members, draws) the case's
        runs draws[0]..draws[-1] (consecutive); metric columns (P,) per part."""
        cases = [case_of(settings, runs=len(draws), seed=spec.seed, first_run=int(draws[0]), threads=spec.threads)
                 for settings, _, draws in parts]
        return [self._columns(spec, case, flight) for case, flight in zip(cases, fly_cases(cases))]

    def _columns(self, spec, case: FlightCase, flight) -> dict:
        error = (flight.x[:, :, :3] - reference_positions(case, flight.t)).norm(dim=-1)  # (R, T), NaN after a crash
        R = flight.runs
        columns = {
            "rmse": flight.rmse.numpy(),
            "crashed": flight.crashed.numpy(),
            "final_error": error[:, -1].numpy(),
            "max_error": torch.where(flight.crashed, torch.nan, error.nan_to_num(0.0).amax(dim=1)).numpy(),
            "mpc_failures": np.asarray(flight.stats.get("failures", [0] * R), dtype=np.int64),
            "positions": [run[::POSITIONS_EVERY].reshape(-1).tolist() for run in flight.x[:, :, :3]],
        }
        if "policy_status" in spec.metrics or "policy_iterations" in spec.metrics:
            status, iterations = self._policy_summary(case)
            columns["policy_status"] = [status] * R
            columns["policy_iterations"] = [iterations] * R
        nothing = np.full(R, np.nan)
        wind_estimate = case.controller == "mpc" and case.estimator in ("wind", "known-wind")
        if "wind_estimate_rms" in spec.metrics:
            columns["wind_estimate_rms"] = np.asarray(
                wind_estimate_error(flight, after=WIND_ESTIMATE_AFTER)["rms_m_s"], dtype=np.float64
            ) if wind_estimate else nothing
        if {"worst_wind_max", "worst_wind_on_box"} & set(spec.metrics):
            columns["worst_wind_max"], columns["worst_wind_on_box"] = nothing, nothing
            if case.wind_budget is not None:
                columns["worst_wind_max"], columns["worst_wind_on_box"] = worst_case_per_run(flight, case.wind_budget)
        if {"model_accel_rmse", "model_position_error_1s"} & set(spec.metrics):
            if case.model is None or case.controller == "se3":
                columns["model_accel_rmse"], columns["model_position_error_1s"] = nothing, nothing
            else:
                from torch_gtddp.flight.model_quality import model_errors
                from torch_gtddp.training.checkpoint import load_model

                columns.update(model_errors(flight, load_model(case.model)))
        if "latency_p50_ms" in spec.metrics:
            latency = flight.stats.get("latency_ms")
            columns["latency_p50_ms"] = np.full(R, float(np.median(latency)) if latency else np.nan)
        return {k: v for k, v in columns.items() if k in spec.metrics}

    @staticmethod
    def _policy_summary(case: FlightCase) -> tuple[str | None, int | None]:
        """The offline policy's solve status and iterations (a "policy" case; None otherwise):
        the process's cached solve, the one the flight flew."""
        if case.controller != "policy":
            return None, None
        result = policy_solve(case)
        return result.status[0].value, int(result.iterations[0])
