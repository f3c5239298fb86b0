"""Batch experiments: a sweep over scenarios, run on a local process pool or a Dask cluster.

    rdv-sumo batch SWEEP.toml [--workers N] [--scheduler ADDRESS] [--out DIR]
                              [--retry-errors] [--dry-run] [--no-progress]

The sweep file format is in `rdv_sumo.batch.sweep`, the result rows (DIR/rows, DIR/sweep.json,
task ids, resuming) in `rdv_sumo.batch.rows`, the engines (process pool, Dask) in
`rdv_sumo.batch.engines`.  This module runs a batch: it locks DIR, writes DIR/sweep.json, runs
the tasks that have no row yet and writes each mission's row as its result arrives.  The
command line is `rdv_sumo.cli.batch`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rdv_sumo.batch.engines import (
    BatchError,
    DaskEngine,
    LocalEngine,
    run_task,
)
from rdv_sumo.batch.rows import (
    done_task_ids,
    write_row,
)
from rdv_sumo.batch.sweep import (
    Sweep,
    Task,
)
from rdv_sumo.outputs import atomic_path, jsonable
from rdv_sumo.pool import progress_bar, usable_cpus
from rdv_sumo.worlds.sumo import demand_cache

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
            raise BatchError(
                f"another batch is writing to {self.path.parent}; wait for it or "
                "choose another --out"
            ) from None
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
        "tasks": [
            {"task_id": t.task_id, "params": t.params, "overrides": t.overrides}
            for t in sweep.tasks
        ],
    }


def write_sweep_json(out_dir: Path, sweep: Sweep) -> None:

    text = (
        json.dumps(
            jsonable(sweep_metadata(sweep)),
            indent=1,
            sort_keys=False,
            ensure_ascii=False,
            default=str,
        )
        + "\n"
    )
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


def run_batch(
    sweep: Sweep,
    out_dir: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    retry_errors: bool = False,
    task_fn: Callable[[Task], dict[str, Any]] = run_task,
    engine: LocalEngine | DaskEngine | None = None,
    no_cache: bool = False,
    keep_logs: bool = False,
) -> BatchStats:
    """Run the sweep's missions that have no row in `out_dir` yet, writing a row as each ends.

    With `no_cache`, or when the demand cache is off in this process (RDV_SUMO_NO_CACHE, which
    `--no-cache` sets), every task carries the setting to its worker (`Task.no_cache`): a
    remote Dask worker does not inherit this process's environment.  Rows are the same either
    way.  With `keep_logs`, each mission's run folder (summary.json, log.parquet) goes to
    `out_dir/runs/<label>-<seed>/`, written before its row (`Task.run_label`)."""
    no_cache = no_cache or not demand_cache.enabled()
    out = Path(out_dir)
    rows_dir = out / "rows"
    rows_dir.mkdir(parents=True, exist_ok=True)
    if engine is None:
        engine = (
            DaskEngine(scheduler, task_fn)
            if scheduler
            else LocalEngine(workers or default_workers(), task_fn)
        )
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
        if no_cache:
            todo = [dataclasses.replace(t, no_cache=True) for t in todo]
        if keep_logs:
            runs = (out / "runs").resolve()
            todo = [dataclasses.replace(t, run_dir=str(runs / t.run_label)) for t in todo]
        stats = BatchStats(
            total=len(sweep.tasks), skipped=len(sweep.tasks) - len(todo), orphans=orphans
        )
        columns = sweep.columns()
        bar = _progress_bar(stats, progress)

        def on_row(row: dict[str, Any]) -> None:
            write_row(rows_dir, row, columns)
            stats.ran += 1
            stats.outcomes[row.get("outcome") or "error"] += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(outcome_text(stats.outcomes), refresh=False)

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


def fly_seeds(
    scenario_path: Path,
    seeds: Iterable[int],
    out_dir: Path,
    *,
    name: str,
    fixed: dict[str, Any] | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> Path:
    """Fly a scenario file on `seeds` as a batch in `out_dir` (resuming what is there), with
    every mission's run folder kept; returns the folder of run folders (`out_dir/runs`).
    `fixed`: dotted scenario keys to change in every mission."""
    from rdv_sumo.batch.sweep import parse_sweep

    data = {
        "name": name,
        "base": str(Path(scenario_path).resolve()),
        "grid": {"seed": list(seeds)},
        "fixed": dict(fixed or {}),
    }
    sweep = parse_sweep(data, Path.cwd(), where=f"rdv-sumo {name.split('-')[0]}")
    run_batch(sweep, out_dir, workers=workers, progress=progress, keep_logs=True)
    return Path(out_dir) / "runs"


def outcome_text(outcomes: Counter) -> str:
    order = ["rendezvous", "abort", "failure", "error"]
    keys = order + sorted(k for k in outcomes if k not in order)
    return " ".join(f"{k} {outcomes[k]}" for k in keys if outcomes.get(k))


def _progress_bar(stats: BatchStats, enabled: bool) -> Any:
    if not enabled:
        return None
    return progress_bar(
        stats.total,
        "mission",
        initial=stats.skipped,
        mininterval=0.5,
        smoothing=0.05,
        bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} missions "
        "[{elapsed}<{remaining}, {rate_fmt}{postfix}]",
    )


def default_workers() -> int:
    """One mission per CPU this process may use."""
    return usable_cpus()


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
