"""The target car's route: choosing it, turning it into a PolylinePath, and locating the car on it.

Geometry.  The path concatenates, for each route edge, one lane shape and then the shapes of the
junction-internal (`via`) lanes of one connection to the next edge.  The connections are chosen
by a small dynamic programme that needs the least lane changing, preferring the rightmost lanes.
Where the lane a connection arrives on differs from the lane the next one leaves from, the path
moves across gradually over the whole edge (a blend of the two lane shapes), which adds only
centimetres of length instead of a sideways jump.  θ is the arc length of that polyline.

Locating.  SUMO reports the car as (lane, position along the lane).  Lane positions count in the
lane's *length*, which may differ from the length of its drawn *shape* (by a quarter on some
lanes of the Ingolstadt network); SUMO draws a car at position p at arc length
p · shape length / length along the shape.  So θ comes from the lane and its position, not from
the odometer: θ = θ_start + p · scale on a path piece, scale = piece length / lane length; on
another lane of the same edge (after a lane change) or on another connection through the same
junction, the same fraction of the corresponding path piece is used.  θ is then continuous
across junctions, and path.position(θ) is level with where SUMO draws the car (across the road
the car may be on a neighbouring lane).  θ̇ = speed · scale.
"""

from __future__ import annotations

import math
import os
import pathlib
import tempfile
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import numpy as np
import sumolib

from rdv_sumo.core.path import PolylinePath
from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo import demand_cache
from rdv_sumo.worlds.sumo.config import TargetConfig
from rdv_sumo.worlds.sumo.install import run_sumo_tool, sumo_binary, sumo_version, tool_errors
from rdv_sumo.worlds.sumo.net import CAR_CLASS, SumoNetwork

_CANDIDATE_ROUTES = 80  # OD pairs tried when the route is drawn by seed
MIN_ORIGIN_EDGE_M = 20.0  # the car is inserted with its back at the start of the first edge
_LANE_INDEX_PREFERENCE_M = 0.01  # tie-break towards the rightmost lane in the lane chain


# --- choosing the route ----------------------------------------------------------------------


def choose_route(
    network: SumoNetwork, target: TargetConfig, rng: np.random.Generator
) -> tuple[str, ...]:
    """Edge ids of the target car's route, routed by SUMO's duarouter (fastest path, empty net)."""
    if not target.has_origin:
        return _draw_route(network, target, rng)
    origin = _end_edge(network, target.origin_edge, target.origin_lonlat, "origin")
    destination = _end_edge(
        network, target.destination_edge, target.destination_lonlat, "destination"
    )
    vias = [network.car_edge(v, "via").getID() for v in target.via_edges]
    routes = route_trips(network, [("target", origin, destination, vias)], ignore_errors=False)
    if "target" not in routes:  # duarouter succeeded without a route: treat as disconnected
        raise WorldError(_no_route_message(origin, destination, vias, "no route was written"))
    return routes["target"]


def _end_edge(
    network: SumoNetwork, edge_id: str | None, lonlat: tuple[float, float] | None, role: str
) -> str:
    if edge_id is not None:
        return network.car_edge(edge_id, role).getID()
    assert lonlat is not None
    x, y = network.lonlat_to_xy(float(lonlat[0]), float(lonlat[1]))
    if not network.contains(x, y):
        raise WorldError(network.outside_message(f"{role} lon/lat {tuple(lonlat)}", x, y))
    return network.nearest_car_edge(x, y, f"{role} lon/lat {tuple(lonlat)}").getID()


def _no_route_message(origin: str, destination: str, vias: list[str], detail: str) -> str:
    via = f" via {', '.join(vias)}" if vias else ""
    return (
        f"SUMO finds no route for a car from edge {origin!r} to edge {destination!r}{via} "
        f"({detail}); the edges are not connected in driving direction — check one-way "
        "streets and turn restrictions, pick edges that connect, or add via_edges"
    )


def _draw_route(
    network: SumoNetwork, target: TargetConfig, rng: np.random.Generator
) -> tuple[str, ...]:
    """A route of length [min, max] between random car edges, drawn by `rng`."""
    return draw_routes(network, target, rng, 1)[0]


def draw_routes(
    network: SumoNetwork, target: TargetConfig, rng: np.random.Generator, count: int
) -> list[tuple[str, ...]]:
    """Up to `count` routes of length [min, max] between random car edges, drawn by `rng` and
    routed in one duarouter run (at least one, else a WorldError)."""
    edges = [e for e in network.car_edges() if e.getLength() >= MIN_ORIGIN_EDGE_M]
    if len(edges) < 2:
        raise WorldError(
            f"network {network.path.name} has fewer than two car edges; "
            "give origin_edge and destination_edge"
        )
    mids = np.array([_midpoint(e) for e in edges])
    candidates = max(_CANDIDATE_ROUTES, 2 * count)
    trips = []
    for i in range(candidates * 20):  # rejection sampling on the straight-line distance
        a, b = rng.integers(len(edges), size=2)
        dist = float(np.linalg.norm(mids[a] - mids[b]))
        if a != b and 0.5 * target.min_route_length_m <= dist <= target.max_route_length_m:
            trips.append((f"c{i}", edges[a].getID(), edges[b].getID(), []))
        if len(trips) == candidates:
            break
    routes = route_trips(network, trips, ignore_errors=True) if trips else {}
    chosen = []
    for trip_id, *_ in trips:  # the drawn order decides, so the choice depends on the seed only
        edge_ids = routes.get(trip_id)
        if edge_ids and (
            target.min_route_length_m
            <= route_length_m(network, edge_ids)
            <= target.max_route_length_m
        ):
            chosen.append(edge_ids)
            if len(chosen) == count:
                break
    if not chosen:
        raise WorldError(
            f"no route of {target.min_route_length_m:g}–{target.max_route_length_m:g} m "
            f"found in network {network.path.name} among {len(trips)} random trips; "
            "widen [sumo.target] min/max_route_length_m or give origin and destination"
        )
    return chosen


def _midpoint(edge: sumolib.net.edge.Edge) -> tuple[float, float]:
    shape = edge.getShape()
    return sumolib.geomhelper.positionAtShapeOffset(shape, sumolib.geomhelper.polyLength(shape) / 2)


def route_length_m(network: SumoNetwork, edge_ids: tuple[str, ...]) -> float:
    """Sum of the route's edge lengths (SUMO lengths, without junctions), m."""
    return float(sum(network.net.getEdge(e).getLength() for e in edge_ids))


def route_trips(
    network: SumoNetwork, trips: list[tuple[str, str, str, list[str]]], ignore_errors: bool
) -> dict[str, tuple[str, ...]]:
    """Route (id, from, to, vias) trips for a passenger car with duarouter; id → edge ids."""
    with tempfile.TemporaryDirectory(prefix="rdv-sumo-route-") as tmp:
        tmp_dir = pathlib.Path(tmp)
        trip_file, route_file = tmp_dir / "trips.xml", tmp_dir / "routes.xml"
        with open(trip_file, "w", encoding="utf-8") as fh:
            fh.write("<routes>\n")
            for trip_id, origin, destination, vias in trips:
                via = f" via={quoteattr(' '.join(vias))}" if vias else ""
                fh.write(
                    f'    <trip id={quoteattr(trip_id)} depart="0" '
                    f"from={quoteattr(origin)} to={quoteattr(destination)}{via}/>\n"
                )
            fh.write("</routes>\n")
        args = [
            sumo_binary("duarouter"),
            "--net-file",
            str(network.path),
            "--route-files",
            str(trip_file),
            "--output-file",
            str(route_file),
            "--alternatives-output",
            os.devnull,
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--xml-validation",
            "never",
            "--seed",
            "0",
        ]
        if ignore_errors:
            args += ["--ignore-errors", "true"]

        def run() -> None:
            proc = run_sumo_tool(args, what="duarouter", check=ignore_errors)
            if proc.returncode != 0:
                _, origin, destination, vias = trips[0]
                raise WorldError(
                    _no_route_message(origin, destination, vias, f"duarouter: {tool_errors(proc)}")
                )

        # Cached on disk (demand_cache), like the background demand; failures are not cached.
        demand_cache.run_cached(
            args,
            run,
            inputs=[network.path, trip_file],
            outputs=[route_file],
            version=sumo_version(),
            tokens={args[0]: "duarouter"},
        )
        return {
            veh.id: tuple(veh.route[0].edges.split())
            for veh in sumolib.xml.parse(str(route_file), "vehicle")
        }


# --- the route as a path ---------------------------------------------------------------------


@dataclass(frozen=True)
class EdgeSpan:
    """Where one route edge lies on the path (θ in m)."""

    edge_id: str
    lane_id: str
    """The lane the path leaves the edge on (it may enter on a neighbour and blend across)."""

    theta_start_m: float
    theta_end_m: float
    lane_length_m: float
    """SUMO's length of the edge's lanes, m (the unit of SUMO lane positions)."""

    speed_limit_mps: float
    width_m: float
    """Total width of the edge's car lanes, m (how far a car on it can be from the path)."""


@dataclass(frozen=True)
class JunctionSpan:
    """The path between route edge k and k+1: θ range and every internal lane a car may use.

    `internal_lanes` maps an internal lane id to (offset, chain length) in SUMO lane-length
    units: the lane's position within its connection's chain of via lanes.
    """

    theta_start_m: float
    theta_end_m: float
    chain_length_m: float
    speed_limit_mps: float
    internal_lanes: dict[str, tuple[float, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class RouteGeometry:
    """A route of SUMO edges and the PolylinePath the car drives along."""

    edges: tuple[str, ...]
    path: PolylinePath
    edge_spans: tuple[EdgeSpan, ...]
    junction_spans: tuple[JunctionSpan, ...]
    lane_route_indices: dict[str, tuple[int, ...]]
    """Every car lane of a route edge → the route indices of that edge (loops visit it twice)."""

    internal_lane_junctions: dict[str, tuple[int, ...]]
    """Every internal lane between route edges → the junction indices it belongs to."""

    lane_lengths_m: dict[str, float]

    @property
    def length_m(self) -> float:
        return self.path.length_m


def _via_chain(network: SumoNetwork, conn: sumolib.net.connection.Connection) -> list:
    """The internal lanes of a connection, in driving order (two when the junction has an
    internal stop line, e.g. for left turns)."""
    chain, via_id = [], conn.getViaLaneID()
    while via_id:
        lane = network.net.getLane(via_id)
        chain.append(lane)
        onward = [
            c for c in lane.getOutgoing() if c.getToLane() == conn.getToLane()
        ] or lane.getOutgoing()
        via_id = onward[0].getViaLaneID() if onward else ""
    return chain


def _car_lanes(edge: sumolib.net.edge.Edge) -> list:
    return [lane for lane in edge.getLanes() if lane.allows(CAR_CLASS)]


def _chain_shape(chain: list) -> list[tuple[float, float]]:
    return [pt for lane in chain for pt in lane.getShape()]


def _arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _at_fractions(points: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Points at the given fractions of a polyline's arc length."""
    s = _arc(points)
    target = fractions * s[-1]
    return np.column_stack([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])])


def _blend(entry: list, exit_: list, sample_m: float = 5.0) -> np.ndarray:
    """A shape that starts on the entry lane and ends on the exit lane of one edge.

    The path changes lanes gradually over the whole edge (weight = fraction of the edge), so a
    lane change adds only (lateral shift)² / (2 · length) of arc length instead of the shift
    itself, and a car on either lane stays level with the path along the road.
    """
    a, b = np.asarray(entry, dtype=float), np.asarray(exit_, dtype=float)
    if a.shape == b.shape and np.array_equal(a, b):
        return a
    sa, sb = _arc(a), _arc(b)
    n = int(np.ceil(max(sa[-1], sb[-1]) / sample_m)) + 1
    f = np.unique(
        np.concatenate([sa / max(sa[-1], 1e-9), sb / max(sb[-1], 1e-9), np.linspace(0.0, 1.0, n)])
    )
    w = f[:, None]
    return (1.0 - w) * _at_fractions(a, f) + w * _at_fractions(b, f)


def _lane_change_cost(entry, exit_) -> float:
    """Approximate extra arc length of blending from lane `entry` to lane `exit_`, m."""
    if entry is exit_:
        return 0.0
    ea, eb = entry.getShape(), exit_.getShape()
    shift = 0.5 * (math.dist(ea[0], eb[0]) + math.dist(ea[-1], eb[-1]))
    return shift**2 / (2.0 * max(entry.getLength(), 1.0)) + shift * 1e-3


def build_route_geometry(network: SumoNetwork, edge_ids: tuple[str, ...]) -> RouteGeometry:
    """Pick one connection per junction (and so the lanes), and build the path."""
    edges = [network.net.getEdge(e) for e in edge_ids]
    lanes = [_car_lanes(e) for e in edges]
    conns = []  # per junction: (connection, via chain) for car connections edge k → k+1
    for k in range(len(edges) - 1):
        options = [
            (c, _via_chain(network, c))
            for c in edges[k].getOutgoing().get(edges[k + 1], [])
            if c.allows(CAR_CLASS)
            and c.getFromLane().allows(CAR_CLASS)
            and c.getToLane().allows(CAR_CLASS)
        ]
        if not options:
            raise WorldError(
                f"route edges {edge_ids[k]!r} → {edge_ids[k + 1]!r} are not "
                "connected for cars; route with SUMO (omit the route or use "
                "via_edges) instead of listing edges"
            )
        conns.append(options)
    choice = _choose_connections(conns)
    chosen = [conns[k][c] for k, c in enumerate(choice)]
    # Each edge is driven from the lane the previous connection arrives on to the lane the
    # next one leaves from; the first and last edges use one lane.
    entry = [chosen[0][0].getFromLane() if chosen else lanes[0][0]] + [
        conn.getToLane() for conn, _ in chosen
    ]
    exit_ = [conn.getFromLane() for conn, _ in chosen] + [entry[-1]]

    pieces: list[np.ndarray] = []
    for k in range(len(edges)):
        pieces.append(_blend(entry[k].getShape(), exit_[k].getShape()))
        if k < len(chosen):
            chain = chosen[k][1]
            pieces.append(np.asarray(_chain_shape(chain), dtype=float).reshape(-1, 2))
    points = np.concatenate(pieces)
    s = _arc(points)
    path = PolylinePath(points)
    first_vertex = np.cumsum([0] + [len(p) for p in pieces])  # index of each piece's first point

    edge_spans, junction_spans = [], []
    for k, edge in enumerate(edges):
        e_first, e_last = first_vertex[2 * k], first_vertex[2 * k + 1] - 1
        edge_spans.append(
            EdgeSpan(
                edge.getID(),
                exit_[k].getID(),
                float(s[e_first]),
                float(s[e_last]),
                edge.getLength(),
                min(entry[k].getSpeed(), exit_[k].getSpeed()),
                sum(ln.getWidth() for ln in lanes[k]),
            )
        )
        if k < len(chosen):
            chain = chosen[k][1]
            internal = {}
            for _, other_chain in conns[k]:
                total = sum(ln.getLength() for ln in other_chain)
                offset = 0.0
                for ln in other_chain:
                    internal[ln.getID()] = (offset, total)
                    offset += ln.getLength()
            junction_spans.append(
                JunctionSpan(
                    float(s[e_last]),
                    float(s[first_vertex[2 * k + 2]]),
                    sum(ln.getLength() for ln in chain),
                    min((ln.getSpeed() for ln in chain), default=exit_[k].getSpeed()),
                    internal,
                )
            )

    lane_route_indices: dict[str, list[int]] = {}
    lane_lengths: dict[str, float] = {}
    for k, edge_lanes in enumerate(lanes):
        for lane in edge_lanes:
            lane_route_indices.setdefault(lane.getID(), []).append(k)
            lane_lengths[lane.getID()] = lane.getLength()
    internal_junctions: dict[str, list[int]] = {}
    for j, span in enumerate(junction_spans):
        for lane_id in span.internal_lanes:
            internal_junctions.setdefault(lane_id, []).append(j)
    return RouteGeometry(
        tuple(edge_ids),
        path,
        tuple(edge_spans),
        tuple(junction_spans),
        {k: tuple(v) for k, v in lane_route_indices.items()},
        {k: tuple(v) for k, v in internal_junctions.items()},
        lane_lengths,
    )


def _choose_connections(conns: list[list]) -> list[int]:
    """Dynamic programme over the junctions: the connections whose lanes need the least lane
    changing in between (cost ≈ extra arc length), rightmost lanes on ties."""
    if not conns:
        return []

    def pref(conn) -> float:
        return _LANE_INDEX_PREFERENCE_M * (
            conn.getFromLane().getIndex() + conn.getToLane().getIndex()
        )

    cost = [pref(c) for c, _ in conns[0]]
    back: list[list[int]] = []
    for k in range(1, len(conns)):
        row, row_back = [], []
        for conn, _ in conns[k]:
            options = [
                cost[i] + _lane_change_cost(prev.getToLane(), conn.getFromLane())
                for i, (prev, _) in enumerate(conns[k - 1])
            ]
            best = int(np.argmin(options))
            row.append(options[best] + pref(conn))
            row_back.append(best)
        cost, back = row, back + [row_back]
    choice = [int(np.argmin(cost))]
    for row_back in reversed(back):
        choice.append(row_back[choice[-1]])
    return choice[::-1]


# --- locating the car ------------------------------------------------------------------------


class RouteTracker:
    """Maps SUMO's (lane, lane position) of the car to (θ, dθ/d lane position) on the path.

    Keeps the car's current route index so that a route visiting an edge twice is resolved
    in driving order.
    """

    def __init__(
        self,
        geometry: RouteGeometry,
        start_index: int = 0,
        last: tuple[float, float, float] | None = None,
    ) -> None:
        """`start_index`: the route index the car is at (a route changed under way keeps the
        edges driven); `last`: the previous tracker's last fix, to dead-reckon from."""
        self._g = geometry
        self._index = start_index
        self._last = last  # θ, odometer, scale

    @property
    def index(self) -> int:
        """The route index of the edge the car is on (or has just left, inside a junction)."""
        return self._index

    @property
    def last_fix(self) -> tuple[float, float, float] | None:
        """(θ, odometer, scale) of the last `locate`."""
        return self._last

    def locate(self, lane_id: str, lane_pos_m: float, odometer_m: float) -> tuple[float, float]:
        """(θ (m), scale) where scale = dθ / d(lane position); θ̇ = speed · scale."""
        theta_scale = self._on_edge(lane_id, lane_pos_m) or self._on_junction(lane_id, lane_pos_m)
        if theta_scale is None:
            theta_scale = self._dead_reckon(odometer_m)
        self._last = (theta_scale[0], odometer_m, theta_scale[1])
        return theta_scale

    def _on_edge(self, lane_id: str, pos: float) -> tuple[float, float] | None:
        indices = self._g.lane_route_indices.get(lane_id)
        k = _first_at_least(indices, self._index)
        if k is None:
            return None
        self._index = k
        span = self._g.edge_spans[k]
        scale = (span.theta_end_m - span.theta_start_m) / max(self._g.lane_lengths_m[lane_id], 1e-9)
        return span.theta_start_m + pos * scale, scale

    def _on_junction(self, lane_id: str, pos: float) -> tuple[float, float] | None:
        j = _first_at_least(self._g.internal_lane_junctions.get(lane_id), self._index)
        if j is None:
            return None
        self._index = j
        span = self._g.junction_spans[j]
        offset, total = span.internal_lanes[lane_id]
        scale = (span.theta_end_m - span.theta_start_m) / max(total, 1e-9)
        return span.theta_start_m + (offset + pos) * scale, scale

    def _dead_reckon(self, odometer_m: float) -> tuple[float, float]:
        """A lane off the route (should not happen): advance by the odometer."""
        if self._last is None:
            return 0.0, 1.0
        theta, odo, scale = self._last
        return theta + (odometer_m - odo) * scale, scale


def _first_at_least(values: tuple[int, ...] | None, low: int) -> int | None:
    if values:
        for v in values:
            if v >= low:
                return v
    return None


# --- the historical profile ------------------------------------------------------------------


def walk_profile(
    geometry: RouteGeometry,
    speed_factor_mean: float,
    speed_factor_std: float,
    accel_mps2: float,
    decel_mps2: float,
    depart_theta_m: float,
    depart_speed_mps: float = 0.0,
    step_m: float = 1.0,
    sample_s: float = 1.0,
    clock_offset_s: float = 0.0,
) -> TabulatedProfile:
    """θ̇_h(t): drive the route at the speed limits × mean speed factor, from rest at the depart
    position, accelerating and braking at the given rates for slower lanes (junction turns).
    Ignores traffic lights and other cars; std = speed-factor spread × speed.  m/s, s.
    `clock_offset_s` is the car time at which the world reports the depart state (one step:
    the first observation comes after the step the car departs in), so profile and car share
    one clock.
    """
    if geometry.length_m - depart_theta_m < 2.0 * step_m:  # a route hardly longer than the car
        return TabulatedProfile(np.array([0.0, sample_s]), np.zeros(2), np.zeros(2))
    theta = np.arange(depart_theta_m, geometry.length_m + step_m, step_m)
    theta[-1] = min(theta[-1], geometry.length_m)
    limit = _speed_limits_on_path(geometry, theta) * speed_factor_mean
    v = limit.copy()
    v[0] = min(depart_speed_mps, v[0])
    ds = np.diff(theta)
    for i in range(len(v) - 1):  # accelerate no faster than accel
        v[i + 1] = min(v[i + 1], math.sqrt(v[i] ** 2 + 2.0 * accel_mps2 * ds[i]))
    for i in range(len(v) - 2, 0, -1):  # brake in time for slower pieces ahead
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * decel_mps2 * ds[i]))
    dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-6)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    grid = np.arange(0.0, t[-1] + sample_s, sample_s)
    mean = np.interp(grid, t, v)
    std = speed_factor_std / max(speed_factor_mean, 1e-9) * mean
    return TabulatedProfile(grid + clock_offset_s, mean, std)


def _speed_limits_on_path(geometry: RouteGeometry, theta: np.ndarray) -> np.ndarray:
    """Speed limit at each θ in path units (m of path per s), from the edge and junction pieces."""
    starts, speeds = [], []
    for k, span in enumerate(geometry.edge_spans):
        scale = (span.theta_end_m - span.theta_start_m) / max(span.lane_length_m, 1e-9)
        starts.append(span.theta_start_m)
        speeds.append(span.speed_limit_mps * scale)
        if k < len(geometry.junction_spans):
            j = geometry.junction_spans[k]
            if j.theta_end_m > j.theta_start_m and j.chain_length_m > 0:
                scale = (j.theta_end_m - j.theta_start_m) / max(j.chain_length_m, 1e-9)
                starts.append(j.theta_start_m)
                speeds.append(j.speed_limit_mps * scale)
    idx = np.clip(np.searchsorted(np.asarray(starts), theta, side="right") - 1, 0, len(starts) - 1)
    return np.asarray(speeds)[idx]
