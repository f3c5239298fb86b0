"""Measuring the network speed table in the scenario's own SUMO traffic, and validating it.

Measuring.  Each run is one SUMO simulation of the scenario's network, demand and driver
population (a `SumoWorld` started without its target car), seeded by a seed of its own.  From
`record_from_s` (the missions' departure time `warmup_s`, or the end of the first time bin when
that comes sooner) to the end of the demand, every vehicle is sampled each step through a
libsumo subscription (edge, lane position, speed) and binned online (`SpeedAccumulator`), so no
rows are kept.  Subscriptions rather than `--fcd-output`: both cost about the same (docs/history.md
gives the figures), and subscriptions need neither an output file nor a change to how the world
starts SUMO.

Resuming and sharing.  A table is kept in a folder named by its key (`table_key`: the network's
SHA-256, the demand and drivers, the step, the time bins, the runs and the model version).  Each
finished run's partial table is saved there (run-NNN.parquet), so an interrupted make resumes
with the runs still missing; the finished table is table.parquet.  Making takes an exclusive
`fcntl.flock` on the folder's lock file: concurrent batch workers wait for the one making it and
then read its table.

Validating.  Probe cars drive held-out routes (drawn by a seed stream of their own) in SUMO runs
of their own seeds, several routes at once in one run; each probe's travel time and θ(t) are
compared with the profile composed for its route and departure time.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import fcntl
import hashlib
import json
import math
import pathlib
import sys
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pandas as pd

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.errors import UserError
from rdv_sumo.history.fit import time_bins
from rdv_sumo.history.make import network_sha256
from rdv_sumo.history.network import (
    DEFAULT_BIN_M,
    FORMAT,
    MODEL_VERSION,
    ComposedRoute,
    NetworkTable,
    SpeedAccumulator,
    check_time_bins,
    compose_route_profile,
    merge_frames,
    movement_id,
    profile_route,
    read_table,
    write_table,
)
from rdv_sumo.history.probes import run_seeds
from rdv_sumo.pool import process_pool, progress_bar
from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo.config import SumoWorldConfig
from rdv_sumo.worlds.sumo.install import sumo_version

_NOISE = MeasurementModel(speed_noise_std_mps=1.0)  # a world needs one; nothing is measured
_STREAM_TABLE, _STREAM_VALIDATION, _STREAM_ROUTES, _STREAM_PROBE_DRIVERS = 31, 32, 33, 34
TABLE_FILE = "table.parquet"
DEFAULT_TABLE_RUNS = 4
TABLE_SEED = 0  # the table is the network's, not a mission's: one seed for every scenario


class NetworkTableMakeError(UserError):
    """A network table cannot be made or used as asked; the message says what to change."""


@dataclass(frozen=True)
class TableRequest:
    """What a network table is made from: the scenario's SUMO world (network, demand, drivers),
    any route of it (a world needs one; no car is put on it), the step, the time bins (starts,
    s), the runs and the position bin (m)."""

    sumo: SumoWorldConfig
    route_edges: tuple[str, ...]
    network_path: pathlib.Path
    time_step_s: float
    time_bins_s: tuple[float, ...]
    runs: int = DEFAULT_TABLE_RUNS
    bin_m: float = DEFAULT_BIN_M
    seed: int = TABLE_SEED

    def __post_init__(self) -> None:
        object.__setattr__(self, "time_bins_s", check_time_bins(self.time_bins_s))
        if self.runs < 1:
            raise ValueError(f"a network table needs at least one run, got {self.runs}")


def _stream_seed(seed: int, stream: int) -> int:
    """A base seed of its own for the measuring or the validation runs."""
    return int(np.random.SeedSequence([int(seed), stream]).generate_state(1)[0] % 2**31)


def demand_time_bins(sumo: SumoWorldConfig) -> tuple[float, ...]:
    """The bin starts that follow the demand: one bin per period when their rates differ
    (`rdv_sumo.history.fit.time_bins`), else one."""
    bins = time_bins(sumo.demand.periods, sumo.demand.scale)
    return tuple(b.begin_s for b in bins) if len(bins) > 1 else (0.0,)


def record_window(request: TableRequest) -> tuple[float, float]:
    """SUMO times (s) between which vehicles are sampled: from the missions' departure (or
    the second bin's start when sooner: the first bin is then sampled once the network has
    filled) to the end of the demand."""
    cfg = request.sumo
    start = float(cfg.warmup_s)
    if len(request.time_bins_s) > 1:
        start = min(start, request.time_bins_s[1])
    end = max((e for _, e, _ in cfg.demand.periods), default=start)
    if end <= start:
        raise NetworkTableMakeError(
            f"the demand ends at {end:g} s, before the missions depart ({start:g} s): there is "
            "no traffic to measure; extend [sumo.demand] periods past [sumo] warmup_s"
        )
    return start, float(end)


def table_key(request: TableRequest) -> str:
    """SHA-256 naming a table: everything that changes its numbers (not the SUMO version,
    which is recorded and checked with a warning)."""
    cfg = request.sumo
    text = json.dumps(
        {
            "format": FORMAT,
            "model_version": MODEL_VERSION,
            "network_sha256": network_sha256(request.network_path),
            "demand": dataclasses.asdict(cfg.demand),
            "drivers": dataclasses.asdict(cfg.drivers),
            "warmup_s": cfg.warmup_s,
            "time_to_teleport_s": cfg.time_to_teleport_s,
            "time_step_s": request.time_step_s,
            "time_bins_s": list(request.time_bins_s),
            "runs": request.runs,
            "bin_m": request.bin_m,
            "seed": request.seed,
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ----------------------------------------------------------------------------------------------
# One measuring run
# ----------------------------------------------------------------------------------------------


def measure_run(request: TableRequest, run_seed: int) -> pd.DataFrame:
    """One SUMO run's partial table (TABLE_COLUMNS)."""
    import libsumo

    from rdv_sumo.worlds.sumo.world import SumoWorld

    start_s, end_s = record_window(request)
    config = dataclasses.replace(request.sumo, warmup_s=start_s)
    road, pos, speed, route_index = (
        libsumo.constants.VAR_ROAD_ID,
        libsumo.constants.VAR_LANEPOSITION,
        libsumo.constants.VAR_SPEED,
        libsumo.constants.VAR_ROUTE_INDEX,
    )
    subs = (road, pos, speed, route_index)
    with SumoWorld(
        config, run_seed, request.time_step_s, _NOISE, route_edges=request.route_edges
    ) as world:
        sim = world.start()
        try:
            edges = list(sim.edge.getIDList())
            lengths = {e: sim.lane.getLength(f"{e}_0") for e in edges}
            # every normal edge's movements: to each edge it connects to
            moves = {
                (e.getID(), n.getID()): movement_id(e.getID(), n.getID())
                for e in world.network.net.getEdges()
                for n in e.getOutgoing()
                if e.getID() in lengths
            }
            names = edges + list(moves.values())
            acc = SpeedAccumulator(
                names,
                [lengths[e] for e in edges] + [lengths[e] for e, _ in moves],
                bin_m=request.bin_m,
                time_bins_s=request.time_bins_s,
            )
            index = acc.index
            # the move index of each vehicle's route position (its route is fixed: no rerouting)
            turns: dict[str, tuple[int, ...]] = {}

            def follow(vid: str) -> None:
                route = sim.vehicle.getRoute(vid)
                turns[vid] = tuple(
                    index.get(moves.get((a, b), ""), -1) for a, b in zip(route, route[1:])
                ) + (-1,)
                sim.vehicle.subscribe(vid, subs)

            for vid in sim.vehicle.getIDList():  # on the road at the end of the warm-up
                follow(vid)
            while sim.simulation.getTime() < end_s - 1e-9:
                now = float(sim.simulation.getTime())
                results = sim.vehicle.getAllSubscriptionResults()
                if results:
                    rows = list(results.items())
                    n = len(rows)
                    e = np.fromiter((index[r[road]] for _, r in rows), np.int64, n)
                    p = np.fromiter((r[pos] for _, r in rows), float, n)
                    v = np.fromiter((r[speed] for _, r in rows), float, n)
                    acc.add(e, p, v, now)
                    # on a junction the route index still names the edge before it: no move
                    m = np.fromiter(
                        (
                            -1 if r[road].startswith(":") else turns[vid][r[route_index]]
                            for vid, r in rows
                        ),
                        np.int64,
                        n,
                    )
                    on = m >= 0
                    acc.add(m[on], p[on], v[on], now)
                sim.simulationStep()
                for vid in sim.simulation.getDepartedIDList():
                    follow(vid)
                for vid in sim.simulation.getArrivedIDList():
                    turns.pop(vid, None)
        except WorldError:
            raise
        except Exception as exc:  # libsumo TraCIException: SUMO itself failed
            raise WorldError(f"SUMO failed in network table run (seed {run_seed}): {exc}") from None
    return acc.frame()


def _run_file(folder: pathlib.Path, run: int) -> pathlib.Path:
    return folder / f"run-{run:03d}.parquet"


def _measure_job(args: tuple[TableRequest, int, int, pathlib.Path]) -> int:
    request, run, run_seed, folder = args
    frame = measure_run(request, run_seed)
    write_table(_run_file(folder, run), NetworkTable(frame, _meta(request, [run_seed], part=run)))
    return run


def _meta(request: TableRequest, seeds: list[int], part: int | None = None) -> dict:
    cfg = request.sumo
    start_s, end_s = record_window(request)
    meta = {
        "format": FORMAT,
        "model_version": MODEL_VERSION,
        "key": table_key(request),
        "network": cfg.network,
        "network_file": request.network_path.name,
        "network_sha256": network_sha256(request.network_path),
        "sumo_version": sumo_version(),
        "bin_m": request.bin_m,
        "time_bins_s": list(request.time_bins_s),
        "record_s": [start_s, end_s],
        "time_step_s": request.time_step_s,
        "runs": request.runs,
        "seed": request.seed,
        "run_seeds": seeds,
        "demand": dataclasses.asdict(cfg.demand),
        "drivers": dataclasses.asdict(cfg.drivers),
    }
    if part is not None:
        meta["part"] = part
    return meta


# ----------------------------------------------------------------------------------------------
# Making a table: resumable, under a lock
# ----------------------------------------------------------------------------------------------


@contextlib.contextmanager
def locked(folder: pathlib.Path, progress: bool = True) -> Iterator[None]:
    """Hold the folder's exclusive lock (waiting, with a note on stderr, while another process
    holds it)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if progress:
                print(
                    f"rdv-sumo: waiting for another process making the network table {folder}",
                    file=sys.stderr,
                )
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def make_table(
    request: TableRequest,
    folder: pathlib.Path,
    *,
    workers: int = 1,
    progress: bool = True,
) -> NetworkTable:
    """The table in `folder` (table.parquet), made when missing: the runs not yet saved there
    are measured (`workers` processes), each saved as it finishes, then merged."""
    folder = pathlib.Path(folder)
    with locked(folder, progress):
        final = folder / TABLE_FILE
        if final.is_file():
            return read_table(final)
        seeds = run_seeds(_stream_seed(request.seed, _STREAM_TABLE), request.runs)
        missing = [i for i in range(request.runs) if not _run_file(folder, i).is_file()]
        bar = progress_bar(request.runs, "run", progress, desc="network table runs")
        bar.update(request.runs - len(missing))
        jobs = [(request, i, seeds[i], folder) for i in missing]
        try:
            if workers <= 1 or len(jobs) <= 1:
                for job in jobs:
                    _measure_job(job)
                    bar.update(1)
            else:
                with process_pool(min(workers, len(jobs))) as pool:
                    futures = [pool.submit(_measure_job, job) for job in jobs]
                    for future in concurrent.futures.as_completed(futures):
                        future.result()
                        bar.update(1)
        finally:
            bar.close()
        parts = [read_table(_run_file(folder, i)).frame for i in range(request.runs)]
        table = NetworkTable(merge_frames(parts), _meta(request, seeds))
        write_table(final, table)
        for i in range(request.runs):  # the table holds them now
            _run_file(folder, i).unlink(missing_ok=True)
        return read_table(final)


# ----------------------------------------------------------------------------------------------
# Validation on held-out routes
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProbeResult:
    """One validation probe: its route (index), departure (SUMO time, s), travel time (s;
    nan when it did not arrive) and the composed and speed-limit predictions of it."""

    route: int
    depart_s: float
    travel_s: float
    composed_s: float
    limits_s: float
    theta_rms_m: float  # RMS of composed θ(t) − the probe's θ over its trace
    limits_theta_rms_m: float


def _theta_rms(route: ComposedRoute, t: np.ndarray, theta: np.ndarray) -> float:
    return float(np.sqrt(np.mean((route.theta_at(t) - theta) ** 2)))


def validate_table(
    request: TableRequest,
    table: NetworkTable,
    *,
    routes: int = 8,
    probes_per_route: int = 2,
    depart_window_s: float = 600.0,
    runs: int = 1,
    max_trace_s: float = 900.0,
) -> pd.DataFrame:
    """Probe cars on `routes` held-out routes (drawn from the scenario's route length range),
    `probes_per_route` each per run, all routes in one SUMO run; one row per probe
    (ProbeResult's fields).  Each probe departs at a seeded uniform time within
    `depart_window_s` of the missions' departure (on the step grid, the window cut to the end of
    the demand): fixed-time lights run the same programme in every run, so probes departing
    together would meet every light at much the same phase, and their error would be that
    phase's rather than the profile's."""
    from rdv_sumo.worlds.sumo.route import (
        RouteTracker,
        build_route_geometry,
        draw_routes,
    )
    from rdv_sumo.worlds.sumo.world import SumoWorld, depart_theta_m

    cfg = request.sumo
    target = dataclasses.replace(
        cfg.target,
        origin_edge=None,
        destination_edge=None,
        via_edges=(),
        origin_lonlat=None,
        destination_lonlat=None,
    )
    seeds = run_seeds(_stream_seed(request.seed, _STREAM_VALIDATION), runs)
    out: list[ProbeResult] = []
    for run_seed in seeds:
        start_s, demand_end_s = record_window(request)
        window_s = max(0.0, min(depart_window_s, demand_end_s - start_s))
        end_s = start_s + window_s + cfg.target.max_depart_wait_s + max_trace_s
        config = dataclasses.replace(cfg, warmup_s=start_s)
        with SumoWorld(
            config, run_seed, request.time_step_s, _NOISE, route_edges=request.route_edges
        ) as world:
            rng = np.random.default_rng([run_seed, _STREAM_ROUTES])
            drawn = draw_routes(world.network, target, rng, routes)
            geometries = [build_route_geometry(world.network, r) for r in drawn]
            sim = world.start()
            drv_rng = np.random.default_rng([run_seed, _STREAM_PROBE_DRIVERS])
            probes: dict[str, int] = {}
            step = request.time_step_s
            for r, edges in enumerate(drawn):
                for k in range(probes_per_route):
                    vid = f"rdv_vprobe_{r}_{k}"
                    driver = world.drivers[int(drv_rng.integers(len(world.drivers)))]
                    offset = math.floor(drv_rng.uniform(0.0, window_s) / step) * step
                    depart = round(start_s + step + offset, 3)  # after the start-up's step
                    world.add_car(vid, driver.type_id, depart=f"{depart:.3f}", route_edges=edges)
                    probes[vid] = r
            active: dict[str, tuple[RouteTracker, float, list, list]] = {}
            done: dict[str, tuple[float, list, list, bool]] = {}
            while (len(done) < len(probes)) and sim.simulation.getTime() < end_s:
                sim.simulationStep()
                now = float(sim.simulation.getTime())
                for vid in sim.simulation.getDepartedIDList():
                    if vid in probes:
                        tracker = RouteTracker(geometries[probes[vid]])
                        active[vid] = (tracker, float(sim.vehicle.getDeparture(vid)), [], [])
                arrived = set(sim.simulation.getArrivedIDList())
                teleported = set(sim.simulation.getStartingTeleportIDList())
                for vid in list(active):
                    tracker, departed, ts, thetas = active[vid]
                    if vid in arrived or vid in teleported:
                        done[vid] = (departed, ts, thetas, vid in arrived)
                        del active[vid]
                        continue
                    theta, _ = tracker.locate(
                        sim.vehicle.getLaneID(vid),
                        sim.vehicle.getLanePosition(vid),
                        sim.vehicle.getDistance(vid),
                    )
                    ts.append(now - departed)
                    thetas.append(theta)
            for vid, (_, departed, ts, thetas) in active.items():
                done[vid] = (departed, ts, thetas, False)
            for vid, (departed, ts, thetas, arrived_ok) in sorted(done.items()):
                geometry = geometries[probes[vid]]
                limits = world.default_profile(geometry)
                theta0 = depart_theta_m(geometry)
                composed = compose_route_profile(
                    geometry,
                    table,
                    depart_time_s=departed,
                    depart_theta_m=theta0,
                    fallback=limits,
                    depart_speed_mps=cfg.target.depart_speed_mps,
                    accel_mps2=cfg.drivers.accel_mps2,
                )
                limits_route = profile_route(limits, theta0, geometry.length_m)
                t, th = np.asarray(ts), np.asarray(thetas)
                out.append(
                    ProbeResult(
                        probes[vid],
                        departed,
                        # the last sample is a step short of the end: arrival is the step after
                        float(t[-1] + request.time_step_s) if arrived_ok and len(t) else math.nan,
                        composed.travel_time_s,
                        limits_route.travel_time_s,
                        _theta_rms(composed, t, th) if len(t) else math.nan,
                        _theta_rms(limits_route, t, th) if len(t) else math.nan,
                    )
                )
    return pd.DataFrame([dataclasses.asdict(p) for p in out])


def validation_summary(results: pd.DataFrame) -> dict[str, float]:
    """Travel-time errors of the arrived probes (composed and speed limits; s and relative)."""
    arrived = results[np.isfinite(results["travel_s"])]
    if arrived.empty:
        raise NetworkTableMakeError(
            "no validation probe arrived; lengthen the demand or shorten the routes"
        )
    err = arrived["composed_s"] - arrived["travel_s"]
    lim = arrived["limits_s"] - arrived["travel_s"]
    return {
        "probes": int(len(results)),
        "arrived": int(len(arrived)),
        "routes": int(results["route"].nunique()),
        "travel_mean_s": float(arrived["travel_s"].mean()),
        "bias_s": float(err.mean()),
        "mae_s": float(err.abs().mean()),
        "mape": float((err.abs() / arrived["travel_s"]).mean()),
        "limits_bias_s": float(lim.mean()),
        "limits_mae_s": float(lim.abs().mean()),
        "limits_mape": float((lim.abs() / arrived["travel_s"]).mean()),
        "theta_rms_m": float(arrived["theta_rms_m"].mean()),
        "limits_theta_rms_m": float(arrived["limits_theta_rms_m"].mean()),
    }


def summary_line(summary: dict[str, float]) -> str:
    """One line for the CLI."""
    s = summary
    return (
        f"validation {s['arrived']}/{s['probes']} probes on {s['routes']} held-out routes arrived "
        f"(mean {s['travel_mean_s']:.0f} s): composed travel time error {s['bias_s']:+.1f} s "
        f"bias, {s['mae_s']:.1f} s mean |error| ({100 * s['mape']:.1f} %), θ(t) RMS "
        f"{s['theta_rms_m']:.0f} m; speed limits {s['limits_bias_s']:+.1f} s, "
        f"{s['limits_mae_s']:.1f} s ({100 * s['limits_mape']:.1f} %), {s['limits_theta_rms_m']:.0f} m"
    )


__all__ = [
    "DEFAULT_TABLE_RUNS",
    "NetworkTableMakeError",
    "TableRequest",
    "demand_time_bins",
    "make_table",
    "measure_run",
    "table_key",
    "validate_table",
    "validation_summary",
]
