"""Scenario files (TOML): schema, validation, and building the mission from them.

Each table of the file maps 1:1 onto a frozen config dataclass; every key is checked for
being known, present (unless the dataclass lists it in `__optional__`, or the table is the
`[sumo]` one whose advanced knobs have defaults), of the right type and in range.  Errors name
the file, the key and what is allowed.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any, Literal

import numpy as np

from .measurement import MeasurementModel
from .mission import Mission, MissionConfig, MissionResult
from .planner import PlannerConfig, RendezvousPlanner
from .profile import HistoricalProfile, LinearDecayProfile
from .regression import (BayesianLinearRegression, Posterior, RegressionConfig, make_psi,
                         profile_weights)
from .risk import RiskConfig
from .uas import UASConfig
from .worlds.base import World, WorldError
from .worlds.synthetic import SyntheticWorld, SyntheticWorldConfig

WorldKind = Literal["synthetic", "sumo"]


class ScenarioError(ValueError):
    """A scenario file is wrong; the message names the file, the key and the fix."""


@dataclass(frozen=True)
class HistoryConfig:
    """Where θ̇_h(t) comes from: `linear_decay` (the paper's v₀(1 − t/T)), `speed_limits`
    (the SUMO route's limits), or `file` (a Parquet profile made by `rdv-sumo history`)."""

    kind: Literal["linear_decay", "speed_limits", "file"] = "linear_decay"
    initial_speed_mps: float = 10.0
    decay_time_s: float = 200.0
    file: str = ""
    make_if_missing: bool = False

    __optional__ = ("initial_speed_mps", "decay_time_s", "file", "make_if_missing")

    def __post_init__(self) -> None:
        if self.kind == "linear_decay" and (self.initial_speed_mps <= 0 or self.decay_time_s <= 0):
            raise ValueError("initial_speed_mps and decay_time_s must be positive")
        if self.kind == "file" and not self.file:
            raise ValueError("kind = 'file' needs file = 'path/to/profile.parquet'")


@dataclass(frozen=True)
class Scenario:
    """A validated scenario.  `source` is the file it came from (for messages and outputs)."""

    name: str
    source: str
    world: WorldKind
    seed: int
    uas: UASConfig
    planner: PlannerConfig
    risk: RiskConfig
    mission: MissionConfig
    measurement: MeasurementModel
    regression: RegressionConfig
    history: HistoryConfig
    synthetic: SyntheticWorldConfig | None = None
    sumo: Any = None
    uas_lonlat: tuple[tuple[str, tuple[float, float]], ...] = ()


_TOP_KEYS = {"name", "description", "world", "seed"}
_SECTIONS: dict[str, type] = {
    "uas": UASConfig,
    "planner": PlannerConfig,
    "risk": RiskConfig,
    "mission": MissionConfig,
    "measurement": MeasurementModel,
    "regression": RegressionConfig,
    "history": HistoryConfig,
}
_LONLAT_KEYS = {"start_lonlat": "start_m", "landing_lonlat": "landing_m", "abort_lonlat": "abort_m"}


def _sumo_config_class() -> type:
    from .worlds.sumo import SumoWorldConfig  # SUMO is imported only for SUMO scenarios

    return SumoWorldConfig


# ----------------------------------------------------------------------------------------------
# Generic validation of a TOML table against a frozen dataclass
# ----------------------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} ({', '.join(_type_name(a) for a in args)})"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp) if a is not type(None))
    if dataclasses.is_dataclass(tp):
        return "a table"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def _convert(value: Any, tp: Any, key: str, where: str) -> Any:
    """Check `value` against the type hint `tp`, returning it in the dataclass's form."""
    origin = typing.get_origin(tp)
    bad = ScenarioError(f"{where}: '{key}' must be {_type_name(tp)}, got {value!r}")
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, key, where)
            except ScenarioError:
                pass
        raise bad
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise bad
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise bad
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]", where) for i, v in enumerate(value))
        if len(value) != len(args):
            raise bad
        return tuple(_convert(v, a, f"{key}[{i}]", where) for i, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise bad
        return from_table(tp, value, f"{where} [{key}]", strict=False)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is bool or tp is str:
        if not isinstance(value, tp):
            raise bad
        return value
    return value


def from_table(cls: type, table: dict[str, Any], where: str, strict: bool = True) -> Any:
    """Build the frozen dataclass `cls` from a TOML table, or raise a ScenarioError.

    strict: every field must be present unless listed in `cls.__optional__`; otherwise fields
    with defaults may be left out.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and not f.name.startswith("_")}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ScenarioError(f"{where}: unknown key '{unknown[0]}'; allowed keys are "
                            f"{', '.join(sorted(fields))}")
    optional = set(getattr(cls, "__optional__", ()))
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        has_default = (f.default is not dataclasses.MISSING
                       or f.default_factory is not dataclasses.MISSING)
        if name not in table:
            if not has_default or (strict and name not in optional):
                raise ScenarioError(f"{where}: missing key '{name}' ({_type_name(hints[name])}); "
                                    f"add it to the table")
            continue
        kwargs[name] = _convert(table[name], hints[name], name, where)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as err:
        raise ScenarioError(f"{where}: {err}") from None


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------


def apply_overrides(data: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Set dotted keys ("planner.kind", "sumo.demand.scale") in a parsed scenario table."""
    out = copy.deepcopy(data)
    for dotted, value in overrides.items():
        node = out
        parts = dotted.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ScenarioError(f"override '{dotted}': '{part}' is not a table")
        node[parts[-1]] = value
    return out


def read_toml(path: str | FsPath) -> dict[str, Any]:
    p = FsPath(path)
    if not p.is_file():
        raise ScenarioError(f"scenario file {p} does not exist; give the path to a .toml file "
                            f"(see scenarios/ for examples)")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{p}: not valid TOML: {err}") from None


def load_scenario(path: str | FsPath, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read and validate a scenario file; `overrides` are dotted keys applied first."""
    data = read_toml(path)
    return parse_scenario(apply_overrides(data, overrides or {}), str(path))


def parse_scenario(data: dict[str, Any], source: str) -> Scenario:
    where = str(source)
    world = data.get("world")
    if world not in ("synthetic", "sumo"):
        raise ScenarioError(f"{where}: 'world' must be 'synthetic' or 'sumo', got {world!r}")
    world_section = world
    allowed = _TOP_KEYS | set(_SECTIONS) | {world_section}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ScenarioError(f"{where}: unknown key or table '{unknown[0]}'; allowed are "
                            f"{', '.join(sorted(allowed))}")
    for key, tp in (("name", str), ("seed", int)):
        if key not in data:
            raise ScenarioError(f"{where}: missing key '{key}' ({_type_name(tp)})")
        _convert(data[key], tp, key, where)
    configs: dict[str, Any] = {}
    for section, cls in _SECTIONS.items():
        table = data.get(section)
        if not isinstance(table, dict):
            raise ScenarioError(f"{where}: missing table [{section}]; every scenario spells out "
                                f"[{'], ['.join(_SECTIONS)}]")
        table = dict(table)
        if section == "uas":
            lonlat = {k: table.pop(k) for k in list(table) if k in _LONLAT_KEYS}
            for k in lonlat:  # placeholder x/y until the world converts lon/lat
                table.setdefault(_LONLAT_KEYS[k], [0.0, 0.0])
            uas_lonlat = tuple(
                (_LONLAT_KEYS[k], _convert(v, tuple[float, float], k, f"{where} [uas]"))
                for k, v in sorted(lonlat.items()))
        configs[section] = from_table(cls, table, f"{where} [{section}]")
    ts, planner = configs["mission"].time_step_s, configs["planner"]
    if ts > planner.dwell_time_s:
        # A leg shorter than one step would be overflown: v₁ is held for a whole step.
        raise ScenarioError(f"{where}: [mission] time_step_s = {ts:g} is longer than [planner] "
                            f"dwell_time_s = {planner.dwell_time_s:g}; every leg must last at "
                            f"least one step: raise dwell_time_s or shorten the step")
    world_table = data.get(world_section)
    if not isinstance(world_table, dict):
        raise ScenarioError(f"{where}: world = '{world}' needs a [{world_section}] table")
    if world == "synthetic":
        world_cfg = from_table(SyntheticWorldConfig, world_table, f"{where} [synthetic]")
        if uas_lonlat:
            raise ScenarioError(f"{where} [uas]: lon/lat positions need a SUMO network; "
                                f"use start_m/landing_m/abort_m on the synthetic road")
        if configs["history"].kind == "speed_limits":
            raise ScenarioError(f"{where} [history]: kind 'speed_limits' needs world = 'sumo'")
    else:
        world_cfg = from_table(_sumo_config_class(), world_table, f"{where} [sumo]", strict=False)
    return Scenario(
        name=data["name"], source=where, world=world, seed=data["seed"],
        synthetic=world_cfg if world == "synthetic" else None,
        sumo=world_cfg if world == "sumo" else None,
        uas_lonlat=uas_lonlat, **configs,
    )


# ----------------------------------------------------------------------------------------------
# Building
# ----------------------------------------------------------------------------------------------


def make_world(scenario: Scenario, seed: int, gui: bool = False,
               profile: HistoricalProfile | None = None) -> World:
    ts = scenario.mission.time_step_s
    if scenario.world == "synthetic":
        assert scenario.synthetic is not None
        h = scenario.history
        prof = profile or LinearDecayProfile(h.initial_speed_mps, h.decay_time_s)
        return SyntheticWorld(scenario.synthetic, prof, seed, ts, scenario.measurement)
    from .worlds.sumo import SumoWorld

    return SumoWorld(scenario.sumo, seed, ts, scenario.measurement, gui=gui)


def resolve_uas(scenario: Scenario, world: World) -> UASConfig:
    """UAS positions in the world's metres, lon/lat converted; reject a start off the map."""
    uas = scenario.uas
    if scenario.uas_lonlat:
        to_xy = getattr(world, "lonlat_to_xy", None)
        if to_xy is None:
            raise WorldError(f"{scenario.source} [uas]: this world has no geo-reference; "
                             f"give start_m/landing_m/abort_m in metres")
        uas = dataclasses.replace(uas, **{k: tuple(to_xy(*ll)) for k, ll in scenario.uas_lonlat})
    bounds = getattr(world, "bounds_m", None)
    if bounds is not None:
        xmin, ymin, xmax, ymax = bounds
        for name in ("start_m", "landing_m", "abort_m"):
            x, y = getattr(uas, name)
            if not (xmin <= x <= xmax and ymin <= y <= ymax):
                raise WorldError(
                    f"{scenario.source} [uas]: {name} = ({x:.1f}, {y:.1f}) lies outside the "
                    f"network bounds x ∈ [{xmin:.0f}, {xmax:.0f}], y ∈ [{ymin:.0f}, {ymax:.0f}]; "
                    f"move it onto the map")
    return uas


def load_profile(scenario: Scenario, world: World) -> HistoricalProfile:
    h = scenario.history
    if h.kind == "linear_decay":
        return LinearDecayProfile(h.initial_speed_mps, h.decay_time_s)
    if h.kind == "speed_limits":
        return world.default_profile()
    from .history import profile_for_mission  # file profiles come from the history module

    return profile_for_mission(scenario, world)


def build_mission(scenario: Scenario, world: World, profile: HistoricalProfile) -> Mission:
    """Everything below the world, wired once (the planner is built here, once)."""
    uas = resolve_uas(scenario, world)
    m = scenario.mission
    basis = scenario.regression.make_basis()
    if scenario.planner.kind == "prior_only":
        # No learning: predict with the historical profile itself, and no weight uncertainty.
        speeds = np.asarray(profile.mean(np.arange(0.0, m.max_duration_s, m.time_step_s)))
        w_h = profile_weights(basis, np.linspace(speeds.min() - 1.0, speeds.max() + 1.0, 50))
        prior = Posterior(w_h, 1e-9 * np.eye(basis.dim), 0)
    elif scenario.regression.prior_source == "history":
        from .history import prior_for_mission

        prior = prior_for_mission(scenario, world, basis)
    else:
        prior = scenario.regression.prior()
    regression = BayesianLinearRegression(basis, prior, scenario.measurement.speed_noise_std_mps)
    # ψ must cover every time a plan may query: warm-up, the whole mission and a horizon.
    horizon = m.warmup_steps * m.time_step_s + m.max_duration_s + scenario.planner.horizon_s + 60.0
    psi = make_psi(basis, profile, horizon, m.time_step_s)
    planner = RendezvousPlanner(scenario.planner, uas, world.path, psi, basis.dim,
                                scenario.risk.confidence_z)
    return Mission(world, planner, regression, profile, uas, scenario.risk, m,
                   theta_var_m2=scenario.measurement.position_noise_std_m**2)


def default_scenario_path() -> FsPath:
    """scenarios/berlin_adlershof.toml, from the working directory or the source checkout."""
    for base in (FsPath.cwd(), FsPath(__file__).resolve().parents[1]):
        p = base / "scenarios" / "berlin_adlershof.toml"
        if p.is_file():
            return p
    raise ScenarioError("no scenario given and scenarios/berlin_adlershof.toml not found; "
                        "pass a scenario file: rdv-sumo run path/to/scenario.toml")



def run_scenario(scenario: Scenario, seed: int | None = None, gui: bool = False) -> MissionResult:
    """Build the world and the mission, fly it, close the world.

    A scenario that cannot be built or run (a bad edge id, a route that does not connect, a
    start off the map, a missing profile) gives outcome "error" with the reason: no traceback.
    """
    seed = scenario.seed if seed is None else seed
    head = {"scenario": scenario.name, "seed": seed, "planner_kind": scenario.planner.kind}
    world: World | None = None
    try:
        world = make_world(scenario, seed, gui)
        profile = load_profile(scenario, world)
        result = build_mission(scenario, world, profile).run()
        result.summary.update(world.summary())
    except (ScenarioError, WorldError) as err:
        summary = {**head, "outcome": "error", "decision": None, "decision_time_s": None,
                   "rho_at_decision_J": None, "energy_left_J": None, "min_energy_J": None,
                   "reason": str(err)}
        return MissionResult(summary, [])
    finally:
        if world is not None:
            world.close()
    result.summary.update(head)
    return result
