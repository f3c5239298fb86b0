"""SumoWorld against the real SUMO (libsumo): geometry, determinism, faults, configuration.

Drives are short and the background demand light so the file stays well under two minutes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.core.path import PolylinePath
from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.worlds.base import Observation, WorldError
from rdv_sumo.worlds.sumo.route import RouteGeometry
from rdv_sumo.worlds.sumo.world import (
    TARGET_ID,
    DemandConfig,
    DriverConfig,
    SumoWorld,
    SumoWorldConfig,
    TargetConfig,
)

REPO = pathlib.Path(__file__).resolve().parent.parent
NOISE = MeasurementModel(speed_noise_std_mps=1.0, position_noise_std_m=0.5)
BERLIN_ROUTE = TargetConfig(origin_edge="-143308562#6", destination_edge="-314415495#0")
# Two blocks east, a left turn, two blocks north: lane changes and a left-turn internal junction.
GRID_ROUTE = TargetConfig(origin_edge="A1B1", destination_edge="C2C3")
LIGHT = DemandConfig(periods=((0.0, 900.0, 400.0),))
NO_TRAFFIC = DemandConfig(periods=())


@pytest.fixture(scope="module", autouse=True)
def network_cache(tmp_path_factory: pytest.TempPathFactory):
    """Generated networks go to a temporary cache, not the user's home."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RDV_SUMO_CACHE", str(tmp_path_factory.mktemp("net-cache")))
        yield


def grid_config(**changes) -> SumoWorldConfig:
    base = dict(network="grid", warmup_s=60.0, demand=LIGHT, target=GRID_ROUTE)
    base.update(changes)
    return SumoWorldConfig(**base)


def drive(world: SumoWorld, max_steps: int = 5000) -> list[Observation]:
    """reset() and step until the car is gone (or max_steps)."""
    observations = [world.reset()]
    while observations[-1].car_active and len(observations) < max_steps:
        observations.append(world.step())
    return observations


def along_and_across(
    path: PolylinePath, theta: float, xy: tuple[float, float]
) -> tuple[float, float]:
    """Offset of a SUMO position from path.position(θ): along the tangent and across it (m)."""
    d = np.asarray(xy) - path.position(theta)
    t = path.tangent(theta)
    return float(d @ t), float(t[0] * d[1] - t[1] * d[0])


def road_width_at(geometry: RouteGeometry, theta: float) -> float:
    """Width of the car lanes at θ: of the edge, or of the wider neighbour inside a junction."""
    spans = geometry.edge_spans
    for k, span in enumerate(spans):
        if span.theta_start_m - 1e-6 <= theta <= span.theta_end_m + 1e-6:
            return span.width_m
        if k + 1 < len(spans) and span.theta_end_m < theta < spans[k + 1].theta_start_m:
            return max(span.width_m, spans[k + 1].width_m)
    return max(s.width_m for s in spans)


def assert_follows_path(world: SumoWorld, observations: list[Observation]) -> None:
    """path.position(θ_true) is where SUMO reports the car: ≤ 1 m along, ≤ road width across."""
    active = [o for o in observations if o.car_active]
    assert len(active) > 20
    for obs in active:
        along, across = along_and_across(world.path, obs.theta_true_m, obs.car_xy_m)
        assert abs(along) <= 1.0, (obs, along)
        assert abs(across) <= road_width_at(world.geometry, obs.theta_true_m) + 0.2, (obs, across)
    thetas = np.array([o.theta_true_m for o in active])
    speeds = np.array([o.theta_dot_true_mps for o in active])
    dt = world.time_step_s
    # Continuous and consistent with the speed: SUMO moves by (new speed) × dt each step.  Where
    # the car passes onto a lane with another length/shape ratio within the step, the two parts
    # of the move are scaled differently, so only most steps match exactly.
    steps, expected = np.diff(thetas), speeds[1:] * dt
    assert np.all(steps >= -1e-6)
    assert np.all(steps <= 1.5 * np.maximum(speeds[:-1], speeds[1:]) * dt + 0.1)
    assert np.mean(np.isclose(steps, expected, rtol=0.02, atol=0.05)) > 0.9


# --- the geometry on every step --------------------------------------------------------------


@pytest.mark.sumo
def test_grid_drive_follows_path_and_arrives() -> None:
    with SumoWorld(grid_config(), seed=2, time_step_s=0.5, measurement=NOISE) as world:
        observations = drive(world)
        assert_follows_path(world, observations)
        first, last = observations[0], observations[-1]
        assert first.car_active and first.theta_dot_true_mps == 0.0
        assert first.car_time_s == pytest.approx(0.5)  # one step after SUMO inserted the car
        assert first.world_time_s == pytest.approx(first.car_time_s + 60.0)
        assert [o.world_time_s for o in observations] == pytest.approx(
            [first.world_time_s + 0.5 * i for i in range(len(observations))]
        )
        assert last.event == "arrived" and not last.car_active
        assert last.theta_true_m > world.path.length_m - 10.0
        # After the car is gone the θ fields keep their last values, the clocks run on.
        after = world.step()
        assert (after.car_active, after.event) == (False, "arrived")
        assert after.theta_true_m == last.theta_true_m and after.car_xy_m == last.car_xy_m
        assert after.world_time_s == pytest.approx(last.world_time_s + 0.5)
        assert world.summary().sumo_time_s == pytest.approx(after.world_time_s)


@pytest.fixture(scope="module")
def berlin_run() -> dict:
    """One drive over the Berlin-Adlershof scenario route, plus geo checks while SUMO runs."""
    import libsumo

    config = SumoWorldConfig(
        warmup_s=60.0, demand=DemandConfig(periods=((0.0, 900.0, 600.0),)), target=BERLIN_ROUTE
    )
    world = SumoWorld(config, seed=11, time_step_s=1.0, measurement=NOISE)
    try:
        observations = drive(world)
        xs = [(500.0, 200.0), (1400.0, 700.0), (2300.0, 1500.0)]
        geo = [(xy, libsumo.simulation.convertGeo(*xy)) for xy in xs]  # SUMO's own x/y → lon/lat
        origin_lane = world.network.net.getEdge(BERLIN_ROUTE.origin_edge).getLane(0)
        dest_lane = world.network.net.getEdge(BERLIN_ROUTE.destination_edge).getLane(0)
        mids = [_lane_midpoint(origin_lane.getShape()), _lane_midpoint(dest_lane.getShape())]
        ends_lonlat = [libsumo.simulation.convertGeo(*xy) for xy in mids]
        summary = world.summary()
    finally:
        world.close()
    return dict(
        world=world, observations=observations, geo=geo, ends_lonlat=ends_lonlat, summary=summary
    )


def _lane_midpoint(shape: list[tuple[float, float]]) -> tuple[float, float]:
    path = PolylinePath(np.asarray(shape))
    return tuple(path.position(path.length_m / 2))  # type: ignore[return-value]


@pytest.mark.sumo
def test_berlin_drive_follows_path_and_arrives(berlin_run: dict) -> None:
    world, observations = berlin_run["world"], berlin_run["observations"]
    assert 1900 < world.path.length_m < 2100
    assert_follows_path(world, observations)
    assert observations[-1].event == "arrived"
    assert berlin_run["summary"].network == "berlin_adlershof"
    assert berlin_run["summary"].sumo_version.startswith("1.")


@pytest.mark.sumo
def test_lane_length_differs_from_shape_length() -> None:
    """In Ingolstadt SUMO's lane lengths exceed the drawn shapes by 13 m along this route: the
    odometer would place the car 13 m ahead of where SUMO draws it; θ must not."""
    import libsumo

    config = SumoWorldConfig(
        network="ingolstadt",
        warmup_s=0.0,
        demand=NO_TRAFFIC,
        target=TargetConfig(origin_edge="737320747#4", destination_edge="148050455#1"),
    )
    with SumoWorld(config, seed=0, time_step_s=0.5, measurement=NOISE) as world:
        observations = [world.reset()]
        depart_pos = libsumo.vehicle.getLanePosition(TARGET_ID)
        odometer_error = 0.0
        while observations[-1].car_active:
            obs = observations[-1]
            odo_theta = libsumo.vehicle.getDistance(TARGET_ID) + depart_pos
            odometer_error = max(
                odometer_error, abs(along_and_across(world.path, odo_theta, obs.car_xy_m)[0])
            )
            observations.append(world.step())
        assert_follows_path(world, observations)
        assert odometer_error > 5.0


# --- determinism -----------------------------------------------------------------------------


def _run_grid(seed: int, steps: int = 120) -> list[Observation]:
    with SumoWorld(grid_config(), seed=seed, time_step_s=0.5, measurement=NOISE) as world:
        observations = [world.reset()]
        observations += [world.step() for _ in range(steps)]
    return observations


@pytest.mark.sumo
def test_same_seed_same_observations_other_seed_differs() -> None:
    first, again, other = _run_grid(3), _run_grid(3), _run_grid(4)
    assert first == again
    assert [o.theta_true_m for o in first] != [o.theta_true_m for o in other]
    assert [o.theta_meas_m for o in first] != [o.theta_meas_m for o in other]


@pytest.mark.sumo
def test_same_seed_same_observations_in_another_process() -> None:
    code = (
        "import dataclasses, json\n"
        "from rdv_sumo.core.measurement import MeasurementModel\n"
        "from rdv_sumo.worlds.sumo.config import *\n"
        "from rdv_sumo.worlds.sumo.world import SumoWorld\n"
        f"config = {grid_config()!r}\n"
        f"world = SumoWorld(config, seed=3, time_step_s=0.5, measurement={NOISE!r})\n"
        "obs = [world.reset()] + [world.step() for _ in range(120)]\n"
        "world.close()\n"
        "print(json.dumps([dataclasses.astuple(o) for o in obs]))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
        env=dict(os.environ),
    )
    theirs = json.loads(proc.stdout)
    ours = json.loads(json.dumps([dataclasses.astuple(o) for o in _run_grid(3)]))
    assert theirs == ours


# --- faults ----------------------------------------------------------------------------------


@pytest.mark.sumo
def test_unknown_edge_is_a_clear_error() -> None:
    config = grid_config(target=TargetConfig(origin_edge="A1B1", destination_edge="Z9Z9"))
    with pytest.raises(WorldError, match=r"destination edge 'Z9Z9' does not exist"):
        SumoWorld(config, seed=0, time_step_s=0.5, measurement=NOISE)


@pytest.mark.sumo
def test_unconnected_route_is_a_clear_error() -> None:
    # 40191607#1 leaves Berlin-Adlershof to the north-west: nothing can be reached from it.
    config = SumoWorldConfig(
        target=TargetConfig(origin_edge="40191607#1", destination_edge=BERLIN_ROUTE.origin_edge)
    )
    with pytest.raises(WorldError, match=r"no route .* from edge '40191607#1'.*not connected"):
        SumoWorld(config, seed=0, time_step_s=0.5, measurement=NOISE)


@pytest.mark.sumo
def test_lonlat_outside_the_network_is_a_clear_error() -> None:
    config = SumoWorldConfig(
        target=TargetConfig(
            origin_lonlat=(13.40, 52.52),  # Berlin-Mitte
            destination_edge=BERLIN_ROUTE.destination_edge,
        )
    )
    with pytest.raises(WorldError, match=r"outside network osm\.net\.xml"):
        SumoWorld(config, seed=0, time_step_s=0.5, measurement=NOISE)


@pytest.mark.sumo
def test_lonlat_on_a_network_without_projection_is_a_clear_error() -> None:
    config = grid_config(target=TargetConfig(origin_lonlat=(13.5, 52.4), destination_edge="C2C3"))
    with pytest.raises(WorldError, match="not geo-referenced"):
        SumoWorld(config, seed=0, time_step_s=0.5, measurement=NOISE)


@pytest.mark.sumo
def test_teleport_ends_the_drive() -> None:
    # With a 3 s patience SUMO teleports the car at its first red light.
    config = grid_config(time_to_teleport_s=3.0, warmup_s=0.0, demand=NO_TRAFFIC)
    with SumoWorld(config, seed=0, time_step_s=1.0, measurement=NOISE) as world:
        last = drive(world)[-1]
    assert (last.car_active, last.event) == (False, "teleported")


@pytest.mark.sumo
def test_removed_car_ends_the_drive() -> None:
    import libsumo

    with SumoWorld(
        grid_config(demand=NO_TRAFFIC), seed=0, time_step_s=1.0, measurement=NOISE
    ) as world:
        world.reset()
        before = [world.step() for _ in range(5)][-1]
        libsumo.vehicle.remove(TARGET_ID)
        gone = world.step()
        assert (gone.car_active, gone.event) == (False, "removed")
        assert gone.theta_true_m == before.theta_true_m


# --- lon/lat, bounds, routes -----------------------------------------------------------------


@pytest.mark.sumo
def test_lonlat_to_xy_matches_sumo(berlin_run: dict) -> None:
    world = berlin_run["world"]
    for (x, y), (lon, lat) in berlin_run["geo"]:
        assert world.lonlat_to_xy(lon, lat) == pytest.approx((x, y), abs=0.01)
    xmin, ymin, xmax, ymax = world.bounds_m
    assert (xmin, ymin) == pytest.approx((0.0, 0.0)) and xmax > 2000 and ymax > 3000
    pts = world.path.points_m
    assert np.all(
        (pts[:, 0] >= xmin) & (pts[:, 0] <= xmax) & (pts[:, 1] >= ymin) & (pts[:, 1] <= ymax)
    )


@pytest.mark.sumo
def test_route_from_lonlat(berlin_run: dict) -> None:
    origin, destination = berlin_run["ends_lonlat"]
    config = SumoWorldConfig(
        target=TargetConfig(origin_lonlat=origin, destination_lonlat=destination)
    )
    world = SumoWorld(config, seed=0, time_step_s=1.0, measurement=NOISE)
    assert world.route_edges[0] == BERLIN_ROUTE.origin_edge
    assert world.route_edges[-1] == BERLIN_ROUTE.destination_edge


@pytest.mark.sumo
def test_route_drawn_by_seed_is_long_and_reproducible() -> None:
    config = SumoWorldConfig(
        target=TargetConfig(min_route_length_m=1500.0, max_route_length_m=3000.0)
    )
    a = SumoWorld(config, seed=5, time_step_s=1.0, measurement=NOISE)
    b = SumoWorld(config, seed=5, time_step_s=1.0, measurement=NOISE)
    assert a.route_edges == b.route_edges
    length = sum(a.network.net.getEdge(e).getLength() for e in a.route_edges)
    assert 1500.0 <= length <= 3000.0


@pytest.mark.sumo
def test_default_profile_walks_the_route(berlin_run: dict) -> None:
    world = berlin_run["world"]
    profile = world.default_profile()
    assert isinstance(profile, TabulatedProfile)
    # The car departs from rest, and the world first reports it one step later (car time
    # = dt): the profile runs on that same clock.
    assert profile.t_s[0] == pytest.approx(world.time_step_s)
    assert profile.mean(world.time_step_s) == pytest.approx(0.0)
    factor = max(d.speed_factor for d in world.drivers)
    assert np.all(profile.mean_mps <= 13.89 * factor * 1.05)
    # Integrating the profile drives the route from the depart position to its end.
    travelled = np.trapezoid(profile.mean_mps, profile.t_s)
    assert travelled == pytest.approx(world.path.length_m - 5.1, abs=15.0)
    assert np.all(profile.std(profile.t_s) >= 0.0)


# --- lifecycle -------------------------------------------------------------------------------


@pytest.mark.sumo
def test_close_is_idempotent_and_removes_files() -> None:
    world = SumoWorld(grid_config(), seed=0, time_step_s=0.5, measurement=NOISE)
    with pytest.raises(WorldError, match="before reset"):
        world.step()
    world.reset()
    work_dir = world.work_dir
    assert work_dir is not None and any(work_dir.glob("*.rou.xml"))
    world.render((100.0, 100.0), [(0.0, 0.0), (50.0, 50.0)])  # headless: nothing to draw
    world.close()
    world.close()
    assert not work_dir.exists() and world.work_dir is None
    with pytest.raises(WorldError, match="after close"):
        world.step()


@pytest.mark.sumo
def test_reset_twice_repeats_the_run() -> None:
    with SumoWorld(grid_config(), seed=1, time_step_s=0.5, measurement=NOISE) as world:
        first = [world.reset()] + [world.step() for _ in range(30)]
        second = [world.reset()] + [world.step() for _ in range(30)]
    assert first == second


@pytest.mark.sumo
def test_one_simulation_per_process() -> None:
    with SumoWorld(grid_config(), seed=0, time_step_s=0.5, measurement=NOISE) as first:
        first.reset()
        with SumoWorld(grid_config(), seed=1, time_step_s=0.5, measurement=NOISE) as second:
            with pytest.raises(WorldError, match="already running"):
                second.reset()
            first.close()
            assert second.reset().car_active


@pytest.mark.sumo
def test_a_run_prints_nothing(capfd: pytest.CaptureFixture[str]) -> None:
    with SumoWorld(grid_config(), seed=0, time_step_s=0.5, measurement=NOISE) as world:
        drive(world, max_steps=200)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


@pytest.mark.sumo
@pytest.mark.skipif(
    bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")),
    reason="a display is available",
)
def test_gui_without_display_is_a_clear_error() -> None:
    with SumoWorld(grid_config(), seed=0, time_step_s=0.5, measurement=NOISE, gui=True) as world:
        with pytest.raises(WorldError, match="no display"):
            world.reset()


# --- configuration (no SUMO) -----------------------------------------------------------------


def test_config_range_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"sumo\.drivers\.sigma_min must be in \[0, 1\]"):
        DriverConfig(sigma_min=1.5)
    with pytest.raises(ValueError, match=r"sumo\.demand\.periods\[0\] end_s"):
        DemandConfig(periods=((100.0, 50.0, 10.0),))
    with pytest.raises(ValueError, match=r"sumo\.warmup_s"):
        SumoWorldConfig(warmup_s=-1.0)
    with pytest.raises(ValueError, match="both an origin and a destination"):
        TargetConfig(origin_edge="A1B1")
    with pytest.raises(ValueError, match="not both"):
        TargetConfig(origin_edge="A1B1", origin_lonlat=(13.5, 52.4), destination_edge="C2C3")
    with pytest.raises(ValueError, match=r"sumo\.drivers\.tau_min_s .* must not exceed"):
        DriverConfig(tau_min_s=2.0, tau_max_s=1.0)


def test_config_accepts_toml_lists() -> None:
    demand = DemandConfig(periods=[[0, 600, 300], [600, 1200, 900]])  # as tomllib returns them
    assert demand.periods == ((0, 600, 300), (600, 1200, 900))
    target = TargetConfig(
        origin_lonlat=[13.5, 52.43], destination_lonlat=[13.55, 52.44], via_edges=["a", "b"]
    )
    assert target.origin_lonlat == (13.5, 52.43) and target.via_edges == ("a", "b")
    hash(SumoWorldConfig(demand=demand, target=target))  # frozen and hashable


def test_bad_seed_and_time_step_are_clear_errors() -> None:
    with pytest.raises(WorldError, match="seed"):
        SumoWorld(SumoWorldConfig(), seed=-1, time_step_s=0.5, measurement=NOISE)
    with pytest.raises(WorldError, match="multiple of 0.001 s"):
        SumoWorld(SumoWorldConfig(), seed=0, time_step_s=0.0005, measurement=NOISE)
    with pytest.raises(WorldError, match="tau"):
        SumoWorld(SumoWorldConfig(), seed=0, time_step_s=2.0, measurement=NOISE)


@pytest.mark.sumo
def test_the_car_departs_at_a_seeded_time_within_the_jitter() -> None:
    """depart_jitter_s: the car meets the lights at any phase, the same one for the same seed."""
    target = dataclasses.replace(GRID_ROUTE, depart_jitter_s=60.0)
    departs = {}
    for seed in (1, 2, 3, 1):
        world = SumoWorld(grid_config(target=target), seed=seed, time_step_s=0.5, measurement=NOISE)
        try:
            world.reset()
            departs.setdefault(seed, []).append(world.summary().target_depart_time_s)
        finally:
            world.close()
    assert departs[1][0] == departs[1][1]  # deterministic by seed
    first = [d[0] for d in departs.values()]
    assert len(set(first)) == 3  # and different across seeds
    assert all(60.0 <= d < 60.0 + 60.0 + 5.0 for d in first)
    assert all((d / 0.5) == int(d / 0.5) for d in first)  # on the step grid
