"""Re-planning when the car changes route (`[mission] reroute = "replan"`).

The world's path is already the new route (the edges driven, then the new ones: θ runs on).
The history for it is composed from where the car is, as the scenario's `[history]` composes
a route's (the network table; the speed limits otherwise: a per-route profile file knows only
its own route), and spliced after the history so far, so that the samples learned keep the
speeds they were learned with.  The regression, its learned noise, the process spread and the
residual shape are kept: they describe the driver and the network, not the route.  The planner
forks onto the new route's tables (`RendezvousPlanner.on_route`: no compile where the sizes
match).
"""

from __future__ import annotations

from collections.abc import Callable

from rdv_sumo.core.planner import RendezvousPlanner
from rdv_sumo.core.profile import HistoricalProfile, TabulatedProfile, splice_profiles
from rdv_sumo.core.regression import Psi
from rdv_sumo.mission.loop import Rerouter
from rdv_sumo.mission.network_profiles import (
    compose_for_world,
    limits_under_way,
    table_for_mission,
)
from rdv_sumo.mission.scenario import Scenario
from rdv_sumo.worlds.base import Observation, World


def make_rerouter(
    scenario: Scenario, world: World, psi_of: Callable[[HistoricalProfile], Psi]
) -> Rerouter | None:
    """The mission's re-planner on `world` (None for a world whose car keeps its route);
    `psi_of` makes the mission's ψ of a history (`build.make_mission_psi`)."""
    if not hasattr(world, "geometry"):
        return None

    def reroute(
        obs: Observation, planner: RendezvousPlanner, profile: HistoricalProfile
    ) -> tuple[RendezvousPlanner, HistoricalProfile]:
        new = _profile_under_way(scenario, world, obs)
        if isinstance(profile, TabulatedProfile):
            new = splice_profiles(profile, new, obs.car_time_s)
        return planner.on_route(world.path, psi_of(new)), new

    return reroute


def _profile_under_way(scenario: Scenario, world: World, obs: Observation) -> TabulatedProfile:
    """θ̇_h(t) of the world's (new) route from where `obs` has the car."""
    if scenario.history.kind == "network":
        table, _ = table_for_mission(scenario, world, progress=False)
        return compose_for_world(scenario, world, table, under_way=obs)
    return limits_under_way(world, obs)
