"""One tracked car in a running SUMO simulation: its subscription, where it is on its route
(θ, θ̇), what the UAS measures of it, and whether it has left the route (arrived, teleported,
removed).  The SUMO world tracks one; the fleet world tracks many in the same simulation.

Route changes.  SUMO gives a replaced route a new route id, so the subscription's route id
says when to look: the route has *changed* when the edges ahead differ (a rerouting that
finds the same way is none).  With a `rebuild` function the car then follows its new route:
the path is the edges driven so far and the new edges ahead, so θ runs on without a jump, and
the route version counts up.  Without one, a car off its route is dead-reckoned along the old
route by its odometer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import traci.constants as tc

from rdv_sumo.core.measurement import BufferedNormals, MeasurementModel
from rdv_sumo.worlds.base import Observation, WorldError
from rdv_sumo.worlds.sumo.route import RouteGeometry, RouteTracker

SUBSCRIPTION = (
    tc.VAR_SPEED,
    tc.VAR_DISTANCE,
    tc.VAR_LANE_ID,
    tc.VAR_LANEPOSITION,
    tc.VAR_POSITION,
    tc.VAR_ROUTE_ID,
)


class TrackedCar:
    """A car on `geometry`'s route, observed every step once it has departed.

    `noise_rng` draws the θ/θ̇ measurement noise, `xy_noise_rng` the GNSS x/y noise (streams of
    their own, so the same seed gives the same observations)."""

    def __init__(
        self,
        vehicle_id: str,
        geometry: RouteGeometry,
        measurement: MeasurementModel,
        noise_rng: np.random.Generator,
        xy_noise_rng: np.random.Generator,
        rebuild: Callable[[tuple[str, ...]], RouteGeometry] | None = None,
    ) -> None:
        """`rebuild`: the geometry of a route's edges, to follow a changed route (see the
        module docstring); None keeps the first route."""
        self.vehicle_id = vehicle_id
        self.rebuild = rebuild
        self.route_version = 0
        self._route_id: str | None = None  # SUMO's id of the route the geometry follows
        self._ahead: tuple[int, int, tuple[str, ...]] = (-1, -1, ())  # version, index, edges
        self.geometry = geometry
        self.measurement = measurement
        self.tracker = RouteTracker(geometry)
        self.noise_rng = BufferedNormals(noise_rng)
        self.xy_noise_rng = BufferedNormals(xy_noise_rng)
        self.last: Observation | None = None
        self.depart_time_s = math.nan

    def subscribe(self, sim: Any) -> None:
        sim.vehicle.subscribe(self.vehicle_id, list(SUBSCRIPTION))

    def departed(self, sim: Any) -> None:
        """SUMO has inserted the car: its clock starts at its departure time."""
        self.depart_time_s = float(sim.vehicle.getDeparture(self.vehicle_id))

    @property
    def active(self) -> bool:
        """Departed and still on its route."""
        return self.last is None or self.last.car_active

    def observe(
        self,
        sim: Any,
        time_s: float,
        arrived: Any = None,
        teleported: Any = None,
        results: Any = None,
    ) -> Observation:
        """The car at SUMO time `time_s`; once it has left, the last observation, re-timed.
        `arrived`, `teleported`: this step's SUMO id lists, `results` its subscription results
        of this car, when the caller already has them (read for all cars in one call)."""
        if self.last is not None and not self.last.car_active:
            return replace(self.last, world_time_s=time_s, car_time_s=time_s - self.depart_time_s)
        event = self.fault_event(sim, arrived, teleported, results)
        if event and self.last is None:
            raise WorldError(
                f"the target car was {event} in the step it departed; choose a longer route"
            )
        if event:
            assert self.last is not None
            self.last = replace(
                self.last,
                world_time_s=time_s,
                car_time_s=time_s - self.depart_time_s,
                car_active=False,
                event=event,
            )
            return self.last
        res = self._subscription(sim, results)
        self._follow_route(sim, res[tc.VAR_ROUTE_ID])
        theta, scale = self.tracker.locate(
            res[tc.VAR_LANE_ID], res[tc.VAR_LANEPOSITION], res[tc.VAR_DISTANCE]
        )
        theta_dot = float(res[tc.VAR_SPEED]) * scale
        theta_meas, theta_dot_meas = self.measurement.measured(
            theta, theta_dot, *self.noise_rng.two()
        )
        x, y = res[tc.VAR_POSITION]
        # GNSS-like: the same position noise on x and y, from a stream of its own.
        nx, ny = self.xy_noise_rng.two()
        std = self.measurement.position_noise_std_m
        ex, ey = std * nx, std * ny
        self.last = Observation(
            world_time_s=time_s,
            car_time_s=time_s - self.depart_time_s,
            theta_true_m=float(theta),
            theta_dot_true_mps=theta_dot,
            theta_meas_m=float(theta_meas),
            theta_dot_meas_mps=float(theta_dot_meas),
            car_xy_m=(float(x), float(y)),
            car_xy_meas_m=(float(x + ex), float(y + ey)),
            route_version=self.route_version,
            route_ahead=self.route_ahead,
        )
        return self.last

    @property
    def route_ahead(self) -> tuple[str, ...]:
        """The route's edges from the one the car is on (made once per edge and route)."""
        version, index, edges = self._ahead
        if version != self.route_version or index != self.tracker.index:
            edges = self.geometry.edges[self.tracker.index :]
            self._ahead = (self.route_version, self.tracker.index, edges)
        return edges

    def _follow_route(self, sim: Any, route_id: str) -> None:
        """Follow the car onto a changed route (see the module docstring)."""
        if route_id == self._route_id:
            return
        first, self._route_id = self._route_id is None, route_id
        if first or self.rebuild is None:
            return
        ahead = tuple(sim.vehicle.getRoute(self.vehicle_id))[
            sim.vehicle.getRouteIndex(self.vehicle_id) :
        ]
        edges = self.geometry.edges
        try:  # the car's edge now: the tracker's, or one it has entered since its last fix
            k = edges.index(ahead[0], self.tracker.index) if ahead else -1
        except ValueError:
            k = -1
        if k < 0:
            raise WorldError(
                f"car {self.vehicle_id!r} was given a route from {ahead[:1]}, an edge its "
                f"route does not reach from {edges[self.tracker.index]!r}"
            )
        if ahead == edges[k:]:
            return
        self.geometry = self.rebuild(edges[:k] + ahead)
        self.tracker = RouteTracker(self.geometry, k, self.tracker.last_fix)
        self.route_version += 1

    def forget_if_removed(self, sim: Any, vehicle_ids: Any = None) -> bool:
        """True (and the subscription dropped) when the car has vanished from SUMO;
        `vehicle_ids`: SUMO's vehicle ids when the caller already has them."""
        ids = sim.vehicle.getIDList() if vehicle_ids is None else vehicle_ids
        if self.vehicle_id in ids:
            return False
        try:
            sim.vehicle.unsubscribe(self.vehicle_id)
        except Exception:  # already unsubscribed
            pass
        return True

    def _subscription(self, sim: Any, results: Any) -> Any:
        """This step's subscription results of the car: `results` when given, else asked."""
        return sim.vehicle.getSubscriptionResults(self.vehicle_id) if results is None else results

    def fault_event(
        self, sim: Any, arrived: Any = None, teleported: Any = None, results: Any = None
    ) -> str:
        """'arrived', 'teleported' or 'removed' when the car left its route this step, else ''
        (`results`: the car's subscription results of this step, when the caller has them)."""
        if arrived is None:
            arrived = sim.simulation.getArrivedIDList()
        if self.vehicle_id in arrived:
            return "arrived"
        if teleported is None:
            teleported = sim.simulation.getStartingTeleportIDList()
        if self.vehicle_id in teleported:
            return "teleported"
        # A removed vehicle's subscription comes back empty: no need to scan every vehicle id.
        res = self._subscription(sim, results)
        if not res or not res.get(tc.VAR_LANE_ID):
            return "removed"
        return ""
