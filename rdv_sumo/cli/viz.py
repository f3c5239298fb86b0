"""`rdv-sumo animate` and `rdv-sumo export`: the run folder's video and GeoJSON.

    rdv-sumo animate RUN_DIR [--out FILE.mp4|FILE.gif] [--fps N] [--net FILE]
    rdv-sumo export RUN_DIR --geojson [--start-time ISO] [--out FILE] [--net FILE]

Both read only the run folder (and the network file scenario.json names, or --net); a fleet
run's folder (`rdv-sumo fleet --out DIR`) gives the whole fleet's video and tracks.  A run
folder, a network or a flag that cannot serve raises a UserError: one line, exit code 2.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any


def cmd_animate(args: argparse.Namespace) -> int:
    from rdv_sumo.pool import progress_bar
    from rdv_sumo.viz.animate import animate
    from rdv_sumo.viz.fleetdata import FleetRunData, is_fleet_folder
    from rdv_sumo.viz.rundata import RunData

    out = Path(args.out) if args.out else Path(args.run_dir) / "animation.mp4"
    start = time.perf_counter()
    run: RunData | FleetRunData
    if is_fleet_folder(args.run_dir):
        run = FleetRunData.load(args.run_dir)
        frames = len(run.times)
    else:
        run = RunData.load(args.run_dir)
        frames = len(run.log)
    bars: list[Any] = []  # made at the first frame: a video refused (its name, --fps) shows none

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(progress_bar(total, "frame", not args.no_progress, desc="animate"))
        bars[0].update(done - bars[0].n)

    try:
        animate(run, out, fps=args.fps, net_file=args.net, progress=progress)
    finally:
        for bar in bars:
            bar.close()
    print(
        f"animation  {out}: {frames / args.fps:.1f} s of video ({frames} frames at "
        f"{args.fps:g} fps), made in {time.perf_counter() - start:.1f} s wall time"
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from rdv_sumo.viz.export import (
        DEFAULT_START_TIME,
        fleet_geojson,
        tracks_geojson,
        write_geojson,
    )
    from rdv_sumo.viz.fleetdata import FleetRunData, is_fleet_folder
    from rdv_sumo.viz.rundata import RunData

    start = args.start_time or DEFAULT_START_TIME
    if is_fleet_folder(args.run_dir):
        data = fleet_geojson(FleetRunData.load(args.run_dir), start, net_file=args.net)
    else:
        data = tracks_geojson(RunData.load(args.run_dir), start, net_file=args.net)
    out = Path(args.out) if args.out else Path(args.run_dir) / "tracks.geojson"
    write_geojson(data, out)
    print(f"geojson    {out}: {len(data['features'])} features")
    return 0


def add_cli(sub: Any) -> None:
    """Register the `animate` and `export` subcommands."""
    anim = sub.add_parser("animate", help="a video of one run (MP4, or GIF for a .gif name)")
    anim.add_argument(
        "run_dir", help="the run folder (the --out of `rdv-sumo run`, or of `rdv-sumo fleet`)"
    )
    anim.add_argument("--out", default=None, help="video file (default RUN_DIR/animation.mp4)")
    anim.add_argument("--fps", type=float, default=10.0, help="frames per second (default 10)")
    anim.add_argument("--net", default=None, help="network file, if scenario.json's is gone")
    anim.add_argument("--no-progress", action="store_true", help="no progress bar")
    anim.set_defaults(func=cmd_animate)

    exp = sub.add_parser("export", help="the tracks of one run as GeoJSON")
    exp.add_argument(
        "run_dir", help="the run folder (the --out of `rdv-sumo run`, or of `rdv-sumo fleet`)"
    )
    exp.add_argument(
        "--geojson", action="store_true", required=True, help="GeoJSON (the one format so far)"
    )
    exp.add_argument(
        "--start-time",
        default=None,
        help="ISO date-time of SUMO time 0 (default 2024-01-01T00:00:00Z)",
    )
    exp.add_argument("--out", default=None, help="output file (default RUN_DIR/tracks.geojson)")
    exp.add_argument("--net", default=None, help="network file, if scenario.json's is gone")
    exp.set_defaults(func=cmd_export)
