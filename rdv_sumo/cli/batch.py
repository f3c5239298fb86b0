"""`rdv-sumo batch`: run a sweep on a local process pool or a Dask cluster."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

from rdv_sumo.api import batch, load_sweep
from rdv_sumo.batch.rows import done_task_ids
from rdv_sumo.batch.run import outcome_text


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
            print(
                "\t".join(
                    [
                        t.task_id,
                        *(
                            json.dumps(t.params[k])
                            if not isinstance(t.params[k], str)
                            else t.params[k]
                            for k in keys
                        ),
                        "yes" if t.task_id in done else "no",
                    ]
                )
            )
        print(
            f"{len(sweep.tasks)} missions, {len(done & {t.task_id for t in sweep.tasks})} "
            f"already in {out}",
            file=sys.stderr,
        )
        return 0
    if args.scheduler and args.workers is not None:
        print(
            "rdv-sumo: note: --workers is ignored with --scheduler (the cluster's "
            "workers run the missions)",
            file=sys.stderr,
        )
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)  # `kill` stops it cleanly too
    try:
        stats = batch(
            sweep,
            out=out,
            workers=args.workers,
            scheduler=args.scheduler,
            keep_logs=args.keep_logs,
            retry_errors=args.retry_errors,
            progress=not args.no_progress,
        ).stats
    finally:
        signal.signal(signal.SIGTERM, previous)
    if stats.orphans:
        print(
            f"rdv-sumo: note: {stats.orphans} rows in {out / 'rows'} belong to no mission of this sweep "
            "(an earlier version of it?); `rdv-sumo report` leaves them out",
            file=sys.stderr,
        )
    rate = f", {stats.missions_per_hour:,.0f} missions/hour" if stats.ran else ""
    print(
        f"sweep {sweep.name}: {stats.ran} missions run ({outcome_text(stats.outcomes) or 'none'}), "
        f"{stats.skipped} skipped as done, in {stats.wall_time_s:.1f} s{rate} ({stats.engine})"
    )
    if stats.outcomes.get("error"):
        print(
            f"{stats.outcomes['error']} missions ended in error: see the 'error' column "
            f"(re-run them with --retry-errors)"
        )
    print(f"results    {out / 'rows'}  (rdv-sumo report {out})")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register the `batch` subcommand."""
    p = sub.add_parser(
        "batch",
        help="run a sweep of missions in parallel (resumable)",
        description="Run every mission of a sweep file; one Parquet row per "
        "mission in DIR/rows.  Re-running resumes.",
    )
    p.add_argument(
        "sweep", help="sweep TOML file or the name of a shipped sweep (see `rdv-sumo sweeps`)"
    )
    p.add_argument(
        "--workers", type=int, default=None, help="local worker processes (default: the CPU count)"
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run on a Dask distributed cluster, e.g. tcp://127.0.0.1:8786",
    )
    p.add_argument(
        "--out", default=None, metavar="DIR", help="results directory (default: runs/<sweep name>)"
    )
    p.add_argument(
        "--retry-errors",
        action="store_true",
        help="re-run the missions whose row has outcome 'error'",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="list the missions (and which are done) without running them",
    )
    p.add_argument(
        "--keep-logs",
        action="store_true",
        help="also keep each mission's run folder (summary.json, log.parquet) under DIR/runs/ "
        "(for `rdv-sumo calibrate DIR`)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_batch)
