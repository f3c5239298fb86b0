"""`rdv-sumo history`: learn a scenario's historical speed profile from SUMO traffic."""

from __future__ import annotations

import argparse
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
from rdv_sumo.mission.scenario import ScenarioError, load_scenario, resolve_scenario_path
from rdv_sumo.outputs import atomic_path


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


def cmd_history(args: argparse.Namespace) -> int:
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
    p.add_argument("scenario", help="scenario TOML or shipped scenario name (world = 'sumo')")
    p.add_argument(
        "--runs",
        type=int,
        default=DEFAULT_RUNS,
        help=f"SUMO runs, each with its own seed and departure time (default {DEFAULT_RUNS})",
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_history)
