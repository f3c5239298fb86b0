"""Many tracked cars in one SUMO run: the ride-share fleet among the background traffic.

`SumoFleetWorld` runs the same simulation as `SumoWorld` (network, drivers, background demand,
warm-up: it holds one) and keeps `cars` ride-share cars on the roads at all times: each is
inserted on a route drawn by seed from a pool of routes (one duarouter run) with a driver drawn
from the population, and when one leaves its route (arrives, is teleported or removed) another
takes its place.  Each step returns one `Observation` per car that has departed, keyed by the
car's id; a car that left is reported once more with `car_active = False` and its `event`, then
dropped.  Same config and seed ⇒ the same cars, routes, drivers and observations.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.core.path import PolylinePath
from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.worlds.base import Observation, WorldError
from rdv_sumo.worlds.sumo.car import TrackedCar
from rdv_sumo.worlds.sumo.config import SumoWorldConfig
from rdv_sumo.worlds.sumo.gui import DEPOT_RGBA
from rdv_sumo.worlds.sumo.net import load_network
from rdv_sumo.worlds.sumo.networks import resolve_network
from rdv_sumo.worlds.sumo.route import RouteGeometry, build_route_geometry, draw_routes
from rdv_sumo.worlds.sumo.world import SumoWorld

CAR_PREFIX = "ride_"
# sumo-gui shows the depots with this much of the map around each, so that the drones are
# seen leaving and coming back.
_DEPOT_VIEW_RADIUS_M = 300.0
# Random streams of their own, beside the SUMO world's (1-5).
_STREAM_ROUTES, _STREAM_CARS, _STREAM_NOISE, _STREAM_XY_NOISE, _STREAM_POINTS = 11, 12, 13, 14, 15


@dataclass(frozen=True)
class RideShareCar:
    """One ride-share trip: the car's id, its route (edge ids, geometry) and driver (vType)."""

    car_id: str
    route_index: int
    route_edges: tuple[str, ...]
    geometry: RouteGeometry
    type_id: str
    end_xy_m: tuple[float, float]  # where the route ends (network m)

    @property
    def path(self) -> PolylinePath:
        return self.geometry.path


class SumoFleetWorld:
    """`cars` tracked ride-share cars in one libsumo (or sumo-gui) run; see the module text.

    `route_pool`: how many routes are drawn (cars pick among them); `stagger_s`: the first
    `cars` cars depart spread over this long after the SUMO warm-up, so that their trips are
    at every stage when the fleet starts."""

    def __init__(
        self,
        config: SumoWorldConfig,
        seed: int,
        time_step_s: float,
        measurement: MeasurementModel,
        cars: int,
        route_pool: int,
        stagger_s: float,
        gui: bool = False,
    ) -> None:
        if cars < 1:
            raise WorldError(f"a fleet needs at least one car, got {cars}")
        network = load_network(resolve_network(config.network))
        routes = draw_routes(
            network, config.target, np.random.default_rng([seed, _STREAM_ROUTES]), route_pool
        )
        self.base = SumoWorld(
            config, seed, time_step_s, measurement, gui=gui, route_edges=routes[0]
        )
        self.seed = self.base.seed
        self.measurement = measurement
        self.routes: list[tuple[str, ...]] = routes
        self.n_cars = cars
        self.stagger_s = stagger_s
        self._geometries: dict[int, RouteGeometry] = {0: self.base.geometry}
        self.cars: dict[str, RideShareCar] = {}  # every car ever inserted
        self._tracked: dict[str, TrackedCar] = {}  # inserted and not yet reported gone
        self._waiting: set[str] = set()  # inserted, not yet departed
        self._spawned = 0
        self._time_s = 0.0
        self.events: dict[str, int] = {"arrived": 0, "teleported": 0, "removed": 0}
        self._paced = False  # sumo-gui keeps [sumo] gui_delay_ms once the fleet has started

    # --- the network -----------------------------------------------------------------------

    @property
    def network(self) -> Any:
        return self.base.network

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        return self.base.bounds_m

    @property
    def time_step_s(self) -> float:
        return self.base.time_step_s

    @property
    def time_s(self) -> float:
        """SUMO's clock (s)."""
        return self._time_s

    @property
    def sim(self) -> Any:
        """The running simulation (libsumo or a TraCI connection); None when closed."""
        return self.base._sim

    def lonlat_to_xy(self, lon: float, lat: float) -> tuple[float, float]:
        return self.base.lonlat_to_xy(lon, lat)

    def geometry(self, route_index: int) -> RouteGeometry:
        """The route's geometry, built once."""
        if route_index not in self._geometries:
            self._geometries[route_index] = build_route_geometry(
                self.base.network, self.routes[route_index]
            )
        return self._geometries[route_index]

    def default_profile(self, car_id: str) -> TabulatedProfile:
        """The speed-limit profile of the car's route (as `SumoWorld.default_profile`)."""
        return self.base.default_profile(self.cars[car_id].geometry)

    def road_points(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """`count` points on car roads, edges drawn in proportion to their length (m, (n, 2))."""
        edges = self.base.network.car_edges()
        lengths = np.array([e.getLength() for e in edges])
        picks = rng.choice(len(edges), size=count, p=lengths / lengths.sum())
        fractions = rng.uniform(0.0, 1.0, size=count)
        out = np.empty((count, 2))
        for i, (k, f) in enumerate(zip(picks, fractions, strict=True)):
            shape = np.asarray(edges[int(k)].getShape(), dtype=float)
            seg = np.hypot(*np.diff(shape, axis=0).T)
            arc = np.r_[0.0, np.cumsum(seg)]
            s = f * arc[-1]
            out[i] = [np.interp(s, arc, shape[:, 0]), np.interp(s, arc, shape[:, 1])]
        return out

    # --- running ---------------------------------------------------------------------------

    def reset(self) -> dict[str, Observation]:
        """Start SUMO, warm up, insert the first cars (staggered) and run until the last of
        them is due; returns the observations of the cars that have departed by then."""
        self.base.start()
        self._time_s = float(self.sim.simulation.getTime())
        rng = np.random.default_rng([self.seed, _STREAM_CARS, 0])
        offsets = np.sort(rng.uniform(0.0, self.stagger_s, size=self.n_cars))
        for off in offsets:
            self._spawn(
                depart=f"{self._time_s + math.floor(off / self.time_step_s) * self.time_step_s:.3f}"
            )
        obs: dict[str, Observation] = {}
        self._paced = False
        for _ in range(max(1, math.ceil(self.stagger_s / self.time_step_s))):
            obs = self.step()
        self._paced = True
        return obs

    def step(self) -> dict[str, Observation]:
        """One SUMO step; the observation of every departed car (see the module text)."""
        sim = self.sim
        if sim is None:
            raise WorldError("SumoFleetWorld.step() called before reset() (or after close())")
        if self._paced and self.base._view is not None:
            self.base._view.pace()
        try:
            sim.simulationStep()
        except Exception as exc:  # libsumo raises when a subscribed car was removed
            ids = set(sim.vehicle.getIDList())
            gone = [
                c for c in self._tracked.values() if c.forget_if_removed(sim, ids | self._waiting)
            ]
            if not gone:
                raise WorldError(
                    f"SUMO failed during a step at t = {self._time_s:g} s: {exc}"
                ) from None
        self._time_s = float(sim.simulation.getTime())
        for vid in sim.simulation.getDepartedIDList():
            if vid in self._waiting:
                self._waiting.discard(vid)
                self._tracked[vid].departed(sim)
        arrived = set(sim.simulation.getArrivedIDList())
        teleported = set(sim.simulation.getStartingTeleportIDList())
        results = sim.vehicle.getAllSubscriptionResults()  # every car's, in one call
        out: dict[str, Observation] = {}
        ended = []
        for vid, car in self._tracked.items():
            if vid in self._waiting:
                continue
            ob = car.observe(sim, self._time_s, arrived, teleported, results.get(vid, {}))
            out[vid] = ob
            if not ob.car_active:
                ended.append(vid)
                self.events[ob.event] = self.events.get(ob.event, 0) + 1
        for vid in ended:
            del self._tracked[vid]
            self._spawn(depart="now")
        return out

    def _spawn(self, depart: str) -> None:
        """One more ride-share car: route and driver drawn by its own seeded stream."""
        n = self._spawned
        self._spawned += 1
        rng = np.random.default_rng([self.seed, _STREAM_CARS, n + 1])
        route_index = int(rng.integers(len(self.routes)))
        driver = self.base.drivers[int(rng.integers(len(self.base.drivers)))]
        car_id = f"{CAR_PREFIX}{n}"
        geometry = self.geometry(route_index)
        self.base.add_car(
            car_id, driver.type_id, depart=depart, route_edges=self.routes[route_index]
        )
        end = geometry.path.position(geometry.path.length_m)
        self.cars[car_id] = RideShareCar(
            car_id,
            route_index,
            self.routes[route_index],
            geometry,
            driver.type_id,
            (float(end[0]), float(end[1])),
        )
        tracked = TrackedCar(
            car_id,
            geometry,
            self.measurement,
            np.random.default_rng([self.seed, _STREAM_NOISE, n]),
            np.random.default_rng([self.seed, _STREAM_XY_NOISE, n]),
        )
        tracked.subscribe(self.sim)
        self._tracked[car_id] = tracked
        self._waiting.add(car_id)

    def remove_car(self, car_id: str) -> None:
        """Take a car out of the simulation (a fault: its drones must abort).  Its subscription
        goes first, so the next step reports it `removed` (libsumo raises on a subscribed car
        removed from outside)."""
        car = self._tracked.get(car_id)
        if car is not None:
            self.sim.vehicle.unsubscribe(car_id)
        self.sim.vehicle.remove(car_id)

    def show_depots(self, depots_m: dict[str, tuple[float, float]]) -> None:
        """Zoom sumo-gui on the depots (with the roads around them) and mark each; headless
        it does nothing.  Every depot is in view however far apart they are (no car to
        follow): the drones keep their size on screen, the cars their exaggeration."""
        view = self.base._view
        if view is None:
            return
        around = _around(depots_m.values(), _DEPOT_VIEW_RADIUS_M)
        view.focus([*depots_m.values(), *around], max_m_per_px=math.inf)
        view.draw_points("depot_", list(depots_m.values()), DEPOT_RGBA, 14.0)

    def render(self, drones_xy_m: dict[str, tuple[float, float]]) -> None:
        """Draw the flying drones in sumo-gui; headless it does nothing."""
        view = self.base._view
        if view is None:
            return
        for name, xy in drones_xy_m.items():
            view.draw_drone(name, xy)

    def summary(self) -> dict[str, Any]:
        """The run's entries in the fleet summary."""
        return {
            "network": self.base.config.network,
            "sumo_time_s": self._time_s,
            "cars_inserted": self._spawned,
            "car_events": dict(sorted(self.events.items())),
            "route_pool": len(self.routes),
        }

    def close(self) -> None:
        self.base.close()

    def __enter__(self) -> SumoFleetWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _around(points: Iterable[tuple[float, float]], radius_m: float) -> list[tuple[float, float]]:
    """The corners of the square of half-side `radius_m` around each point."""
    return [
        (x + dx, y + dy)
        for x, y in points
        for dx in (-radius_m, radius_m)
        for dy in (-radius_m, radius_m)
    ]
