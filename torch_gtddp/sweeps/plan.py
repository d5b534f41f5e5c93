"""A sweep's points cut into chunks: its groups, the points of each, and the chunks that batch them, each with its key.

A group is one setting of the grid axes that change the task; its points are the product of
its member axes' grid values and the draws, the draw index fastest. A chunk holds one or more
segments (a group's points start..stop-1), keyed by a hash of its part of the spec; it takes
several groups only where the task can run them as one batched call (`batch_key`).
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass

import numpy as np

from torch_gtddp.sweeps.spec import SweepSpec, digest
from torch_gtddp.sweeps.tasks import task_named


@dataclass(frozen=True)
class Group:
    """One setting of the grid axes that are not batch members.

    Attributes:
        index: its place in the sweep (the product of those axes, in spec order).
        labels: axis name -> the grid value (or bundle label) it takes.
        settings: the task's settings: the spec's fixed ones, then each axis value's.
    """

    index: int
    labels: dict
    settings: dict


@dataclass(frozen=True)
class Segment:
    """Points start..stop-1 of group ``group``."""

    group: int
    start: int
    stop: int


@dataclass(frozen=True)
class Chunk:
    """One batched call: its segments and its key (a hash of what its results depend on)."""

    key: str
    segments: tuple[Segment, ...]

    @property
    def points(self) -> int:
        return sum(s.stop - s.start for s in self.segments)


def groups(spec: SweepSpec) -> list[Group]:
    """The sweep's groups, in order."""
    member = set(task_named(spec.task).member_axes(spec))
    axes = [a for a in spec.grid_axes if a.name not in member]
    found = []
    for index, labels in enumerate(itertools.product(*(a.labels for a in axes))):
        settings = dict(spec.fixed)
        for axis, label in zip(axes, labels):
            settings.update(axis.settings_at(label))
        found.append(Group(index, {a.name: label for a, label in zip(axes, labels)}, settings))
    return found


def group_settings(spec: SweepSpec) -> list[tuple[str, dict]]:
    """(where, settings) of every group: where names its axis values, for error messages."""
    def where(group: Group) -> str:
        return "axes " + ", ".join(f"{k} = {v!r}" for k, v in group.labels.items()) if group.labels else "fixed"

    return [(where(g), g.settings) for g in groups(spec)]


def member_grid(spec: SweepSpec) -> list[tuple]:
    """The member axes that are grid axes, as (name, values)."""
    member = set(task_named(spec.task).member_axes(spec))
    return [(a.name, a.values) for a in spec.grid_axes if a.name in member]


def points_per_group(spec: SweepSpec) -> int:
    return spec.draws * int(np.prod([len(values) for _, values in member_grid(spec)] or [1]))


def member_values(spec: SweepSpec, start: int, stop: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The member axes' values (name -> (P,)) and the draw indices (P,) of a group's points start..stop-1."""
    index = np.arange(start, stop)
    draws = index % spec.draws
    combos = index // spec.draws
    values = {}
    grid = member_grid(spec)
    sizes = [len(v) for _, v in grid]
    for position, (name, axis_values) in enumerate(grid):
        stride = int(np.prod(sizes[position + 1:] or [1]))
        values[name] = np.asarray(axis_values, dtype=np.float64)[(combos // stride) % sizes[position]]
    for axis in spec.random_axes:
        values[axis.name] = axis.draw(spec.draws, spec.seed)[draws]
    return values, draws


def plan_chunks(spec: SweepSpec, chunk: int | None = None) -> list[Chunk]:
    """The sweep's chunks of at most ``chunk`` points (None: the spec's, else the task's default)."""
    task = task_named(spec.task)
    size = chunk or spec.chunk or task.default_chunk(spec)
    per_group = points_per_group(spec)
    all_groups = groups(spec)
    # Groups the task can batch together, in order of their first appearance.
    batches: dict = {}
    for group in all_groups:
        key = task.batch_key(group.settings)
        batches.setdefault(group.index if key is None else ("key", json.dumps(key, sort_keys=True, default=str)),
                           []).append(group)
    fingerprint = {**spec.results_fingerprint(), "draws": spec.draws, "members": member_grid(spec)}
    chunks = []
    for members in batches.values():
        pending: list[Segment] = []
        room = size
        for group in members:
            start = 0
            while start < per_group:
                stop = min(per_group, start + room)
                pending.append(Segment(group.index, start, stop))
                room -= stop - start
                start = stop
                if room == 0:
                    chunks.append(_chunk(fingerprint, pending, all_groups))
                    pending, room = [], size
        if pending:
            chunks.append(_chunk(fingerprint, pending, all_groups))
    return chunks


def _chunk(fingerprint: dict, segments: list[Segment], all_groups: list[Group]) -> Chunk:
    part = [{"settings": all_groups[s.group].settings, "start": s.start, "stop": s.stop} for s in segments]
    return Chunk(digest({"spec": fingerprint, "segments": part}), tuple(segments))
