"""sumo-gui under a virtual display: the view on the mission, the drone in a screenshot, the GUI
run equal to the headless one; and the view's arithmetic without SUMO.

The GUI tests need a display: the one in DISPLAY, else an Xvfb this file starts.  Without
either they skip, except in CI (CI=true), where they fail: CI must show the GUI works.
"""

from __future__ import annotations

import dataclasses
import math
import os
import select
import shutil
import subprocess
import time

import numpy as np
import pytest
from PIL import Image

from rdv_sumo.cli.main import main
from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.errors import UserError
from rdv_sumo.fleet.config import load_fleet_scenario
from rdv_sumo.fleet.run import FleetRun, with_fleet
from rdv_sumo.mission.build import build_mission, load_profile, make_world
from rdv_sumo.mission.scenario import load_scenario, resolve_scenario_path, with_gui
from rdv_sumo.worlds.sumo import gui
from rdv_sumo.worlds.sumo.config import DemandConfig, SumoWorldConfig, TargetConfig
from rdv_sumo.worlds.sumo.world import SumoWorld

NOISE = MeasurementModel(speed_noise_std_mps=1.0, position_noise_std_m=0.5)
SCREEN = "1600x1000x24"  # larger than sumo-gui's window (gui.WINDOW_PX)


@pytest.fixture(scope="module")
def display():
    """A display for sumo-gui: DISPLAY's, else a private Xvfb (its number chosen by Xvfb)."""
    with pytest.MonkeyPatch.context() as mp:
        if os.environ.get("DISPLAY"):
            yield os.environ["DISPLAY"]
            return
        xvfb = shutil.which("Xvfb")
        if xvfb is None:
            why = "no DISPLAY and no Xvfb to make one (apt-get install xvfb)"
            if os.environ.get("CI") == "true":
                pytest.fail(f"CI must run the sumo-gui tests: {why}; .ci/run installs it")
            pytest.skip(why)
        read_fd, write_fd = os.pipe()
        proc = subprocess.Popen(
            [xvfb, "-displayfd", str(write_fd), "-screen", "0", SCREEN, "-nolisten", "tcp"],
            pass_fds=(write_fd,),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(write_fd)
        try:
            ready, _, _ = select.select([read_fd], [], [], 20.0)
            number = os.read(read_fd, 64).decode().strip() if ready else ""
            if not number:
                pytest.fail("Xvfb did not report a display number within 20 s")
            mp.setenv("DISPLAY", f":{number}")
            yield f":{number}"
        finally:
            proc.terminate()
            proc.wait(timeout=10)
            os.close(read_fd)  # only now: Xvfb quits when the pipe's reading end closes


class _Seen(Exception):
    """Stops a run once the test has seen what it needs."""


def _drone_pixels(png: str, centre_px: tuple[float, float], radius_px: float) -> tuple[int, int]:
    """(magenta pixels within `radius_px` of `centre_px`, magenta pixels in the image)."""
    rgb = np.asarray(Image.open(png).convert("RGB")).astype(int)
    magenta = np.all(rgb == np.array(gui.DRONE_RGBA[:3]), axis=2)
    rows, cols = np.nonzero(magenta)
    near = np.hypot(cols - centre_px[0], rows - centre_px[1]) <= radius_px
    return int(near.sum()), int(magenta.sum())


@pytest.mark.sumo
def test_a_mission_in_sumo_gui_shows_the_drone_on_the_route(display, tmp_path) -> None:
    """The default city mission in sumo-gui: the view is on the route and the depot, and a
    screenshot has the drone's magenta X where the drone is."""
    scenario = with_gui(load_scenario(resolve_scenario_path("berlin_adlershof")), True, 0.0)
    # A shorter warm-up and no departure jitter keep the test quick: sumo-gui draws every
    # step of the warm-up too.
    sumo = dataclasses.replace(
        scenario.world_config,
        warmup_s=60.0,
        target=dataclasses.replace(scenario.world_config.target, depart_jitter_s=0.0),
    )
    scenario = dataclasses.replace(scenario, world_config=sumo)
    world = make_world(scenario, scenario.seed, gui=True)
    try:
        mission = build_mission(scenario, world, load_profile(scenario, world))
        obs = world.reset()
        depot = tuple(map(float, mission.uas_config.start_m))
        world.render(depot, [])
        for _ in range(mission.config.warmup_steps):
            obs = world.step()
            mission._learn(obs)
        mission.start(obs)
        for _ in range(12):  # the drone is on its way, clear of the depot and the car
            assert mission.step()
            mission.observe(world.step())
        sim, view = world._sim, world._view
        shot = str(tmp_path / "gui.png")
        sim.gui.screenshot(gui.VIEW_ID, shot)
        drone = tuple(map(float, mission.uas.position_m))
        world.step()  # sumo-gui writes the screenshot during the next step
        (bx0, by0), (bx1, by1) = sim.gui.getBoundary(gui.VIEW_ID)
        drawn = set(sim.polygon.getIDList()), set(sim.poi.getIDList())
    finally:
        world.close()
    # The view shows the whole route and the depot, at a scale where streets can be read.
    route = world.geometry.path.points_m
    assert bx0 <= min(route[:, 0].min(), depot[0]) and max(route[:, 0].max(), depot[0]) <= bx1
    assert by0 <= min(route[:, 1].min(), depot[1]) and max(route[:, 1].max(), depot[1]) <= by1
    assert view.m_per_px <= gui.MAX_M_PER_PX
    assert {"rdv_uas", "rdv_route", "rdv_plan"} <= drawn[0]
    assert "rdv_depot_0" in drawn[1] and "rdv_wp_0" in drawn[1]
    assert math.dist(drone, depot) > 100.0  # really on its way
    width, height = Image.open(shot).size
    assert width > 1000 and height > 500  # sumo-gui's window, not a thumbnail
    centre = ((drone[0] - bx0) / (bx1 - bx0) * width, (by1 - drone[1]) / (by1 - by0) * height)
    near, total = _drone_pixels(shot, centre, radius_px=gui.DRONE_PX)
    # The X of DRONE_PX covers about 400 px; the car or a marker may hide a part of it.
    assert near >= 150, f"{near} drone pixels near {centre} (of {total} in the image)"
    assert near >= 0.9 * total  # and nothing else on the map has the drone's colour


@pytest.mark.sumo
def test_a_fleet_in_sumo_gui_shows_every_depot_and_the_flying_drones(display, tmp_path) -> None:
    fs = load_fleet_scenario(resolve_scenario_path("berlin_fleet"))
    sumo = dataclasses.replace(fs.scenario.world_config, warmup_s=30.0, gui_delay_ms=0.0)
    fs = dataclasses.replace(fs, scenario=dataclasses.replace(fs.scenario, world_config=sumo))
    fs = with_fleet(fs, cars=20, route_pool=30, stagger_s=10.0, duration_s=40.0, drain_s=0.0)
    fs = with_fleet(fs, order_rate_per_h=3600.0, turnaround_s=10.0)
    shot = str(tmp_path / "fleet.png")
    seen: dict[str, object] = {}

    def on_step(run: FleetRun) -> None:
        sim = run.world.sim
        if "flying" in seen and "boundary" not in seen:  # the screenshot is written now
            seen["boundary"] = sim.gui.getBoundary(gui.VIEW_ID)
            seen["area"] = run.world.base._view.area
            seen["polygons"] = set(sim.polygon.getIDList())
            seen["pois"] = set(sim.poi.getIDList())
            raise _Seen  # enough: the rest of the run is the headless fleet tests' business
        elif "flying" not in seen and sum(d.flying for d in run.drones) >= 2:
            # Drawn after the step that follows: take the picture a few steps on.
            seen.setdefault("first", run.t)
            if run.t >= seen["first"] + 5 * run.ts:
                seen["flying"] = {d.drone_id: tuple(d.position_m) for d in run.drones if d.flying}
                sim.gui.screenshot(gui.VIEW_ID, shot)

    run = FleetRun(fs, fs.scenario.seed, gui=True, on_step=on_step)
    with pytest.raises(_Seen):
        run.run()
    (bx0, by0), (bx1, by1) = seen["boundary"]
    for x, y in run.depots.values():
        assert bx0 < x < bx1 and by0 < y < by1
    assert {f"depot_{i}" for i in range(len(run.depots))} <= seen["pois"]
    assert set(seen["flying"]) <= seen["polygons"]
    width, height = Image.open(shot).size
    rgb = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    rows, cols = np.nonzero(np.all(rgb == np.array(gui.DRONE_RGBA[:3]), axis=2))
    near = np.zeros(len(rows), dtype=bool)
    for x, y in seen["flying"].values():
        px, py = (x - bx0) / (bx1 - bx0) * width, (by1 - y) / (by1 - by0) * height
        near |= np.hypot(cols - px, rows - py) <= gui.DRONE_PX
    assert near.sum() >= 150 and near.sum() >= 0.9 * len(rows)


@pytest.mark.sumo
def test_gui_run_matches_headless_and_draws_the_plan(display) -> None:
    config = SumoWorldConfig(
        network="grid",
        warmup_s=60.0,
        demand=DemandConfig(periods=((0.0, 900.0, 400.0),)),
        target=TargetConfig(origin_edge="A1B1", destination_edge="C2C3"),
        gui_delay_ms=0.0,
    )

    def run(gui_on: bool) -> tuple[list, list[str]]:
        with SumoWorld(config, seed=3, time_step_s=0.5, measurement=NOISE, gui=gui_on) as world:
            obs = [world.reset()]
            world.render((100.0, 50.0), [])
            for i in range(40):
                obs.append(world.step())
                waypoints = [(0.0, 0.0), (300.0, 300.0), (600.0, 300.0)]
                world.render((100.0 + i, 50.0), waypoints, waiting_m=(300.0, 300.0))
            drawn = []
            if gui_on:
                drawn = sorted(world._sim.poi.getIDList()) + sorted(world._sim.polygon.getIDList())
        return obs, drawn

    shown, drawn = run(True)
    headless, _ = run(False)
    assert shown == headless
    assert drawn == [
        "rdv_depot_0",
        "rdv_wait_0",
        "rdv_wp_0",
        "rdv_wp_1",
        "rdv_wp_2",
        "rdv_plan",
        "rdv_route",
        "rdv_target_hl0",  # the target car's ring
        "rdv_uas",
    ]


# --- the view's arithmetic (no SUMO) ---------------------------------------------------------


def test_the_default_pace_is_ten_times_real_time_for_any_step() -> None:
    assert gui.step_delay_ms(None, 1.0) == 100.0
    assert gui.step_delay_ms(None, 0.5) == 50.0
    assert gui.step_delay_ms(30.0, 1.0) == 30.0
    assert gui.step_delay_ms(0.0, 1.0) == 0.0


def test_pace_holds_each_step_to_the_delay() -> None:
    view = gui.GuiView(sim=None, step_delay_ms=40.0)
    view.pace()  # the first step is due at once
    t0 = time.monotonic()
    view.pace()
    view.pace()
    assert 0.075 <= time.monotonic() - t0 < 0.5


def test_follow_centre_keeps_the_car_and_as_much_of_the_area_as_fits() -> None:
    area = (0.0, 0.0, 1000.0, 400.0)
    # The view covers the area's height, not its width: centred on the area's y; on the car's
    # x while the car is far from the area's sides, pulled back inside at the ends.
    assert gui.follow_centre((500.0, 10.0), area, (200.0, 250.0)) == (500.0, 200.0)
    assert gui.follow_centre((50.0, 10.0), area, (200.0, 250.0)) == (200.0, 200.0)
    assert gui.follow_centre((990.0, 390.0), area, (200.0, 250.0)) == (800.0, 200.0)


def test_the_drone_is_an_x_of_the_given_span() -> None:
    shape = np.array(gui.drone_shape(100.0, 50.0, 30.0))
    assert len(shape) == 12
    assert np.allclose(shape.mean(axis=0), (100.0, 50.0))
    assert np.allclose(shape.max(axis=0) - shape.min(axis=0), 30.0)


def test_the_scheme_draws_a_car_about_car_px_long() -> None:
    assert gui.scheme_for(5.0 / gui.CAR_PX) == "rdv-sumo x1"
    assert gui.scheme_for(1.5) == "rdv-sumo x6"  # 22 px × 1.5 m/px ÷ 5 m = 6.6
    assert gui.bounding_box([(0.0, 0.0), (100.0, 50.0)], margin=0.1) == (-10.0, -10.0, 110.0, 60.0)


def test_delay_needs_the_gui_and_a_sumo_world() -> None:
    city = load_scenario(resolve_scenario_path("berlin_adlershof"))
    assert with_gui(city, True, 250.0).world_config.gui_delay_ms == 250.0
    assert with_gui(city, False, None) is city
    with pytest.raises(UserError, match="add --gui"):
        with_gui(city, False, 250.0)
    with pytest.raises(UserError, match="has no GUI"):
        with_gui(load_scenario(resolve_scenario_path("paper_low_risk")), True, 250.0)
    assert dataclasses.replace(city.world_config).gui_delay_ms is None  # the default


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["run", "--delay", "50"], "add --gui"),
        (["fleet", "berlin_fleet", "--delay", "50"], "add --gui"),
        (["run", "paper_low_risk", "--gui", "--delay", "50"], "has no GUI"),
        (["run", "--gui", "--delay", "-5"], "--delay must lie in [0, 10000] ms"),
        (["run", "--gui", "--delay", "fast"], "--delay must be a number of ms"),
    ],
)
def test_a_wrong_delay_is_one_line_that_says_why(argv, words, capsys) -> None:
    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("rdv-sumo: error:") and words in err and len(err.splitlines()) == 1
