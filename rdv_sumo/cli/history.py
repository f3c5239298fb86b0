"""`rdv-sumo history`: learn a scenario's historical speed profile from SUMO traffic."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import numpy as np

from rdv_sumo.api import history, load_mission_scenario
from rdv_sumo.history.make import (
    DEFAULT_PROBE_SPACING_S,
    DEFAULT_PROBES_PER_RUN,
    DEFAULT_RUNS,
    HistoryError,
    make_network_spread,
    spread_meta,
)
from rdv_sumo.history.probes import default_workers
from rdv_sumo.history.store import History
from rdv_sumo.mission.profiles import (
    default_output_path,
    network_spread_path,
    network_spread_requests,
)
from rdv_sumo.mission.scenario import (
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    read_scenario,
    resolve_scenario_path,
)
from rdv_sumo.outputs import atomic_path
from rdv_sumo.worlds.sumo.networks import list_networks


def _summary_lines(
    history: History, out: pathlib.Path | None, plot: bool, seconds: float, workers: int
) -> list[str]:
    meta = history.meta
    lines = [
        f"history    {meta['scenario']}: {meta['runs']} runs × {meta['probes_per_run']} "
        f"probes on {meta['network']} (route {meta['route_length_m']:.0f} m, "
        f"{len(meta['route_edges'])} edges), SUMO {meta['sumo_version']}, seed "
        f"{meta['seed']}"
    ]
    for b, time_bin in enumerate(history.bins):
        traces = history.traces[history.traces["bin"] == b]
        ends = traces.groupby(["run", "probe"]).agg(t=("t_s", "last"), event=("event", "first"))
        arrived = ends[ends["event"] == "arrived"]["t"]
        travel = (
            f"travel time {arrived.mean():.0f} ± {arrived.std():.0f} s"
            if len(arrived) > 1
            else "too few arrivals for a travel time"
        )
        prof = history.tabulated(b)
        prior = history.prior(b)
        lines.append(
            f"bin {b}      departures {time_bin.label()}: {len(ends)} probes, "
            f"{len(arrived)} arrived, {travel}, mean θ̇_h {prof.mean_mps.mean():.1f} m/s"
        )
        lines.append(
            f"prior {b}    μ₀ = {np.array2string(prior.mean, precision=3)}, "
            f"sd = {np.array2string(np.sqrt(np.diag(prior.cov)), precision=3)}"
        )
    if out is not None:
        files = f"{out}" + (f", {out.with_suffix('.png')}" if plot else "")
        lines.append(f"files      {files}")
    lines.append(f"time       {seconds:.1f} s ({workers} worker{'s' if workers > 1 else ''})")
    return lines


def cmd_network_spread(args: argparse.Namespace) -> int:
    """Fit σ²_proc(T) of the scenario's network over --routes random routes and keep it in the
    user cache, where `[regression] model = "calibrated"` missions on that network find it."""
    scenario = load_scenario(resolve_scenario_path(args.scenario))
    if args.routes < 1:
        raise ScenarioError(f"--routes must be at least 1, got {args.routes}")
    start = time.perf_counter()
    requests = network_spread_requests(scenario, args.routes)
    try:
        fit, probes = make_network_spread(
            requests,
            runs_per_route=args.runs,
            seed=args.seed or 0,
            workers=args.workers,
            probes_per_run=args.probes,
            probe_spacing_s=args.probe_spacing,
            progress=not args.no_progress,
        )
    except HistoryError as err:
        raise ScenarioError(f"{scenario.source}: {err}") from None
    out = pathlib.Path(args.out) if args.out else network_spread_path(requests[0].network_path)
    meta = {
        **spread_meta(fit, "network", held_out="speed-limit profiles: not fitted to traces"),
        "network": scenario.world_config.network,
        "routes": args.routes,
        "runs_per_route": args.runs,
        "probes": probes,
        "seed": args.seed or 0,
    }
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    q, tau = fit.spread.speed_var_m2ps2, fit.spread.correlation_time_s
    print(
        f"spread     {scenario.world_config.network}: q = {q:.2f} (m/s)², τ = {tau:.1f} s "
        f"from {probes} probes on {args.routes} routes "
        f"({time.perf_counter() - start:.0f} s)"
    )
    print(f"file       {out}")
    print(f"registry   spread = {{ speed_var_m2ps2 = {q:.2f}, correlation_time_s = {tau:.1f} }}")
    return 0


def _table_scenario(name: str) -> Scenario:
    """A scenario, or a network (a registry name or a .net.xml path) driven with the default
    scenario's traffic (its demand, drivers and warm-up), routes of any length drawn by seed."""
    try:
        return load_scenario(resolve_scenario_path(name))
    except ScenarioError:
        if name not in list_networks() and not name.endswith((".net.xml", ".net.xml.gz")):
            raise
    data = read_scenario(resolve_scenario_path(None))
    data["name"] = pathlib.Path(name).name.split(".")[0]
    data["sumo"]["network"] = name
    target = data["sumo"].setdefault("target", {})
    for key in (
        "origin_edge",
        "destination_edge",
        "via_edges",
        "origin_lonlat",
        "destination_lonlat",
    ):
        target.pop(key, None)
    # any route will do for the world (no car drives it) and for the validation probes
    target.update(min_route_length_m=200.0, max_route_length_m=100000.0)
    return parse_scenario(data, name)


def cmd_network_table(args: argparse.Namespace) -> int:
    """Make the network speed table of the scenario's traffic (into the user cache, or --out),
    then validate composed profiles on probes along held-out routes."""
    from rdv_sumo.history.network_make import summary_line, validate_table, validation_summary
    from rdv_sumo.mission.build import make_world
    from rdv_sumo.mission.network_profiles import make_and_write_table, table_request

    scenario = _table_scenario(args.scenario)
    if scenario.world != "sumo":
        raise ScenarioError(
            f"{scenario.source}: a network table is measured in SUMO traffic; it needs "
            f"world = 'sumo', not {scenario.world!r}"
        )
    if args.runs is not None:
        if args.runs < 1:
            raise ScenarioError(f"--runs must be at least 1, got {args.runs}")
        scenario = dataclasses.replace(
            scenario, history=dataclasses.replace(scenario.history, runs=args.runs)
        )
    if args.validate_routes < 0:
        raise ScenarioError(f"--validate-routes must not be negative, got {args.validate_routes}")
    start = time.perf_counter()
    world = make_world(scenario, scenario.seed)
    try:
        request = table_request(scenario, world)
        table, path = make_and_write_table(
            scenario,
            world,
            pathlib.Path(args.out) if args.out else None,
            workers=default_workers(request.runs) if args.workers is None else args.workers,
            progress=not args.no_progress,
        )
    finally:
        world.close()
    made_s = time.perf_counter() - start
    meta = table.meta
    frame = table.frame
    print(
        f"table      {meta['network']}: {len(frame)} bins ({meta['bin_m']:g} m × "
        f"{len(meta['time_bins_s'])} time bins) on {frame['edge'].nunique()} edges from "
        f"{int(frame['count'].sum())} samples of {meta['runs']} runs, SUMO "
        f"{meta['sumo_version']}"
    )
    print(f"file       {path} ({path.stat().st_size / 1e6:.2f} MB)")
    if args.validate_routes:
        results = validate_table(request, table, routes=args.validate_routes)
        print(summary_line(validation_summary(results)))
    print(f"time       {made_s:.1f} s to make, {time.perf_counter() - start:.1f} s in all")
    return 0


def cmd_history(args: argparse.Namespace) -> int:
    if args.network_table:
        return cmd_network_table(args)
    if args.runs is None:
        args.runs = DEFAULT_RUNS
    if args.network_spread:
        return cmd_network_spread(args)
    scenario = load_mission_scenario(args.scenario)
    out = pathlib.Path(args.out) if args.out else default_output_path(scenario)
    workers = default_workers(args.runs) if args.workers is None else args.workers
    start = time.perf_counter()
    made = history(
        scenario,
        out=out,
        runs=args.runs,
        seed=args.seed,
        workers=workers,
        probes_per_run=args.probes,
        probe_spacing_s=args.probe_spacing,
        plot=not args.no_plot,
        progress=not args.no_progress,
    )
    seconds = time.perf_counter() - start
    print("\n".join(_summary_lines(made, out, not args.no_plot, seconds, workers)))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register the `history` subcommand."""
    p = sub.add_parser(
        "history",
        help="learn the historical speed profile of a scenario's route from SUMO",
        description="Run the scenario's SUMO network and demand N times with probe cars on its "
        "target route, and write the historical speed profile θ̇_h (mean and "
        "standard deviation against time since departure and against θ, per "
        "time-of-day bin), the regression prior fitted to the probes, and the probe "
        "traces, as one Parquet file with a plot beside it (same name, .png).  Use "
        'it in a scenario with [history] kind = "file", file = "PATH".',
    )
    p.add_argument(
        "scenario",
        help="scenario TOML or shipped scenario name (world = 'sumo'); with --network-table "
        "also a network (registry name or .net.xml path), driven with the default scenario's "
        "traffic",
    )
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help=f"SUMO runs, each with its own seed and departure time (default {DEFAULT_RUNS}; "
        "with --network-table the scenario's [history] runs)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="base seed of the runs (default: the scenario's seed)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="output Parquet file (default: the scenario's [history] file when it "
        "has kind = 'file', else profiles/NAME.parquet beside the scenarios/ "
        "directory holding the scenario, or in the scenario's directory; for a shipped "
        "scenario, the user cache's profiles/ folder)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel SUMO processes (default: one per CPU, at most one per run)",
    )
    p.add_argument(
        "--probes",
        type=int,
        default=DEFAULT_PROBES_PER_RUN,
        help=f"probe cars per run (default {DEFAULT_PROBES_PER_RUN})",
    )
    p.add_argument(
        "--probe-spacing",
        type=float,
        default=DEFAULT_PROBE_SPACING_S,
        help=f"seconds between the probes' departures in a run "
        f"(default {DEFAULT_PROBE_SPACING_S:g})",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the PNG figure")
    p.add_argument(
        "--network-spread",
        action="store_true",
        help="instead: fit the process spread σ²_proc(T) of the scenario's network on probes "
        "along --routes random routes (--runs SUMO runs each) and keep it in the user cache "
        "for [regression] model = 'calibrated'",
    )
    p.add_argument(
        "--routes", type=int, default=20, help="routes for --network-spread (default 20)"
    )
    p.add_argument(
        "--network-table",
        action="store_true",
        help="instead: measure the speed of every car edge of the scenario's network in its "
        "traffic (by position bin and time-of-day bin) into the user cache (or --out), as "
        "[history] kind = 'network' uses it, and validate it on held-out routes",
    )
    p.add_argument(
        "--validate-routes",
        type=int,
        default=8,
        help="held-out routes driven by probes to validate --network-table (default 8; 0: none)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_history)
