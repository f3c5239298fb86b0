"""Result rows: one Parquet file per finished mission, and reading them back.

Results (DIR, default ``runs/<sweep name>``)
-------------------------------------------
- ``DIR/rows/<task_id>.parquet``: one row per finished mission, written atomically by the
  batch process as the mission's result arrives.  ``pandas.read_parquet(DIR / "rows")`` reads
  them all; every file has the same columns: ``task_id``, ``base``, ``seed``, one column per
  swept key (named by the dotted key; a list or table value is stored as JSON text), the
  mission summary's keys (``outcome`` ... ``planner_kind``, and for SUMO ``network`` ...),
  ``extra_json`` (any other summary keys, as a JSON object), ``error`` (null unless the outcome
  is "error"), ``traceback`` (when the mission raised) and ``wall_time_s``.
- ``DIR/sweep.json``: the sweep (parameters, column types, every task with its overrides, the
  base scenarios' tables).  ``rdv-sumo report DIR`` reads both.

The task id is the first 16 hex digits of the SHA-256 of the mission's effective scenario (the
base table after the overrides, without ``description`` and ``seed``, as canonical JSON) and
its seed.  Comments, key order and where the files lie do not change it; any change of a value
does.  Re-running the same command resumes: tasks with a row are skipped, so a killed batch
loses at most the missions in flight and no mission gets two rows; ``--retry-errors`` re-runs
the tasks whose row has outcome "error".  Adding values to a sweep and re-running runs only
the new missions.  Rows of missions no longer in the sweep (a base scenario was edited, say)
stay in DIR/rows; the batch counts them and the report leaves them out.  (Files a scenario
refers to, such as a history profile or a network, and the code version are not part of the
id.)  Missions run in task-id order, a fixed shuffle, so the rows of an interrupted batch
sample every group and the progress bar's ETA holds.

A mission that raises becomes a row with outcome "error", the exception in ``error`` and the
traceback; a worker process that dies (SUMO can abort its process) is found by re-running the
missions that were in flight one by one, and the one that kills its process again gets an error
row.  Neither stops the batch.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from rdv_sumo.batch.sweep import SUMMARY_COLUMNS, TAIL_COLUMNS, Task
from rdv_sumo.outputs import atomic_path, canonical_json, jsonable

__all__ = [
    "SUMMARY_COLUMNS",
    "TAIL_COLUMNS",
    "TIMING_COLUMNS",
    "arrow_schema",
    "done_task_ids",
    "error_row",
    "make_row",
    "read_rows",
    "write_row",
]

# Columns that differ between two runs of the same mission.
TIMING_COLUMNS = ("wall_time_s",)


def _coerce(value: Any, kind: str) -> Any:
    """`value` in the column's type, or raise ValueError."""
    if value is None:
        return None
    if kind == "json":
        return canonical_json(value)
    if kind == "string":
        if isinstance(value, str):
            return value
        raise ValueError(value)
    if kind == "bool":
        if isinstance(value, bool):
            return value
        raise ValueError(value)
    if isinstance(value, bool):
        raise ValueError(value)
    if hasattr(value, "item"):  # numpy scalar
        value = value.item()
    if kind == "int64":
        if isinstance(value, int) or (isinstance(value, float) and value.is_integer()):
            return int(value)
        raise ValueError(value)
    if kind == "float64":
        if isinstance(value, (int, float)):
            return float(value)
        raise ValueError(value)
    raise ValueError(kind)


def make_row(
    task: Task,
    summary: dict[str, Any],
    error: str | None = None,
    tb: str | None = None,
    wall_time_s: float | None = None,
) -> dict[str, Any]:
    """The result row of one mission: task id, parameters, summary, error, timing."""
    # imported here, not at the top: rdv_sumo.outputs imports pandas

    row: dict[str, Any] = {"task_id": task.task_id, **task.params}  # typed by write_row
    extra: dict[str, Any] = {}
    columns = task.summary_columns  # a mission's or a fleet's
    for name, kind in columns:
        value = summary.get(name)
        try:
            row[name] = _coerce(value, kind)
        except ValueError:
            row[name] = None
            extra[name] = value
    known = {c for c, _ in columns} | set(task.params)
    extra.update({k: v for k, v in summary.items() if k not in known})
    row["extra_json"] = canonical_json(jsonable(extra)) if extra else None
    row["error"] = error
    row["traceback"] = tb
    row["wall_time_s"] = wall_time_s
    return row


def error_row(
    task: Task, error: str, tb: str | None = None, wall_time_s: float | None = None
) -> dict[str, Any]:
    """The row of a mission (or fleet) that did not produce a summary."""
    if task.is_fleet:
        summary = {"outcome": "error", "reason": error, "scenario": task.scenario.get("name")}
        return make_row(task, summary, error, tb, wall_time_s)
    planner = task.scenario.get("planner")
    summary = {
        "outcome": "error",
        "reason": error,
        "scenario": task.scenario.get("name"),
        "planner_kind": planner.get("kind") if isinstance(planner, dict) else None,
        "decision": None,
    }
    return make_row(task, summary, error, tb, wall_time_s)


def arrow_schema(columns: Sequence[tuple[str, str]]) -> Any:
    import pyarrow as pa

    types = {
        "string": pa.string(),
        "json": pa.string(),
        "int64": pa.int64(),
        "float64": pa.float64(),
        "bool": pa.bool_(),
    }
    return pa.schema([(name, types[kind]) for name, kind in columns])


def write_row(rows_dir: Path, row: dict[str, Any], columns: Sequence[tuple[str, str]]) -> Path:
    """DIR/rows/<task_id>.parquet, atomically, with every column of the sweep (`columns`:
    name and type; a list or table parameter is stored as JSON text)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    values = {}
    for name, kind in columns:
        try:
            values[name] = _coerce(row.get(name), kind)
        except ValueError:
            values[name] = None
    table = pa.Table.from_pylist([values], schema=arrow_schema(columns))
    target = rows_dir / f"{row['task_id']}.parquet"
    with atomic_path(target) as tmp:
        pq.write_table(table, tmp)
    return target


def done_task_ids(rows_dir: Path) -> set[str]:
    """Ids of the tasks that have a row (finished files only: temporary files start with '.')."""
    if not rows_dir.is_dir():
        return set()
    return {
        p.stem
        for p in rows_dir.iterdir()
        if p.suffix == ".parquet" and not p.name.startswith((".", "_"))
    }


def read_rows(out_dir: str | Path, task_ids: Iterable[str] | None = None) -> Any:
    """All rows of DIR/rows as one DataFrame (sorted by task id); optionally only `task_ids`.

    Files are read one by one and their schemas unified, so rows written by an older sweep
    definition (a column more, an int that became a float) still read.
    """
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows_dir = Path(out_dir) / "rows"
    ids = sorted(
        done_task_ids(rows_dir) if task_ids is None else set(task_ids) & done_task_ids(rows_dir)
    )
    if not ids:
        return pd.DataFrame()
    tables = [pq.read_table(rows_dir / f"{i}.parquet") for i in ids]
    table = pa.concat_tables(tables, promote_options="permissive")
    return table.to_pandas().sort_values("task_id", ignore_index=True)
