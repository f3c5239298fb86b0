"""The calibrated model's fitted parameters for one network and its traffic, kept in one file:
the process spread σ²_proc(T) and the residual shape (with the decision's own), as
`rdv-sumo fit` makes them (`rdv_sumo.batch.fit`).

Which file a mission reads (`[regression] model = "calibrated"`, `spread = "network"`):

1. `[regression] calibration = "FILE"` (relative to the scenario file): that file, which must
   have been fitted for this scenario's network and traffic;
2. else a file of the user cache (`<cache>/calibrations/<network>-<key>.json`, where
   `rdv-sumo fit` writes without `--out`), or one shipped with the package
   (`networks/calibration/*.json`), whose key is this scenario's;
3. else the older per-network entries (`rdv-sumo history --network-spread` in the user cache,
   `networks/registry.toml`), for the traffic they were fitted on;
4. else none: the mission stops with the `rdv-sumo fit` command that makes one.

The key is a SHA-256 over what changes the fitted numbers: the network file's bytes, the
demand (route files by their bytes), the drivers, the warm-up, the teleport time, the step and
the historical speeds the missions predict with (`[history] kind`, and the network table's own
key for `kind = "network"`).  A file made for another network or other traffic is refused with
the command that fits the right one.  The planner's and the regression's settings are not in
the key: a scenario that changes them flies with the map's calibration (and should be
re-fitted when it changes how the bound is used, e.g. another `confidence_z`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.history.make import network_sha256
from rdv_sumo.history.network_make import table_key
from rdv_sumo.mission.network_profiles import table_request
from rdv_sumo.mission.scenario import Scenario, ScenarioError, file_of_scenario
from rdv_sumo.outputs import atomic_path
from rdv_sumo.shipped import cache_dir, shipped_dir

FORMAT = "rdv-sumo calibration"
MODEL_VERSION = 1  # bump when the calibrated model reads its parameters differently


@dataclass(frozen=True)
class Calibration:
    """What the calibrated model reads for a network and its traffic.

    Attributes:
        spread: σ²_proc(T)'s q and τ.
        shape: the residual quantiles (with the decision's own), None for a Gaussian.
        meta: key, network, how it was fitted (stages, seeds, command), coverage measured.
    """

    spread: ProcessSpread
    shape: ResidualShape | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            **self.meta,
            "spread": dataclasses.asdict(self.spread),
            "shape": self.shape.to_dict() if self.shape is not None else None,
        }


class CalibrationFileError(ScenarioError):
    """A calibration file that cannot be read, or was fitted for other traffic."""


def _file_sha256(path: str) -> str:
    """A file's SHA-256, cached per file version (`network_sha256` hashes any file)."""
    p = pathlib.Path(path)
    return network_sha256(p) if p.is_file() else f"missing:{p.name}"


def traffic_key(scenario: Scenario, world: Any) -> dict[str, Any]:
    """What a calibration is fitted for (see the module docstring), as JSON-able values."""
    cfg = scenario.world_config
    demand = dataclasses.asdict(cfg.demand)
    demand["route_files"] = [_file_sha256(p) for p in cfg.demand.route_files]
    key: dict[str, Any] = {
        "format": FORMAT,
        "model_version": MODEL_VERSION,
        "network_sha256": network_sha256(world.network_path),
        "demand": demand,
        "drivers": dataclasses.asdict(cfg.drivers),
        "additional_files": [_file_sha256(p) for p in cfg.additional_files],
        "warmup_s": cfg.warmup_s,
        "time_to_teleport_s": cfg.time_to_teleport_s,
        "time_step_s": scenario.mission.time_step_s,
        "history_kind": scenario.history.kind,
    }
    if scenario.history.kind == "network":
        key["history_table_key"] = table_key(table_request(scenario, world))
    elif scenario.history.kind == "file":
        key["history_file"] = pathlib.Path(scenario.history.file).name
    return key


def calibration_key(scenario: Scenario, world: Any) -> str:
    """The SHA-256 naming the calibration of a scenario's network and traffic."""
    text = json.dumps(traffic_key(scenario, world), sort_keys=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def cache_path(scenario: Scenario, world: Any) -> pathlib.Path:
    """Where `rdv-sumo fit` writes without `--out`: the user cache, by network and key."""
    stem = world.network_path.name.split(".")[0]
    return cache_dir("calibrations") / f"{stem}-{calibration_key(scenario, world)[:16]}.json"


def explicit_path(scenario: Scenario) -> pathlib.Path | None:
    """`[regression] calibration` as a path (relative to the scenario file), None if not given."""
    text = scenario.regression.calibration
    return file_of_scenario(scenario, text, "calibrations") if text else None


def fit_command(scenario: Scenario, out: pathlib.Path | None = None) -> str:
    """The command that fits this scenario's calibration (into `out` when given)."""
    return f"rdv-sumo fit {scenario.source}" + (f" --out {out}" if out is not None else "")


def write_calibration(path: pathlib.Path, calibration: Calibration) -> None:
    """Write the file whole or not at all."""
    with atomic_path(pathlib.Path(path)) as tmp:
        tmp.write_text(json.dumps(calibration.to_dict(), indent=2, sort_keys=True) + "\n")


@lru_cache(maxsize=16)
def _read(path: pathlib.Path, mtime_ns: int, size: int) -> Calibration:
    try:
        d = json.loads(path.read_text())
        if d.get("format") != FORMAT:
            raise ValueError(f"its format is {d.get('format')!r}, not {FORMAT!r}")
        spread = ProcessSpread(**d["spread"])
        shape = ResidualShape.from_dict(d["shape"]) if d.get("shape") else None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CalibrationFileError(
            f"the calibration file {path} cannot be read ({err}); make it again with "
            "`rdv-sumo fit SCENARIO`"
        ) from None
    meta = {k: v for k, v in d.items() if k not in ("format", "spread", "shape")}
    return Calibration(spread, shape, meta)


def read_calibration(path: pathlib.Path) -> Calibration:
    """A calibration file, read once per process and file version."""
    path = pathlib.Path(path)
    st = path.stat()
    return _read(path, st.st_mtime_ns, st.st_size)


def _shipped_files() -> list[pathlib.Path]:
    try:
        return sorted((shipped_dir("networks") / "calibration").glob("*.json"))
    except FileNotFoundError:
        return []


def calibration_for_mission(scenario: Scenario, world: Any) -> Calibration | None:
    """The scenario's calibration file (1 and 2 of the module docstring), None when it has
    none: the caller falls back to the older per-network entries."""
    key = calibration_key(scenario, world)
    explicit = explicit_path(scenario)
    if explicit is not None:
        if not explicit.is_file():
            raise CalibrationFileError(
                f"{scenario.source} [regression]: the calibration file {explicit} does not "
                f"exist; make it with `{fit_command(scenario, explicit)}`"
            )
        cal = read_calibration(explicit)
        if cal.meta.get("key") != key:
            raise CalibrationFileError(
                f"{scenario.source} [regression]: {explicit} was fitted for "
                f"{_fitted_for(cal)}, not for this scenario's network and traffic "
                f"({world.network_path.name}); fit one with "
                f"`{fit_command(scenario, explicit)}`"
            )
        return cal
    cached = cache_path(scenario, world)
    for path in (cached, *_shipped_files()):
        if path.is_file():
            cal = read_calibration(path)
            if cal.meta.get("key") == key:
                return cal
    return None


def _fitted_for(cal: Calibration) -> str:
    m = cal.meta
    return f"network {m.get('network', '?')!r} ({m.get('network_file', '?')}) and its traffic"
