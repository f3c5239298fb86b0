"""Fleet throughput: one Berlin fleet run (one libsumo run, every drone planning every step),
timed step by step, and deliveries per hour against the fleet size.

For every step of the fleet's clock: the SUMO step (libsumo and the cars' observations:
`sumo_step_ms`), the whole step (orders, every drone's observe/plan/act, dispatch, the beliefs
learning, SUMO: `fleet_step_ms`) and how many drones solved an OCP in it.  `per_mission_ms` is
(fleet_step_ms − sumo_step_ms) / drones that solved, median over the steps in which any did;
`realtime_factor` is simulated seconds per wall second of the clock's loop (one core).
`solve_ms_per_mission` is the same median of the time in `planner.solve` calls alone (the
solver, the parameters and the plan) per drone that solved: the floor under `per_mission_ms`.
`*_at_50`: the same figures over the steps with at least 50 drones airborne.  Every run is
strict: a mission that raises stops the benchmark rather than leave a fleet short of a drone.
`--sizes 1,5,20,50` also runs the scenario with that many drones (spread over the depots,
shorter order window `--size-duration`) and prints deliveries per hour for each.  The last line
printed is one JSON object with the figures.

    python benchmarks/fleet.py [--scenario berlin_fleet] [--seed 0] [--duration S] [--sizes 1,5,20,50]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

from rdv_sumo.core.planner import RendezvousPlanner
from rdv_sumo.fleet.config import load_fleet_scenario
from rdv_sumo.fleet.run import FleetRun, with_fleet
from rdv_sumo.mission.scenario import resolve_scenario_path


def spread_drones(fs, drones: int):
    """`fs` with `drones` drones over its depots (the first ones get the remainder)."""
    depots = fs.fleet.depots
    base, extra = divmod(drones, len(depots))
    counts = [base + (i < extra) for i in range(len(depots))]
    kept = tuple(
        dataclasses.replace(d, drones=n) for d, n in zip(depots, counts, strict=True) if n > 0
    )
    names = {d.name for d in kept}
    orders = tuple(o for o in fs.fleet.orders if o.depot in names)
    return with_fleet(fs, depots=kept, orders=orders)


def progress(run: FleetRun) -> None:
    """Every 50 steps, one line on stderr: the clock, drones airborne, orders open."""
    if round(run.t) % 50 == 0:
        airborne = sum(d.flying for d in run.drones)
        open_ = sum(o.is_open for o in run.orders if o.release_time_s <= run.t)
        print(f"  t = {run.t:5.0f} s: {airborne} airborne, {open_} open", file=sys.stderr)


def _per_planning_drone_s(step) -> float:
    """A step's cost beyond SUMO's per drone that solved an OCP in it (s)."""
    return (step.fleet_s - step.sumo_s) / step.solved


def _median_ms(values_s: list[float]) -> float | None:
    """The median of times in s, in ms (None when there are none)."""
    return round(statistics.median(values_s) * 1e3, 3) if values_s else None


def main_run(fs, seed: int, name: str) -> dict:
    """The timed fleet run: its figures (printed, and returned for the JSON line)."""
    solve_s = [0.0]  # this step's time in planner.solve so far
    per_step: list[float] = []  # each step's, in the order of result.timings
    solve = RendezvousPlanner.solve

    def timed_solve(self, *args, **kwargs):
        w0 = time.perf_counter()
        try:
            return solve(self, *args, **kwargs)
        finally:
            solve_s[0] += time.perf_counter() - w0

    def on_step(run: FleetRun) -> None:
        per_step.append(solve_s[0])
        solve_s[0] = 0.0
        progress(run)

    RendezvousPlanner.solve = timed_solve  # type: ignore[method-assign]
    try:
        t0 = time.perf_counter()
        result = FleetRun(fs, seed, on_step=on_step, strict=True).run()
        wall = time.perf_counter() - t0
    finally:
        RendezvousPlanner.solve = solve  # type: ignore[method-assign]
    s = result.summary
    steps = result.timings
    solving = [(x, sv) for x, sv in zip(steps, per_step) if x.solved > 0]
    per_mission = [_per_planning_drone_s(x) for x, _ in solving]
    solve_per_mission = [sv / x.solved for x, sv in solving]
    loop_s = sum(x.fleet_s for x in steps)
    ts = fs.scenario.mission.time_step_s
    busy = [x for x in steps if x.airborne >= 50]
    per_mission_busy = [_per_planning_drone_s(x) for x in busy if x.solved > 0]
    figures = {
        "drones": s.drones,
        "cars": s.cars,
        "concurrent_missions_max": s.concurrent_missions_max,
        "steps": len(steps),
        "steps_with_50_airborne": len(busy),
        "sumo_step_ms": _median_ms([x.sumo_s for x in steps]),
        "fleet_step_ms": _median_ms([x.fleet_s for x in steps]),
        "per_mission_ms": _median_ms(per_mission),
        "solve_ms_per_mission": _median_ms(solve_per_mission),
        "fleet_step_ms_at_50": _median_ms([x.fleet_s for x in busy]),
        # the targets' own reading: in the steps with >= 50 drones airborne
        "per_mission_ms_at_50": _median_ms(per_mission_busy),
        "realtime_factor_at_50": (
            round(len(busy) * ts / sum(x.fleet_s for x in busy), 3) if busy else None
        ),
        "realtime_factor": round(len(steps) * ts / loop_s, 3) if loop_s else None,
        "wall_s": round(wall, 1),
        "planner_build_ms": (
            round(s.planner_build_s_median * 1e3, 1) if s.planner_build_s_median else None
        ),
        "planner_builds": s.planner_builds,
        "orders": s.orders,
        "delivered": s.delivered,
        "deliveries_per_hour": round(s.deliveries_per_hour, 1),
        "battery_failures": s.battery_failures,
    }
    print(
        f"{name}, seed {seed}: {s.drones} drones, {s.cars} cars, "
        f"{len(steps)} steps ({wall:.0f} s wall)"
    )
    print(
        f"airborne at once: at most {s.concurrent_missions_max}; {len(busy)} steps with 50 or more"
        f" (in them: per planning drone {figures['per_mission_ms_at_50']} ms, realtime factor "
        f"{figures['realtime_factor_at_50']})"
    )
    print(
        f"step medians: SUMO {figures['sumo_step_ms']} ms, fleet {figures['fleet_step_ms']} ms, "
        f"per planning drone {figures['per_mission_ms']} ms "
        f"(of it in planner.solve {figures['solve_ms_per_mission']} ms); "
        f"realtime factor {figures['realtime_factor']}"
    )
    print(
        f"orders {s.orders}: {s.delivered} delivered ({s.deliveries_per_hour:.0f}/h), "
        f"{s.aborted} aborted, {s.missed} missed, {s.failed} failed, {s.open} open; "
        f"battery failures {s.battery_failures}"
    )
    return figures


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="berlin_fleet")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=None, help="order window (s)")
    ap.add_argument("--drain", type=float, default=None, help="drain after it (s)")
    ap.add_argument(
        "--sizes", default="", help="fleet sizes for deliveries per hour, e.g. 1,5,20,50"
    )
    ap.add_argument("--size-duration", type=float, default=300.0)
    ap.add_argument(
        "--sweep",
        type=int,
        default=0,
        metavar="N",
        help="also fly seeds 0..N-1 with --sweep-drones drones and count battery failures",
    )
    ap.add_argument("--sweep-drones", type=int, default=6)
    ap.add_argument("--sweep-cars", type=int, default=60)
    ap.add_argument("--sweep-duration", type=float, default=60.0)
    ap.add_argument("--sweep-drain", type=float, default=120.0)
    ap.add_argument("--skip-main", action="store_true", help="only the sizes and the sweep")
    args = ap.parse_args()
    fs = load_fleet_scenario(resolve_scenario_path(args.scenario))
    if args.duration is not None:
        fs = with_fleet(fs, duration_s=args.duration)
    if args.drain is not None:
        fs = with_fleet(fs, drain_s=args.drain)

    figures: dict = {}
    if not args.skip_main:
        figures = main_run(fs, args.seed, args.scenario)
    if args.sizes:
        rates = {}
        for n in (int(v) for v in args.sizes.split(",")):
            sized = with_fleet(spread_drones(fs, n), duration_s=args.size_duration)
            r = FleetRun(sized, args.seed, strict=True).run().summary
            rates[str(n)] = round(r.deliveries_per_hour, 1)
            print(
                f"{n:3d} drones: {r.delivered}/{r.orders} delivered, "
                f"{r.deliveries_per_hour:.0f} deliveries/h, utilisation {r.drone_utilisation:.2f}"
            )
        figures["deliveries_per_hour_by_drones"] = rates
    if args.sweep:
        failures, delivered, orders = 0, 0, 0
        for seed in range(args.sweep):
            sized = with_fleet(
                spread_drones(fs, args.sweep_drones),
                cars=args.sweep_cars,
                route_pool=2 * args.sweep_cars,
                duration_s=args.sweep_duration,
                drain_s=args.sweep_drain,
            )
            r = FleetRun(sized, seed, on_step=progress, strict=True).run().summary
            failures += r.battery_failures
            delivered, orders = delivered + r.delivered, orders + r.orders
            print(
                f"seed {seed:2d}: {r.delivered}/{r.orders} delivered, "
                f"battery failures {r.battery_failures}"
            )
        figures["sweep"] = {
            "seeds": args.sweep,
            "drones": args.sweep_drones,
            "cars": args.sweep_cars,
            "orders": orders,
            "delivered": delivered,
            "battery_failures": failures,
        }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
