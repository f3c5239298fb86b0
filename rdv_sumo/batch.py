"""Batch experiments: a sweep over scenarios, run on a local process pool or a Dask cluster.

    rdv-sumo batch SWEEP.toml [--workers N] [--scheduler ADDRESS] [--out DIR]
                              [--retry-errors] [--dry-run] [--no-progress]

Sweep files
-----------
A sweep file (TOML) names the base scenario(s) and the parameters to vary::

    name = "baselines"            # optional; default: the sweep file's stem
    base = ["../scenarios/paper_high_risk.toml", "../scenarios/berlin_adlershof.toml"]

    [fixed]                       # optional: the same value for every mission (not a column)
    "mission.max_duration_s" = 600.0

    [grid]                        # the Cartesian product of every list
    "planner.kind" = ["risk_aware", "risk_neutral", "robust", "prior_only", "pursuit"]
    seed = { start = 0, count = 20 }      # or a list: seed = [0, 1, 2]

    [[cases]]                     # optional: an explicit list of points, crossed with [grid]
    "measurement.speed_noise_std_mps" = 3.0
    [[cases]]
    "measurement.speed_noise_std_mps" = 6.0
    "risk.max_risk_J" = 300.0

- Keys are scenario keys; dotted keys address nested tables (``"sumo.demand.scale"``), and a
  TOML sub-table (``[grid.planner]`` with ``kind = [...]``) means the same as the dotted key.
- Two keys are not scenario overrides. ``base`` is the scenario file, relative to the sweep
  file or absolute; ``seed`` is the mission seed (default: the base scenario's ``seed``).
- ``base`` at the top of the file is a string (every mission) or a list (one more axis of the
  grid, the same as ``[grid] base = [...]``); a case may name its own ``base``.
- In ``[grid]`` every value is the list of values to take (a list-valued parameter takes a
  list of lists).  Each ``[[cases]]`` table is one point; with a ``[grid]`` as well, every case
  is combined with every grid point (a key may not be in both).
- A mission is the base file with ``[fixed]`` and then the point's keys applied.  Every mission
  is validated like a scenario file before anything runs, so a misspelt key or a bad value
  stops the batch at once, naming the point.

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

Engines
-------
One mission per task, one libsumo per worker process.  The default engine is a local
``ProcessPoolExecutor`` ("spawn" start method) with ``--workers`` processes (default: the CPU
count).  ``--scheduler tcp://host:8786`` runs the same task function on a Dask distributed
cluster instead and gives the same rows; its workers need rdv_sumo installed and the base
scenarios' referenced files at the same paths, and should run one thread each
(``dask worker ADDRESS --nthreads 1``): missions in one process run one at a time.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .scenario import ScenarioError, apply_overrides, parse_scenario, read_toml

__all__ = [
    "BatchError", "BatchStats", "DaskEngine", "LocalEngine", "Sweep", "SweepError", "Task",
    "load_sweep", "parse_sweep", "read_rows", "run_batch", "run_mission", "run_task",
    "task_id_for",
]

SPECIAL_KEYS = ("base", "seed")
_SWEEP_KEYS = {"name", "description", "base", "fixed", "grid", "cases"}

# The mission summary's keys with their column types; any other key goes to `extra_json`.
SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("outcome", "string"),
    ("decision", "string"),
    ("decision_time_s", "float64"),
    ("rho_at_decision_J", "float64"),
    ("worst_case_energy_J", "float64"),
    ("energy_left_J", "float64"),
    ("min_energy_J", "float64"),
    ("rendezvous_time_s", "float64"),
    ("mission_time_s", "float64"),
    ("reason", "string"),
    ("safety_violations", "int64"),
    ("world_time_offset_s", "float64"),
    ("scenario", "string"),
    ("planner_kind", "string"),
    ("world", "string"),
    ("network", "string"),
    ("sumo_time_s", "float64"),
    ("sumo_version", "string"),
    ("route_length_m", "float64"),
    ("route_origin_edge", "string"),
    ("route_destination_edge", "string"),
    ("target_depart_time_s", "float64"),
    ("target_speed_factor", "float64"),
)
TAIL_COLUMNS: tuple[tuple[str, str], ...] = (
    ("extra_json", "string"), ("error", "string"), ("traceback", "string"),
    ("wall_time_s", "float64"),
)
# Columns that differ between two runs of the same mission.
TIMING_COLUMNS = ("wall_time_s",)


class SweepError(ScenarioError):
    """A sweep file is wrong; the message names the file, the key or the point, and the fix."""


class BatchError(RuntimeError):
    """The batch cannot go on (the output directory is in use, the cluster went away, ...)."""


# ----------------------------------------------------------------------------------------------
# Sweeps: parsing and expansion (pure)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=True)
class Task:
    """One mission of a sweep; plain data, sent as is to a worker."""

    task_id: str
    base: str  # the base scenario as written in the sweep
    source: str  # the base file's resolved path (scenario messages name it)
    seed: int
    params: dict[str, Any]  # column -> value: base, seed and every swept key
    overrides: dict[str, Any]  # dotted key -> value applied to the base ([fixed] + point)
    scenario: dict[str, Any] = field(repr=False)  # the effective scenario table


@dataclass(frozen=True)
class Sweep:
    name: str
    path: str | None
    fixed: dict[str, Any]
    parameters: dict[str, str]  # column -> "string" | "int64" | "float64" | "bool" | "json"
    tasks: tuple[Task, ...]
    bases: dict[str, dict[str, Any]]  # base as written -> {"path", "name", "data"}

    def columns(self) -> list[tuple[str, str]]:
        """Every row's columns with their types, in order."""
        return ([("task_id", "string")] + list(self.parameters.items())
                + list(SUMMARY_COLUMNS) + list(TAIL_COLUMNS))


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      default=str)


def task_id_for(scenario: dict[str, Any], seed: int) -> str:
    """Deterministic id of a mission: its effective scenario table (without description and
    seed) and its seed."""
    table = {k: v for k, v in scenario.items() if k not in ("description", "seed")}
    digest = hashlib.sha256(_canonical({"scenario": table, "seed": seed}).encode()).hexdigest()
    return digest[:16]


def _flatten(table: dict[str, Any], where: str, prefix: str = "",
             keep_tables: Sequence[str] = ()) -> dict[str, Any]:
    """{"planner": {"kind": x}} -> {"planner.kind": x}; tables named in keep_tables stay."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and dotted not in keep_tables:
            if not value:
                raise SweepError(f"{where}: table '{dotted}' is empty")
            inner = _flatten(value, where, f"{dotted}.", keep_tables)
        else:
            inner = {dotted: value}
        for k, v in inner.items():
            if k in out:
                raise SweepError(f"{where}: key '{k}' is given twice (as a dotted key and in "
                                 "a sub-table); keep one")
            out[k] = v
    return out


def _seed_values(value: Any, where: str) -> list[int]:
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"start", "count"})
        if unknown or "count" not in value:
            raise SweepError(f"{where}: a seed range is {{ start = 0, count = 20 }}, got "
                             f"{value!r}")
        start, count = value.get("start", 0), value["count"]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (start, count)) \
                or start < 0 or count < 1:
            raise SweepError(f"{where}: seed range start must be an integer >= 0 and count "
                             f">= 1, got {value!r}")
        return list(range(start, start + count))
    if not isinstance(value, list) or not value:
        raise SweepError(f"{where}: 'seed' must be a non-empty list of integers or a range "
                         f"{{ start = 0, count = 20 }}, got {value!r}")
    for v in value:
        _check_seed(v, where)
    return list(value)


def _check_seed(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise SweepError(f"{where}: a seed must be an integer >= 0, got {value!r}")
    return value


def _column_type(values: Iterable[Any]) -> str:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return "bool"
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return "int64"
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return "float64"
    if all(isinstance(v, str) for v in present):
        return "string"
    return "json"


def _describe_point(point: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in point.items()) or "(the base scenario)"


def load_sweep(path: str | Path, validate: bool = True) -> Sweep:
    """Read, expand and (by default) validate a sweep file."""
    p = Path(path)
    if not p.is_file():
        raise SweepError(f"sweep file {p} does not exist; give the path to a .toml sweep "
                         "(see sweeps/ for examples)")
    try:
        data = read_toml(p)
    except ScenarioError as err:
        raise SweepError(str(err)) from None
    return parse_sweep(data, p.resolve().parent, where=str(p), default_name=p.stem,
                       path=str(p.resolve()), validate=validate)


def parse_sweep(data: dict[str, Any], base_dir: str | Path, where: str = "sweep",
                default_name: str = "sweep", path: str | None = None,
                validate: bool = True) -> Sweep:
    """Expand a parsed sweep table into its tasks (see the module docstring for the format).

    base_dir: where relative `base` paths start.  validate: check every distinct scenario
    with the scenario schema (raises SweepError naming the point).
    """
    unknown = sorted(set(data) - _SWEEP_KEYS)
    if unknown:
        raise SweepError(f"{where}: unknown key or table '{unknown[0]}'; a sweep has "
                         f"{', '.join(sorted(_SWEEP_KEYS))}")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise SweepError(f"{where}: 'name' must be a non-empty string, got {name!r}")

    fixed_table = data.get("fixed", {})
    if not isinstance(fixed_table, dict):
        raise SweepError(f"{where}: [fixed] must be a table of key = value")
    fixed = _flatten(fixed_table, f"{where} [fixed]")
    if "base" in fixed:
        raise SweepError(f"{where} [fixed]: put 'base' at the top of the sweep file")
    if "seed" in fixed:
        _check_seed(fixed["seed"], f"{where} [fixed]")

    grid_table = data.get("grid", {})
    if not isinstance(grid_table, dict):
        raise SweepError(f"{where}: [grid] must be a table of key = [values]")
    grid = _flatten(grid_table, f"{where} [grid]", keep_tables=("seed",))
    axes: dict[str, list[Any]] = {}
    top_base = data.get("base")
    if isinstance(top_base, list):
        if "base" in grid:
            raise SweepError(f"{where}: 'base' is a list at the top and in [grid]; give it once")
        axes["base"] = top_base
        top_base = None
    elif top_base is not None and not isinstance(top_base, str):
        raise SweepError(f"{where}: 'base' must be a scenario file path or a list of them, "
                         f"got {top_base!r}")
    for key, values in grid.items():
        w = f"{where} [grid]"
        if key == "seed":
            axes[key] = _seed_values(values, w)
            continue
        if not isinstance(values, list) or not values:
            raise SweepError(f"{w}: '{key}' must be a non-empty list of the values to take "
                             f"(got {values!r}); a single value goes in [fixed] or in brackets")
        axes[key] = values
    for key in fixed:
        if key in axes:
            raise SweepError(f"{where}: '{key}' is in [fixed] and swept; keep one")
    if "base" in axes:
        for b in axes["base"]:
            if not isinstance(b, str):
                raise SweepError(f"{where}: every base must be a scenario file path, got {b!r}")

    raw_cases = data.get("cases", [])
    if not isinstance(raw_cases, list) or not all(isinstance(c, dict) for c in raw_cases):
        raise SweepError(f"{where}: cases must be an array of tables ([[cases]])")
    cases: list[dict[str, Any]] = []
    for i, case in enumerate(raw_cases):
        w = f"{where} [[cases]] #{i + 1}"
        flat = _flatten(case, w)
        for key, value in flat.items():
            if key in axes:
                raise SweepError(f"{w}: '{key}' is also swept in [grid]; keep one")
            if key in fixed:
                raise SweepError(f"{w}: '{key}' is also in [fixed]; keep one")
            if key == "seed":
                _check_seed(value, w)
            if key == "base" and not isinstance(value, str):
                raise SweepError(f"{w}: 'base' must be a scenario file path, got {value!r}")
        cases.append(flat)

    swept: list[str] = []
    for key in itertools.chain(axes, *(c.keys() for c in cases)):
        if key not in swept:
            swept.append(key)
    param_keys = [k for k in swept if k not in SPECIAL_KEYS]

    points: list[dict[str, Any]] = []
    for combo in itertools.product(*axes.values()):
        grid_point = dict(zip(axes, combo))
        for case in cases or [{}]:
            points.append({**grid_point, **case})

    bases: dict[str, dict[str, Any]] = {}
    tasks: list[Task] = []
    seen: dict[str, dict[str, Any]] = {}
    validated: set[str] = set()
    for point in points:
        base = point.get("base", top_base)
        if base is None:
            raise SweepError(f"{where}: no base scenario for the point {_describe_point(point)}; "
                             "set base = \"path/to/scenario.toml\" at the top of the sweep")
        if base not in bases:
            bpath = Path(base).expanduser()
            bpath = bpath if bpath.is_absolute() else Path(base_dir) / bpath
            if not bpath.is_file():
                raise SweepError(f"{where}: base scenario {base!r} not found (looked for "
                                 f"{bpath}); paths are relative to the sweep file")
            try:
                bdata = read_toml(bpath)
            except ScenarioError as err:
                raise SweepError(f"{where}: base {base!r}: {err}") from None
            bases[base] = {"path": str(bpath.resolve()), "name": bdata.get("name"),
                           "data": bdata}
        binfo = bases[base]
        overrides = {**fixed, **{k: v for k, v in point.items() if k not in SPECIAL_KEYS}}
        overrides.pop("seed", None)
        seed = point.get("seed", fixed.get("seed", binfo["data"].get("seed", 0)))
        seed = _check_seed(seed, f"{where}: point {_describe_point(point)}")
        try:
            scenario = apply_overrides(binfo["data"], overrides)
        except ScenarioError as err:
            raise SweepError(f"{where}: point {_describe_point(point)}: {err}") from None
        table_id = task_id_for(scenario, 0)
        if validate and table_id not in validated:
            try:
                parse_scenario(copy.deepcopy(scenario), binfo["path"])
            except ScenarioError as err:
                raise SweepError(f"{where}: point {_describe_point(point)} is not a valid "
                                 f"scenario: {err}") from None
            validated.add(table_id)
        tid = task_id_for(scenario, seed)
        if tid in seen:
            raise SweepError(f"{where}: the points {_describe_point(seen[tid])} and "
                             f"{_describe_point(point)} are the same mission (same scenario "
                             "values and seed); remove one")
        seen[tid] = point
        params = {"base": base, "seed": seed, **{k: point.get(k) for k in param_keys}}
        tasks.append(Task(tid, base, binfo["path"], seed, params, overrides, scenario))

    parameters = {"base": "string", "seed": "int64"}
    for key in param_keys:
        parameters[key] = _column_type(t.params[key] for t in tasks)
    clash = sorted(set(parameters) & ({c for c, _ in SUMMARY_COLUMNS}
                                      | {c for c, _ in TAIL_COLUMNS} | {"task_id"}))
    if clash:
        raise SweepError(f"{where}: '{clash[0]}' cannot be swept: it names a result column")
    return Sweep(name, path, fixed, parameters, tuple(tasks), bases)


# ----------------------------------------------------------------------------------------------
# Rows
# ----------------------------------------------------------------------------------------------


def _coerce(value: Any, kind: str) -> Any:
    """`value` in the column's type, or raise ValueError."""
    if value is None:
        return None
    if kind == "json":
        return _canonical(value)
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


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item"):
        return _jsonable(value.item())
    return value


def make_row(task: Task, summary: dict[str, Any], error: str | None = None,
             tb: str | None = None, wall_time_s: float | None = None) -> dict[str, Any]:
    """The result row of one mission: task id, parameters, summary, error, timing."""
    row: dict[str, Any] = {"task_id": task.task_id, **task.params}  # typed by write_row
    extra: dict[str, Any] = {}
    for name, kind in SUMMARY_COLUMNS:
        value = summary.get(name)
        try:
            row[name] = _coerce(value, kind)
        except ValueError:
            row[name] = None
            extra[name] = value
    known = {c for c, _ in SUMMARY_COLUMNS} | set(task.params)
    extra.update({k: v for k, v in summary.items() if k not in known})
    row["extra_json"] = _canonical(_jsonable(extra)) if extra else None
    row["error"] = error
    row["traceback"] = tb
    row["wall_time_s"] = wall_time_s
    return row


def error_row(task: Task, error: str, tb: str | None = None,
              wall_time_s: float | None = None) -> dict[str, Any]:
    """The row of a mission that did not produce a summary."""
    planner = task.scenario.get("planner")
    summary = {"outcome": "error", "reason": error, "scenario": task.scenario.get("name"),
               "planner_kind": planner.get("kind") if isinstance(planner, dict) else None,
               "decision": None}
    return make_row(task, summary, error, tb, wall_time_s)


def arrow_schema(columns: Sequence[tuple[str, str]]) -> Any:
    import pyarrow as pa

    types = {"string": pa.string(), "json": pa.string(), "int64": pa.int64(),
             "float64": pa.float64(), "bool": pa.bool_()}
    return pa.schema([(name, types[kind]) for name, kind in columns])


def write_row(rows_dir: Path, row: dict[str, Any], columns: Sequence[tuple[str, str]]) -> Path:
    """DIR/rows/<task_id>.parquet, atomically, with every column of the sweep (`columns`:
    name and type; a list or table parameter is stored as JSON text)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .outputs import atomic_path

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
    return {p.stem for p in rows_dir.iterdir()
            if p.suffix == ".parquet" and not p.name.startswith((".", "_"))}


def read_rows(out_dir: str | Path, task_ids: Iterable[str] | None = None) -> Any:
    """All rows of DIR/rows as one DataFrame (sorted by task id); optionally only `task_ids`.

    Files are read one by one and their schemas unified, so rows written by an older sweep
    definition (a column more, an int that became a float) still read.
    """
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows_dir = Path(out_dir) / "rows"
    ids = sorted(done_task_ids(rows_dir) if task_ids is None
                 else set(task_ids) & done_task_ids(rows_dir))
    if not ids:
        return pd.DataFrame()
    tables = [pq.read_table(rows_dir / f"{i}.parquet") for i in ids]
    table = pa.concat_tables(tables, promote_options="permissive")
    return table.to_pandas().sort_values("task_id", ignore_index=True)


# ----------------------------------------------------------------------------------------------
# The task function (runs in the worker)
# ----------------------------------------------------------------------------------------------

_MISSION_LOCK = threading.Lock()  # libsumo holds one simulation per process


def run_mission(task: Task) -> dict[str, Any]:
    """Fly the task's mission; its summary."""
    from .scenario import run_scenario

    scenario = parse_scenario(copy.deepcopy(task.scenario), task.source)
    return run_scenario(scenario, task.seed).summary


def run_task(task: Task, runner: Callable[[Task], dict[str, Any]] = run_mission) -> dict[str, Any]:
    """One mission -> its row.  Never raises for the mission's sake: an exception becomes an
    error row.  Missions in the same process run one at a time."""
    start = time.perf_counter()
    with _MISSION_LOCK:
        try:
            summary = runner(task)
        except (Exception, SystemExit) as exc:  # the mission's own failure: recorded
            return error_row(task, f"{type(exc).__name__}: {exc}", traceback.format_exc(),
                             time.perf_counter() - start)
    error = None
    if summary.get("outcome") == "error":
        error = str(summary.get("reason") or "error")
    return make_row(task, summary, error, None, time.perf_counter() - start)


def _worker_init() -> None:
    # Ctrl-C reaches the whole process group; only the batch process handles it (it stops the
    # workers), so that an interrupted mission is not recorded as an error row.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ----------------------------------------------------------------------------------------------
# Engines
# ----------------------------------------------------------------------------------------------

RowSink = Callable[[dict[str, Any]], None]
_DIED = ("the worker process died while running this mission (SUMO or a native library may "
         "have aborted it)")


def _remote_traceback(exc: BaseException) -> str:
    cause = exc.__cause__
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return f"{cause}\n{text}" if cause is not None else text


class LocalEngine:
    """A local process pool ("spawn"): `workers` processes, each running one mission at a time.

    At most `window` tasks are queued at once, so an interrupted batch has little in flight and
    a dead worker process can be traced to one of few missions.
    """

    def __init__(self, workers: int, task_fn: Callable[[Task], dict[str, Any]] = run_task,
                 window: int | None = None, start_method: str = "spawn") -> None:
        if workers < 1:
            raise BatchError(f"--workers must be at least 1, got {workers}")
        self.workers = workers
        self.task_fn = task_fn
        self.window = window or 2 * workers
        self.context = multiprocessing.get_context(start_method)

    def describe(self) -> str:
        return f"local process pool, {self.workers} worker{'s' * (self.workers != 1)}"

    def run(self, tasks: Sequence[Task], on_row: RowSink) -> None:
        queue = deque(tasks)
        while queue:
            suspects = self._run_pool(queue, on_row, self.workers)
            for task in suspects:  # the pool broke: find the mission that kills its process
                rest = deque([task])
                if self._run_pool(rest, on_row, 1):
                    on_row(error_row(task, _DIED))

    def _run_pool(self, queue: deque[Task], on_row: RowSink, workers: int) -> list[Task]:
        """Run tasks off `queue`; returns the tasks in flight if the pool broke, else []."""
        executor = ProcessPoolExecutor(workers, mp_context=self.context,
                                       initializer=_worker_init)
        inflight: dict[Future, Task] = {}
        clean = False
        try:
            while queue or inflight:
                broken: list[Task] = []
                while queue and len(inflight) < (self.window if workers > 1 else 1):
                    try:
                        future = executor.submit(self.task_fn, task := queue.popleft())
                    except BrokenProcessPool:  # a worker died since the last wait
                        queue.appendleft(task)
                        broken.extend(inflight.values())
                        return sorted(broken, key=lambda t: t.task_id)
                    inflight[future] = task
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for future in sorted(done, key=lambda f: inflight[f].task_id):
                    task = inflight.pop(future)
                    try:
                        row = future.result()
                    except BrokenProcessPool:
                        broken.append(task)
                        continue
                    except (Exception, SystemExit) as exc:  # raised by the task function
                        row = error_row(task, f"{type(exc).__name__}: {exc}",
                                        _remote_traceback(exc))
                    on_row(row)
                if broken:
                    broken.extend(inflight.values())
                    inflight.clear()
                    return sorted(broken, key=lambda t: t.task_id)
            clean = True
            return []
        finally:
            _stop_pool(executor, hard=not clean)


def _stop_pool(executor: ProcessPoolExecutor, hard: bool) -> None:
    """Shut the pool down; `hard` (interrupted or broken) terminates its processes first."""
    processes = list((getattr(executor, "_processes", None) or {}).values())
    if hard:
        for p in processes:
            if p.is_alive():
                p.terminate()
        executor.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            p.join(timeout=10)
    else:
        executor.shutdown(wait=True)


class DaskEngine:
    """The same tasks on a Dask distributed cluster (`distributed.Client(address)`)."""

    def __init__(self, address: str, task_fn: Callable[[Task], dict[str, Any]] = run_task,
                 connect_timeout_s: float = 15.0) -> None:
        self.address = address
        self.task_fn = task_fn
        self.connect_timeout_s = connect_timeout_s
        self.nthreads: dict[str, int] = {}

    def describe(self) -> str:
        n = len(self.nthreads)
        extra = f", {n} worker{'s' * (n != 1)}" if self.nthreads else ""
        return f"Dask scheduler {self.address}{extra}"

    def connect(self) -> Any:
        try:
            from distributed import Client
        except ImportError:
            raise BatchError("--scheduler needs dask.distributed: pip install "
                             "'rdv-sumo[dask]'") from None
        try:
            client = Client(self.address, timeout=self.connect_timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise BatchError(f"cannot reach the Dask scheduler at {self.address}: {exc}") from None
        try:
            client.wait_for_workers(1, timeout=self.connect_timeout_s)
        except (TimeoutError, OSError):
            client.close()
            raise BatchError(f"the Dask scheduler at {self.address} has no workers; start some "
                             f"with: dask worker {self.address} --nthreads 1") from None
        self.nthreads = dict(client.nthreads())
        return client

    def run(self, tasks: Sequence[Task], on_row: RowSink) -> None:
        from concurrent.futures import CancelledError

        from distributed import KilledWorker, as_completed

        client = self.connect()
        many = sorted(w for w, n in self.nthreads.items() if n > 1)
        if many:
            print(f"rdv-sumo batch: warning: Dask worker {many[0]} has {self.nthreads[many[0]]} "
                  "threads; missions in one process run one at a time (libsumo holds one "
                  "simulation per process): start workers with --nthreads 1", file=sys.stderr)
        futures: dict[Any, Task] = {}
        try:
            for task in tasks:
                futures[client.submit(self.task_fn, task, key=f"rdv-sumo-{task.task_id}",
                                      pure=False, retries=0)] = task
            for future in as_completed(list(futures), loop=client.loop):
                task = futures.pop(future)
                try:
                    row = future.result()
                except KilledWorker as exc:
                    row = error_row(task, f"{_DIED} ({exc})")
                except CancelledError:
                    raise BatchError("the Dask cluster cancelled the missions (did the "
                                     "scheduler restart?); re-run to resume") from None
                except Exception as exc:
                    if type(exc).__name__ in ("CommClosedError", "FutureCancelledError"):
                        raise BatchError(f"lost the Dask cluster: {exc}; re-run to resume") from None
                    row = error_row(task, f"{type(exc).__name__}: {exc}",
                                    "".join(traceback.format_exception(exc)))
                on_row(row)
        finally:
            if futures:
                client.cancel(list(futures))
            client.close()


# ----------------------------------------------------------------------------------------------
# The batch
# ----------------------------------------------------------------------------------------------


@dataclass
class BatchStats:
    total: int  # missions in the sweep
    skipped: int  # already had a row
    ran: int = 0  # rows written by this run
    outcomes: Counter = field(default_factory=Counter)  # of the rows written by this run
    orphans: int = 0  # rows in DIR/rows that belong to no task of this sweep
    wall_time_s: float = 0.0
    engine: str = ""

    @property
    def missions_per_hour(self) -> float:
        return 3600.0 * self.ran / self.wall_time_s if self.wall_time_s > 0 else math.nan


class _DirLock:
    """An exclusive lock on DIR (released when the process ends, however it ends)."""

    def __init__(self, out_dir: Path) -> None:
        self.path = out_dir / ".batch.lock"
        self.fh: Any = None

    def __enter__(self) -> _DirLock:
        self.fh = self.path.open("a+")
        try:
            import fcntl
        except ImportError:  # not on POSIX: no lock
            return self
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.close()
            raise BatchError(f"another batch is writing to {self.path.parent}; wait for it or "
                             "choose another --out") from None
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fh is not None:
            self.fh.close()


def sweep_metadata(sweep: Sweep) -> dict[str, Any]:
    """What DIR/sweep.json holds."""
    return {
        "name": sweep.name,
        "sweep_file": sweep.path,
        "parameters": sweep.parameters,
        "fixed": sweep.fixed,
        "columns": dict(sweep.columns()),
        "bases": sweep.bases,
        "tasks": [{"task_id": t.task_id, "params": t.params, "overrides": t.overrides}
                  for t in sweep.tasks],
    }


def write_sweep_json(out_dir: Path, sweep: Sweep) -> None:
    from .outputs import atomic_path

    text = json.dumps(_jsonable(sweep_metadata(sweep)), indent=1, sort_keys=False,
                      ensure_ascii=False, default=str) + "\n"
    with atomic_path(out_dir / "sweep.json") as tmp:
        tmp.write_text(text, encoding="utf-8")


def _error_task_ids(rows_dir: Path, ids: Iterable[str]) -> set[str]:
    import pyarrow.parquet as pq

    bad = set()
    for i in ids:
        table = pq.read_table(rows_dir / f"{i}.parquet", columns=["outcome"])
        if "error" in table.column("outcome").to_pylist():
            bad.add(i)
    return bad


def run_batch(sweep: Sweep, out_dir: str | Path, workers: int | None = None,
              scheduler: str | None = None, progress: bool = True,
              retry_errors: bool = False,
              task_fn: Callable[[Task], dict[str, Any]] = run_task,
              engine: LocalEngine | DaskEngine | None = None) -> BatchStats:
    """Run the sweep's missions that have no row in `out_dir` yet, writing a row as each ends."""
    out = Path(out_dir)
    rows_dir = out / "rows"
    rows_dir.mkdir(parents=True, exist_ok=True)
    if engine is None:
        engine = (DaskEngine(scheduler, task_fn) if scheduler
                  else LocalEngine(workers or default_workers(), task_fn))
    with _DirLock(out):
        for stale in rows_dir.glob(".*.tmp"):  # left by a killed batch mid-write
            stale.unlink(missing_ok=True)
        ids = {t.task_id for t in sweep.tasks}
        done = done_task_ids(rows_dir)
        orphans = len(done - ids)
        done &= ids
        if retry_errors:
            done -= _error_task_ids(rows_dir, done)
        write_sweep_json(out, sweep)
        todo = sorted((t for t in sweep.tasks if t.task_id not in done), key=lambda t: t.task_id)
        stats = BatchStats(total=len(sweep.tasks), skipped=len(sweep.tasks) - len(todo),
                           orphans=orphans)
        columns = sweep.columns()
        bar = _progress_bar(stats, progress)

        def on_row(row: dict[str, Any]) -> None:
            write_row(rows_dir, row, columns)
            stats.ran += 1
            stats.outcomes[row.get("outcome") or "error"] += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(_outcome_text(stats.outcomes), refresh=False)

        start = time.perf_counter()
        try:
            if todo:
                engine.run(todo, on_row)
        finally:
            stats.wall_time_s = time.perf_counter() - start
            stats.engine = engine.describe()
            if bar is not None:
                bar.close()
    return stats


def _outcome_text(outcomes: Counter) -> str:
    order = ["rendezvous", "abort", "failure", "error"]
    keys = order + sorted(k for k in outcomes if k not in order)
    return " ".join(f"{k} {outcomes[k]}" for k in keys if outcomes.get(k))


def _progress_bar(stats: BatchStats, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=stats.total, initial=stats.skipped, unit="mission", file=sys.stderr,
                dynamic_ncols=True, mininterval=0.5, smoothing=0.05,
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} missions "
                           "[{elapsed}<{remaining}, {rate_fmt}{postfix}]")


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def cmd_batch(args: argparse.Namespace) -> int:
    sweep = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("runs") / sweep.name
    if args.dry_run:
        done = done_task_ids(out / "rows")
        keys = list(sweep.parameters)
        print("\t".join(["task_id", *keys, "done"]))
        for t in sweep.tasks:
            print("\t".join([t.task_id, *(json.dumps(t.params[k]) if not isinstance(
                t.params[k], str) else t.params[k] for k in keys),
                "yes" if t.task_id in done else "no"]))
        print(f"{len(sweep.tasks)} missions, {len(done & {t.task_id for t in sweep.tasks})} "
              f"already in {out}", file=sys.stderr)
        return 0
    if args.workers is not None and args.workers < 1:
        raise BatchError(f"--workers must be at least 1, got {args.workers}")
    if args.scheduler and args.workers is not None:
        print("rdv-sumo batch: note: --workers is ignored with --scheduler (the cluster's "
              "workers run the missions)", file=sys.stderr)
    engine: LocalEngine | DaskEngine = (DaskEngine(args.scheduler) if args.scheduler
                                        else LocalEngine(args.workers or default_workers()))
    n_done = len(done_task_ids(out / "rows") & {t.task_id for t in sweep.tasks})
    print(f"sweep {sweep.name}: {len(sweep.tasks)} missions, {n_done} already in {out}, "
          f"{engine.describe()}", file=sys.stderr)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)  # `kill` stops it cleanly too
    try:
        stats = run_batch(sweep, out, progress=not args.no_progress,
                          retry_errors=args.retry_errors, engine=engine)
    except BatchError as err:
        print(f"rdv-sumo batch: error: {err}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)
    if stats.orphans:
        print(f"note: {stats.orphans} rows in {out / 'rows'} belong to no mission of this sweep "
              "(an earlier version of it?); `rdv-sumo report` leaves them out", file=sys.stderr)
    rate = (f", {stats.missions_per_hour:,.0f} missions/hour" if stats.ran else "")
    print(f"{stats.ran} missions run ({_outcome_text(stats.outcomes) or 'none'}), "
          f"{stats.skipped} skipped as done, in {stats.wall_time_s:.1f} s{rate}")
    if stats.outcomes.get("error"):
        print(f"{stats.outcomes['error']} missions ended in error: see the 'error' column "
              f"(re-run them with --retry-errors)")
    print(f"results    {out / 'rows'}  (rdv-sumo report {out})")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register the `batch` subcommand."""
    p = sub.add_parser("batch", help="run a sweep of missions in parallel (resumable)",
                       description="Run every mission of a sweep file; one Parquet row per "
                                   "mission in DIR/rows.  Re-running resumes.")
    p.add_argument("sweep", help="sweep TOML (see sweeps/example.toml)")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: the CPU count)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask distributed cluster, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="results directory (default: runs/<sweep name>)")
    p.add_argument("--retry-errors", action="store_true",
                   help="re-run the missions whose row has outcome 'error'")
    p.add_argument("--dry-run", action="store_true",
                   help="list the missions (and which are done) without running them")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_batch)
