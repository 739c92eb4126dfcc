"""A sweep's results files: the columns (:func:`results_schema`), results.csv appended and flushed as runs finish
and results.parquet rewritten atomically (:class:`Results`), and results.csv read back (:func:`read_results`)."""
from __future__ import annotations

import io
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from hil.batch.spec import Run, Spec
from hil.errors import ConfigError
from hil.rig.scenario import SCHEMA

PARQUET_EVERY_S = 2.0  # results.parquet is rewritten (atomically) at most this often while the sweep runs


def _arrow_type(value: Any) -> pa.DataType:
    if isinstance(value, bool):
        return pa.bool_()
    if isinstance(value, int):
        return pa.int64()
    if isinstance(value, str):
        return pa.string()
    return pa.float64()  # floats, and metrics that are None when a run never settles


def results_schema(spec: Spec, runs: Sequence[Run], metric_example: Mapping[str, Any]) -> pa.Schema:
    """The columns: run, hash, each swept key by its dotted name, seed, metrics.json's scalars, error, times."""
    fields = [pa.field("run", pa.int64()), pa.field("hash", pa.string())]
    for key in spec.swept:
        section, _, k = key.partition(".")
        kind = SCHEMA[section][k].kind
        fields.append(pa.field(key, {bool: pa.bool_(), int: pa.int64(), float: pa.float64(), str: pa.string()}[kind]))
    fields.append(pa.field("seed", pa.int64()))
    taken = {f.name for f in fields} | {"error", "wall_time_s", "task_time_s"}
    fields += [pa.field(k, _arrow_type(v)) for k, v in metric_example.items() if k not in taken]
    fields += [pa.field("error", pa.string()), pa.field("wall_time_s", pa.float64()),
               pa.field("task_time_s", pa.float64())]
    return pa.schema(fields)


class Results:
    """results.csv appended (and flushed) as runs finish; results.parquet rewritten atomically from all rows."""

    def __init__(self, out: Path, schema: pa.Schema, *, resume: bool) -> None:
        self.out, self.schema = out, schema
        self.csv_path, self.parquet_path = out / "results.csv", out / "results.parquet"
        self.rows: list[dict[str, Any]] = []
        self._rewrite = False  # resumed from a results.csv with other columns (another version's metrics)
        if resume and self.csv_path.exists():
            table = read_results(self.csv_path, schema)
            self.rows = [{name: row.get(name) for name in schema.names} for row in table.to_pylist()]
            self._rewrite = table.column_names != schema.names and self.csv_path.stat().st_size > 0
        elif self.csv_path.exists():
            raise ConfigError(f"--out {out} already holds a sweep (pass --resume to run only its missing rows)")
        self._file = None
        self._last_parquet = 0.0

    @property
    def done(self) -> set[str]:
        return {r["hash"] for r in self.rows}

    def __enter__(self) -> "Results":
        if self._rewrite:  # the rows kept, in this sweep's columns (new ones empty), before any line is appended
            tmp = self.csv_path.with_suffix(".csv.tmp")
            pacsv.write_csv(self.table(), tmp)
            os.replace(tmp, self.csv_path)
        fresh = not self.csv_path.exists() or self.csv_path.stat().st_size == 0
        self._file = open(self.csv_path, "a", newline="")
        if fresh:
            self._file.write(",".join(_csv_quote(n) for n in self.schema.names) + "\n")
            self._file.flush()
        return self

    def add(self, row: Mapping[str, Any]) -> None:
        row = {name: row.get(name) for name in self.schema.names}
        self._file.write(_csv_line(pa.Table.from_pylist([row], schema=self.schema)))
        self._file.flush()
        os.fsync(self._file.fileno())
        self.rows.append(row)  # after its CSV line: results.parquet never holds a row results.csv lacks
        if time.monotonic() - self._last_parquet > PARQUET_EVERY_S:
            self.write_parquet()

    def table(self) -> pa.Table:
        return pa.Table.from_pylist(sorted(self.rows, key=lambda r: r["run"]), schema=self.schema)

    def write_parquet(self) -> None:
        tmp = self.parquet_path.with_suffix(".parquet.tmp")
        pq.write_table(self.table(), tmp)
        os.replace(tmp, self.parquet_path)
        self._last_parquet = time.monotonic()

    def __exit__(self, *exc: Any) -> None:
        self._file.close()
        if exc[0] is not None:  # interrupted (Ctrl-C can land between a row's CSV line and its entry in rows):
            self.rows = read_results(self.csv_path, self.schema).to_pylist()  # results.csv is the record
        self.write_parquet()
        if exc[0] is None:  # complete: the CSV in run order too (same spec, same table but for the times)
            tmp = self.csv_path.with_suffix(".csv.tmp")
            pacsv.write_csv(self.table(), tmp)
            os.replace(tmp, self.csv_path)


def _csv_quote(name: str) -> str:
    return f'"{name}"'


def _csv_line(table: pa.Table) -> str:
    buf = io.BytesIO()
    pacsv.write_csv(table, buf, pacsv.WriteOptions(include_header=False))
    return buf.getvalue().decode()


def read_results(path: str | Path, schema: pa.Schema | None = None) -> pa.Table:
    """results.csv back as a table (with the sweep's schema, its types are exact)."""
    convert = pacsv.ConvertOptions(column_types=dict(zip(schema.names, schema.types)) if schema else None,
                                   strings_can_be_null=True)
    return pacsv.read_csv(path, convert_options=convert)
