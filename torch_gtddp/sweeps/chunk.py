"""One chunk computed: its points rebuilt from the spec, the task's batched call, its rows as an Arrow table.

`compute_chunk` is what a backend runs, in-process or in a Ray worker: it takes the spec as
plain data, so that a worker needs nothing but the package.
"""

from __future__ import annotations

import json
import os
import socket
import time

import pyarrow as pa
import torch

from torch_gtddp.sweeps.plan import Chunk, groups, member_values, points_per_group
from torch_gtddp.sweeps.spec import SweepSpec, spec_from_dict
from torch_gtddp.sweeps.tasks import task_named

ARROW_TYPES = {"float64": pa.float64(), "int64": pa.int64(), "string": pa.string(), "bool": pa.bool_(),
               "list<float64>": pa.list_(pa.float64())}


def axis_type(labels) -> pa.DataType:
    """The column type of a grid axis's values: bool, int64, float64 or string (anything else as JSON text)."""
    if all(isinstance(v, bool) for v in labels):
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in labels):
        return pa.int64()
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in labels):
        return pa.float64()
    return pa.string()


def axis_cell(value, kind: pa.DataType):
    if kind == pa.string() and not isinstance(value, str):
        return json.dumps(value, sort_keys=True)
    return float(value) if kind == pa.float64() else value


def table_schema(spec: SweepSpec) -> pa.Schema:
    """The results table's columns: the point's index, its axes (grid values, member values),
    its draw, and the metrics."""
    task = task_named(spec.task)
    member = set(task.member_axes(spec))
    fields = [pa.field("point", pa.int64())]
    for axis in spec.axes:
        kind = pa.float64() if axis.is_random or axis.name in member else axis_type(axis.labels)
        fields.append(pa.field(axis.name, kind))
    fields.append(pa.field("draw", pa.int64()))
    fields += [pa.field(m, ARROW_TYPES[task.metrics[m]]) for m in spec.metrics]
    return pa.schema(fields)


def compute_chunk(spec_data: dict, chunk: Chunk) -> pa.Table:
    """The rows of ``chunk``'s points (one per point, in point order), with the chunk's key,
    wall time and worker in the table's metadata."""
    started = time.perf_counter()
    spec = spec_from_dict(spec_data)
    task = task_named(spec.task)
    schema = table_schema(spec)
    all_groups = groups(spec)
    per_group = points_per_group(spec)
    parts, rows = [], {name: [] for name in schema.names}
    for segment in chunk.segments:
        group = all_groups[segment.group]
        members, draws = member_values(spec, segment.start, segment.stop)
        parts.append((group.settings, members, draws))
        count = segment.stop - segment.start
        rows["point"] += range(group.index * per_group + segment.start, group.index * per_group + segment.stop)
        for axis in spec.grid_axes:
            if axis.name in group.labels:
                rows[axis.name] += [axis_cell(group.labels[axis.name], schema.field(axis.name).type)] * count
        for name, values in members.items():
            rows[name] += [float(v) for v in values]
        rows["draw"] += [int(d) for d in draws]
    previous = torch.get_num_threads()
    torch.set_num_threads(spec.threads)
    try:
        results = task.run(spec, parts)
    finally:
        torch.set_num_threads(previous)
    for columns in results:
        for metric in spec.metrics:
            rows[metric] += list(columns[metric].tolist() if hasattr(columns[metric], "tolist") else columns[metric])
    table = pa.table({name: pa.array(rows[name], type=schema.field(name).type) for name in schema.names},
                     schema=schema)
    metadata = {"key": chunk.key, "wall_s": f"{time.perf_counter() - started:.6f}",
                "worker": f"{socket.gethostname()}:{os.getpid()}"}
    return table.replace_schema_metadata({k: str(v) for k, v in metadata.items()})

