"""Building a mission from a validated scenario, and running it: the world from the registry,
the profile, the prior, ψ and the planner, each made once."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from rdv_sumo.compiled import default_compiler
from rdv_sumo.core.path import Path
from rdv_sumo.core.planner import RendezvousPlanner
from rdv_sumo.core.profile import HistoricalProfile, LinearDecayProfile
from rdv_sumo.core.regression import (
    BayesianLinearRegression,
    Posterior,
    Psi,
    make_psi,
    profile_weights,
)
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.spread import NoiseScale, ProcessSpread
from rdv_sumo.core.uas import UASConfig
from rdv_sumo.errors import UserError
from rdv_sumo.mission.loop import Mission, MissionResult
from rdv_sumo.mission.network_profiles import network_profile_for_mission
from rdv_sumo.mission.profiles import (
    prior_for_mission,
    profile_for_mission,
    shape_for_mission,
    spread_for_mission,
)
from rdv_sumo.mission.records import MissionSummary
from rdv_sumo.mission.reroute import make_rerouter
from rdv_sumo.mission.run_files import run_files
from rdv_sumo.mission.scenario import Scenario
from rdv_sumo.worlds.base import World, WorldError
from rdv_sumo.worlds.registry import WORLDS


def make_world(
    scenario: Scenario, seed: int, gui: bool = False, profile: HistoricalProfile | None = None
) -> World:
    """The scenario's world (its registry entry), seeded; `profile` overrides the paper's
    linear-decay profile for a world that draws its car from one."""
    h = scenario.history
    if profile is None and h.kind == "linear_decay":
        profile = LinearDecayProfile(h.initial_speed_mps, h.decay_time_s)
    return WORLDS[scenario.world].make(
        scenario.world_config,
        seed,
        scenario.mission.time_step_s,
        scenario.measurement,
        profile,
        gui,
    )


def resolve_uas(scenario: Scenario, world: World) -> UASConfig:
    """UAS positions in the world's metres, lon/lat converted; reject a start off the map."""
    uas = scenario.uas
    if scenario.uas_lonlat:
        to_xy = getattr(world, "lonlat_to_xy", None)
        if to_xy is None:
            raise WorldError(
                f"{scenario.source} [uas]: this world has no geo-reference; "
                f"give start_m/landing_m/abort_m in metres"
            )
        uas = dataclasses.replace(uas, **{k: tuple(to_xy(*ll)) for k, ll in scenario.uas_lonlat})
    bounds = getattr(world, "bounds_m", None)
    if bounds is not None:
        xmin, ymin, xmax, ymax = bounds
        for name in ("start_m", "landing_m", "abort_m"):
            x, y = getattr(uas, name)
            if not (xmin <= x <= xmax and ymin <= y <= ymax):
                raise WorldError(
                    f"{scenario.source} [uas]: {name} = ({x:.1f}, {y:.1f}) lies outside the "
                    f"network bounds x ∈ [{xmin:.0f}, {xmax:.0f}], y ∈ [{ymin:.0f}, {ymax:.0f}]; "
                    f"move it onto the map"
                )
    return uas


def load_profile(scenario: Scenario, world: World) -> HistoricalProfile:
    h = scenario.history
    if h.kind == "linear_decay":
        return LinearDecayProfile(h.initial_speed_mps, h.decay_time_s)
    if h.kind == "speed_limits":
        return world.default_profile()
    if h.kind == "network":
        return network_profile_for_mission(scenario, world)
    return profile_for_mission(scenario, world)


def make_regression(
    scenario: Scenario, world: World, profile: HistoricalProfile
) -> BayesianLinearRegression:
    """The BLR at its prior: the scenario's, the profile file's, or (no learning) the
    historical profile itself with no weight uncertainty."""
    m = scenario.mission
    basis = scenario.regression.make_basis()
    if scenario.planner.variant.profile_prior:
        speeds = np.asarray(profile.mean(np.arange(0.0, m.max_duration_s, m.time_step_s)))
        w_h = profile_weights(basis, np.linspace(speeds.min() - 1.0, speeds.max() + 1.0, 50))
        prior = Posterior(w_h, 1e-9 * np.eye(basis.dim), 0)
    elif scenario.regression.prior_source == "history":
        prior = prior_for_mission(scenario, world, basis)
    else:
        prior = scenario.regression.prior()
    return BayesianLinearRegression(basis, prior, scenario.measurement.speed_noise_std_mps)


def make_mission_psi(
    scenario: Scenario, profile: HistoricalProfile, warmup_s: float | None = None
) -> Psi:
    """ψ covering every time a plan may query: the warm-up (`warmup_s`, default the
    scenario's warm-up steps), the whole mission and a horizon."""
    m = scenario.mission
    if warmup_s is None:
        warmup_s = m.warmup_steps * m.time_step_s
    horizon = warmup_s + m.max_duration_s + scenario.planner.horizon_s + 60.0
    return make_psi(scenario.regression.make_basis(), profile, horizon, m.time_step_s)


def make_planner(
    scenario: Scenario,
    uas: UASConfig,
    path: Path,
    psi: Psi,
    spread: ProcessSpread,
    shape: ResidualShape | None = None,
) -> RendezvousPlanner:
    """The scenario's planner on `path` (its CasADi problem built here, once); `shape` the
    calibrated model's residual shape, if any (`shape_for_mission`)."""
    return RendezvousPlanner(
        scenario.planner,
        uas,
        path,
        psi,
        scenario.regression.make_basis().dim,
        scenario.risk.confidence_z,
        spread,
        scenario.risk.worst_case,
        shape,
        default_compiler(),
    )


def make_noise_scale(scenario: Scenario) -> NoiseScale | None:
    """The calibrated model's learned noise at its prior (None for the paper's model)."""
    reg = scenario.regression
    if reg.model != "calibrated":
        return None
    return NoiseScale.prior(scenario.measurement.speed_noise_std_mps, reg.noise_prior_samples)


def build_mission(scenario: Scenario, world: World, profile: HistoricalProfile) -> Mission:
    """Everything below the world, wired once (the planner is built here, once)."""
    uas = resolve_uas(scenario, world)
    regression = make_regression(scenario, world, profile)
    psi = make_mission_psi(scenario, profile)
    planner = make_planner(
        scenario,
        uas,
        world.path,
        psi,
        spread_for_mission(scenario, world),
        shape_for_mission(scenario, world),
    )
    return Mission(
        world,
        planner,
        regression,
        profile,
        uas,
        scenario.risk,
        scenario.mission,
        theta_var_m2=scenario.measurement.position_noise_std_m**2,
        noise_scale=make_noise_scale(scenario),
        rerouter=make_rerouter(scenario, world, lambda p: make_mission_psi(scenario, p)),
    )


def run_scenario(
    scenario: Scenario,
    seed: int | None = None,
    gui: bool = False,
    on_step: Callable[[float], None] | None = None,
) -> MissionResult:
    """Build the world and the mission, fly it, close the world.  The result carries the
    run-folder files that describe the flight (`run_files`: scenario.json, route.parquet);
    `on_step(t_s)` is called after each step flown (`Mission.run`).

    A scenario that cannot be built or run (a bad edge id, a route that does not connect, a
    start off the map, a missing profile) gives outcome "error" with the reason: no traceback.
    """
    seed = scenario.seed if seed is None else seed
    head = dict(scenario=scenario.name, seed=seed, planner_kind=scenario.planner.kind)
    world: World | None = None
    try:
        world = make_world(scenario, seed, gui)
        profile = load_profile(scenario, world)
        mission = build_mission(scenario, world, profile)
        result = mission.run(on_step)
        report = world.summary()
        result.run_files = run_files(scenario, seed, world, mission.uas_config)
    except UserError as err:
        return MissionResult(MissionSummary(outcome="error", reason=str(err), **head))
    finally:
        if world is not None:
            world.close()
    result.record = dataclasses.replace(result.record, world_report=report, **head)
    return result
