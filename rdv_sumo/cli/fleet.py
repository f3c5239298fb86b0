"""`rdv-sumo fleet SCENARIO`: one SUMO run with the scenario's ride-share cars, depots, drones
and orders; writes orders.parquet, tracks.parquet, summary.json, map.png and timeline.png.
A progress bar on stderr follows the simulated time (--no-progress: none); a mission that
raises is counted in mission_errors and listed on stderr (--strict: it stops the run)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from rdv_sumo.outputs import write_figure


def human_fleet_summary(s: dict) -> str:
    return "\n".join(
        [
            f"scenario   {s['scenario']}  (seed {s['seed']}; {s['cars']} cars, "
            f"{s['drones']} drones at {s['depots']} depots)",
            f"orders     {s['orders']}: {s['delivered']} delivered, {s['aborted']} aborted, "
            f"{s['missed']} missed, {s['failed']} failed, {s['open']} open",
            f"rate       {s['deliveries_per_hour']:.0f} deliveries/h; utilisation "
            f"{s['drone_utilisation']:.2f}; at most {s['concurrent_missions_max']} missions at once",
            f"battery    {s['battery_failures']} failures",
            f"errors     {s['mission_errors']} mission(s) raised",
        ]
    )


def write_fleet_folder(out: Path, result: object, figures: bool = True) -> list[str]:
    """The run folder (`rdv_sumo.fleet.records.write_fleet_run`), with the map and the
    timeline unless `figures` is off."""
    from rdv_sumo.fleet.records import write_fleet_run

    def draw(folder: Path, orders: pd.DataFrame, tracks: pd.DataFrame) -> list[str]:
        for name in ("map.png", "timeline.png"):
            (folder / name).unlink(missing_ok=True)
        if not figures or not len(tracks):
            return []
        from rdv_sumo.viz.fleet import fleet_map, fleet_timeline

        write_figure(
            folder / "map.png", fleet_map(orders, tracks, result.depots, result.network_file)
        )
        write_figure(folder / "timeline.png", fleet_timeline(orders, tracks))
        return ["map.png", "timeline.png"]

    return write_fleet_run(
        out,
        result.orders,
        result.tracks,
        result.summary,
        draw,
        result.missions,
        result.as_flown,
    )


def cmd_fleet(args: argparse.Namespace) -> int:
    from rdv_sumo.fleet.config import load_fleet_scenario
    from rdv_sumo.fleet.run import run_fleet
    from rdv_sumo.mission.scenario import resolve_scenario_path

    fs = load_fleet_scenario(resolve_scenario_path(args.scenario))
    seed = fs.scenario.seed if args.seed is None else args.seed
    out = Path(args.out) if args.out else Path("runs") / f"{fs.name}-seed{seed}"
    result = run_fleet(fs, seed, gui=args.gui, strict=args.strict, progress=not args.no_progress)
    written = write_fleet_folder(out, result, figures=not args.no_figures)
    for error in result.mission_errors:
        print(f"mission error: {error}", file=sys.stderr)
    print(human_fleet_summary(result.summary.to_dict()))
    print(f"results    {out}/: {', '.join(written)}")
    return 0


def add_cli(sub: argparse._SubParsersAction, seed_arg: object) -> None:
    """Register the `fleet` subcommand (`seed_arg`: the command line's seed type)."""
    p = sub.add_parser("fleet", help="run a fleet: ride-share cars, depots of drones, orders")
    p.add_argument("scenario", help="fleet scenario TOML file or shipped name (berlin_fleet)")
    p.add_argument("--seed", type=seed_arg, default=None, help="seed (default: the scenario's)")
    p.add_argument("--out", default=None, help="output directory (default: runs/NAME-seedN)")
    p.add_argument("--gui", action="store_true", help="show the run in sumo-gui")
    p.add_argument("--no-figures", action="store_true", help="skip map.png and timeline.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--strict",
        action="store_true",
        help="a mission that raises stops the run with its traceback (default: it is counted "
        "in mission_errors and the other drones fly on)",
    )
    p.set_defaults(func=cmd_fleet)
