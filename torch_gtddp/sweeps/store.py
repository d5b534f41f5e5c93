"""A sweep's folder: one Parquet file per finished chunk, written atomically, and the merged results table.

Layout of ``DIR``: ``spec.json`` (the spec the folder's results are of), ``chunks/KEY.parquet``
(one per finished chunk, named by its key), ``results.parquet`` (every finished point, one row
each, in point order), and the summary and plots (`torch_gtddp.sweeps.report`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def write_atomically(table: pa.Table, path: Path) -> Path:
    """Write ``table`` as Parquet at ``path`` through a temporary file in the same folder and a
    rename, so that a reader never sees a half-written file and a crash leaves none."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        pq.write_table(table, temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


class SweepStore:
    """The folder of one sweep."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.chunks = self.folder / "chunks"

    @property
    def spec_path(self) -> Path:
        return self.folder / "spec.json"

    @property
    def results_path(self) -> Path:
        return self.folder / "results.parquet"

    def recorded_spec(self) -> dict | None:
        """The spec the folder holds results of; None for a new folder."""
        return json.loads(self.spec_path.read_text()) if self.spec_path.exists() else None

    def record_spec(self, spec_data: dict) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        temporary = self.spec_path.with_name(f".spec.json.{os.getpid()}.tmp")
        temporary.write_text(json.dumps(spec_data, indent=2, sort_keys=True))
        os.replace(temporary, self.spec_path)

    def chunk_path(self, key: str) -> Path:
        return self.chunks / f"{key}.parquet"

    def finished(self, key: str) -> bool:
        return self.chunk_path(key).exists()

    def write_chunk(self, key: str, table: pa.Table) -> Path:
        return write_atomically(table, self.chunk_path(key))

    def read_chunk(self, key: str) -> pa.Table:
        return pq.read_table(self.chunk_path(key))

    def merge(self, keys: list[str], schema: pa.Schema) -> pa.Table:
        """The finished chunks among ``keys`` as one table in point order, written as ``results.parquet``."""
        tables = [self.read_chunk(k).replace_schema_metadata(None) for k in keys if self.finished(k)]
        table = pa.concat_tables(tables) if tables else schema.empty_table()
        table = table.sort_by("point")
        write_atomically(table, self.results_path)
        return table


def read_results(folder: str | Path) -> pa.Table:
    """A sweep folder's results table (``table.to_pandas()`` gives a DataFrame)."""
    path = SweepStore(folder).results_path
    if not path.exists():
        raise ValueError(f"folder: {str(folder)!r} holds no results.parquet (not a sweep's folder?)")
    return pq.read_table(path)
