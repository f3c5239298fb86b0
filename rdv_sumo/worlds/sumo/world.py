"""The SUMO world: the target car drives a real road network among background traffic.

One SUMO simulation runs per process through libsumo (or through TraCI and sumo-gui with
``gui=True``).  `reset()` generates the demand, starts SUMO, lets background traffic warm up,
inserts the target car and returns its first observation; each `step()` is one SUMO step.
θ is the distance along the car's route as a PolylinePath (see sumo_route for how SUMO's lane
positions map onto it).  Same config and seed ⇒ identical observations: randomTrips, the driver
draws, the route draw and SUMO itself are all seeded from the mission seed, and the measurement
noise has its own stream.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import weakref
from typing import IO, Any

import numpy as np
import sumolib

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.core.path import PolylinePath
from rdv_sumo.core.profile import HistoricalProfile, TabulatedProfile
from rdv_sumo.worlds.base import Observation, WorldError
from rdv_sumo.worlds.sumo.car import TrackedCar
from rdv_sumo.worlds.sumo.config import (
    DemandConfig,
    DriverConfig,
    SumoReport,
    SumoWorldConfig,
    TargetConfig,
)
from rdv_sumo.worlds.sumo.demand import (
    TARGET_TYPE,
    Driver,
    check_user_files,
    draw_drivers,
    draw_target_driver,
    generate_background,
    user_additional_files,
    user_route_files,
    write_driver_files,
)
from rdv_sumo.worlds.sumo.gui import (
    DEPOT_RGBA,
    PLAN_RGBA,
    ROUTE_RGBA,
    TARGET_CAR_RGBA,
    WAITING_RGBA,
    WAYPOINT_RGBA,
    GuiView,
    gui_args,
    step_delay_ms,
)
from rdv_sumo.worlds.sumo.install import (
    sumo_binary,
    sumo_env,
    sumo_version,
    use_sumo_proj_data,
)
from rdv_sumo.worlds.sumo.net import SumoNetwork, load_network
from rdv_sumo.worlds.sumo.networks import resolve_network
from rdv_sumo.worlds.sumo.route import (
    RouteGeometry,
    build_route_geometry,
    choose_route,
    walk_profile,
)
from rdv_sumo.worlds.sumo.route_changes import (
    apply_detour,
    check_detours,
    close_edge_ahead,
    draw_closures,
    reroute_by_travel_time,
)

__all__ = ["DemandConfig", "DriverConfig", "SumoWorld", "SumoWorldConfig", "TargetConfig"]

TARGET_ID = "rdv_target"
_ROUTE_ID = "rdv_target_route"
_VEHICLE_LENGTH_M = 5.0  # SUMO's default passenger car; departPos "base" puts its back at 0
_POSITION_EPS_M = 0.1  # SUMO inserts "base" vehicles this far beyond their length
# Independent random streams derived from the one mission seed.
_STREAM_DRIVERS, _STREAM_ROUTE, _STREAM_NOISE, _STREAM_XY_NOISE, _STREAM_DEPART = 1, 2, 3, 4, 5
_STREAM_CLOSURES = 6

_running: weakref.ref[SumoWorld] | None = None  # libsumo holds one simulation per process


class SumoWorld:
    """`World` driven by SUMO.  Use as a context manager or call close()."""

    @classmethod
    def build(
        cls,
        config: SumoWorldConfig,
        *,
        seed: int,
        time_step_s: float,
        measurement: MeasurementModel,
        profile: HistoricalProfile | None = None,
        gui: bool = False,
    ) -> SumoWorld:
        """The registry's constructor (`rdv_sumo.worlds.registry`); SUMO drives the car, so
        the historical profile is not needed."""
        return cls(config, seed, time_step_s, measurement, gui=gui)

    def __init__(
        self,
        config: SumoWorldConfig,
        seed: int,
        time_step_s: float,
        measurement: MeasurementModel,
        gui: bool = False,
        route_edges: tuple[str, ...] | None = None,
    ) -> None:
        """`route_edges` fixes the car's route (edge ids, e.g. another world's route_edges)
        instead of choosing it from `config.target` and the seed."""
        self.config = config
        self.seed = _check_seed(seed)
        self._dt = _check_time_step(time_step_s)
        shortest_tau = min(
            config.drivers.tau_min_s,
            config.target.tau_s if config.target.tau_s is not None else math.inf,
        )
        if shortest_tau < self._dt:
            raise WorldError(
                f"sumo.drivers.tau_min_s / sumo.target.tau_s must be at least the "
                f"time step ({self._dt:g} s): SUMO's car following collides with a "
                "headway shorter than its step; raise tau or shorten the step"
            )
        self.measurement = measurement
        self.gui = gui
        self.network_path = resolve_network(config.network)
        self.network: SumoNetwork = load_network(self.network_path)
        check_user_files(self.network, config)  # before any SUMO tool runs
        check_detours(self.network, config.target.detour)
        rng = np.random.default_rng([self.seed, _STREAM_DRIVERS])
        self.drivers: tuple[Driver, ...] = draw_drivers(config.drivers, rng)
        self.target_driver: Driver = draw_target_driver(self.drivers, config.target, rng)
        if route_edges is None:
            route_rng = np.random.default_rng([self.seed, _STREAM_ROUTE])
            route_edges = choose_route(self.network, config.target, route_rng)
        self.route_edges: tuple[str, ...] = tuple(route_edges)
        self.geometry: RouteGeometry = build_route_geometry(self.network, self.route_edges)

        self._sim: Any = None  # the libsumo module or a traci connection while SUMO runs
        self._work_dir: pathlib.Path | None = None
        self._cleanup: weakref.finalize | None = None
        self._files: tuple[list[pathlib.Path], list[pathlib.Path]] | None = None
        self._car: TrackedCar | None = None  # the target car, from reset()
        self._time_s = 0.0
        self._view: GuiView | None = None  # sumo-gui's view while the GUI runs
        self._gui_depot_shown = False  # the view is on the route and the UAS's depot
        self._gui_log: IO[str] | None = None
        self._detours_due = list(config.target.detour)  # in the order of their times
        self._closures_due = self._draw_closures()
        self.closed_edges: list[str] = []
        self._next_reroute_s = config.target.reroute_period_s or math.inf

    # --- World protocol --------------------------------------------------------------------

    @property
    def path(self) -> PolylinePath:
        """The target car's route (m), known before reset()."""
        return self.geometry.path

    @property
    def time_step_s(self) -> float:
        return self._dt

    @property
    def work_dir(self) -> pathlib.Path | None:
        """Directory of this run's generated files (routes, vTypes, sumo.log); None when closed."""
        return self._work_dir

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """Network boundary (xmin, ymin, xmax, ymax) in network metres."""
        return self.network.bounds_m

    def lonlat_to_xy(self, lon: float, lat: float) -> tuple[float, float]:
        """WGS84 longitude/latitude (degrees) → network x/y (m)."""
        return self.network.lonlat_to_xy(lon, lat)

    def start(self) -> Any:
        """Start SUMO with the network and the background traffic and run the warm-up, without
        the target car; returns the simulation (the libsumo module, or a traci connection with
        the GUI).  reset() is this plus the target car; `add_car` puts more cars on the route."""
        self._stop_simulation()
        route_files, additional_files = self._prepare_files()
        self._start(route_files, additional_files)
        try:
            if self.config.warmup_s > 0:
                self._sim.simulationStep(self.config.warmup_s)
        except BaseException:
            self._stop_simulation()
            raise
        return self._sim

    def reset(self) -> Observation:
        """Start SUMO, warm up the background traffic, insert the car, return its first step."""
        self.start()
        try:
            jitter = self.config.target.depart_jitter_s
            if jitter > 0:  # a departure at any phase of the lights, on the step grid
                offset = np.random.default_rng([self.seed, _STREAM_DEPART]).uniform(0.0, jitter)
                steps = int(offset // self._dt)
                if steps:
                    self._sim.simulationStep(self.config.warmup_s + steps * self._dt)
            self._insert_target()
            self._wait_for_departure()
            obs = self._observe()
        except BaseException:
            self._stop_simulation()
            raise
        return obs

    def step(self) -> Observation:
        """Exactly one SUMO step."""
        if self._sim is None:
            raise WorldError("SumoWorld.step() called before reset() (or after close())")
        if self._view is not None:
            self._view.pace()
        if self._detours_due or self._closures_due or self._next_reroute_s < math.inf:
            self._apply_due_route_changes()
        try:
            self._sim.simulationStep()
        except Exception as exc:  # libsumo/traci TraCIException
            # libsumo raises (after completing the step) when a subscribed vehicle was removed
            # by someone else; that is the "removed" fault, anything else is SUMO failing.
            if self._car is None or not self._car.forget_if_removed(self._sim):
                raise WorldError(
                    f"SUMO failed during a step at t = {self._time_s:g} s: {exc}"
                ) from None
        obs = self._observe()
        if self._view is not None and obs.car_active:
            self._view.follow(obs.car_xy_m)
        return obs

    def default_profile(
        self,
        geometry: RouteGeometry | None = None,
        *,
        from_theta_m: float | None = None,
        speed_mps: float = 0.0,
        car_time_s: float = 0.0,
    ) -> TabulatedProfile:
        """θ̇_h(t) from the speed limits along the route (the target car's, or `geometry`'s)
        × the population's mean speed factor, from the departure; or, given `from_theta_m`,
        from there at `speed_mps` at car time `car_time_s` (a route changed under way)."""
        geometry = self.geometry if geometry is None else geometry
        factors = np.array([d.speed_factor for d in self.drivers])
        if from_theta_m is None:
            from_theta_m = depart_theta_m(geometry)
            speed_mps, car_time_s = self.config.target.depart_speed_mps, self.time_step_s
        return walk_profile(
            geometry,
            float(factors.mean()),
            float(factors.std()),
            self.config.drivers.accel_mps2,
            self.config.drivers.decel_mps2,
            from_theta_m,
            speed_mps,
            clock_offset_s=car_time_s,
        )

    def render(
        self,
        uas_xy_m: tuple[float, float],
        waypoints_m: list[tuple[float, float]],
        waiting_m: tuple[float, float] | None = None,
    ) -> None:
        """Draw the UAS, its plan and its waiting point in sumo-gui; headless it does nothing.
        The first call, with the UAS at its depot, zooms the view on the route and the depot."""
        view = self._view
        if view is None:
            return
        uas = (float(uas_xy_m[0]), float(uas_xy_m[1]))
        if not self._gui_depot_shown:
            view.focus([*self._route_points(), uas])
            view.draw_points("rdv_depot_", [uas], DEPOT_RGBA, 14.0)
            self._gui_depot_shown = True
        points = [(float(wx), float(wy)) for wx, wy in waypoints_m]
        view.draw_drone("rdv_uas", uas)
        view.draw_line("rdv_plan", points, PLAN_RGBA, 2.0, layer=200)
        view.draw_points("rdv_wp_", points, WAYPOINT_RGBA, 9.0)
        view.draw_points(
            "rdv_wait_", [waiting_m] if waiting_m is not None else [], WAITING_RGBA, 16.0
        )

    def summary(self) -> SumoReport:
        """This run's entries in the mission summary."""
        return SumoReport(
            network=self.config.network,
            sumo_time_s=self._time_s,
            sumo_version=sumo_version(),
            route_length_m=self.geometry.length_m,
            route_origin_edge=self.route_edges[0],
            route_destination_edge=self.route_edges[-1],
            target_depart_time_s=self._depart_time_or_none(),
            target_speed_factor=self.target_driver.speed_factor,
            reroutes=self._car.route_version if self._car is not None else 0,
            closed_edges=tuple(self.closed_edges),
        )

    def _depart_time_or_none(self) -> float | None:
        if self._car is None or math.isnan(self._car.depart_time_s):
            return None
        return self._car.depart_time_s

    def close(self) -> None:
        """Stop SUMO and delete the generated files; safe to call more than once."""
        self._stop_simulation()
        if self._cleanup is not None:
            self._cleanup()  # runs shutil.rmtree once
        self._cleanup, self._work_dir, self._files = None, None, None

    def __enter__(self) -> SumoWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- running SUMO ----------------------------------------------------------------------

    def _prepare_files(self) -> tuple[list[pathlib.Path], list[pathlib.Path]]:
        """Driver types and background routes, generated once per world into a private dir."""
        if self._files is not None:
            return self._files
        self._work_dir = pathlib.Path(tempfile.mkdtemp(prefix="rdv-sumo-run-"))
        self._cleanup = weakref.finalize(self, shutil.rmtree, self._work_dir, True)
        population, target = write_driver_files(
            self._work_dir, self.config.drivers, self.drivers, self.target_driver
        )
        routes = generate_background(
            self.network_path, self.config.demand, population, self._work_dir, self.seed
        )
        routes += user_route_files(self.config.demand, self._work_dir)
        user_additional = user_additional_files(self.config.additional_files, self._work_dir)
        self._files = (routes, [*user_additional, population, target])
        return self._files

    def _sumo_args(
        self, binary: str, route_files: list[pathlib.Path], additional_files: list[pathlib.Path]
    ) -> list[str]:
        assert self._work_dir is not None
        args = [
            binary,
            "--net-file",
            str(self.network_path),
            "--additional-files",
            ",".join(map(str, additional_files)),
            "--seed",
            str(self.seed),
            "--step-length",
            f"{self._dt:.3f}",
            "--begin",
            "0",
            "--time-to-teleport",
            f"{self.config.time_to_teleport_s:g}",
            # Quiet: warnings off (SUMO writes them to the terminal even with a log file),
            # other messages to a log file; errors raise.
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--duration-log.disable",
            "true",
            "--message-log",
            str(self._work_dir / "sumo.log"),
            "--xml-validation",
            "never",
            "--ignore-route-errors",
            "true",
        ]
        if route_files:
            args += ["--route-files", ",".join(map(str, route_files))]
        demand = self.config.demand
        if demand.route_files and demand.scale != 1.0:  # the cars TraCI adds are not scaled
            args += ["--scale", f"{demand.scale:g}"]
        if self.gui:
            args += gui_args(self._work_dir)
        return args

    def _start(self, route_files: list[pathlib.Path], additional_files: list[pathlib.Path]) -> None:
        global _running
        other = _running() if _running is not None else None
        if other is not None and other is not self and other._sim is not None:
            raise WorldError(
                "another SumoWorld is already running in this process; close() it "
                "first — SUMO runs one simulation per process (use one process "
                "per run for parallel runs)"
            )
        if self.gui:
            self._sim = self._start_gui(route_files, additional_files)
        else:
            self._sim = self._start_libsumo(route_files, additional_files)
        _running = weakref.ref(self)
        self._time_s = float(self._sim.simulation.getTime())

    def _start_libsumo(
        self, route_files: list[pathlib.Path], additional_files: list[pathlib.Path]
    ) -> Any:
        import libsumo

        if libsumo.simulation.isLoaded():  # left over by a world that was never closed
            libsumo.close()
        use_sumo_proj_data()
        try:
            libsumo.start(self._sumo_args(sumo_binary("sumo"), route_files, additional_files))
        except libsumo.TraCIException as exc:
            raise WorldError(f"SUMO could not start on {self.network_path.name}: {exc}") from None
        return libsumo

    def _start_gui(
        self, route_files: list[pathlib.Path], additional_files: list[pathlib.Path]
    ) -> Any:
        import traci

        if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            raise WorldError(
                "sumo-gui cannot start: no display (DISPLAY is not set); run without "
                "--gui, run it on a desktop, or give it a virtual display: "
                "`apt-get install xvfb`, then `xvfb-run -a rdv-sumo run --gui`"
            )
        assert self._work_dir is not None
        label = f"rdv-sumo-{os.getpid()}-{id(self)}"
        port = sumolib.miscutils.getFreeSocketPort()
        args = self._sumo_args(sumo_binary("sumo-gui"), route_files, additional_files)
        # Started here rather than by traci.start, so that sumo-gui's own output (toolkit and
        # font warnings) goes to a log file instead of the terminal.
        log_path = self._work_dir / "sumo-gui.log"
        self._gui_log = open(log_path, "w", encoding="utf-8")
        proc = subprocess.Popen(
            args + ["--remote-port", str(port)],
            stdout=self._gui_log,
            stderr=subprocess.STDOUT,
            env=sumo_env(),
        )
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # traci prints its retries
                traci.init(port, numRetries=30, label=label, proc=proc)
        except (traci.exceptions.FatalTraCIError, traci.exceptions.TraCIException, OSError) as exc:
            proc.kill()
            proc.wait()
            self._gui_log.close()
            detail = " | ".join(log_path.read_text(errors="replace").splitlines()[-3:])
            raise WorldError(
                f"sumo-gui could not start ({exc}; {detail or 'no output'}); check "
                "that a display is available and that sumo-gui runs on this "
                "machine, or run without the GUI"
            ) from None
        conn = traci.getConnection(label)
        self._view = GuiView(conn, step_delay_ms(self.config.gui_delay_ms, self._dt))
        return conn

    def _stop_simulation(self) -> None:
        global _running
        if self._sim is None:
            return
        sim, self._sim = self._sim, None
        self._view, self._gui_depot_shown = None, False
        try:
            sim.close()
        except Exception:  # closing a simulation that already ended must not mask the cause
            pass
        if self._gui_log is not None:
            self._gui_log.close()
            self._gui_log = None
        if _running is not None and _running() is self:
            _running = None

    def add_car(
        self,
        vehicle_id: str,
        type_id: str,
        depart: str = "now",
        route_edges: tuple[str, ...] | None = None,
    ) -> None:
        """Put a car of vType `type_id` on the target car's route (or on `route_edges`),
        inserted as the target car is (from rest at the start of the first edge, on the best
        lane) at `depart` ("now" or a simulation time in s).  The vTypes are TARGET_TYPE and
        the population's `self.drivers[i].type_id`."""
        if self._sim is None:
            raise WorldError("SumoWorld.add_car() called before start() (or after close())")
        sim = self._sim
        edges = self.route_edges if route_edges is None else tuple(route_edges)
        route_id = _ROUTE_ID if route_edges is None else f"{_ROUTE_ID}_{vehicle_id}"
        try:
            if route_id not in sim.route.getIDList():
                sim.route.add(route_id, list(edges))
            sim.vehicle.add(
                vehicle_id,
                route_id,
                typeID=type_id,
                depart=depart,
                departLane="best",
                departPos="base",
                departSpeed=f"{self.config.target.depart_speed_mps:g}",
            )
        except Exception as exc:  # libsumo/traci TraCIException
            raise WorldError(
                f"SUMO rejected car {vehicle_id!r} on the route {edges[0]} → {edges[-1]}: {exc}"
            ) from None

    def _insert_target(self) -> None:
        self.add_car(TARGET_ID, TARGET_TYPE)
        self._detours_due = list(self.config.target.detour)
        self._closures_due, self.closed_edges = self._draw_closures(), []
        self._next_reroute_s = self.config.target.reroute_period_s or math.inf
        self._car = TrackedCar(
            TARGET_ID,
            self.geometry,
            self.measurement,
            np.random.default_rng([self.seed, _STREAM_NOISE]),
            np.random.default_rng([self.seed, _STREAM_XY_NOISE]),
            rebuild=self._follow_route,
        )
        self._car.subscribe(self._sim)

    def _follow_route(self, edges: tuple[str, ...]) -> RouteGeometry:
        """The target car's route changed to `edges` (those driven, then the new ones): the
        world's route and path become it."""
        self.route_edges = edges
        self.geometry = build_route_geometry(self.network, edges)
        if self._view is not None:
            self._show_route_in_gui()
        return self.geometry

    def _draw_closures(self) -> list:
        rng = np.random.default_rng([self.seed, _STREAM_CLOSURES])
        return draw_closures(self.config.closures, rng)

    def _apply_due_route_changes(self) -> None:
        """The periodic rerouting, scripted detours and closures whose time has come."""
        car = self._car
        if car is None or not car.active or math.isnan(car.depart_time_s) or car.last is None:
            return
        driven_s = self._time_s - car.depart_time_s
        if driven_s >= self._next_reroute_s and reroute_by_travel_time(self._sim, TARGET_ID):
            self._next_reroute_s += self.config.target.reroute_period_s
        while self._detours_due and driven_s >= self._detours_due[0].at_s:
            if not apply_detour(self._sim, TARGET_ID, self._detours_due[0]):
                break  # inside a junction: the next step
            self._detours_due.pop(0)
        if self._closures_due and driven_s >= self._closures_due[0].at_s:
            closure = self._closures_due.pop(0)
            edge = close_edge_ahead(
                self._sim,
                TARGET_ID,
                car.geometry,
                car.tracker.index,
                car.last.theta_true_m,
                closure.ahead_m,
            )
            if edge is not None:
                self.closed_edges.append(edge)

    def _wait_for_departure(self) -> None:
        """Step until SUMO has inserted the car (its first edge may be full)."""
        max_steps = max(1, math.ceil(self.config.target.max_depart_wait_s / self._dt))
        for _ in range(max_steps):
            self._sim.simulationStep()
            if TARGET_ID in self._sim.simulation.getDepartedIDList():
                assert self._car is not None
                self._car.departed(self._sim)
                if self._view is not None:
                    self._show_route_in_gui()
                return
        raise WorldError(
            f"the target car could not enter edge {self.route_edges[0]!r} within "
            f"{self.config.target.max_depart_wait_s:g} s (the edge is jammed); "
            "reduce [sumo.demand], choose another origin, or raise "
            "max_depart_wait_s"
        )

    def _route_points(self) -> list[tuple[float, float]]:
        return [(float(x), float(y)) for x, y in self.geometry.path.points_m]

    def _show_route_in_gui(self) -> None:
        """The car departed: colour it, draw its route and zoom on it (on the depot too once
        render() has shown the UAS)."""
        assert self._view is not None
        route = self._route_points()
        if not self._gui_depot_shown:
            self._view.focus(route)
        self._view.draw_line("rdv_route", route, ROUTE_RGBA, 6.0, layer=190)
        self._view.mark_car(TARGET_ID, TARGET_CAR_RGBA)

    def _observe(self) -> Observation:
        self._time_s = float(self._sim.simulation.getTime())
        assert self._car is not None
        return self._car.observe(self._sim, self._time_s)


def depart_theta_m(geometry: RouteGeometry) -> float:
    """θ of a car's front when SUMO inserts it on the route ("base": its back at the start)."""
    first = geometry.edge_spans[0]
    scale = (first.theta_end_m - first.theta_start_m) / max(first.lane_length_m, 1e-9)
    return first.theta_start_m + (_VEHICLE_LENGTH_M + _POSITION_EPS_M) * scale


def _check_seed(seed: int) -> int:
    if (
        isinstance(seed, bool)
        or not isinstance(seed, (int, np.integer))
        or not (0 <= int(seed) < 2**31)
    ):
        raise WorldError(f"the SUMO seed must be an integer in [0, 2^31), got {seed!r}")
    return int(seed)


def _check_time_step(time_step_s: float) -> float:
    dt = float(time_step_s)
    # SUMO counts time in milliseconds, so the step must be a whole number of them.
    if not (0.001 <= dt <= 10.0) or abs(dt * 1000 - round(dt * 1000)) > 1e-6:
        raise WorldError(
            f"the time step must be a multiple of 0.001 s in [0.001, 10] s for "
            f"SUMO, got {time_step_s!r}"
        )
    return dt
