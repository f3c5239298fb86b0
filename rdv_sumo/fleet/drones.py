"""The drones of the depots: where each is, whether it is flying a mission, and when a landed
one is ready again (turnaround, battery full)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from rdv_sumo.core.uas import UASConfig
from rdv_sumo.fleet.config import FleetConfig
from rdv_sumo.fleet.orders import Order
from rdv_sumo.mission.loop import Mission


@dataclass
class Drone:
    """One drone: its depot and drone type (S = S_L = S_A = the depot), its mission and order
    while it flies one, and the time (s, fleet clock) it is ready again once landed.  `energy_J`
    is the battery now (J); `retired`: a battery failure or its mission's error took it out
    of service."""

    drone_id: str
    depot: str
    uas: UASConfig
    ready_at_s: float = 0.0
    energy_J: float = math.nan
    mission: Mission | None = None
    order: Order | None = None
    car: str = ""
    mission_start_s: float = 0.0
    mission_energy0_J: float = 0.0  # the battery when its mission began (J)
    retired: bool = False
    returning: bool = False  # its mission's time ran out away from the depot: flying home
    airborne_steps: int = 0

    def __post_init__(self) -> None:
        self.energy_J = self.uas.initial_energy_J

    @property
    def flying(self) -> bool:
        return self.mission is not None

    def ready(self, t_s: float) -> bool:
        return not self.retired and self.mission is None and t_s >= self.ready_at_s - 1e-9

    @property
    def position_m(self) -> tuple[float, float]:
        if self.mission is not None:
            x, y = self.mission.uas.position_m
            return float(x), float(y)
        return self.uas.start_m


def make_drones(
    fleet: FleetConfig, uas: UASConfig, positions: dict[str, tuple[float, float]]
) -> list[Drone]:
    """Every depot's drones, named DEPOT-i, at their depot (`positions`: network m)."""
    drones = []
    for depot in fleet.depots:
        xy = positions[depot.name]
        at_depot = dataclasses.replace(uas, start_m=xy, landing_m=xy, abort_m=xy)
        drones += [Drone(f"{depot.name}-{i}", depot.name, at_depot) for i in range(depot.drones)]
    return drones
