"""Orders: when they appear, where, and what became of them.

An order's life: queued at its depot → flying (a drone and a car assigned) → dropped (the
parcel is on the car) → delivered (the car reached its route's end).  An attempt that aborts
sends the order back to the queue until it has been tried `max_attempts` times (then aborted);
an order that waits `order_timeout_s` in the queue is missed; a drone's failure fails it; a
car that leaves its route otherwise than by arriving, with the parcel on board, fails it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rdv_sumo.fleet.config import FleetConfig
from rdv_sumo.fleet.records import OrderOutcome, OrderRecord

Status = OrderOutcome | str  # "queued" | "flying" | "dropped" while open


@dataclass
class Order:
    """One order's state (s on the fleet's clock, m, J)."""

    order_id: int
    release_time_s: float
    depot: str
    destination_m: tuple[float, float]
    status: Status = "queued"
    queued_since_s: float = 0.0
    attempts: int = 0
    car: str = ""
    drone: str = ""
    decision: str = ""
    reason: str = ""
    drop_time_s: float = math.nan
    delivery_time_s: float = math.nan
    energy_J: float = 0.0
    dispatch: str = ""
    planned_at_s: dict[str, float] = field(default_factory=dict)  # car → when last planned for

    def __post_init__(self) -> None:
        self.queued_since_s = self.release_time_s

    def close(self, outcome: OrderOutcome, reason: str) -> None:
        self.status, self.reason = outcome, reason

    @property
    def is_open(self) -> bool:
        return self.status in ("queued", "flying", "dropped")

    def record(self) -> OrderRecord:
        return OrderRecord(
            order_id=self.order_id,
            release_time_s=self.release_time_s,
            depot=self.depot,
            destination_x_m=float(self.destination_m[0]),
            destination_y_m=float(self.destination_m[1]),
            car=self.car,
            drone=self.drone,
            attempts=self.attempts,
            decision=self.decision,
            outcome="open" if self.is_open else self.status,  # type: ignore[arg-type]
            reason=(
                f"still {self.status} at the end"
                + (f" (last: {self.reason})" if self.reason else "")
                if self.is_open
                else self.reason
            ),
            drop_time_s=self.drop_time_s,
            delivery_time_s=self.delivery_time_s,
            energy_J=self.energy_J,
            dispatch=self.dispatch,
        )


def order_schedule(
    fleet: FleetConfig, rng: np.random.Generator, road_points: np.ndarray
) -> list[Order]:
    """The listed orders and the Poisson ones (rate over all depots, each at a uniformly drawn
    depot), in release order; `road_points` are the candidate destinations, drawn on the roads
    by the caller, one per Poisson order in turn (as many as it may need)."""
    specs = [(o.release_s, o.depot, tuple(map(float, o.destination_m))) for o in fleet.orders]
    if fleet.order_rate_per_h > 0:
        rate_per_s = fleet.order_rate_per_h / 3600.0
        t, k = 0.0, 0
        names = [d.name for d in fleet.depots]
        while True:
            t += float(rng.exponential(1.0 / rate_per_s))
            if t >= fleet.duration_s or k >= len(road_points):
                break
            depot = names[int(rng.integers(len(names)))]
            specs.append((t, depot, (float(road_points[k][0]), float(road_points[k][1]))))
            k += 1
    specs.sort(key=lambda s: s[0])
    return [Order(i, t, depot, dest) for i, (t, depot, dest) in enumerate(specs)]


def poisson_bound(fleet: FleetConfig) -> int:
    """Enough destinations for the Poisson orders (mean + 10 sd + 10)."""
    mean = fleet.order_rate_per_h * fleet.duration_s / 3600.0
    return int(mean + 10.0 * math.sqrt(mean) + 10)
