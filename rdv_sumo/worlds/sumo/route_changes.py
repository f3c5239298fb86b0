"""What makes the target car change route, applied through SUMO's own router: a navigation
app's periodic look for a faster way (`[sumo.target] reroute_period_s`), scripted detours
(`[[sumo.target.detour]]`: `setVia` + `rerouteTraveltime` through an edge, `changeTarget` for a
new destination) and seeded road closures ahead of it (`[sumo.closures]`: an edge's lanes
closed to cars, the cars that meant to use it rerouted).  The car then follows its new route
(`TrackedCar`, "Route changes")."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo.config import ClosureConfig, DetourConfig
from rdv_sumo.worlds.sumo.net import SumoNetwork
from rdv_sumo.worlds.sumo.route import RouteGeometry

OPEN_TO = ["pedestrian"]  # a closed edge's lanes: closed to every vehicle class


def check_detours(network: SumoNetwork, detours: Sequence[DetourConfig]) -> None:
    """Refuse, before SUMO starts, a detour naming an edge the network does not have."""
    for i, d in enumerate(detours):
        if not network.net.hasEdge(d.edge):
            key = "via_edge" if d.via_edge is not None else "to_edge"
            raise WorldError(
                f"[[sumo.target.detour]] number {i + 1}: {key} = {d.edge!r} is not an edge of "
                f"{network.path.name}; name an edge of the network (sumo-gui or netedit show "
                "the ids)"
            )


def _normal_edge(sim: Any, vehicle_id: str) -> str | None:
    """The edge the car is on; None inside a junction, where SUMO cannot route it from."""
    road = sim.vehicle.getRoadID(vehicle_id)
    return None if not road or road.startswith(":") else road


def reroute_by_travel_time(sim: Any, vehicle_id: str) -> bool:
    """SUMO's router on the current travel times, from the car's edge to its destination;
    False (nothing done) inside a junction."""
    if _normal_edge(sim, vehicle_id) is None:
        return False
    sim.vehicle.rerouteTraveltime(vehicle_id)
    return True


def apply_detour(sim: Any, vehicle_id: str, detour: DetourConfig) -> bool:
    """Send the car on `detour` now; False (nothing done) while it is inside a junction, where
    SUMO cannot route it from, so that the caller tries again next step."""
    road = _normal_edge(sim, vehicle_id)
    if road is None:
        return False
    what = f"detour at {detour.at_s:g} s " + (
        f"via {detour.via_edge!r}" if detour.via_edge is not None else f"to {detour.to_edge!r}"
    )
    try:
        if detour.via_edge is not None:
            sim.vehicle.setVia(vehicle_id, [detour.via_edge])
            sim.vehicle.rerouteTraveltime(vehicle_id)
        else:
            sim.vehicle.changeTarget(vehicle_id, detour.to_edge)
        route = tuple(sim.vehicle.getRoute(vehicle_id))[sim.vehicle.getRouteIndex(vehicle_id) :]
    except Exception as exc:  # libsumo TraCIException: no route
        raise WorldError(
            f"[[sumo.target.detour]] {what}: SUMO found no route from the car's edge {road!r} "
            f"({exc}); choose an edge the car can reach from where it is then"
        ) from None
    if detour.edge not in route:
        raise WorldError(
            f"[[sumo.target.detour]] {what}: SUMO found no route from the car's edge {road!r} "
            "through it; choose an edge the car can reach from where it is then"
        )
    return True


@dataclass(frozen=True)
class Closure:
    """One drawn closure: when (s after the target car departs) and how far ahead (m)."""

    at_s: float
    ahead_m: float


def draw_closures(config: ClosureConfig, rng: np.random.Generator) -> list[Closure]:
    """The scenario's closures, in the order of their times."""
    times = np.sort(rng.uniform(*config.at_s, size=config.count))
    ahead = rng.uniform(*config.ahead_m, size=config.count)
    return [Closure(float(t), float(a)) for t, a in zip(times, ahead, strict=True)]


def close_edge_ahead(
    sim: Any, vehicle_id: str, geometry: RouteGeometry, index: int, theta_m: float, ahead_m: float
) -> str | None:
    """Close the edge of the car's route (at route index `index`, at θ = `theta_m`) that starts
    nearest `ahead_m` ahead of it, never the car's edge, the next one or the destination, and
    send the car and every car that meant to use it around it.  An edge the car cannot get
    around is opened again and the next nearest tried; returns the closed edge (None: none)."""
    spans = geometry.edge_spans
    wanted = theta_m + ahead_m
    candidates = sorted(
        range(index + 2, len(spans) - 1), key=lambda k: abs(spans[k].theta_start_m - wanted)
    )
    for k in candidates:
        edge = spans[k].edge_id
        lanes = [f"{edge}_{i}" for i in range(sim.edge.getLaneNumber(edge))]
        allowed = [sim.lane.getAllowed(lane) for lane in lanes]
        for lane in lanes:
            sim.lane.setAllowed(lane, OPEN_TO)
        if _rerouted_around(sim, vehicle_id, edge):
            _reroute_others(sim, vehicle_id, edge)
            return edge
        for lane, classes in zip(lanes, allowed, strict=True):  # no way around: open it again
            sim.lane.setAllowed(lane, list(classes))
        sim.vehicle.rerouteTraveltime(vehicle_id)
    return None


def _rerouted_around(sim: Any, vehicle_id: str, edge: str) -> bool:
    try:
        sim.vehicle.rerouteTraveltime(vehicle_id)
    except Exception:  # libsumo TraCIException: no route
        return False
    return (
        edge not in tuple(sim.vehicle.getRoute(vehicle_id))[sim.vehicle.getRouteIndex(vehicle_id) :]
    )


def _reroute_others(sim: Any, vehicle_id: str, edge: str) -> None:
    """The other cars whose route goes on through the closed edge: around it (one that cannot
    keep its route, and queues or teleports as SUMO has it)."""
    for vid in sim.vehicle.getIDList():
        if vid == vehicle_id:
            continue
        route = sim.vehicle.getRoute(vid)
        if edge in route[sim.vehicle.getRouteIndex(vid) + 1 :]:
            try:
                sim.vehicle.rerouteTraveltime(vid)
            except Exception:  # no way around for this one
                pass
