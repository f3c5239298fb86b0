"""The registry of worlds: a scenario's `world = "NAME"` picks one entry here.

A new world is one module (a config dataclass and a class with `reset()`/`step()`) and one line
in `WORLDS`.  Modules are imported only when a scenario asks for them, so SUMO is loaded only
for SUMO scenarios.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.core.profile import HistoricalProfile
from rdv_sumo.worlds.base import World


@dataclass(frozen=True)
class WorldEntry:
    """`module` holds the world class `world`; `config_module` the config dataclass `config` and
    the frozen `report` dataclass its `summary()` returns (pure modules: no simulator loaded).

    strict: every key of the world's table must be spelled out (else the config's defaults
    apply); geo: the world converts lon/lat (`lonlat_to_xy`); route_speed_limits: it has a
    speed-limit profile for `[history] kind = "speed_limits"`.  `make` builds the world.
    `prepare`: a function of `config_module` that readies the world's table of a scenario
    file before it is validated (`prepare(table, folder=, time_step_s=)` → (table, warnings):
    paths relative to the file made absolute, files it names read), or "" for none."""

    module: str
    world: str
    config_module: str
    config: str
    report: str
    strict: bool
    geo: bool
    route_speed_limits: bool
    prepare: str = ""

    def config_class(self) -> type:
        return getattr(importlib.import_module(self.config_module), self.config)

    def prepare_table(
        self, table: dict[str, Any], folder: Any, time_step_s: float
    ) -> tuple[dict[str, Any], list[str]]:
        """The world's table readied by `prepare` (unchanged without one), and its warnings."""
        if not self.prepare:
            return table, []
        prepare = getattr(importlib.import_module(self.config_module), self.prepare)
        return prepare(table, folder=folder, time_step_s=time_step_s)

    def report_class(self) -> type:
        return getattr(importlib.import_module(self.config_module), self.report)

    def make(
        self,
        config: Any,
        seed: int,
        time_step_s: float,
        measurement: MeasurementModel,
        profile: HistoricalProfile | None,
        gui: bool = False,
    ) -> World:
        """The world, seeded; `profile` drives a world that draws its car from the historical
        profile (the paper road), `gui` shows a world that has a GUI."""
        cls = getattr(importlib.import_module(self.module), self.world)
        return cls.build(
            config,
            seed=seed,
            time_step_s=time_step_s,
            measurement=measurement,
            profile=profile,
            gui=gui,
        )


WORLDS: dict[str, WorldEntry] = {
    "synthetic": WorldEntry(
        "rdv_sumo.worlds.synthetic",
        "SyntheticWorld",
        "rdv_sumo.worlds.synthetic",
        "SyntheticWorldConfig",
        "SyntheticReport",
        strict=True,
        geo=False,
        route_speed_limits=False,
    ),
    "sumo": WorldEntry(
        "rdv_sumo.worlds.sumo.world",
        "SumoWorld",
        "rdv_sumo.worlds.sumo.config",
        "SumoWorldConfig",
        "SumoReport",
        strict=False,
        geo=True,
        route_speed_limits=True,
        prepare="prepare_table",
    ),
}
