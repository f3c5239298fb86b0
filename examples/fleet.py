"""A short fleet run in Berlin-Adlershof: 40 ride-share cars, two depots of two drones, orders
for one minute (about five), every drone landed within two more.

    python examples/fleet.py [--out DIR]      (default: out/fleet)

Writes DIR/ as `rdv-sumo fleet --out DIR` does: summary.json, orders.parquet,
tracks.parquet, scenario.json, missions/ (one run folder per mission), map.png and
timeline.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import rdv_sumo as rs

SMALL_FLEET = {  # the shipped berlin_fleet scenario, made small enough for a laptop
    "fleet.cars": 40,
    "fleet.route_pool": 80,
    "fleet.duration_s": 60.0,
    "fleet.drain_s": 120.0,
    "fleet.order_rate_per_h": 300.0,  # about five orders in the minute, for four drones
    "fleet.depots": [
        {"name": "north", "position_m": [1220.0, 1040.0], "drones": 2},
        {"name": "south", "position_m": [1610.0, 340.0], "drones": 2},
    ],
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/fleet", help="output folder")
    out = Path(parser.parse_args().out)

    fleet = rs.run_fleet("berlin_fleet", seed=1000, **SMALL_FLEET)
    print(fleet)  # the lines `rdv-sumo fleet` prints

    orders = fleet.orders  # one row per order
    print(f"\norders by outcome:\n{orders['outcome'].value_counts().to_string()}")
    flying = fleet.tracks[~fleet.tracks["phase"].isin(["landed", "turnaround", "retired"])]
    print(f"drone-steps airborne: {len(flying)}")

    written = fleet.save(out)
    print(f"\nwritten    {out}/: {', '.join(written)}")


if __name__ == "__main__":
    main()
