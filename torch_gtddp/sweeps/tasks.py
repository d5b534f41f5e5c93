"""The sweep tasks by name: what a spec's ``task`` can be."""

from __future__ import annotations


def task_named(name: str):
    """The task called ``name`` ("problem" or "flight"); a ValueError lists the names otherwise."""
    from torch_gtddp.sweeps.flight_task import FlightTask
    from torch_gtddp.sweeps.problem_task import ProblemTask

    tasks = {"problem": ProblemTask(), "flight": FlightTask()}
    if name not in tasks:
        raise ValueError(f"task: expected one of {tuple(tasks)}, got {name!r}")
    return tasks[name]
