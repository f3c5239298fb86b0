"""The schemas of a fleet run's outputs, defined once: `OrderRecord` is one row of
orders.parquet, `TrackRecord` one row of tracks.parquet (every drone at every step),
`FleetSummary` is summary.json."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

OrderOutcome = Literal["delivered", "aborted", "missed", "failed", "open"]


@dataclass(frozen=True)
class OrderRecord:
    """One order as it ended (s on the fleet's clock, which starts at 0; m; J).

    car, drone: of its last attempt ('' when none was made); decision: that attempt's
    ("proceed" | "abort" | "" when undecided or never flown); drop_time_s: when the parcel went
    onto the car; delivery_time_s: when that car reached its route's end; energy_J: what every
    attempt for it cost the drones; dispatch: why the car was chosen (the candidates' plans)."""

    order_id: int
    release_time_s: float
    depot: str
    destination_x_m: float
    destination_y_m: float
    car: str
    drone: str
    attempts: int
    decision: str
    outcome: OrderOutcome
    reason: str
    drop_time_s: float
    delivery_time_s: float
    energy_J: float
    dispatch: str


@dataclass(frozen=True)
class TrackRecord:
    """One drone at the start of one step (s, m, J).  phase: the mission's (deciding,
    committed, landing, aborting), 'returning' (its mission's time ran out: flying home),
    'landed' (at its depot, ready), 'turnaround' (landed, not ready yet) or 'retired'."""

    time_s: float
    drone: str
    x_m: float
    y_m: float
    energy_J: float
    phase: str
    order_id: int
    car: str


@dataclass(frozen=True)
class FleetSummary:
    """What a fleet run came to: orders by outcome, rates (per hour of the order window),
    energy (J), utilisation (the share of drone-time airborne), the most missions flown at
    once, battery failures (energy < 0, or a drone not landed at the end), timings (s)."""

    scenario: str
    seed: int
    cars: int
    depots: int
    drones: int
    duration_s: float
    fleet_time_s: float
    orders: int
    delivered: int
    aborted: int
    missed: int
    failed: int
    open: int
    deliveries_per_hour: float
    energy_per_delivery_J: float | None
    drone_utilisation: float
    concurrent_missions_max: int
    missions_flown: int
    battery_failures: int
    planner_builds: int
    planner_build_s_median: float | None
    wall_time_s: float
    world: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """The summary.json entries; timings that vary from run to run are left out, so the
        same scenario and seed give the same bytes."""
        out = dataclasses.asdict(self)
        for volatile in ("wall_time_s", "planner_build_s_median"):
            out.pop(volatile)
        return out
