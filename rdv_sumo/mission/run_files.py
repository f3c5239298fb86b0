"""What a run folder keeps beside summary.json and log.parquet, so that it can be drawn,
animated and exported from its files alone (see `rdv_sumo.viz.rundata`):

- ``scenario.json``: the scenario as it was flown: every table of the scenario with its values
  after validation (defaults filled in, UAS lon/lat converted to world metres), the seed the
  run used, and a ``resolved`` table with what the world worked out (the route length and, on
  a SUMO network, the network file, its bounds and the route's edge ids);
- ``route.parquet``: the car's route p(θ) as a polyline: columns ``theta_m``, ``x_m``, ``y_m``
  (θ increasing; p(θ) between two rows is linear in θ, exactly as the world's path is).

Pure: built from the scenario, the world and the UAS configuration the mission flew with; the
world is asked only for what the `World` protocol and its optional attributes offer.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.core.uas import UASConfig
from rdv_sumo.mission.scenario import Scenario
from rdv_sumo.worlds.base import World

SCENARIO_FORMAT = "rdv-sumo-scenario/1"
SCENARIO_FILE = "scenario.json"
ROUTE_FILE = "route.parquet"
RUN_FILES = (SCENARIO_FILE, ROUTE_FILE)
_SECTIONS = ("planner", "risk", "mission", "measurement", "regression", "history")


def route_table(path: Any) -> pd.DataFrame:
    """The route polyline of a world's path (a PolylinePath, or the paper's straight LinePath,
    for which the two end points suffice)."""
    theta = getattr(path, "arc_lengths_m", None)
    if theta is None:
        theta = np.array([0.0, float(path.length_m)])
    theta = np.asarray(theta, dtype=float)
    xy = np.asarray(path.position(theta), dtype=float)
    return pd.DataFrame({"theta_m": theta, "x_m": xy[:, 0], "y_m": xy[:, 1]})


def resolved_scenario(
    scenario: Scenario, seed: int, world: World, uas: UASConfig
) -> dict[str, Any]:
    """The scenario as flown, as plain data for scenario.json."""
    data: dict[str, Any] = {
        "format": SCENARIO_FORMAT,
        "name": scenario.name,
        "source": scenario.source,
        "world": scenario.world,
        "seed": int(seed),
    }
    for section in _SECTIONS:
        data[section] = dataclasses.asdict(getattr(scenario, section))
    data["uas"] = dataclasses.asdict(uas)  # lon/lat already converted to world metres
    if dataclasses.is_dataclass(scenario.world_config):
        data[scenario.world] = dataclasses.asdict(scenario.world_config)
    resolved: dict[str, Any] = {"route_length_m": float(world.path.length_m)}
    network = getattr(world, "network_path", None)
    if network is not None:
        resolved["network_file"] = str(Path(network).resolve())
    bounds = getattr(world, "bounds_m", None)
    if bounds is not None:
        resolved["bounds_m"] = [float(v) for v in bounds]
    edges = getattr(world, "route_edges", None)
    if edges is not None:
        resolved["route_edges"] = [str(e) for e in edges]
    data["resolved"] = resolved
    return data


def run_files(scenario: Scenario, seed: int, world: World, uas: UASConfig) -> dict[str, Any]:
    """The further run-folder files, by name: a dict for .json, a table for .parquet."""
    return {
        SCENARIO_FILE: resolved_scenario(scenario, seed, world, uas),
        ROUTE_FILE: route_table(world.path),
    }
