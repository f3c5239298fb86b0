"""Fleet scenarios: a SUMO scenario (every table of a mission scenario: the drone type is its
`[uas]`, the planner, risk and regression are its own) plus a `[fleet]` table of ride-share
cars, depots with drones, orders and the dispatch rules.  Validated like the rest: each key is
checked and an error names the file, the key and what is allowed, in one line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any

from rdv_sumo.mission.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    from_table,
    parse_scenario,
    read_scenario,
)

MAX_RADIUS_M = 300.0  # a car is a candidate when its route ends this close to the destination


@dataclass(frozen=True)
class DepotConfig:
    """A depot (`[[fleet.depots]]`): its drones start, land and abort to it.

    Attributes:
        name: The depot's name, unique in the fleet; orders name it.
        drones: How many drones it holds.  In [1, 1000].
        position_m: Where it is, [x, y] network m.  Give this or `lonlat`.
        lonlat: Where it is, [lon, lat] in degrees, on a geo-referenced network.
    """

    name: str
    drones: int
    position_m: tuple[float, float] | None = None
    lonlat: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("a depot needs a non-empty name")
        if not 1 <= self.drones <= 1000:
            raise ValueError(
                f"depot {self.name!r}: drones must lie in [1, 1000], got {self.drones}"
            )
        if (self.position_m is None) == (self.lonlat is None):
            raise ValueError(f"depot {self.name!r}: give position_m or lonlat (one of them)")


@dataclass(frozen=True)
class OrderSpec:
    """One listed order (`[[fleet.orders]]`), besides the random ones.

    Attributes:
        release_s: When it appears, s after the fleet's clock starts.  Must be ≥ 0.
        depot: The name of the depot it appears at.
        destination_m: Where the parcel goes, [x, y] network m.
    """

    release_s: float
    depot: str
    destination_m: tuple[float, float]

    def __post_init__(self) -> None:
        if self.release_s < 0:
            raise ValueError(f"an order's release_s must be >= 0, got {self.release_s:g}")


@dataclass(frozen=True)
class FleetConfig:
    """The `[fleet]` table (s, m; rates per hour).

    Attributes:
        cars: Ride-share cars on the roads at any time (K); a car that ends its trip is
            replaced.  In [1, 5000].
        depots: The depots, `[[fleet.depots]]`; at least one, names unique.
        duration_s: Orders are released in [0, duration_s); then the fleet drains until
            every order is closed and every drone has landed.  In [1, 86400].
        order_rate_per_h: Poisson rate of orders over all depots, each at a depot drawn
            uniformly, to a destination drawn on the roads independently of the cars.
            In [0, 100000]; 0 needs `orders`.
        orders: Listed orders, `[[fleet.orders]]`, besides the random ones.
        route_pool: Routes drawn by seed for the cars (lengths from `[sumo.target]`
            min/max_route_length_m).  In [1, 5000].
        stagger_s: The first cars depart spread over this long before the fleet's clock
            starts.  In [0, 3600].
        drain_s: After duration_s, dispatch goes on for at most this long; then the flying
            drones land and what is still open stays open.  In [0, 86400].
        radius_m: R: a car is a candidate for an order when its route ends this close to
            the destination.  In [1, 300].
        min_remaining_route_m: A candidate car also has at least this much of its route
            still ahead.  In [0, 100000].
        max_candidates: The nearest candidates the dispatcher plans for (one OCP each).
            In [1, 50].
        drones_per_car: At most this many drones fly to one car at once.  In [1, 100].
        turnaround_s: A landed drone is ready again this long after landing, battery full.
            In [0, 86400].
        max_attempts: An order whose drone aborted is retried with the next candidate car
            until it has been tried this often, then counts as aborted.  In [1, 100].
        wait_in_air: The aborting drone first plans for the next candidate cars from where
            it is, with the energy it has left (flying its abort path home while none is
            acceptable); false: once home, the order waits at the depot for the next ready
            drone.
        order_timeout_s: An order no drone and car can take this long after its release (or
            its last abort) is missed.  In [0, 86400].
    """

    cars: int
    depots: tuple[DepotConfig, ...]
    duration_s: float
    order_rate_per_h: float = 0.0
    orders: tuple[OrderSpec, ...] = ()
    route_pool: int = 200
    stagger_s: float = 120.0
    drain_s: float = 900.0
    radius_m: float = 300.0
    min_remaining_route_m: float = 500.0
    max_candidates: int = 3
    drones_per_car: int = 1
    turnaround_s: float = 60.0
    max_attempts: int = 2
    wait_in_air: bool = True
    order_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        def check(name: str, low: float, high: float) -> None:
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise ValueError(f"{name} must lie in [{low:g}, {high:g}], got {value:g}")

        check("cars", 1, 5000)
        check("duration_s", 1.0, 86400.0)
        check("order_rate_per_h", 0.0, 1e5)
        check("route_pool", 1, 5000)
        check("stagger_s", 0.0, 3600.0)
        check("drain_s", 0.0, 86400.0)
        check("radius_m", 1.0, MAX_RADIUS_M)
        check("min_remaining_route_m", 0.0, 1e5)
        check("max_candidates", 1, 50)
        check("drones_per_car", 1, 100)
        check("turnaround_s", 0.0, 86400.0)
        check("max_attempts", 1, 100)
        check("order_timeout_s", 0.0, 86400.0)
        if not self.depots:
            raise ValueError("give at least one depot: [[fleet.depots]] name, drones, position_m")
        names = [d.name for d in self.depots]
        if len(set(names)) != len(names):
            raise ValueError(f"depot names must be unique, got {names}")
        for order in self.orders:
            if order.depot not in names:
                raise ValueError(
                    f"order at {order.release_s:g} s names depot {order.depot!r}; "
                    f"the depots are {', '.join(names)}"
                )
        if self.order_rate_per_h == 0.0 and not self.orders:
            raise ValueError("no orders: give order_rate_per_h > 0 or list [[fleet.orders]]")

    @property
    def drones(self) -> int:
        return sum(d.drones for d in self.depots)


@dataclass(frozen=True)
class FleetScenario:
    """A validated fleet scenario: the mission scenario (drone type, planner, risk, SUMO
    world) and the fleet."""

    scenario: Scenario
    fleet: FleetConfig

    @property
    def name(self) -> str:
        return self.scenario.name


def load_fleet_scenario(
    path: str | FsPath, overrides: dict[str, Any] | None = None
) -> FleetScenario:
    """Read and validate a fleet scenario file (its `base` chain resolved); `overrides` are
    dotted keys applied first."""
    data = apply_overrides(read_scenario(path), overrides or {})
    return parse_fleet_scenario(data, str(path))


def parse_fleet_scenario(data: dict[str, Any], source: str) -> FleetScenario:
    data = dict(data)
    table = data.pop("fleet", None)
    if not isinstance(table, dict):
        raise ScenarioError(
            f"{source}: missing table [fleet]; a fleet scenario gives cars, duration_s, "
            "order_rate_per_h (or [[fleet.orders]]) and [[fleet.depots]]"
        )
    scenario = parse_scenario(data, source)
    if scenario.world != "sumo":
        raise ScenarioError(f"{source}: a fleet runs on world = 'sumo', not {scenario.world!r}")
    if scenario.history.kind not in ("speed_limits", "network"):
        raise ScenarioError(
            f"{source} [history]: a fleet's cars drive routes drawn by seed, so kind must be "
            "'speed_limits' (the route's own limits) or 'network' (composed from the "
            f"network's speed table), not {scenario.history.kind!r}"
        )
    reg = scenario.regression
    if reg.prior_source == "history" or (reg.model == "calibrated" and reg.spread == "profile"):
        raise ScenarioError(
            f"{source} [regression]: a fleet has no profile file per route; use "
            "prior_source = 'config' and spread = 'network'"
        )
    if not scenario.planner.variant.uses_ocp:
        raise ScenarioError(
            f"{source} [planner]: the dispatcher chooses by the OCP's plans; kind "
            f"{scenario.planner.kind!r} has none"
        )
    fleet = from_table(FleetConfig, table, f"{source} [fleet]", strict=False)
    return FleetScenario(scenario, fleet)
