"""The schemas of a fleet run's outputs, defined once: `OrderRecord` is one row of
orders.parquet, `TrackRecord` one row of tracks.parquet (every drone at every step),
`FleetSummary` is summary.json."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rdv_sumo.mission.records import record_columns
from rdv_sumo.outputs import write_run, write_summary, write_table

FLEET_SCENARIO_FORMAT = "rdv-sumo-fleet/1"  # a fleet folder's scenario.json
OrderOutcome = Literal["delivered", "aborted", "missed", "failed", "open"]


@dataclass(frozen=True)
class OrderRecord:
    """One order as it ended (s on the fleet's clock, which starts at 0; m; J).

    car, drone: of its last attempt ('' when none was made); decision: that attempt's
    ("proceed" | "abort" | "" when undecided or never flown); drop_time_s: when the parcel went
    onto the car; delivery_time_s: when that car reached its route's end; energy_J: what every
    attempt for it cost the drones; dispatch: why the car was chosen (the candidates' plans)."""

    order_id: int
    release_time_s: float
    depot: str
    destination_x_m: float
    destination_y_m: float
    car: str
    drone: str
    attempts: int
    decision: str
    outcome: OrderOutcome
    reason: str
    drop_time_s: float
    delivery_time_s: float
    energy_J: float
    dispatch: str


@dataclass(frozen=True)
class TrackRecord:
    """One drone at the start of one step (s, m, J).  phase: the mission's (deciding,
    committed, landing, aborting), 'returning' (its mission's time ran out, or it raised:
    flying home), 'landed' (at its depot, ready), 'turnaround' (landed, not ready yet) or
    'retired'."""

    time_s: float
    drone: str
    x_m: float
    y_m: float
    energy_J: float
    phase: str
    order_id: int
    car: str


@dataclass(frozen=True)
class FleetSummary:
    """What a fleet run came to: orders by outcome, rates (per hour of the order window),
    energy (J), utilisation (the share of drone-time airborne), the most missions flown at
    once, battery failures (energy < 0, or a drone not landed at the end), mission errors
    (missions that raised: defects, not flight outcomes; see `rdv_sumo.fleet.run`), timings
    (s)."""

    scenario: str
    seed: int
    cars: int
    depots: int
    drones: int
    duration_s: float
    fleet_time_s: float
    orders: int
    delivered: int
    aborted: int
    missed: int
    failed: int
    open: int
    deliveries_per_hour: float
    energy_per_delivery_J: float | None
    drone_utilisation: float
    concurrent_missions_max: int
    missions_flown: int
    battery_failures: int
    mission_errors: int
    planner_builds: int
    planner_build_s_median: float | None
    wall_time_s: float
    world: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """The summary.json entries; timings that vary from run to run are left out, so the
        same scenario and seed give the same bytes."""
        out = dataclasses.asdict(self)
        for volatile in ("wall_time_s", "planner_build_s_median"):
            out.pop(volatile)
        return out


@dataclass(frozen=True)
class MissionLog:
    """One mission of a fleet run as it ended: `label` (order, drone, attempt), its
    summary.json entries (the mission's, with the fleet's scenario and seed, the order, the
    drone and the car) and its log rows (`rdv_sumo.mission.records`)."""

    label: str
    summary: dict[str, Any]
    log: list[Any]
    files: dict[str, Any] = dataclasses.field(default_factory=dict)  # scenario.json, route


def fleet_summary_columns() -> tuple[tuple[str, str], ...]:
    """A fleet batch row's summary columns with their types (`rdv_sumo.batch`): the fleet
    summary's scalar fields (the seed is a parameter column; the world report goes to
    extra_json).  `outcome` is "done" for a fleet that ran, "error" for one that could not."""
    # the seed is a parameter column, the world report a table (extra_json), the rest timing
    skip = ("seed", "world", "wall_time_s", "planner_build_s_median")
    return (("outcome", "string"), *record_columns(FleetSummary, skip=skip))


def write_fleet_run(
    out: Path,
    orders: list[OrderRecord],
    tracks: list[TrackRecord],
    summary: FleetSummary,
    draw: Callable[[Path, Any, Any], list[str]] | None = None,
    missions: list[MissionLog] | None = None,
    as_flown: dict[str, Any] | None = None,
) -> list[str]:
    """A fleet's run folder: orders.parquet, tracks.parquet, scenario.json (the fleet as
    flown: network file, depots), each mission's folder missions/<label>/ (a run folder like
    `rdv-sumo run`'s: summary.json, log.parquet, scenario.json, route.parquet), then
    what `draw(out, orders, tracks)` writes (the figures; it returns their names), summary.json
    last, each atomically: a folder with a summary.json is complete.  The names written,
    summary first."""
    import shutil

    import pandas as pd

    order_table = pd.DataFrame([dataclasses.asdict(r) for r in orders])
    track_table = pd.DataFrame([dataclasses.asdict(r) for r in tracks])
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").unlink(missing_ok=True)  # the folder is incomplete until the end
    write_table(out / "orders.parquet", order_table)
    write_table(out / "tracks.parquet", track_table)
    written = ["orders.parquet", "tracks.parquet"]
    if as_flown:
        write_summary(out / "scenario.json", as_flown)
        written.append("scenario.json")
    shutil.rmtree(out / "missions", ignore_errors=True)  # none of an earlier run may stay
    if missions:
        for m in missions:
            write_run(out / "missions" / m.label, m.summary, m.log, files=m.files)
        written.append("missions/")
    if draw is not None:
        written += draw(out, order_table, track_table)
    write_summary(out / "summary.json", summary.to_dict())
    return ["summary.json", *written]
