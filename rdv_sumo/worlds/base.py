"""The interface between the mission and whatever drives the car (a formula or SUMO)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from rdv_sumo.core.path import Path
from rdv_sumo.core.profile import HistoricalProfile
from rdv_sumo.errors import UserError


class WorldError(UserError):
    """A world could not be built or run as configured; the message names the fix."""


@dataclass(frozen=True)
class Observation:
    """What one step of a world reports about the target car.

    world_time_s: the world's own clock (SUMO's simulation time), s.
    car_time_s: time since the car started along its route, the historical profile's clock, s.
    theta_*: position along the route (m) and speed along it (m/s), true and as measured.
    car_xy_m is the true position (SUMO's, in its lane), car_xy_meas_m the measured one.
    car_active: False once the car has left the route (arrived, teleported, removed); then
    `event` says which and the θ fields hold the last known values.
    route_version: how many times the car's route has changed (0: the route it started on,
    known in advance); `route_ahead` its edges from the one the car is on (a world of edges).
    After a change the world's `path` is the new route, θ continuing along it.
    """

    world_time_s: float
    car_time_s: float
    theta_true_m: float
    theta_dot_true_mps: float
    theta_meas_m: float
    theta_dot_meas_mps: float
    car_xy_m: tuple[float, float]
    car_active: bool = True
    event: str = ""
    car_xy_meas_m: tuple[float, float] | None = None  # as the UAS measures it (GNSS), m
    route_version: int = 0
    route_ahead: tuple[str, ...] = ()


class World(Protocol):
    """Advance the car one step at a time.  Implementations: synthetic (paper road), SUMO."""

    @property
    def path(self) -> Path:
        """The car's route p(θ), known to the UAS in advance."""

    @property
    def time_step_s(self) -> float: ...

    def reset(self) -> Observation:
        """Start the world; the car is on its route.  Returns the first observation."""

    def step(self) -> Observation:
        """Advance exactly one time step."""

    def default_profile(self) -> HistoricalProfile:
        """A historical profile for the route when the scenario names none."""

    def render(
        self,
        uas_xy_m: tuple[float, float],
        waypoints_m: list[tuple[float, float]],
        waiting_m: tuple[float, float] | None = None,
    ) -> None:
        """Show the UAS, its plan and the point where it waits for the car (a GUI world); a
        no-op elsewhere."""

    def summary(self) -> dict[str, Any]:
        """World-specific entries for summary.json (e.g. network, sumo_time_s)."""

    def close(self) -> None: ...
