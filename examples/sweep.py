"""A small sweep and its report: the risk-aware planner against the risk-neutral baseline on
the paper's high-risk road, three seeds each (the shipped sweep "example", 6 missions).

    python examples/sweep.py [--out DIR] [--workers N]      (default: out/sweep, 2 workers)

Writes DIR/batch/ (rows/ and sweep.json, as `rdv-sumo batch` writes them; a second run
resumes and flies nothing) and DIR/batch/report/ (report.txt, groups.csv, comparison.csv and
the figures, as `rdv-sumo report` writes them).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import rdv_sumo as rs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/sweep", help="output folder")
    parser.add_argument("--workers", type=int, default=2, help="parallel missions")
    args = parser.parse_args()
    out = Path(args.out)

    sweep = rs.load_sweep("example")  # a shipped sweep, by name (`rdv-sumo sweeps`)
    print(f"sweep {sweep.name}: {len(sweep.tasks)} missions over {', '.join(sweep.parameters)}")
    done = rs.batch(sweep, out=out / "batch", workers=args.workers)
    print(f"{done.stats.ran} missions run, {done.stats.skipped} already done")

    # One row per mission: the swept parameters and the mission's summary.
    rows = done.rows.sort_values(["planner.kind", "seed"])
    columns = ["planner.kind", "seed", "outcome", "decision", "energy_left_J"]
    print(rows[columns].to_string(index=False))

    report = done.report()  # the tables and figures of `rdv-sumo report`
    print(f"\n{report.text}")
    print(f"written    {out / 'batch' / 'rows'}/ ({len(rows)} rows)")
    print(f"written    {', '.join(str(p) for p in report.files)}")


if __name__ == "__main__":
    main()
