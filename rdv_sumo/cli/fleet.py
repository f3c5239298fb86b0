"""`rdv-sumo fleet SCENARIO`: one SUMO run with the scenario's ride-share cars, depots, drones
and orders; writes orders.parquet, tracks.parquet, summary.json, map.png and timeline.png.
A progress bar on stderr follows the simulated time (--no-progress: none); a mission that
raises is counted in mission_errors and listed on stderr (--strict: it stops the run)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path

from rdv_sumo.api import fleet_summary_text, load_fleet_scenario, run_fleet


def cmd_fleet(args: argparse.Namespace) -> int:
    from rdv_sumo.mission.scenario import with_gui

    fs = load_fleet_scenario(args.scenario, **dict(args.set))
    fs = dataclasses.replace(fs, scenario=with_gui(fs.scenario, args.gui, args.delay))
    seed = fs.scenario.seed if args.seed is None else args.seed
    out = Path(args.out) if args.out else Path("runs") / f"{fs.name}-seed{seed}"
    result = run_fleet(
        fs, seed=seed, gui=args.gui, progress=not args.no_progress, strict=args.strict
    )
    written = result.save(out, figures=not args.no_figures)
    for error in result.result.mission_errors:
        print(f"mission error: {error}", file=sys.stderr)
    print(fleet_summary_text(result.summary))
    print(f"results    {out}/: {', '.join(written)}")
    return 0


def add_cli(
    sub: argparse._SubParsersAction,
    seed_arg: object,
    add_set_option: Callable[[argparse.ArgumentParser], None],
) -> None:
    """Register the `fleet` subcommand (`seed_arg`: the command line's seed type;
    `add_set_option`: its `--set KEY=VALUE`)."""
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
    add_set_option(p)
    p.set_defaults(func=cmd_fleet)
