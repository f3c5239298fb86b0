"""Configuration of the SUMO world: the `[sumo]` table of a scenario and its nested tables.

Every class is a frozen dataclass of plain fields; the scenario loader maps TOML keys onto the
fields by name (`[sumo]` → SumoWorldConfig, `[sumo.demand]` → DemandConfig, `[sumo.drivers]` →
DriverConfig, `[sumo.target]` → TargetConfig).  Range checks raise ValueError naming the TOML key
and the allowed range.  The SUMO seed and step length are not configured here: they are the
mission's seed and time step, passed to SumoWorld directly.
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass, field, fields
from typing import Any, Literal

from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo.user_demand import read_sumocfg, sumocfg_mismatches


def _check_range(
    table: str, name: str, value: float, low: float, high: float, low_open: bool = False
) -> None:
    """Raise ValueError unless low ≤ value ≤ high (low < value when low_open)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{table}.{name} must be a number, got {value!r}")
    ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ValueError(f"{table}.{name} must be in {bracket}{low:g}, {high:g}], got {value!r}")


def _check_order(table: str, low_name: str, high_name: str, low: float, high: float) -> None:
    if low > high:
        raise ValueError(
            f"{table}.{low_name} ({low:g}) must not exceed {table}.{high_name} ({high:g})"
        )


def _as_tuples(obj: object) -> None:
    """Turn list values (as TOML gives them) into tuples so the frozen config stays hashable."""
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            object.__setattr__(obj, f.name, value)


@dataclass(frozen=True)
class DemandConfig:
    """Background traffic: generated with SUMO's randomTrips.py and routed with duarouter
    (`periods`), and the user's own route files (`route_files`).

    Attributes:
        periods: Demand intervals as [begin_s, end_s, vehicles_per_hour] in simulation time (s
            since SUMO started; the target car departs at `warmup_s`). Several rows express rush
            hours, e.g. [[0, 900, 400], [900, 1800, 1200]]. An empty list means no background
            traffic.
        scale: Multiplier on every period's vehicles_per_hour (one knob for batch sweeps of traffic
            intensity). With route files, SUMO's --scale on all the demand instead. Range
            [0, 100].
        fringe_factor: How much more likely a trip starts/ends on an edge at the network's border
            than inside (randomTrips --fringe-factor); > 1 gives through traffic. Range [1, 100].
        min_trip_distance_m: Minimum straight-line distance between a trip's origin and destination,
            m (randomTrips --min-distance). Range [0, 10000].
        random_depart: Departures uniformly random within each period (true) or evenly spaced
            (false).
        route_files: The user's own SUMO route files (vehicles, trips, flows; .rou.xml or
            .rou.xml.gz), loaded beside the randomTrips periods; in a scenario file relative to
            it. Every edge they name must be in the network. With route files the scenario
            loader takes `periods` as empty unless the table gives it, and `scale` becomes
            SUMO's --scale on all the demand. See docs/demand.md.
        begin_offset_s: The route files' time at which the simulation starts, s: their vehicles
            depart begin_offset_s earlier (those before it are left out), so a file of a whole
            day can start at its rush hour. Range [0, 1e7].
    """

    periods: tuple[tuple[float, float, float], ...] = ((0.0, 3600.0, 600.0),)
    scale: float = 1.0
    fringe_factor: float = 5.0
    min_trip_distance_m: float = 300.0
    random_depart: bool = True
    route_files: tuple[str, ...] = ()
    begin_offset_s: float = 0.0

    def __post_init__(self) -> None:
        _as_tuples(self)
        t = "sumo.demand"
        for i, row in enumerate(self.periods):
            if not isinstance(row, tuple) or len(row) != 3:
                raise ValueError(
                    f"{t}.periods[{i}] must be [begin_s, end_s, vehicles_per_hour], got {row!r}"
                )
            begin, end, rate = row
            _check_range(t, f"periods[{i}] begin_s", begin, 0.0, 1e7)
            _check_range(t, f"periods[{i}] end_s", end, begin, 1e7, low_open=True)
            _check_range(t, f"periods[{i}] vehicles_per_hour", rate, 0.0, 50000.0)
        _check_range(t, "scale", self.scale, 0.0, 100.0)
        _check_range(t, "fringe_factor", self.fringe_factor, 1.0, 100.0)
        _check_range(t, "min_trip_distance_m", self.min_trip_distance_m, 0.0, 10000.0)
        for i, f in enumerate(self.route_files):
            if not (isinstance(f, str) and f):
                raise ValueError(f"{t}.route_files[{i}] must be a file path, got {f!r}")
        _check_range(t, "begin_offset_s", self.begin_offset_s, 0.0, 1e7)


@dataclass(frozen=True)
class DriverConfig:
    """The car population: `count` vehicle types drawn by seed, one per driver style.

    Each vType gets a speedFactor from a normal distribution clipped to
    [speed_factor_min, speed_factor_max], and sigma and tau uniformly from their ranges.
    Background cars pick a vType with equal probability; the target car's driver is one more
    draw from the same distribution (unless `[sumo.target]` fixes it).

    Attributes:
        count: Number of vehicle types in the distribution. Range [1, 1000].
        car_following_model: SUMO car-following model of every vType.
        speed_factor_mean: Mean multiplier on the lane speed limit (desired speed = limit ×
            factor). Range [0.3, 2].
        speed_factor_std: Standard deviation of the speed factor across drivers. Range [0, 0.5].
        speed_factor_min: Lower clip of the speed factor. Range [0.1, 2].
        speed_factor_max: Upper clip of the speed factor. Range [0.1, 3].
        sigma_min: Lowest driver imperfection (Krauss sigma: random dawdling). Range [0, 1].
        sigma_max: Highest driver imperfection. Range [0, 1].
        tau_min_s: Shortest desired time headway, s; must not be below the mission time step.
            Range (0, 5].
        tau_max_s: Longest desired time headway, s. Range (0, 5].
        accel_mps2: Maximum acceleration of every vType, m/s². Range (0, 10].
        decel_mps2: Comfortable deceleration of every vType, m/s². Range (0, 10].
    """

    count: int = 10
    car_following_model: Literal["Krauss", "IDM", "EIDM"] = "Krauss"
    speed_factor_mean: float = 1.0
    speed_factor_std: float = 0.1
    speed_factor_min: float = 0.75
    speed_factor_max: float = 1.25
    sigma_min: float = 0.2
    sigma_max: float = 0.6
    tau_min_s: float = 1.0
    tau_max_s: float = 1.6
    accel_mps2: float = 2.6
    decel_mps2: float = 4.5

    def __post_init__(self) -> None:
        t = "sumo.drivers"
        if (
            isinstance(self.count, bool)
            or not isinstance(self.count, int)
            or not (1 <= self.count <= 1000)
        ):
            raise ValueError(f"{t}.count must be an integer in [1, 1000], got {self.count!r}")
        if self.car_following_model not in ("Krauss", "IDM", "EIDM"):
            raise ValueError(
                f"{t}.car_following_model must be one of Krauss, IDM, EIDM, "
                f"got {self.car_following_model!r}"
            )
        _check_range(t, "speed_factor_mean", self.speed_factor_mean, 0.3, 2.0)
        _check_range(t, "speed_factor_std", self.speed_factor_std, 0.0, 0.5)
        _check_range(t, "speed_factor_min", self.speed_factor_min, 0.1, 2.0)
        _check_range(t, "speed_factor_max", self.speed_factor_max, 0.1, 3.0)
        _check_order(
            t, "speed_factor_min", "speed_factor_max", self.speed_factor_min, self.speed_factor_max
        )
        _check_range(t, "sigma_min", self.sigma_min, 0.0, 1.0)
        _check_range(t, "sigma_max", self.sigma_max, 0.0, 1.0)
        _check_order(t, "sigma_min", "sigma_max", self.sigma_min, self.sigma_max)
        _check_range(t, "tau_min_s", self.tau_min_s, 0.0, 5.0, low_open=True)
        _check_range(t, "tau_max_s", self.tau_max_s, 0.0, 5.0, low_open=True)
        _check_order(t, "tau_min_s", "tau_max_s", self.tau_min_s, self.tau_max_s)
        _check_range(t, "accel_mps2", self.accel_mps2, 0.0, 10.0, low_open=True)
        _check_range(t, "decel_mps2", self.decel_mps2, 0.0, 10.0, low_open=True)


@dataclass(frozen=True)
class DetourConfig:
    """A scripted route change of the target car (`[[sumo.target.detour]]`): at `at_s` the car
    is sent through `via_edge` and then on to its destination, or to the new destination
    `to_edge`, by SUMO's router on the current travel times.  A detour falling while the car
    is inside a junction waits for the next edge.

    Attributes:
        at_s: When, s after the target car departs. Range [0, 86400].
        via_edge: Edge id the car is sent through before it goes on to its destination.
        to_edge: Edge id of the car's new destination, instead of `via_edge`.
    """

    at_s: float
    via_edge: str | None = None
    to_edge: str | None = None

    def __post_init__(self) -> None:
        t = "sumo.target.detour"
        _check_range(t, "at_s", self.at_s, 0.0, 86400.0)
        if (self.via_edge is None) == (self.to_edge is None):
            raise ValueError(f"{t}: give via_edge or to_edge (one of them)")
        edge = self.via_edge if self.via_edge is not None else self.to_edge
        if not (isinstance(edge, str) and edge):
            raise ValueError(f"{t}: the edge must be a non-empty edge id, got {edge!r}")

    @property
    def edge(self) -> str:
        """The edge the detour names."""
        return self.via_edge if self.via_edge is not None else str(self.to_edge)


@dataclass(frozen=True)
class ClosureConfig:
    """Road closures ahead of the target car (`[sumo.closures]`), seeded by the mission seed:
    each closes every lane of one edge of the car's route for cars, at a time drawn in `at_s`
    and on an edge whose start lies `ahead_m` ahead of the car then (never the edge it is on,
    the next one or its destination); SUMO then routes the car, and every other car whose
    route used the edge, around it on the current travel times.  An edge the car could not
    get around is not closed (the next one in the range is tried).

    Attributes:
        count: How many closures, one after the other. Range [0, 10].
        at_s: When each closure comes, s after the target car departs: [earliest, latest].
        ahead_m: How far ahead of the car the closed edge starts, m: [nearest, farthest].
    """

    count: int = 0
    at_s: tuple[float, float] = (20.0, 60.0)
    ahead_m: tuple[float, float] = (200.0, 800.0)

    def __post_init__(self) -> None:
        _as_tuples(self)
        t = "sumo.closures"
        _check_range(t, "count", self.count, 0, 10)
        for name, high in (("at_s", 86400.0), ("ahead_m", 1e5)):
            pair = getattr(self, name)
            if not (isinstance(pair, tuple) and len(pair) == 2):
                raise ValueError(f"{t}.{name} must be [low, high], got {pair!r}")
            _check_range(t, f"{name}[0]", pair[0], 0.0, high)
            _check_range(t, f"{name}[1]", pair[1], 0.0, high)
            _check_order(t, f"{name}[0]", f"{name}[1]", pair[0], pair[1])


@dataclass(frozen=True)
class TargetConfig:
    """The ride-share car the UAS meets, and how its route is chosen.

    Each end of the route is given by an edge id (`origin_edge`) or by a WGS84 position
    (`origin_lonlat`, snapped to the nearest car edge); give both ends or neither.  With neither,
    the route is drawn by seed among the routes of length [min_route_length_m,
    max_route_length_m].  SUMO's router (duarouter) connects the ends through `via_edges`.

    Attributes:
        origin_edge: Edge id where the car starts (it departs at the start of the edge).
        destination_edge: Edge id where the car arrives (at the end of the edge).
        via_edges: Edge ids the route must pass, in order.
        origin_lonlat: Start as (longitude, latitude) in degrees, instead of `origin_edge`.
        destination_lonlat: Destination as (longitude, latitude) in degrees, instead of
            `destination_edge`.
        min_route_length_m: Shortest acceptable route when the route is drawn by seed, m. Range [50,
            100000].
        max_route_length_m: Longest acceptable route when the route is drawn by seed, m. Range [50,
            100000].
        speed_factor: Fix the target driver's speed factor instead of drawing it. Range [0.1, 3].
        sigma: Fix the target driver's imperfection instead of drawing it. Range [0, 1].
        tau_s: Fix the target driver's time headway (s) instead of drawing it. Range (0, 5].
        depart_speed_mps: Speed at insertion, m/s (0: the car starts from rest, as a ride-share
            pickup does).
        max_depart_wait_s: How long the car may wait for space on its first edge before the world
            gives up, s.
        depart_jitter_s: The car departs at warmup_s + a seeded uniform offset in [0,
            depart_jitter_s), on the step grid, s: missions then meet the traffic lights at every
            phase, as real cars do.
        detour: Scripted route changes (`[[sumo.target.detour]]`: when and where to), in the
            order of their times.
        reroute_period_s: Every this many s after its departure, SUMO's router looks for a
            faster way to the car's destination on the current travel times, as a navigation
            app does (0: never). Range [0, 3600].
    """

    origin_edge: str | None = None
    destination_edge: str | None = None
    via_edges: tuple[str, ...] = ()
    origin_lonlat: tuple[float, float] | None = None
    destination_lonlat: tuple[float, float] | None = None
    min_route_length_m: float = 1500.0
    max_route_length_m: float = 3000.0
    speed_factor: float | None = None
    sigma: float | None = None
    tau_s: float | None = None
    depart_speed_mps: float = 0.0
    max_depart_wait_s: float = 120.0
    depart_jitter_s: float = 0.0
    detour: tuple[DetourConfig, ...] = ()
    reroute_period_s: float = 0.0

    def __post_init__(self) -> None:
        _as_tuples(self)
        t = "sumo.target"
        if not all(isinstance(d, DetourConfig) for d in self.detour):
            raise ValueError(f"{t}.detour must be a list of tables with at_s and an edge")
        times = [d.at_s for d in self.detour]
        if times != sorted(times):
            raise ValueError(f"{t}.detour: list the detours in the order of their at_s")
        for end in ("origin", "destination"):
            edge, lonlat = getattr(self, f"{end}_edge"), getattr(self, f"{end}_lonlat")
            if edge is not None and lonlat is not None:
                raise ValueError(f"give {t}.{end}_edge or {t}.{end}_lonlat, not both")
            if lonlat is not None:
                if not isinstance(lonlat, tuple) or len(lonlat) != 2:
                    raise ValueError(
                        f"{t}.{end}_lonlat must be [longitude, latitude], got {lonlat!r}"
                    )
                _check_range(t, f"{end}_lonlat longitude", lonlat[0], -180.0, 180.0)
                _check_range(t, f"{end}_lonlat latitude", lonlat[1], -80.0, 84.0)
            if edge is not None and not (isinstance(edge, str) and edge):
                raise ValueError(f"{t}.{end}_edge must be a non-empty edge id, got {edge!r}")
        if self.has_origin != self.has_destination:
            raise ValueError(
                f"{t}: give both an origin and a destination (edge or lon/lat), "
                "or neither to draw the route by seed"
            )
        if self.via_edges and not self.has_origin:
            raise ValueError(f"{t}.via_edges needs an origin and a destination")
        _check_range(t, "min_route_length_m", self.min_route_length_m, 50.0, 1e5)
        _check_range(t, "max_route_length_m", self.max_route_length_m, 50.0, 1e5)
        _check_order(
            t,
            "min_route_length_m",
            "max_route_length_m",
            self.min_route_length_m,
            self.max_route_length_m,
        )
        if self.speed_factor is not None:
            _check_range(t, "speed_factor", self.speed_factor, 0.1, 3.0)
        if self.sigma is not None:
            _check_range(t, "sigma", self.sigma, 0.0, 1.0)
        if self.tau_s is not None:
            _check_range(t, "tau_s", self.tau_s, 0.0, 5.0, low_open=True)
        _check_range(t, "depart_speed_mps", self.depart_speed_mps, 0.0, 70.0)
        _check_range(t, "max_depart_wait_s", self.max_depart_wait_s, 0.0, 86400.0, low_open=True)
        _check_range(t, "depart_jitter_s", self.depart_jitter_s, 0.0, 3600.0)
        _check_range(t, "reroute_period_s", self.reroute_period_s, 0.0, 3600.0)

    @property
    def has_origin(self) -> bool:
        return self.origin_edge is not None or self.origin_lonlat is not None

    @property
    def has_destination(self) -> bool:
        return self.destination_edge is not None or self.destination_lonlat is not None


@dataclass(frozen=True)
class SumoWorldConfig:
    """The `[sumo]` table: which network, how much traffic, which car.

    Attributes:
        network: A name in the network registry (`rdv-sumo networks` lists them) or a path to a
            .net.xml(.gz) file (a relative path starts at the working directory).
        warmup_s: Simulated time of background traffic before the target car departs, s. [0, 86400].
        time_to_teleport_s: SUMO teleports a car stuck this long (jam, deadlock), s; ≤ 0 disables
            teleporting.
        gui_delay_ms: sumo-gui's pace: the least wall-clock time of one simulation step, ms,
            once the target car has departed (a fleet: once its first cars are on the road);
            the warm-up runs at full speed. GUI runs only. Unset: 100 ms per simulated second,
            ten times real time. Range [0, 10000]; `--delay MS` sets it from the command line.
        demand: `[sumo.demand]`: background traffic.
        drivers: `[sumo.drivers]`: the vType distribution.
        target: `[sumo.target]`: the target car's route and driver.
        closures: `[sumo.closures]`: road closures ahead of the target car (none by default).
        config: A SUMO configuration (.sumocfg) whose net-file, route-files and additional-files
            the scenario uses (paths in it relative to it); the scenario's step, begin and
            warm-up win, and where the .sumocfg differs loading warns with both values. The
            scenario loader fills `network`, `route_files` and `additional_files` from it; give
            `network` only when the .sumocfg names no net-file. See docs/demand.md.
        additional_files: SUMO additional files loaded with the network (vTypes, traffic-light
            programs, stops); in a scenario file relative to it.
    """

    network: str = "berlin_adlershof"
    warmup_s: float = 300.0
    time_to_teleport_s: float = 300.0
    gui_delay_ms: float | None = None
    demand: DemandConfig = field(default_factory=DemandConfig)
    drivers: DriverConfig = field(default_factory=DriverConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    closures: ClosureConfig = field(default_factory=ClosureConfig)
    config: str | None = None
    additional_files: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _as_tuples(self)
        if not (isinstance(self.network, str) and self.network):
            raise ValueError(
                f"sumo.network must name a network or a .net.xml path, got {self.network!r}"
            )
        _check_range("sumo", "warmup_s", self.warmup_s, 0.0, 86400.0)
        if not math.isfinite(self.time_to_teleport_s):
            raise ValueError("sumo.time_to_teleport_s must be finite (≤ 0 disables teleporting)")
        if self.gui_delay_ms is not None:
            _check_range("sumo", "gui_delay_ms", self.gui_delay_ms, 0.0, 10000.0)
        for i, f in enumerate(self.additional_files):
            if not (isinstance(f, str) and f):
                raise ValueError(f"sumo.additional_files[{i}] must be a file path, got {f!r}")
        for name, cls in (
            ("demand", DemandConfig),
            ("drivers", DriverConfig),
            ("target", TargetConfig),
            ("closures", ClosureConfig),
        ):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(
                    f"sumo.{name} must be a {cls.__name__}, "
                    f"got {type(getattr(self, name)).__name__}"
                )


def prepare_table(
    table: dict[str, Any], *, folder: pathlib.Path, time_step_s: float
) -> tuple[dict[str, Any], list[str]]:
    """The `[sumo]` table of a scenario file in `folder`, made ready for SumoWorldConfig: its
    file paths made absolute, its `config` (.sumocfg) read into `network`, `route_files` and
    `additional_files`, and `periods` empty when the demand is route files and the table gives
    none.  Returns the table and the warnings (the .sumocfg's times that the scenario's
    override).  Raises WorldError for a .sumocfg that cannot be used; keys of the wrong type
    are left for the loader to report."""
    t = dict(table)
    demand = t.get("demand", {})
    demand = dict(demand) if isinstance(demand, dict) else demand

    def absolute(paths: object) -> object:
        if not (isinstance(paths, list) and all(isinstance(p, str) and p for p in paths)):
            return paths
        return [str((folder / pathlib.Path(p).expanduser()).resolve()) for p in paths]

    route_files: object = (
        absolute(demand.get("route_files", [])) if isinstance(demand, dict) else []
    )
    additional: object = absolute(t.get("additional_files", []))
    warnings: list[str] = []
    if isinstance(t.get("config"), str) and t["config"]:
        cfg = read_sumocfg(folder / pathlib.Path(t["config"]).expanduser())
        t["config"] = str(cfg.path)
        if cfg.net_file is not None:
            if "network" in t:
                raise WorldError(
                    f"both network = {t['network']!r} and config = {cfg.path.name!r} name the "
                    f"network ({cfg.path.name} names {cfg.net_file}); remove one of them"
                )
            t["network"] = str(cfg.net_file)
        elif "network" not in t:
            raise WorldError(
                f"SUMO configuration {cfg.path} names no net-file; add network = "
                "'NAME or path' to [sumo]"
            )
        if isinstance(route_files, list):
            route_files = [str(p) for p in cfg.route_files] + route_files
        if isinstance(additional, list):
            additional = [str(p) for p in cfg.additional_files] + additional
        offset = demand.get("begin_offset_s", 0.0) if isinstance(demand, dict) else 0.0
        warmup = t.get("warmup_s", SumoWorldConfig.warmup_s)
        if all(isinstance(v, (int, float)) for v in (offset, warmup)):
            warnings = sumocfg_mismatches(
                cfg, step_s=time_step_s, begin_s=float(offset), warmup_s=float(warmup)
            )
    if isinstance(demand, dict) and route_files:
        demand["route_files"] = route_files
        demand.setdefault("periods", [])  # the user's demand alone, unless asked for more
        t["demand"] = demand
    if additional:
        t["additional_files"] = additional
    return t, warnings


@dataclass(frozen=True)
class SumoReport:
    """A SUMO run's entries in a mission summary: the network, SUMO's clock at the end (s) and
    version, the route (m, edge ids; the last one driven, after any route change), the target
    car's departure (s) and speed factor, how many times its route changed and the edges that
    `[sumo.closures]` closed."""

    network: str
    sumo_time_s: float
    sumo_version: str
    route_length_m: float
    route_origin_edge: str
    route_destination_edge: str
    target_depart_time_s: float | None
    target_speed_factor: float
    reroutes: int = 0
    closed_edges: tuple[str, ...] = ()
