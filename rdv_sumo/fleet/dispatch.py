"""The dispatcher: gives a queued order a ready drone of its depot and a candidate car.

A car is a candidate when its route ends within R of the order's destination, at least
`min_remaining_route_m` of it is still ahead, its belief has learned at least the mission's
warm-up samples, and fewer than `drones_per_car` drones are on their way to it.  For the
nearest `max_candidates` candidates the drone's own planner plans the mission's first step
(the OCP and the risk check, exactly as the mission will); among the plans that are feasible,
not decided against and whose ρ is within the risk threshold, the cheapest (energy of legs
1-3) wins, and that mission, already one step flown, is the one the drone flies.  A car whose
ρ is over the threshold before any plan is made (the flyable worst case reads no plan) is not
planned for: no plan could make it acceptable (measured on a Berlin fleet: half the candidate
cars, each a cold solve).  The reason names every candidate's plan.  A car whose plan was not
acceptable is planned for again for the same order only after a while (`REPLAN_CAR_S`): its
prediction changes slowly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rdv_sumo.fleet.cars import CarModel
from rdv_sumo.fleet.config import FleetConfig
from rdv_sumo.fleet.drones import Drone
from rdv_sumo.fleet.orders import Order
from rdv_sumo.mission.loop import Mission

REPLAN_CAR_S = 30.0


@dataclass(frozen=True)
class Choice:
    """The dispatcher's answer: the car, the mission (one step flown) and why."""

    car_id: str
    mission: Mission
    reason: str


@dataclass(frozen=True)
class Eligible:
    """The cars that may take an order this step (any order): active, learned long enough,
    enough route ahead; their ids and route ends (m, (n, 2))."""

    car_ids: tuple[str, ...]
    ends_m: np.ndarray


def eligible(models: dict[str, CarModel], fleet: FleetConfig, min_samples: int) -> Eligible:
    ids, ends = [], []
    for car_id, m in models.items():
        obs = m.obs
        if obs is None or not obs.car_active or m.samples < min_samples:
            continue
        if m.car.path.length_m - obs.theta_meas_m < fleet.min_remaining_route_m:
            continue
        ids.append(car_id)
        ends.append(m.car.end_xy_m)
    return Eligible(tuple(ids), np.asarray(ends, dtype=float).reshape(-1, 2))


def candidates(
    order: Order,
    cars: Eligible,
    load: dict[str, int],
    fleet: FleetConfig,
    exclude: set[str] | frozenset[str] = frozenset(),
) -> list[str]:
    """The candidate cars for `order` but `exclude`: route end within R of the destination,
    fewer than `drones_per_car` drones on the way; nearest first, at most `max_candidates`."""
    if not cars.car_ids:
        return []
    d = np.hypot(*(cars.ends_m - np.asarray(order.destination_m)).T)
    found = []
    for i in np.flatnonzero(d <= fleet.radius_m):
        car_id = cars.car_ids[i]
        if car_id not in exclude and load.get(car_id, 0) < fleet.drones_per_car:
            found.append((float(d[i]), car_id))
    found.sort()
    return [c for _, c in found[: fleet.max_candidates]]


def choose(
    drone: Drone,
    cars: list[str],
    mission_for: Callable[[Drone, str], Mission],
    max_risk_J: float,
) -> tuple[Choice | None, str, int]:
    """Plan the first step towards each car; the cheapest acceptable plan, or None, why, and
    how many cars were planned for.  A car whose risk is over the threshold before any plan
    is made (`Mission.risk_before_planning_J`: the ρ the step would log) is not planned for:
    no plan could make it acceptable."""
    best: tuple[float, str, Mission] | None = None
    notes = []
    planned = 0
    for car_id in cars:
        mission = mission_for(drone, car_id)
        before = mission.risk_before_planning_J()
        if before is not None and not any(math.isfinite(r) and r <= max_risk_J for r in before):
            notes.append(f"{car_id}: rho={before[0]:.0f} J over {max_risk_J:g} J, not planned")
            continue
        mission.step()
        planned += 1
        plan, row = mission.last_plan, mission.result().log[-1]
        rho = row.rho_J
        if plan is None or not plan.ok:
            notes.append(f"{car_id}: no plan ({plan.status if plan else 'none'})")
            continue
        energy = plan.mission_energy_J
        if mission.phase in ("aborting", "done"):
            why = mission.decision.reason if mission.decision else "aborts"
            notes.append(f"{car_id}: E={energy:.0f} J, decided abort ({why})")
            continue
        if not (math.isfinite(rho) and rho <= max_risk_J):
            notes.append(f"{car_id}: E={energy:.0f} J, rho={rho:.0f} J over {max_risk_J:g} J")
            continue
        notes.append(f"{car_id}: E={energy:.0f} J, rho={rho:.0f} J")
        if best is None or energy < best[0]:
            best = (energy, car_id, mission)
    if best is None:
        return None, "; ".join(notes) or "no candidate car", planned
    energy, car_id, mission = best
    reason = f"cheapest acceptable plan: {car_id} (E={energy:.0f} J) of [{'; '.join(notes)}]"
    return Choice(car_id, mission, reason), reason, planned
