"""The one local process pool that probe runs and batches share.

Processes are started with "spawn" (libsumo keeps one simulation per process and must not be
forked mid-run) and ignore Ctrl-C: the parent process handles it and stops them, so that an
interrupted job is not mistaken for a failed one.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Any


def usable_cpus() -> int:
    """The CPUs this process may use (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _ignore_interrupt() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def process_pool(workers: int, start_method: str = "spawn") -> ProcessPoolExecutor:
    """A pool of `workers` processes that leave Ctrl-C to their parent."""
    return ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context(start_method), initializer=_ignore_interrupt
    )


def progress_bar(total: int, unit: str, enabled: bool = True, **options: Any) -> Any:
    """A tqdm bar on stderr, or a notebook's widget (`tqdm.auto`), disabled unless `enabled`;
    `options` go to tqdm."""
    from tqdm.auto import tqdm  # only the commands that show progress pay for the import

    return tqdm(
        total=total, unit=unit, file=sys.stderr, disable=not enabled, dynamic_ncols=True, **options
    )
