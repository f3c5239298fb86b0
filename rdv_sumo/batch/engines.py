"""Engines: the task function that runs in a worker, and the pools that run it.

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

import contextlib
import copy
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from rdv_sumo.batch.rows import error_row, make_row
from rdv_sumo.batch.sweep import Task
from rdv_sumo.errors import UserError
from rdv_sumo.mission.scenario import parse_scenario
from rdv_sumo.outputs import write_run
from rdv_sumo.pool import process_pool
from rdv_sumo.worlds.sumo import demand_cache

__all__ = ["BatchError", "DaskEngine", "LocalEngine", "RowSink", "run_mission", "run_task"]


# Raised by the engines and by rdv_sumo.batch.run_batch (rdv_sumo.batch re-exports it).
class BatchError(UserError):
    """The batch cannot go on (the output directory is in use, the cluster went away, ...)."""


# ----------------------------------------------------------------------------------------------
# The task function (runs in the worker)
# ----------------------------------------------------------------------------------------------

_MISSION_LOCK = threading.Lock()  # libsumo holds one simulation per process


def run_mission(task: Task) -> dict[str, Any]:
    """Fly the task's mission (or run its fleet); its summary."""
    if task.is_fleet:
        return run_fleet_task(task)
    from rdv_sumo.mission.build import run_scenario

    scenario = parse_scenario(copy.deepcopy(task.scenario), task.source)
    result = run_scenario(scenario, task.seed)
    if task.run_dir is not None:  # before the row: a row on disk always has its folder
        write_run(Path(task.run_dir), result.summary, result.log, files=result.run_files)
    return result.summary


def run_task(task: Task, runner: Callable[[Task], dict[str, Any]] = run_mission) -> dict[str, Any]:
    """One mission -> its row.  Never raises for the mission's sake: an exception becomes an
    error row.  Missions in the same process run one at a time.  A task with `no_cache` runs
    with the demand cache off (RDV_SUMO_NO_CACHE=1 for the mission's time), whatever the
    worker's environment."""
    start = time.perf_counter()
    with _MISSION_LOCK:
        try:
            with demand_cache.disabled() if task.no_cache else contextlib.nullcontext():
                summary = runner(task)
        except (Exception, SystemExit) as exc:  # the mission's own failure: recorded
            return error_row(
                task,
                f"{type(exc).__name__}: {exc}",
                traceback.format_exc(),
                time.perf_counter() - start,
            )
    error = None
    if summary.get("outcome") == "error":
        error = str(summary.get("reason") or "error")
    return make_row(task, summary, error, None, time.perf_counter() - start)


def run_fleet_task(task: Task) -> dict[str, Any]:
    """Run the task's fleet; its summary, with outcome "done" (the run folder, without
    figures, when the task has one: orders.parquet, tracks.parquet, summary.json)."""
    from rdv_sumo.fleet.config import parse_fleet_scenario
    from rdv_sumo.fleet.records import write_fleet_run
    from rdv_sumo.fleet.run import run_fleet

    fs = parse_fleet_scenario(copy.deepcopy(task.scenario), task.source)
    result = run_fleet(fs, task.seed)
    if task.run_dir is not None:  # before the row: a row on disk always has its folder
        write_fleet_run(
            Path(task.run_dir),
            result.orders,
            result.tracks,
            result.summary,
            missions=result.missions,
            as_flown=result.as_flown,
        )
    return {"outcome": "done", **result.summary.to_dict()}


# ----------------------------------------------------------------------------------------------
# Engines
# ----------------------------------------------------------------------------------------------

RowSink = Callable[[dict[str, Any]], None]
_DIED = (
    "the worker process died while running this mission (SUMO or a native library may "
    "have aborted it)"
)


def _remote_traceback(exc: BaseException) -> str:
    cause = exc.__cause__
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return f"{cause}\n{text}" if cause is not None else text


class LocalEngine:
    """A local process pool ("spawn"): `workers` processes, each running one mission at a time.

    At most `window` tasks are queued at once, so an interrupted batch has little in flight and
    a dead worker process can be traced to one of few missions.
    """

    def __init__(
        self,
        workers: int,
        task_fn: Callable[[Task], dict[str, Any]] = run_task,
        window: int | None = None,
        start_method: str = "spawn",
    ) -> None:
        if workers < 1:
            raise BatchError(f"--workers must be at least 1, got {workers}")
        self.workers = workers
        self.task_fn = task_fn
        self.window = window or 2 * workers
        self.start_method = start_method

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
        executor = process_pool(workers, self.start_method)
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
                        row = error_row(
                            task, f"{type(exc).__name__}: {exc}", _remote_traceback(exc)
                        )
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

    def __init__(
        self,
        address: str,
        task_fn: Callable[[Task], dict[str, Any]] = run_task,
        connect_timeout_s: float = 15.0,
    ) -> None:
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
            raise BatchError(
                "--scheduler needs dask.distributed: pip install 'rdv-sumo[dask]'"
            ) from None
        try:
            client = Client(self.address, timeout=self.connect_timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise BatchError(f"cannot reach the Dask scheduler at {self.address}: {exc}") from None
        try:
            client.wait_for_workers(1, timeout=self.connect_timeout_s)
        except (TimeoutError, OSError):
            client.close()
            raise BatchError(
                f"the Dask scheduler at {self.address} has no workers; start some "
                f"with: dask worker {self.address} --nthreads 1"
            ) from None
        self.nthreads = dict(client.nthreads())
        return client

    def run(self, tasks: Sequence[Task], on_row: RowSink) -> None:
        from concurrent.futures import CancelledError

        from distributed import KilledWorker, as_completed

        client = self.connect()
        many = sorted(w for w, n in self.nthreads.items() if n > 1)
        if many:
            print(
                f"rdv-sumo: warning: Dask worker {many[0]} has {self.nthreads[many[0]]} "
                "threads; missions in one process run one at a time (libsumo holds one "
                "simulation per process): start workers with --nthreads 1",
                file=sys.stderr,
            )
        futures: dict[Any, Task] = {}
        try:
            for task in tasks:
                futures[
                    client.submit(
                        self.task_fn, task, key=f"rdv-sumo-{task.task_id}", pure=False, retries=0
                    )
                ] = task
            for future in as_completed(list(futures), loop=client.loop):
                task = futures.pop(future)
                try:
                    row = future.result()
                except KilledWorker as exc:
                    row = error_row(task, f"{_DIED} ({exc})")
                except CancelledError:
                    raise BatchError(
                        "the Dask cluster cancelled the missions (did the "
                        "scheduler restart?); re-run to resume"
                    ) from None
                except Exception as exc:
                    if type(exc).__name__ in ("CommClosedError", "FutureCancelledError"):
                        raise BatchError(
                            f"lost the Dask cluster: {exc}; re-run to resume"
                        ) from None
                    row = error_row(
                        task,
                        f"{type(exc).__name__}: {exc}",
                        "".join(traceback.format_exception(exc)),
                    )
                on_row(row)
        finally:
            if futures:
                client.cancel(list(futures))
            client.close()
