"""A fleet run: one SUMO simulation, K ride-share cars, the depots' drones and the orders, all
driven by one clock.  Each step:

    observe   every car's observation, once; each car's belief learns it when read
    orders    release the due ones; a queued order waiting too long is missed
    agents    every flying drone's mission observes its car and flies one step
              (`Mission.observe`, `Mission.step`: the single mission's own loop body)
    dispatch  each queued order, a ready drone of its depot and a candidate car
    record    every drone's track row
    world     one SUMO step

A mission that ends returns its drone to the depot (ready again after the turnaround); the
order is dropped when its drone captured the car, delivered when that car reaches its route's
end, and after an abort goes back to the queue to wait for the next candidate car (until it has
been tried `max_attempts` times).  A car that leaves its route sends its drones onto their abort
paths (the mission sees `car_active = False`).

A mission that raises is a defect, not a flight outcome: it is counted in `mission_errors`
(never as a battery failure), its log kept with outcome "error" and the exception as its
reason, its order failed (unless its parcel is on the car already), and its drone retired and
flown home like a drone whose mission's time ran out; the drone is a battery failure only if it
runs below 0 J or cannot be flown home.  The other drones fly on.  With `strict` the exception
propagates instead (tests: a defect must not hide in a count).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rdv_sumo.fleet.cars import CarModels, CarView
from rdv_sumo.fleet.config import FleetScenario
from rdv_sumo.fleet.dispatch import REPLAN_CAR_S, candidates, choose, eligible
from rdv_sumo.fleet.drones import Drone, make_drones
from rdv_sumo.fleet.orders import Order, order_schedule, poisson_bound
from rdv_sumo.fleet.records import (
    FLEET_SCENARIO_FORMAT,
    FleetSummary,
    MissionLog,
    OrderRecord,
    TrackRecord,
)
from rdv_sumo.mission.loop import Mission
from rdv_sumo.mission.profiles import spread_for_mission
from rdv_sumo.mission.run_files import run_files
from rdv_sumo.pool import progress_bar
from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo.fleet import SumoFleetWorld

_STREAM_ORDERS, _STREAM_DESTINATIONS = 21, 22
_PROGRESS_EVERY_S = 0.25  # wall time between progress redraws: a step takes milliseconds


@dataclass(frozen=True)
class StepTiming:
    """One fleet step's wall times (s) and how many drones solved an OCP in it."""

    time_s: float
    sumo_s: float
    fleet_s: float
    solved: int
    airborne: int


@dataclass
class FleetResult:
    """summary (summary.json), orders (orders.parquet), tracks (tracks.parquet), timings;
    depots and destinations for the figures; network: the network file."""

    summary: FleetSummary
    orders: list[OrderRecord]
    tracks: list[TrackRecord]
    timings: list[StepTiming] = field(default_factory=list)
    depots: dict[str, tuple[float, float]] = field(default_factory=dict)
    network_file: str = ""
    missions: list[MissionLog] = field(default_factory=list)  # every mission flown, as it ended
    as_flown: dict = field(default_factory=dict)  # the folder's scenario.json
    mission_errors: list[str] = field(default_factory=list)  # each: when, who and the exception


class FleetRun:
    """The clock of one fleet run; `run()` steps it to the end."""

    def __init__(
        self,
        fs: FleetScenario,
        seed: int,
        *,
        gui: bool = False,
        on_step: Callable[[FleetRun], None] | None = None,
        strict: bool = False,
        progress: bool = False,
    ) -> None:
        """`strict`: a mission that raises stops the run (else it is counted in
        `mission_errors` and the others fly on); `progress`: a bar on stderr over the
        simulated time, with the drones airborne and the orders delivered."""
        self.fs = fs
        self.seed = seed
        self.strict = strict
        self.progress = progress
        sc, fleet = fs.scenario, fs.fleet
        self.ts = sc.mission.time_step_s
        self.world = SumoFleetWorld(
            sc.world_config,
            seed,
            self.ts,
            sc.measurement,
            cars=fleet.cars,
            route_pool=fleet.route_pool,
            stagger_s=fleet.stagger_s,
            gui=gui,
        )
        self.on_step = on_step
        self.depots = self._depot_positions()
        self.drones: list[Drone] = make_drones(fleet, sc.uas, self.depots)
        self.models = CarModels(
            sc, self.world, self.drones[0].uas, spread_for_mission(sc, self.world.base)
        )
        rng = np.random.default_rng([seed, _STREAM_DESTINATIONS])
        points = self.world.road_points(rng, poisson_bound(fleet))
        self.orders: list[Order] = order_schedule(
            fleet, np.random.default_rng([seed, _STREAM_ORDERS]), points
        )
        self._next_order = 0
        self.carried: dict[str, list[Order]] = {}  # car → parcels on board
        self.tracks: list[TrackRecord] = []
        self.timings: list[StepTiming] = []
        self.concurrent_max = 0
        self.missions_flown = 0
        self.mission_logs: list[MissionLog] = []
        self.battery_failures = 0
        self.mission_errors: list[str] = []  # each: when, which drone, order and car, and why
        self.t = 0.0

    def _depot_positions(self) -> dict[str, tuple[float, float]]:
        out = {}
        xmin, ymin, xmax, ymax = self.world.bounds_m
        for d in self.fs.fleet.depots:
            xy = d.position_m if d.position_m is not None else self.world.lonlat_to_xy(*d.lonlat)
            x, y = float(xy[0]), float(xy[1])
            if not (xmin <= x <= xmax and ymin <= y <= ymax):
                raise WorldError(
                    f"{self.fs.scenario.source} [fleet] depot {d.name!r} at ({x:.0f}, {y:.0f}) "
                    f"lies outside the network x ∈ [{xmin:.0f}, {xmax:.0f}], "
                    f"y ∈ [{ymin:.0f}, {ymax:.0f}]; move it onto the map"
                )
            out[d.name] = (x, y)
        return out

    # -- the clock --------------------------------------------------------------------------
    def run(self) -> FleetResult:
        wall0 = time.perf_counter()
        fleet, sc = self.fs.fleet, self.fs.scenario
        # the latest the clock should reach: the last mission dispatched before the drain ends
        # runs out of time (`_show_progress` follows the clock past it, and snaps at the end)
        bar = progress_bar(
            fleet.duration_s + fleet.drain_s + sc.mission.max_duration_s,
            "s",
            self.progress,
            desc=self.fs.name,
            mininterval=_PROGRESS_EVERY_S,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s simulated "
            "[{elapsed}<{remaining}, {rate_fmt}{postfix}]",
        )
        shown_at = -np.inf
        try:
            self.models.observe(self.world.reset())
            k = 0
            while True:
                self.t = k * self.ts
                t0 = time.perf_counter()
                self._orders_due()
                solved = self._fly_agents()
                solved += self._dispatch()
                airborne = sum(d.flying for d in self.drones)
                self.concurrent_max = max(self.concurrent_max, airborne)
                self._record_tracks()
                if self.on_step is not None:
                    self.on_step(self)
                done = self._finished()
                if self.progress and (done or t0 - shown_at >= _PROGRESS_EVERY_S):
                    self._show_progress(bar, airborne, done)
                    shown_at = t0
                if done:
                    break
                t1 = time.perf_counter()
                obs = self.world.step()
                t2 = time.perf_counter()
                self._cars_moved(obs)
                self.world.render({d.drone_id: d.position_m for d in self.drones if d.flying})
                t3 = time.perf_counter()
                self.timings.append(StepTiming(self.t, t2 - t1, (t3 - t0), solved, airborne))
                k += 1
            report = self.world.summary()
        finally:
            bar.close()
            self.world.close()
        for d in self.drones:  # a drone still flying at the end has not landed: a failure
            if d.flying:
                self.battery_failures += 1
        return self._result(report, time.perf_counter() - wall0)

    def _show_progress(self, bar: Any, airborne: int, done: bool) -> None:
        """The bar at the clock now.  The run's length is known only at its end (it stops
        once every order is closed after the order window, or once the last drones landed
        after the drain); until then the total is the bound `run` set, or the clock past it
        (a drone flying home after its mission's time ran out)."""
        delivered = sum(o.status == "delivered" for o in self.orders)
        bar.total = self.t if done else max(bar.total, self.t)
        bar.set_postfix(airborne=airborne, delivered=delivered, refresh=False)
        bar.update(self.t - bar.n)

    @property
    def _closing(self) -> bool:
        """Past the drain: no new missions; the flying ones land (each is bounded in time)."""
        return self.t >= self.fs.fleet.duration_s + self.fs.fleet.drain_s - 1e-9

    def _finished(self) -> bool:
        fleet = self.fs.fleet
        if self._closing:
            return not any(d.flying for d in self.drones)
        if self.t < fleet.duration_s:
            return False
        busy = any(d.flying for d in self.drones) or any(o.is_open for o in self.orders)
        return not busy

    # -- orders -----------------------------------------------------------------------------
    def _orders_due(self) -> None:
        timeout = self.fs.fleet.order_timeout_s
        for o in self.orders:
            if o.status == "queued" and o.release_time_s <= self.t:
                if self.t - o.queued_since_s >= timeout - 1e-9:
                    o.close(
                        "missed" if o.attempts == 0 else "aborted",
                        f"no drone and candidate car within {timeout:g} s"
                        + (
                            f" (after {o.attempts} aborted attempt(s): {o.reason})"
                            if o.attempts
                            else ""
                        ),
                    )

    def _cars_moved(self, obs: dict) -> None:
        """The world stepped: the beliefs learn; a car that left delivers or loses its load."""
        self.models.observe(obs)
        for car_id, ob in obs.items():
            if ob.car_active:
                continue
            for o in self.carried.pop(car_id, []):
                if ob.event == "arrived":
                    o.delivery_time_s = self.t + self.ts
                    o.close("delivered", f"{car_id} reached its route's end")
                else:
                    o.close("failed", f"{car_id} was {ob.event} with the parcel on board")
            if not any(d.car == car_id for d in self.drones if d.flying):
                self.models.forget(car_id)

    # -- agents -----------------------------------------------------------------------------
    def _fly_agents(self) -> int:
        """Every flying drone: observe its car, fly one step; returns how many planned."""
        solved = 0
        for d in self.drones:
            if d.mission is None:
                continue
            m = d.mission
            if d.returning:
                try:
                    home = m.fly_home_step()
                except Exception as exc:  # the drone is lost, the others fly on (unless strict)
                    self._raised_flying_home(d, exc)
                    continue
                if home or m.uas.depleted:
                    self._landed(d)
                continue
            try:
                m.observe(self.models.models[d.car].obs)
                if m.phase == "landing" and d.order is not None and d.order.status == "flying":
                    self._dropped(d)
                if m.phase == "aborting" and self._retarget(d):
                    solved += 1
                    continue  # the new mission flew this step
                going = m.step() if m.phase != "done" else False
            except Exception as exc:  # one mission's defect never stops the others (unless strict)
                self._mission_raised(d, exc)
                continue
            if m.last_plan is not None:
                solved += 1
            if not going:
                self._mission_ended(d)
        return solved

    def _retarget(self, d: Drone) -> bool:
        """The third path, in the air: an aborting drone whose order may be tried again plans
        for the next candidate cars from where it is, with the energy it has left; True when
        one is acceptable (the drone now flies that mission)."""
        fleet, sc, o = self.fs.fleet, self.fs.scenario, d.order
        if not fleet.wait_in_air or self._closing or o is None or o.status != "flying":
            return False
        if o.attempts >= fleet.max_attempts:
            return False
        recent = {c for c, at in o.planned_at_s.items() if self.t - at < REPLAN_CAR_S}
        cars = candidates(
            o,
            eligible(self.models.models, fleet, sc.mission.warmup_steps),
            self._load(),
            fleet,
            recent | {d.car},
        )
        if not cars:
            return False
        old = d.mission
        assert old is not None
        here = tuple(float(v) for v in old.uas.position_m)

        def from_here(drone: Drone, car_id: str) -> Mission:
            return self._mission_for(drone, car_id, here, old.uas.energy_J, old.uas.min_energy_J)

        choice, why, _ = choose(d, cars, from_here, sc.risk.max_risk_J)
        o.planned_at_s.update(dict.fromkeys(cars, self.t))
        if choice is None:
            return False
        o.energy_J += d.mission_energy0_J - old.uas.energy_J
        self._keep_log(d, old)
        reason = old.decision.reason if old.decision else old.result().record.reason
        o.attempts, o.car = o.attempts + 1, choice.car_id
        o.dispatch = f"in the air after an abort ({reason}): {choice.reason}"
        d.mission, d.car, d.mission_energy0_J = choice.mission, choice.car_id, old.uas.energy_J
        self.missions_flown += 1
        return True

    def _load(self) -> dict[str, int]:
        """Drones on their way to each car (with an order not yet dropped)."""
        load: dict[str, int] = {}
        for d in self.drones:
            if d.flying and d.order is not None and d.order.status == "flying":
                load[d.car] = load.get(d.car, 0) + 1
        return load

    def _dropped(self, d: Drone) -> None:
        assert d.order is not None
        d.order.status, d.order.drop_time_s = "dropped", self.t
        self.carried.setdefault(d.car, []).append(d.order)

    def _mission_ended(self, d: Drone) -> None:
        """The mission is over: its order goes on (dropped), back to the queue or closed."""
        assert d.mission is not None and d.order is not None
        res = d.mission.result().record
        o = d.order
        self._keep_log(d, d.mission)
        o.decision = res.decision or ""
        timed_out = res.outcome == "failure" and not d.mission.uas.depleted
        if res.outcome == "failure" and not timed_out:
            if o.status == "flying":
                o.close("failed", f"{d.drone_id}: {res.reason}")
        elif o.status == "flying":  # aborted: wait for the next candidate car, or give up
            o.reason = res.reason + ("; flew home" if timed_out else "")
            if o.attempts < self.fs.fleet.max_attempts:
                o.status, o.queued_since_s = "queued", self.t
            else:
                o.close("aborted", f"{o.attempts} attempt(s) aborted, the last: {o.reason}")
        if timed_out:
            d.returning = True  # lands first (`_fly_agents`)
        else:
            self._landed(d)

    def _keep_log(self, d: Drone, mission: Mission, *, error: str = "") -> None:
        """A mission's summary and log as it ends (or is replaced in the air), for its folder
        under missions/ (`rdv-sumo calibrate` reads them like any run's, and skips one with
        outcome "error": a mission that raised, `error` its reason)."""
        assert d.order is not None
        o, sc = d.order, self.fs.scenario
        result = mission.result()
        raised = dict(outcome="error", reason=error) if error else {}
        who = dict(
            scenario=sc.name,
            seed=self.seed,
            planner_kind=sc.planner.kind,
            order_id=o.order_id,
            drone=d.drone_id,
            car=d.car,
        )
        label = f"order{o.order_id}-{d.drone_id}-{o.attempts}"
        files = run_files(sc, self.seed, mission.world, mission.uas_config)
        summary = {**result.summary, **raised, **who}
        self.mission_logs.append(MissionLog(label, summary, result.log, files))

    def _landed(self, d: Drone, *, lost: bool = False) -> None:
        """The drone is back at its depot, fell, or is `lost` (it could not be flown home):
        charge its order, free it."""
        assert d.mission is not None and d.order is not None
        uas = d.mission.uas
        d.order.energy_J += float(d.mission_energy0_J - uas.energy_J)
        d.energy_J = float(uas.energy_J)
        if lost or uas.depleted or uas.min_energy_J < 0:
            self.battery_failures += 1
            d.retired = True
        car = d.car
        d.mission, d.order, d.returning = None, None, False
        d.ready_at_s = self.t + self.ts + self.fs.fleet.turnaround_s
        model = self.models.models.get(car)
        if model is not None and model.obs is not None and not model.obs.car_active:
            if not any(x.car == car for x in self.drones if x.flying):
                self.models.forget(car)

    def _mission_raised(self, d: Drone, exc: Exception) -> None:
        """The mission raised: a mission error (see the module's docstring); with `strict`
        the exception goes on, with where it happened."""
        assert d.mission is not None and d.order is not None
        reason = self._mission_error(d, exc)
        self._keep_log(d, d.mission, error=reason)
        if d.order.status == "flying":  # a parcel dropped on the car already is still carried
            d.order.close("failed", f"{d.drone_id}: {reason}")
        d.retired = True  # out of service: the defect may be in its own state
        d.returning = True  # lands first (`_fly_agents`), charged and checked as any drone

    def _raised_flying_home(self, d: Drone, exc: Exception) -> None:
        """Flying home raised: the drone cannot be flown, it never lands (a battery failure).
        A mission error unless the drone flew home because its mission raised (it is retired
        then, and that error was counted) rather than because its time ran out."""
        if not d.retired:
            self._mission_error(d, exc)
        self._landed(d, lost=True)

    def _mission_error(self, d: Drone, exc: Exception) -> str:
        """Count the exception as a mission error (or raise it, with `strict`); its reason."""
        assert d.order is not None
        where = f"t = {self.t:g} s, {d.drone_id}, order {d.order.order_id}, car {d.car}"
        if self.strict:
            exc.add_note(f"raised by a fleet mission ({where})")
            raise exc
        reason = f"mission raised {type(exc).__name__}: {exc}"
        self.mission_errors.append(f"{where}: {reason}")
        return reason

    # -- dispatch ---------------------------------------------------------------------------
    def _dispatch(self) -> int:
        """Give queued orders drones and cars; returns how many OCPs were solved for it."""
        fleet, sc = self.fs.fleet, self.fs.scenario
        solved = 0
        if self._closing:
            return solved
        load = self._load()
        pool = None  # the eligible cars, found once per step when an order needs them
        for o in self.orders:
            if o.release_time_s > self.t + 1e-9:
                break
            if o.status != "queued":
                continue
            drone = next((d for d in self.drones if d.depot == o.depot and d.ready(self.t)), None)
            if drone is None:
                continue
            recent = {c for c, at in o.planned_at_s.items() if self.t - at < REPLAN_CAR_S}
            if pool is None:
                pool = eligible(self.models.models, fleet, sc.mission.warmup_steps)
            cars = candidates(o, pool, load, fleet, recent)
            if not cars:
                continue
            choice, why, planned = choose(drone, cars, self._mission_for, sc.risk.max_risk_J)
            solved += planned
            o.planned_at_s.update(dict.fromkeys(cars, self.t))
            if choice is None:
                o.dispatch = why
                continue
            o.status, o.attempts, o.car, o.drone = (
                "flying",
                o.attempts + 1,
                choice.car_id,
                drone.drone_id,
            )
            o.dispatch, o.decision = choice.reason, ""
            drone.mission, drone.order, drone.car = choice.mission, o, choice.car_id
            drone.mission_start_s, drone.mission_energy0_J = self.t, drone.uas.initial_energy_J
            load[choice.car_id] = load.get(choice.car_id, 0) + 1
            self.missions_flown += 1
        return solved

    def _mission_for(
        self,
        drone: Drone,
        car_id: str,
        start_m: tuple[float, float] | None = None,
        energy_J: float | None = None,
        min_energy_J: float | None = None,
    ) -> Mission:
        """A mission for `drone` towards `car_id`, started at the car's observation now: from
        the depot with a full battery, or from `start_m` (m) with `energy_J` left (J)."""
        sc = self.fs.scenario
        model = self.models.models[car_id]
        uas = drone.uas if start_m is None else dataclasses.replace(drone.uas, start_m=start_m)
        mission = Mission(
            CarView(
                model.car.path,
                self.ts,
                str(self.world.base.network_path),
                self.world.bounds_m,
                model.car.route_edges,
            ),
            self.models.planner(car_id, uas),
            model.belief.regression,
            model.profile,
            uas,
            sc.risk,
            sc.mission,
            theta_var_m2=sc.measurement.position_noise_std_m**2,
            belief=model.belief,
        )
        if energy_J is not None:  # the same drone, in the air: its battery as it is
            mission.uas.energy_J = energy_J
            mission.uas.min_energy_J = energy_J if min_energy_J is None else min_energy_J
        assert model.obs is not None
        mission.start(model.obs)
        return mission

    # -- records ----------------------------------------------------------------------------
    def _record_tracks(self) -> None:
        for d in self.drones:
            if d.mission is not None:
                x, y = d.mission.uas.position_m
                energy = float(d.mission.uas.energy_J)
                phase = "returning" if d.returning else d.mission.phase
                d.airborne_steps += 1
            else:
                (x, y) = d.uas.start_m
                ready = d.ready(self.t)
                energy = d.uas.initial_energy_J if ready else d.energy_J
                phase = "retired" if d.retired else ("landed" if ready else "turnaround")
            self.tracks.append(
                TrackRecord(
                    time_s=self.t,
                    drone=d.drone_id,
                    x_m=float(x),
                    y_m=float(y),
                    energy_J=float(energy),
                    phase=phase,
                    order_id=d.order.order_id if d.order is not None else -1,
                    car=d.car if d.mission is not None else "",
                )
            )

    def _result(self, world_report: dict, wall_s: float) -> FleetResult:
        fleet, sc = self.fs.fleet, self.fs.scenario
        records = [o.record() for o in self.orders]
        count = {
            k: sum(r.outcome == k for r in records)
            for k in ("delivered", "aborted", "missed", "failed", "open")
        }
        delivered_energy = [r.energy_J for r in records if r.outcome == "delivered"]
        total_energy = sum(r.energy_J for r in records)
        steps = max(1, round(self.t / self.ts) + 1)
        builds = self.models.build_times_s
        summary = FleetSummary(
            scenario=sc.name,
            seed=self.seed,
            cars=fleet.cars,
            depots=len(fleet.depots),
            drones=len(self.drones),
            duration_s=fleet.duration_s,
            fleet_time_s=self.t,
            orders=len(records),
            deliveries_per_hour=count["delivered"] * 3600.0 / fleet.duration_s,
            energy_per_delivery_J=(total_energy / count["delivered"]) if delivered_energy else None,
            drone_utilisation=sum(d.airborne_steps for d in self.drones)
            / (steps * len(self.drones)),
            concurrent_missions_max=self.concurrent_max,
            missions_flown=self.missions_flown,
            battery_failures=self.battery_failures,
            mission_errors=len(self.mission_errors),
            planner_builds=len(builds),
            planner_build_s_median=statistics.median(builds) if builds else None,
            wall_time_s=wall_s,
            world=world_report,
            **count,
        )
        return FleetResult(
            summary,
            records,
            self.tracks,
            self.timings,
            dict(self.depots),
            str(self.world.base.network_path),
            self.mission_logs,
            self._as_flown(),
            mission_errors=list(self.mission_errors),
        )

    def _as_flown(self) -> dict:
        """scenario.json of the fleet's folder: the [fleet] table and the scenario as flown,
        and what the world worked out (the network file, its bounds, the depots, m)."""
        sc = self.fs.scenario
        return {
            "format": FLEET_SCENARIO_FORMAT,
            "name": sc.name,
            "source": sc.source,
            "world": sc.world,
            "seed": int(self.seed),
            "fleet": dataclasses.asdict(self.fs.fleet),
            "uas": dataclasses.asdict(sc.uas),
            "resolved": {
                "network_file": str(Path(self.world.base.network_path).resolve()),
                "bounds_m": [float(v) for v in self.world.bounds_m],
                "depots": {k: [float(x), float(y)] for k, (x, y) in self.depots.items()},
            },
        }


def run_fleet(
    fs: FleetScenario,
    seed: int | None = None,
    *,
    gui: bool = False,
    strict: bool = False,
    progress: bool = False,
) -> FleetResult:
    """Build and run the fleet scenario `fs` (seed: the scenario's unless given; `strict`,
    `progress`: see `FleetRun`)."""
    seed = fs.scenario.seed if seed is None else seed
    return FleetRun(fs, seed, gui=gui, strict=strict, progress=progress).run()


def with_fleet(fs: FleetScenario, **changes: object) -> FleetScenario:
    """`fs` with [fleet] fields changed (benchmarks and tests: fleet sizes)."""
    return dataclasses.replace(fs, fleet=dataclasses.replace(fs.fleet, **changes))
