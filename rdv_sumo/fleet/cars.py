"""What the fleet knows about each ride-share car: one belief (regression) per car, given each
step's observation once (it learns when a drone or the dispatcher reads it) and shared by every
drone that targets it, and one built planner per size of the
route's and ψ's tables (the CasADi problem depends on those sizes only), forked onto each route,
from which each drone's mission gets its own warm copy."""

from __future__ import annotations

import time
from dataclasses import dataclass

from rdv_sumo.core.path import Path
from rdv_sumo.core.planner import RendezvousPlanner
from rdv_sumo.core.profile import HistoricalProfile
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.core.uas import UASConfig
from rdv_sumo.history.network import NetworkTable
from rdv_sumo.mission.belief import CarBelief
from rdv_sumo.mission.build import (
    make_mission_psi,
    make_noise_scale,
    make_planner,
    make_regression,
)
from rdv_sumo.mission.network_profiles import compose_for_world, table_for_mission
from rdv_sumo.mission.profiles import shape_for_mission
from rdv_sumo.mission.scenario import Scenario
from rdv_sumo.worlds.base import Observation
from rdv_sumo.worlds.sumo.fleet import RideShareCar, SumoFleetWorld

_PSI_CAR_TIME_S = 1200.0  # ψ covers the first 20 min of a car's trip (and a mission beyond)


@dataclass(frozen=True)
class CarView:
    """The part of a world one mission sees: its car's route and the time step (and, for the
    mission's run folder, the network file, its bounds (m) and the route's edges).  The fleet
    steps the world; the mission only reads its car's observations."""

    path: Path
    time_step_s: float
    network_path: str | None = None
    bounds_m: tuple[float, float, float, float] | None = None
    route_edges: tuple[str, ...] = ()

    def render(
        self,
        uas_xy_m: tuple[float, float],
        waypoints_m: list,
        waiting_m: tuple[float, float] | None = None,
    ) -> None:
        """Drawing is the fleet world's (all drones at once)."""


def fork_planner(base: RendezvousPlanner, uas: UASConfig) -> RendezvousPlanner:
    """A planner for another drone of the same type on the same route: the built CasADi
    problem and solvers are shared; its sites, buffers and warm start are its own
    (`RendezvousPlanner.fork`)."""
    return base.fork(uas)


class CarModel:
    """One car's belief, its profile, its last observation and how many samples it learned."""

    def __init__(self, car: RideShareCar, belief: CarBelief, profile: HistoricalProfile) -> None:
        self.car = car
        self.belief = belief
        self.profile = profile
        self.obs: Observation | None = None
        self.samples = 0


class CarModels:
    """Beliefs of every car on the road, learned from each step's observations."""

    def __init__(
        self, scenario: Scenario, world: SumoFleetWorld, uas: UASConfig, spread: ProcessSpread
    ) -> None:
        self.scenario = scenario
        self.world = world
        self.uas = uas
        self.spread = spread
        self.models: dict[str, CarModel] = {}
        self._profiles: dict[int, HistoricalProfile] = {}
        self._table: NetworkTable | None = None  # [history] kind = "network": read once
        if scenario.history.kind == "network":
            # before the fleet's SUMO starts: a table that must be made first runs SUMO itself
            self._table, _ = table_for_mission(scenario, world.base)
        self._planners: dict[int, RendezvousPlanner] = {}  # route index → its planner
        self._by_shape: dict[tuple[int, int], RendezvousPlanner] = {}  # table sizes → built
        self.build_times_s: list[float] = []

    def observe(self, observations: dict[str, Observation]) -> None:
        """One step: every car's belief is given its observation, once (learned when read).
        A car that left keeps its last observation (its drones fly their abort paths)."""
        for car_id, obs in observations.items():
            model = self.models.get(car_id)
            if model is None:
                model = self._model(car_id)
                self.models[car_id] = model
            model.obs = obs
            model.belief.learn(obs)
            if obs.car_active:
                model.samples += 1

    def forget(self, car_id: str) -> None:
        self.models.pop(car_id, None)

    def _model(self, car_id: str) -> CarModel:
        car = self.world.cars[car_id]
        profile = self._profiles.get(car.route_index)
        if profile is None:
            profile = self._route_profile(car_id)
            self._profiles[car.route_index] = profile
        regression = make_regression(self.scenario, self.world.base, profile)
        learns = self.scenario.planner.variant.learns
        belief = CarBelief(car.path, regression, profile, learns, make_noise_scale(self.scenario))
        return CarModel(car, belief, profile)

    def _route_profile(self, car_id: str) -> HistoricalProfile:
        """θ̇_h of the car's route: its speed limits, or (`[history] kind = "network"`)
        composed from the network table for the time bins of now, when the route's first car
        is seen (a route's profile, like its planner, is made once)."""
        if self.scenario.history.kind != "network":
            return self.world.default_profile(car_id)
        assert self._table is not None  # read when the fleet was built
        return compose_for_world(
            self.scenario,
            self.world.base,
            self._table,
            self.world.cars[car_id].geometry,
            depart_time_s=self.world.time_s,
        )

    def planner(self, car_id: str, uas: UASConfig) -> RendezvousPlanner:
        """A warm-startable planner for a drone (`uas`) on this car's route: the route's
        planner forked for the drone.  A route's planner is the one built for its table sizes
        (`core.piecewise`), forked onto the route (built, and timed, only for a new size or a
        route whose numbers are written into the problem)."""
        model = self.models[car_id]
        route = model.car.route_index
        on_route = self._planners.get(route)
        if on_route is None:
            psi = make_mission_psi(self.scenario, model.profile, warmup_s=_PSI_CAR_TIME_S)
            path = model.car.path
            shape = (path.table_size, psi.table_size)
            base = self._by_shape.get(shape) if 0 not in shape else None
            if base is not None:
                on_route = base.fork(base.uas, path, psi)
            else:
                t0 = time.perf_counter()
                on_route = make_planner(
                    self.scenario,
                    self.uas,
                    path,
                    psi,
                    self.spread,
                    shape_for_mission(self.scenario, self.world.base),
                )
                self.build_times_s.append(time.perf_counter() - t0)
                self._by_shape.setdefault(shape, on_route)
            self._planners[route] = on_route
        return fork_planner(on_route, uas)
