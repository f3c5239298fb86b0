"""`rdv-sumo fit` from an empty user cache: the wall time of a whole fit and of each stage.

A fresh cache folder (`RDV_SUMO_CACHE`) holds nothing (no demand, no network table, no
calibration); tables shipped with the package are used as any user's install uses them.  The
fit is the command a user runs, with its defaults unless given; the last line printed is one
JSON object: `wall_s`, the stages' wall times, the held-out coverage of each round and the
evaluation's coverage at the decision.

    python benchmarks/fit.py [SCENARIO] [--set history.kind=network] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario", nargs="?", default="berlin_adlershof")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--keep", default=None, help="keep the cache here (default: a temporary one)")
    a, more = p.parse_known_args()  # the rest: more `rdv-sumo fit` options
    with tempfile.TemporaryDirectory(prefix="rdv-sumo-fit-bench-") as tmp:
        cache = Path(a.keep or tmp)
        cache.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "rdv_sumo.cli", "fit", a.scenario, "--no-progress"]
        cmd += [x for kv in a.set for x in ("--set", kv)]
        cmd += ["--workers", str(a.workers)] if a.workers else []
        cmd += more
        start = time.perf_counter()
        done = subprocess.run(
            cmd,
            env={**os.environ, "RDV_SUMO_CACHE": str(cache)},
            capture_output=True,
            text=True,
            check=False,
        )
        wall_s = time.perf_counter() - start
    sys.stderr.write(done.stderr[-4000:])
    print(done.stdout, end="")
    if done.returncode != 0:
        return done.returncode
    report = json.loads(done.stdout.strip().splitlines()[-1])
    dec = report["evaluation"].get("at_decision", {}).get("coverage_95", {})
    print(
        json.dumps(
            {
                "scenario": a.scenario,
                "set": a.set,
                "wall_s": round(wall_s, 1),
                "stages_s": report["stages"],
                "rounds_coverage_95": [r["coverage_95_all_plans"] for r in report["rounds"]],
                "decision_coverage_95": dec.get("coverage"),
                "decision_wilson_95": [dec.get("wilson_lo"), dec.get("wilson_hi")],
                "decision_n": dec.get("n"),
                "cpus": os.cpu_count(),
            },
            sort_keys=True,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
