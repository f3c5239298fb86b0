"""Batch throughput: missions per hour on the Berlin scenario with 1 and with 2 local workers,
and with and without the demand cache.

The same task list (the scenario's planner, seeds 0 … N−1) is run several times in one go, into
fresh directories, through `rdv_sumo.batch.run.run_batch` exactly as `rdv-sumo batch` runs it;
the wall time includes starting the pool.  With the demand cache off (RDV_SUMO_NO_CACHE=1), with
1 and with 2 workers (with --repeat R the two are run alternately R times and the best of each is
kept); then with 2 workers and the cache on, into an empty cache ("cold") and again ("warm",
every demand and route from the cache).  Last, the Berlin half of sweeps/baselines.toml (every
planner × its seeds) from an empty cache with 2 workers: how a real sweep gains, as planners
share the demand of a seed.  The caches are temporary directories, never ~/.cache.  The rows
of every run of the task list are compared (same missions, same results).  The last line
printed is one JSON object with the figures.

    python benchmarks/batch.py [--missions 20] [--scenario scenarios/berlin_adlershof.toml]
                               [--repeat 1] [--sweep-seeds 20] [--quick]

--quick: 6 missions and 4 sweep seeds (5 planners × 4 = 20 missions).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import tomllib
from pathlib import Path

import pandas as pd

from rdv_sumo.batch.rows import TIMING_COLUMNS, read_rows
from rdv_sumo.batch.run import default_workers, run_batch
from rdv_sumo.batch.sweep import parse_sweep
from rdv_sumo.worlds.sumo import demand_cache

ROOT = Path(__file__).resolve().parents[1]
BASELINES = ROOT / "sweeps" / "baselines.toml"


def measure(
    sweep, workers: int, scratch: Path, label: str, cache: Path | None = None
) -> tuple[float, float, pd.DataFrame]:
    """One batch; `cache` is the demand cache root ($RDV_SUMO_CACHE), None = cache off.  The
    pool's workers are started by run_batch and inherit the environment."""
    out = scratch / label
    saved = {
        k: os.environ.get(k) for k in (demand_cache.CACHE_ENV_VAR, demand_cache.NO_CACHE_ENV_VAR)
    }
    if cache is None:
        os.environ[demand_cache.NO_CACHE_ENV_VAR] = "1"
    else:
        os.environ.pop(demand_cache.NO_CACHE_ENV_VAR, None)
        os.environ[demand_cache.CACHE_ENV_VAR] = str(cache)
    try:
        stats = run_batch(sweep, out, workers=workers, progress=False)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    assert stats.ran == len(sweep.tasks), stats
    return stats.missions_per_hour, stats.wall_time_s, read_rows(out)


def berlin_baselines(seeds: int):
    """The Berlin half of sweeps/baselines.toml, with seeds 0 … seeds−1."""
    raw = tomllib.loads(BASELINES.read_text(encoding="utf-8"))
    bases = [b for b in raw["base"] if "berlin" in b]
    grid = dict(raw["grid"])
    grid["seed"] = {"start": 0, "count": seeds}
    return parse_sweep(
        {"name": "baselines-berlin", "base": bases, "grid": grid},
        BASELINES.parent,
        where=str(BASELINES),
    )


def _plain(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.drop(columns=list(TIMING_COLUMNS)).sort_values("task_id").reset_index(drop=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default=str(ROOT / "scenarios" / "berlin_adlershof.toml"))
    parser.add_argument("--missions", type=int, default=20, help="seeds 0 … N−1 (default 20)")
    parser.add_argument("--repeat", type=int, default=1, help="alternate runs, keep the best")
    parser.add_argument(
        "--sweep-seeds",
        type=int,
        default=20,
        help="seeds of the Berlin baselines sweep (default 20: 100 missions)",
    )
    parser.add_argument("--quick", action="store_true", help="6 missions and 4 sweep seeds")
    args = parser.parse_args()
    if args.quick:
        args.missions, args.sweep_seeds = 6, 4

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
    cached: dict[str, tuple[float, float]] = {}
    with tempfile.TemporaryDirectory(prefix="rdv-sumo-bench-") as tmp:
        for r in range(args.repeat):
            for workers in (1, 2):
                rate, wall, frame = measure(sweep, workers, Path(tmp), f"w{workers}-r{r}")
                print(
                    f"  run {r + 1}, {workers} worker{'s' * (workers > 1)}, no cache: "
                    f"{len(sweep.tasks)} missions in {wall:6.1f} s → {rate:7,.0f} missions/hour",
                    flush=True,
                )
                if workers not in best or rate > best[workers][0]:
                    best[workers] = (rate, wall)
                rows[workers] = frame
        cache = Path(tmp) / "cache"  # empty
        for label in ("cold", "warm"):
            rate, wall, rows[label] = measure(sweep, 2, Path(tmp), f"cache-{label}", cache)
            cached[label] = (rate, wall)
            print(
                f"  2 workers, {label} cache: {len(sweep.tasks)} missions in {wall:6.1f} s → "
                f"{rate:7,.0f} missions/hour",
                flush=True,
            )
        baselines = berlin_baselines(args.sweep_seeds)
        rate_sweep, wall_sweep, _ = measure(
            baselines, 2, Path(tmp), "sweep", Path(tmp) / "sweep-cache"
        )
        print(
            f"  2 workers, Berlin baselines sweep ({len(baselines.tasks)} missions: 5 planners × "
            f"{args.sweep_seeds} seeds) from an empty cache in {wall_sweep:6.1f} s → "
            f"{rate_sweep:7,.0f} missions/hour",
            flush=True,
        )
    identical = all(_plain(rows[1]).equals(_plain(rows[k])) for k in (2, "cold", "warm"))
    outcomes = rows[2]["outcome"].value_counts().to_dict()
    rate1, rate2 = best[1][0], best[2][0]
    ratio = rate2 / rate1
    mean_mission_s = float(rows[2]["wall_time_s"].mean())
    rate_cached, rate_uncached = cached["warm"][0], rate2
    cache_ratio = rate_cached / rate_uncached
    print(f"1 worker : {rate1:7,.0f} missions/hour")
    print(f"2 workers: {rate2:7,.0f} missions/hour")
    print(
        f"2 workers, warm cache: {rate_cached:7,.0f} missions/hour; without cache: "
        f"{rate_uncached:7,.0f}; cache ratio {cache_ratio:.2f}× (target ≥ 2×: "
        f"{'met' if cache_ratio >= 2 else 'NOT met'}); cold cache {cached['cold'][0]:7,.0f}; "
        f"Berlin baselines sweep from an empty cache {rate_sweep:7,.0f} missions/hour"
    )
    print(
        f"ratio {ratio:.2f}× (target ≥ 1.8×: {'met' if ratio >= 1.8 else 'NOT met'}); "
        f"2 workers ≥ 1,000 missions/hour: {'met' if rate2 >= 1000 else 'NOT met'}; "
        f"mean mission {mean_mission_s:.2f} s; outcomes {outcomes}; rows of the four runs "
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
                "missions_per_hour_cached": round(rate_cached, 1),
                "missions_per_hour_uncached": round(rate_uncached, 1),
                "cache_ratio": round(cache_ratio, 3),
                "missions_per_hour_cold_cache": round(cached["cold"][0], 1),
                "missions_per_hour_sweep": round(rate_sweep, 1),
                "sweep_missions": len(baselines.tasks),
                "wall_s_sweep": round(wall_sweep, 2),
                "quick": args.quick,
                "rows_identical": identical,
                "python": sys.version.split()[0],
            }
        )
    )
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
