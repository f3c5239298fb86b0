"""A complete scenario for a road network: the route of the target car, a UAS depot beside it,
and the scenario file written out (`rdv-sumo new`).

The route, unless given, is drawn by seed: origin and destination among the network's car
edges, connected by sumolib's shortest path for a passenger car, and kept when the route the
world will drive (duarouter's, `route.choose_route`) is `min_length_m`–`max_length_m` long.  The
depot, unless given, lies `min_depot_offset_m`–`max_depot_offset_m` to one side of the point
at a third of the route (or a little before it), inside the network's bounds.  The scenario
text (`scenario_text`) is pure: it only formats what it is given.
"""

from __future__ import annotations

import json
import os
import pathlib
from dataclasses import dataclass

import numpy as np

from rdv_sumo.core.path import PolylinePath
from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo.config import TargetConfig
from rdv_sumo.worlds.sumo.net import CAR_CLASS, SumoNetwork
from rdv_sumo.worlds.sumo.route import (
    MIN_ORIGIN_EDGE_M,
    build_route_geometry,
    choose_route,
    route_length_m,
)

_ROUTE_TRIES = 400  # origin/destination pairs drawn before giving up
_DUAROUTER_TRIES = 8  # of those, how many are routed the world's way (one duarouter run each)
# Where along the route (fractions of its length) the depot may sit beside it, in turn.
_DEPOT_FRACTIONS = (1 / 3, 0.3, 0.25, 0.2, 0.15)
_BOUNDS_MARGIN_M = 20.0  # a depot this far inside the network's bounds at least


@dataclass(frozen=True)
class RouteChoice:
    """The target car's route: its edges (as the world drives them) and their length, m
    (SUMO's edge lengths; the junctions between them add a little)."""

    edges: tuple[str, ...]
    length_m: float

    @property
    def origin(self) -> str:
        return self.edges[0]

    @property
    def destination(self) -> str:
        return self.edges[-1]


def _world_route(network: SumoNetwork, origin: str, destination: str) -> RouteChoice:
    target = TargetConfig(origin_edge=origin, destination_edge=destination)
    edges = choose_route(network, target, np.random.default_rng(0))  # fixed ends: no draw
    return RouteChoice(tuple(edges), route_length_m(network, tuple(edges)))


def given_route(network: SumoNetwork, origin: str, destination: str) -> RouteChoice:
    """The route between two edges, checked to exist, to allow cars and to connect."""
    a = network.car_edge(origin, "--route origin")
    b = network.car_edge(destination, "--route destination")
    path, _ = network.net.getShortestPath(a, b, vClass=CAR_CLASS)
    if not path:
        raise WorldError(
            f"--route {origin},{destination}: no road for cars leads from edge {origin!r} to "
            f"edge {destination!r} in network {network.path.name} (one-way streets, turn "
            "restrictions or separate parts of the network); choose two edges that connect, "
            "or leave --route out to draw one"
        )
    return _world_route(network, a.getID(), b.getID())


def draw_route(
    network: SumoNetwork,
    rng: np.random.Generator,
    *,
    min_length_m: float = 1500.0,
    max_length_m: float = 3000.0,
) -> RouteChoice:
    """A route of min_length_m–max_length_m between car edges, drawn by `rng`."""
    edges = [e for e in network.car_edges() if e.getLength() >= MIN_ORIGIN_EDGE_M]
    if len(edges) < 2:
        raise WorldError(
            f"network {network.path.name} has fewer than two roads for cars of "
            f"{MIN_ORIGIN_EDGE_M:g} m or more; give --route FROM_EDGE,TO_EDGE"
        )
    routed = 0
    for _ in range(_ROUTE_TRIES):
        a, b = (edges[int(i)] for i in rng.integers(len(edges), size=2))
        if a is b:
            continue
        path, _ = network.net.getShortestPath(a, b, vClass=CAR_CLASS)
        if not path or not min_length_m <= sum(e.getLength() for e in path) <= max_length_m:
            continue
        # The world routes with duarouter (fastest path): keep the pair when its route fits.
        choice = _world_route(network, a.getID(), b.getID())
        if min_length_m <= choice.length_m <= max_length_m:
            return choice
        routed += 1
        if routed == _DUAROUTER_TRIES:
            break
    raise WorldError(
        f"no route of {min_length_m / 1000:g}–{max_length_m / 1000:g} km for cars found in "
        f"network {network.path.name}; it may be too small or badly connected: give "
        "--route FROM_EDGE,TO_EDGE"
    )


def draw_depot(
    network: SumoNetwork,
    route: RouteChoice,
    rng: np.random.Generator,
    *,
    min_depot_offset_m: float = 300.0,
    max_depot_offset_m: float = 500.0,
) -> tuple[float, float]:
    """A depot min–max_depot_offset_m to one side of the route's first third, inside the
    bounds and no nearer than min_depot_offset_m to any part of the route (which may fold
    back towards it)."""
    path = build_route_geometry(network, route.edges).path
    _, points = _route_points(path)
    offset = float(rng.uniform(min_depot_offset_m, max_depot_offset_m))
    sides = (1.0, -1.0) if rng.random() < 0.5 else (-1.0, 1.0)
    distances = (offset, min_depot_offset_m, 0.5 * (min_depot_offset_m + max_depot_offset_m))
    for fraction in _DEPOT_FRACTIONS:
        theta = fraction * path.length_m
        px, py = (float(v) for v in path.position(theta))
        tx, ty = (float(v) for v in path.tangent(theta))
        for distance in distances:
            for side in sides:
                x, y = px - side * ty * distance, py + side * tx * distance
                nearest = float(np.min(np.hypot(points[:, 0] - x, points[:, 1] - y)))
                if _inside(network, x, y) and nearest >= min_depot_offset_m - 1.0:
                    return (round(x, 1), round(y, 1))
    raise WorldError(
        f"no point {min_depot_offset_m:g}–{max_depot_offset_m:g} m beside the first third of "
        f"the route {route.origin} → {route.destination} lies inside network "
        f"{network.path.name} away from the rest of the route; give the depot with "
        "--depot-xy X,Y (or --depot LON,LAT)"
    )


def _route_points(path: PolylinePath) -> tuple[np.ndarray, np.ndarray]:
    """θ (m) every 5 m along the path and the points there, (n, 2)."""
    theta = np.linspace(0.0, path.length_m, max(2, int(path.length_m // 5.0) + 1))
    return theta, np.asarray(path.position(theta))


def _inside(network: SumoNetwork, x: float, y: float) -> bool:
    xmin, ymin, xmax, ymax = network.bounds_m
    m = _BOUNDS_MARGIN_M
    return xmin + m <= x <= xmax - m and ymin + m <= y <= ymax - m


def given_depot(
    network: SumoNetwork,
    *,
    lonlat: tuple[float, float] | None = None,
    xy_m: tuple[float, float] | None = None,
) -> tuple[float, float]:
    """The depot from --depot LON,LAT (geo-referenced networks only) or --depot-xy X,Y."""
    if lonlat is not None:
        if not network.net.hasGeoProj():
            raise WorldError(
                f"--depot {lonlat[0]:g},{lonlat[1]:g}: network {network.path.name} is not "
                "geo-referenced (it has no projection), so longitude/latitude cannot be "
                "placed on it; give the depot in network metres with --depot-xy X,Y"
            )
        x, y = network.lonlat_to_xy(*lonlat)
        role = f"--depot {lonlat[0]:g},{lonlat[1]:g}"
    else:
        assert xy_m is not None
        (x, y), role = xy_m, f"--depot-xy {xy_m[0]:g},{xy_m[1]:g}"
    xmin, ymin, xmax, ymax = network.bounds_m
    if not (xmin <= x <= xmax and ymin <= y <= ymax):
        raise WorldError(network.outside_message(role, x, y))
    return (round(float(x), 1), round(float(y), 1))


def depot_note(network: SumoNetwork, route: RouteChoice, depot_xy_m: tuple[float, float]) -> str:
    """Where the depot lies relative to the route: its distance to the nearest route point."""
    path = build_route_geometry(network, route.edges).path
    theta, xy = _route_points(path)
    d = np.hypot(xy[:, 0] - depot_xy_m[0], xy[:, 1] - depot_xy_m[1])
    k = int(np.argmin(d))
    return (
        f"{d[k]:.0f} m from the route, nearest to it {theta[k]:.0f} m along "
        f"({theta[k] / path.length_m:.0%} of the route)"
    )


# --- the scenario file -----------------------------------------------------------------------


@dataclass(frozen=True)
class NewScenario:
    """What the scenario file says: `network` (a NAME or an absolute path) or `config` (a
    .sumocfg, as written: relative to the scenario file), the route, the depot (network m) and
    whether the network's calibration ships with the package (else the file says to make it
    with `rdv-sumo fit`; the calibrated model is written either way)."""

    name: str
    seed: int
    network: str | None
    config: str | None
    network_label: str
    route: RouteChoice
    route_note: str
    depot_xy_m: tuple[float, float]
    depot_note: str
    calibrated: bool
    begin_offset_s: float = 0.0


def _q(text: str) -> str:
    """A TOML basic string (JSON's escapes are TOML's)."""
    return json.dumps(text)


def scenario_text(s: NewScenario) -> str:
    """The complete, commented scenario file."""
    x, y = s.depot_xy_m
    model = (
        'model = "calibrated"            # the predictive model measured on this network\'s '
        "traffic: learned noise, process spread, residual shape"
    )
    if not s.calibrated:
        model += (
            "\n                                 # (fitted for this traffic by `rdv-sumo fit "
            "THIS_FILE`, once, before `rdv-sumo run`;\n                                 # "
            'model = "paper" flies without: the paper\'s Var = ψᵀΣψ)'
        )
    source = [f"network = {_q(s.network)}"] if s.network is not None else []
    if s.config is not None:
        source.append(
            f"config = {_q(s.config)}   # the network, route and additional files of this "
            "SUMO configuration (relative to this file)"
        )
        demand = f"""[sumo.demand]
# The demand is the route files of the configuration above.  More of the user's own files:
# route_files = ["more.rou.xml"]  (relative to this file); randomTrips traffic beside them:
# periods = [[0.0, 3600.0, 600.0]]  ([begin_s, end_s, vehicles_per_hour]).
scale = 1.0                 # SUMO's --scale on all the demand (0.5: half the vehicles)
begin_offset_s = {s.begin_offset_s:.1f}       # the route files' time at which the simulation starts"""
    else:
        demand = """[sumo.demand]
# [begin_s, end_s, vehicles_per_hour] of randomTrips traffic in simulation time; more rows model
# rush hours, e.g. [[0, 600, 800], [600, 3600, 1600]].  Check in sumo-gui (`rdv-sumo run
# THIS_FILE --gui`) that the network does not lock up, and lower the rate if it does.
# Own demand instead: route_files = ["my.rou.xml"] (relative to this file; then periods = []).
periods = [[0.0, 3600.0, 600.0]]
scale = 1.0                 # multiplies every period's vehicles_per_hour
fringe_factor = 5.0         # trips start and end at the network's border this much more often
min_trip_distance_m = 300.0
random_depart = true"""
    source_text = "\n".join(source)
    return f"""# {s.name}: a ride-share rendezvous on {s.network_label}, written by `rdv-sumo new`.
# Run it with `rdv-sumo run THIS_FILE`; every table below may be edited.
name = {_q(s.name)}
description = {_q(f"Ride-share rendezvous on {s.network_label}")}
world = "sumo"
seed = {s.seed}

[history]
kind = "speed_limits"            # the route's speed limits; `rdv-sumo history THIS_FILE` makes a
                                 # traffic-learned profile (then: kind = "file", file = "PATH.parquet")

[measurement]
speed_noise_std_mps = 3.0        # σ on θ̇: the driver's own fluctuation around history is in it too
position_noise_std_m = 2.0       # GNSS-grade noise on θ

[regression]
{model}
basis = "polynomial"
degree = 1                       # φ(h) = [1, h]
prior_mean = [0.0, 1.0]          # a priori the driver drives like history
prior_variance = 1.0

[uas]
# The depot: {s.depot_note}.
start_m = [{x:.1f}, {y:.1f}]             # depot, network metres
landing_m = [{x:.1f}, {y:.1f}]           # S_L
abort_m = [{x:.1f}, {y:.1f}]             # S_A
max_speed_mps = 14.142135623730951
initial_energy_J = 8000.0
reserve_energy_J = 100.0
hover_coeff_W_per_kg = 1.0
loaded_mass_kg = 1.0
unloaded_mass_kg = 0.5

[planner]
kind = "risk_aware"
horizon_s = 200.0
dwell_time_s = 1.0
decision_time_s = 5.0
variance_weight = 0.01           # w_var (1/m²)
decision_time_weight = 1.0
solver = "sqp"
max_iterations = 100
abort_time_weight = 0.001        # tiny weight on t₄: of equal plans, the fastest way home
commit_energy_weight = 1.0       # 1/J in the re-planned commit (mission.commit_course = "replan")

[risk]
measure = "downside_potential"
confidence_z = 1.96
max_risk_J = 200.0
worst_case = "flyable"           # flyable | same_times (the paper's reading: legs at T_R in t₂, t₃)
look_ahead = true                # also decide when one more step would leave the worst case unfit

[mission]
time_step_s = 1.0                # = SUMO's --step-length
warmup_steps = 30                # the car has driven 30 s when the UAS starts planning
capture_radius_m = 5.0
max_duration_s = 600.0
landing_tolerance_m = 1.0
commit_course = "hold"           # after proceeding: get ahead of the bound's fast end and wait

[sumo]
{source_text}
warmup_s = 300.0            # background traffic runs this long before the target car departs
time_to_teleport_s = 300.0  # SUMO removes cars stuck this long (a jam) and puts them further on

{demand}

[sumo.drivers]
# The drivers of the randomTrips traffic and of the target car (route files' vehicles keep
# their own vTypes; those of type="rdv_bg" drive with these).
count = 10
car_following_model = "Krauss"
speed_factor_mean = 1.0
speed_factor_std = 0.1
speed_factor_min = 0.75
speed_factor_max = 1.25
sigma_min = 0.2
sigma_max = 0.6
tau_min_s = 1.0
tau_max_s = 1.6

[sumo.target]
# {s.route_note}
origin_edge = {_q(s.route.origin)}
destination_edge = {_q(s.route.destination)}
depart_speed_mps = 0.0
max_depart_wait_s = 120.0
depart_jitter_s = 120.0          # departs within 2 min after the warm-up (seeded): any phase of the lights
"""


def route_note(route: RouteChoice, drawn: bool, seed: int) -> str:
    how = f"drawn with seed {seed}" if drawn else "given with --route"
    return (
        f"{route.origin} -> {route.destination}: {route.length_m:,.0f} m, {len(route.edges)} "
        f"edges ({how}); SUMO's router connects the two edges."
    )


def relative_to(path: pathlib.Path, folder: pathlib.Path) -> str:
    """`path` as a scenario in `folder` names it: relative when it lies in `folder` or beside
    it (at most one folder up), else absolute; POSIX slashes either way."""
    path, folder = path.resolve(), folder.resolve()
    rel = pathlib.Path(os.path.relpath(path, folder))
    return path.as_posix() if rel.parts[:2] == ("..", "..") else rel.as_posix()
