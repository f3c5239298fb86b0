"""Batch experiments: a sweep over scenarios, run on a local process pool or a Dask cluster.

    rdv-sumo batch SWEEP.toml [--workers N] [--scheduler ADDRESS] [--out DIR]
                              [--retry-errors] [--dry-run] [--no-progress]

The sweep file format is in `rdv_sumo.sweep`, the result rows (DIR/rows, DIR/sweep.json, task
ids, resuming) in `rdv_sumo.batch_rows`, the engines (process pool, Dask) in
`rdv_sumo.batch_engines`.  This module runs a batch: it locks DIR, writes DIR/sweep.json, runs
the tasks that have no row yet and writes each mission's row as its result arrives.  The
public names of those modules can be imported from here as well.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .batch_engines import (
    BatchError,
    DaskEngine,
    LocalEngine,
    RowSink,
    run_mission,
    run_task,
)
from .batch_rows import (
    SUMMARY_COLUMNS,
    TAIL_COLUMNS,
    TIMING_COLUMNS,
    arrow_schema,
    done_task_ids,
    error_row,
    make_row,
    read_rows,
    write_row,
)
from .sweep import (
    SPECIAL_KEYS,
    Sweep,
    SweepError,
    Task,
    load_sweep,
    parse_sweep,
    task_id_for,
)

# Besides this module's names, the public names of rdv_sumo.sweep, rdv_sumo.batch_rows and
# rdv_sumo.batch_engines, so that they can be imported from here.
__all__ = [
    "SPECIAL_KEYS", "SUMMARY_COLUMNS", "TAIL_COLUMNS", "TIMING_COLUMNS", "BatchError",
    "BatchStats", "DaskEngine", "LocalEngine", "RowSink", "Sweep", "SweepError", "Task", "add_cli",
    "arrow_schema", "cmd_batch", "default_workers", "done_task_ids", "error_row", "load_sweep",
    "make_row", "parse_sweep", "read_rows", "run_batch", "run_mission", "run_task",
    "sweep_metadata", "task_id_for", "write_row", "write_sweep_json",
]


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
    from .outputs import atomic_path, jsonable

    text = json.dumps(jsonable(sweep_metadata(sweep)), indent=1, sort_keys=False,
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
