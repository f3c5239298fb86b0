"""Batch throughput: missions per hour on the Berlin scenario with 1 and with 2 local workers.

The same task list (the scenario's planner, seeds 0 … N−1) is run twice in one go, into fresh
directories, through `rdv_sumo.batch.run_batch` exactly as `rdv-sumo batch` runs it; the wall
time includes starting the pool.  With --repeat R the two are run alternately R times and the
best of each is kept.  The rows of both runs are compared (they must be the same missions with
the same results).  The last line printed is one JSON object with the figures.

    python benchmarks/batch.py [--missions 20] [--scenario scenarios/berlin_adlershof.toml]
                               [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import pandas as pd

from rdv_sumo.batch.rows import TIMING_COLUMNS, read_rows
from rdv_sumo.batch.run import default_workers, run_batch
from rdv_sumo.batch.sweep import parse_sweep

ROOT = Path(__file__).resolve().parents[1]


def measure(sweep, workers: int, scratch: Path, label: str) -> tuple[float, float, pd.DataFrame]:
    out = scratch / label
    stats = run_batch(sweep, out, workers=workers, progress=False)
    assert stats.ran == len(sweep.tasks), stats
    return stats.missions_per_hour, stats.wall_time_s, read_rows(out)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default=str(ROOT / "scenarios" / "berlin_adlershof.toml"))
    parser.add_argument("--missions", type=int, default=20, help="seeds 0 … N−1 (default 20)")
    parser.add_argument("--repeat", type=int, default=1, help="alternate runs, keep the best")
    args = parser.parse_args()

    sweep = parse_sweep(
        {
            "name": "benchmark",
            "base": str(Path(args.scenario).resolve()),
            "grid": {"seed": {"start": 0, "count": args.missions}},
        },
        ROOT,
        where="benchmark",
    )
    task = sweep.tasks[0]
    cpus = default_workers()
    print(
        f"{task.scenario.get('name')}: {len(sweep.tasks)} missions (seeds 0–"
        f"{args.missions - 1}), planner {task.scenario['planner']['kind']}, {cpus} CPUs "
        f"available" + ("" if cpus >= 2 else " — 2 workers cannot run in parallel here"),
        flush=True,
    )
    best: dict[int, tuple[float, float]] = {}
    rows: dict[int, pd.DataFrame] = {}
    with tempfile.TemporaryDirectory(prefix="rdv-sumo-bench-") as tmp:
        for r in range(args.repeat):
            for workers in (1, 2):
                rate, wall, frame = measure(sweep, workers, Path(tmp), f"w{workers}-r{r}")
                print(
                    f"  run {r + 1}, {workers} worker{'s' * (workers > 1)}: "
                    f"{len(sweep.tasks)} missions in {wall:6.1f} s → {rate:7,.0f} missions/hour",
                    flush=True,
                )
                if workers not in best or rate > best[workers][0]:
                    best[workers] = (rate, wall)
                rows[workers] = frame
    drop = list(TIMING_COLUMNS)
    identical = rows[1].drop(columns=drop).equals(rows[2].drop(columns=drop))
    outcomes = rows[2]["outcome"].value_counts().to_dict()
    rate1, rate2 = best[1][0], best[2][0]
    ratio = rate2 / rate1
    mean_mission_s = float(rows[2]["wall_time_s"].mean())
    print(f"1 worker : {rate1:7,.0f} missions/hour")
    print(f"2 workers: {rate2:7,.0f} missions/hour")
    print(
        f"ratio {ratio:.2f}× (target ≥ 1.8×: {'met' if ratio >= 1.8 else 'NOT met'}); "
        f"2 workers ≥ 1,000 missions/hour: {'met' if rate2 >= 1000 else 'NOT met'}; "
        f"mean mission {mean_mission_s:.2f} s; outcomes {outcomes}; rows of the two runs "
        f"{'identical' if identical else 'DIFFER'}"
    )
    print(
        json.dumps(
            {
                "scenario": task.scenario.get("name"),
                "missions": len(sweep.tasks),
                "missions_per_hour_1": round(rate1, 1),
                "missions_per_hour_2": round(rate2, 1),
                "ratio": round(ratio, 3),
                "wall_s_1": round(best[1][1], 2),
                "wall_s_2": round(best[2][1], 2),
                "mean_mission_s": round(mean_mission_s, 3),
                "cpus": cpus,
                "repeat": args.repeat,
                "rows_identical": identical,
                "python": sys.version.split()[0],
            }
        )
    )
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
