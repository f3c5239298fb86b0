"""A fleet run's folder as the animation and the export read it (`rdv-sumo fleet --out DIR`):
``summary.json``, ``scenario.json`` (the fleet as flown: network file, depots),
``orders.parquet``, ``tracks.parquet`` (every drone at every step, on the fleet's clock) and
``missions/<label>/`` (each mission's run folder; its log holds its car's positions).

The fleet's clock starts at 0; SUMO's time is the clock plus the run's offset
(`sumo_offset_s`: the SUMO time of the last step less the clock's).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.viz.rundata import RunFolderError

FLEET_FILES = ("summary.json", "scenario.json", "orders.parquet", "tracks.parquet")
GROUND = ("landed", "turnaround", "retired")  # track phases of a drone that is not flying


def is_fleet_folder(folder: str | Path) -> bool:
    """A fleet run's folder (orders and tracks), not one mission's."""
    d = Path(folder)
    return (d / "tracks.parquet").is_file() and (d / "orders.parquet").is_file()


@dataclass
class FleetRunData:
    summary: dict[str, Any]
    scenario: dict[str, Any]
    orders: pd.DataFrame
    tracks: pd.DataFrame
    run_dir: Path
    _cars: list[CarTrack] | None = field(default=None, repr=False)

    @classmethod
    def load(cls, folder: str | Path) -> FleetRunData:
        d = Path(folder)
        missing = [n for n in FLEET_FILES if not (d / n).is_file()]
        if missing:
            raise RunFolderError(
                f"fleet folder {d} has no {', '.join(missing)}; re-run the fleet with this "
                "version of `rdv-sumo fleet`"
            )
        try:
            summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
            scenario = json.loads((d / "scenario.json").read_text(encoding="utf-8"))
            orders = pd.read_parquet(d / "orders.parquet")
            tracks = pd.read_parquet(d / "tracks.parquet")
        except (OSError, ValueError) as exc:
            reason = " ".join(str(exc).split())
            raise RunFolderError(
                f"cannot read fleet folder {d}: {reason}; re-run the fleet into it"
            ) from None
        if tracks.empty:
            raise RunFolderError(f"fleet folder {d}: tracks.parquet has no rows")
        return cls(summary, scenario, orders, tracks, d)

    def network_file(self, override: str | Path | None = None) -> Path:
        name = override or self.scenario.get("resolved", {}).get("network_file")
        if not name:
            raise RunFolderError(
                f"{self.run_dir}: scenario.json names no network file; pass it with --net FILE"
            )
        p = Path(name).expanduser()
        if not p.is_file():
            raise RunFolderError(
                f"network file {p} does not exist (the fleet folder may come from another "
                "machine); pass it with --net FILE"
            )
        return p

    @property
    def depots(self) -> dict[str, tuple[float, float]]:
        raw = self.scenario.get("resolved", {}).get("depots", {})
        return {k: (float(v[0]), float(v[1])) for k, v in raw.items()}

    @property
    def times(self) -> np.ndarray:
        """The fleet's steps (s on its clock)."""
        return np.unique(self.tracks["time_s"].to_numpy(float))

    @property
    def sumo_offset_s(self) -> float:
        world = self.summary.get("world", {})
        return float(world.get("sumo_time_s", 0.0)) - float(self.summary.get("fleet_time_s", 0.0))

    def flights(self) -> list[tuple[str, int, pd.DataFrame]]:
        """Each drone's flights: (drone, order, its airborne track rows in time order)."""
        air = self.tracks[~self.tracks["phase"].isin(GROUND)]
        return [
            (str(drone), int(order), g.sort_values("time_s"))
            for (drone, order), g in air.groupby(["drone", "order_id"], sort=True)
        ]

    def cars(self) -> list[CarTrack]:
        """The track of the car of every mission (from the missions' logs, on the fleet's
        clock), in the missions' order."""
        if self._cars is None:
            found = []
            offset = self.sumo_offset_s
            for log_file in sorted((self.run_dir / "missions").glob("*/log.parquet")):
                log = pd.read_parquet(
                    log_file, columns=["world_time_s", "car_x_m", "car_y_m", "car_active"]
                )
                summary = json.loads((log_file.parent / "summary.json").read_text())
                on = log["car_active"].to_numpy(bool)
                found.append(
                    CarTrack(
                        str(summary.get("car", "")),
                        log_file.parent.name,
                        log["world_time_s"].to_numpy(float)[on] - offset,
                        log[["car_x_m", "car_y_m"]].to_numpy(float)[on],
                    )
                )
            self._cars = found
        return self._cars


@dataclass(frozen=True)
class CarTrack:
    """One mission's car: its id, the mission's folder name, times (s, fleet clock), x/y (m)."""

    car: str
    mission: str
    times_s: np.ndarray
    xy_m: np.ndarray

    def at(self, t: float) -> np.ndarray | None:
        """Where the car is at fleet time t (m), None outside the mission's log."""
        if self.times_s.size == 0 or not (self.times_s[0] <= t <= self.times_s[-1]):
            return None
        k = int(np.searchsorted(self.times_s, t, side="right") - 1)
        return self.xy_m[k]
