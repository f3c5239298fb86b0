"""Scenario files (TOML): schema, validation, and building the mission from them.

Each table of the file maps 1:1 onto a frozen config dataclass; every key is checked for
being known, present (unless the dataclass lists it in `__optional__`, or the table is the
`[sumo]` one whose advanced knobs have defaults), of the right type and in range.  Errors name
the file, the key and what is allowed.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib
import types
import typing
import warnings
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any, Literal

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.core.planner import PlannerConfig
from rdv_sumo.core.regression import RegressionConfig
from rdv_sumo.core.risk import RiskConfig
from rdv_sumo.core.uas import UASConfig
from rdv_sumo.errors import UserError
from rdv_sumo.history.network import check_time_bins
from rdv_sumo.mission.loop import MissionConfig
from rdv_sumo.shipped import cache_dir, find_file, is_shipped, shipped_scenarios
from rdv_sumo.worlds.registry import WORLDS


class ScenarioError(UserError):
    """A scenario file is wrong; the message names the file, the key and the fix."""


class ScenarioWarning(UserWarning):
    """A scenario file works but overrides something the user may not expect (e.g. a
    .sumocfg's step length); the message names both values."""


@dataclass(frozen=True)
class HistoryConfig:
    """Where the historical speed profile θ̇_h(t) comes from.

    Attributes:
        kind: `linear_decay`: the paper's θ̇_h(t) = v₀(1 − t/T); `speed_limits`: the SUMO
            route's speed limits; `file`: a Parquet profile made by `rdv-sumo history`;
            `network`: composed for the route from the network's speed table (by edge,
            position and time bin, measured in the scenario's own traffic; docs/history.md).
        initial_speed_mps: v₀ of `linear_decay`.  Must be > 0.
        decay_time_s: T of `linear_decay`.  Must be > 0.
        file: The profile of `kind = "file"`, or the table of `kind = "network"` (optional
            there: by default the shipped table, else the user cache's).  A relative path is
            taken from the scenario's folder; for a shipped scenario, from the user cache
            (`$RDV_SUMO_CACHE/profiles` or `~/.cache/rdv-sumo/profiles`).
        make_if_missing: Make a missing profile on the spot (`rdv-sumo history`, some
            minutes of SUMO runs) instead of stopping with an error.
        time_bins_s: With `network`: the starts of the table's time bins, in SUMO time (s);
            empty: the demand's periods.
        runs: With `network`: the SUMO runs the table is measured in.  At least 1.
    """

    kind: Literal["linear_decay", "speed_limits", "file", "network"] = "linear_decay"
    initial_speed_mps: float = 10.0
    decay_time_s: float = 200.0
    file: str = ""
    make_if_missing: bool = False
    time_bins_s: tuple[float, ...] = ()
    runs: int = 4

    __optional__ = (
        "initial_speed_mps",
        "decay_time_s",
        "file",
        "make_if_missing",
        "time_bins_s",
        "runs",
    )

    def __post_init__(self) -> None:
        if self.kind == "linear_decay" and (self.initial_speed_mps <= 0 or self.decay_time_s <= 0):
            raise ValueError("initial_speed_mps and decay_time_s must be positive")
        if self.kind == "file" and not self.file:
            raise ValueError("kind = 'file' needs file = 'path/to/profile.parquet'")
        if self.runs < 1:
            raise ValueError(f"runs must be at least 1, got {self.runs}")
        if self.time_bins_s:
            check_time_bins(self.time_bins_s)


@dataclass(frozen=True)
class ScenarioHead:
    """The keys at the top of a scenario file, above its tables.

    `parse_scenario` checks them; `base` is resolved before, by `read_scenario`.

    Attributes:
        base: Start from this scenario and change only what this file gives: the name of a
            shipped scenario, or a path to a .toml file relative to this file's folder.
        name: The scenario's name: it names the output folder (`runs/NAME-seedN/`) and
            appears in the summaries.
        description: One line for `rdv-sumo scenarios`.
        world: Where the car drives: `synthetic` (the paper's straight road, table
            `[synthetic]`) or `sumo` (a SUMO network with traffic, table `[sumo]`).
        seed: Seeds the world, the measurement noise and SUMO.  In [0, 2³¹).
    """

    name: str
    world: str
    seed: int
    description: str = ""
    base: str = ""

    __optional__ = ("description", "base")


@dataclass(frozen=True)
class Scenario:
    """A validated scenario.  `source` is the file it came from (for messages and outputs)."""

    name: str
    source: str
    world: str  # a key of rdv_sumo.worlds.registry.WORLDS
    seed: int
    uas: UASConfig
    planner: PlannerConfig
    risk: RiskConfig
    mission: MissionConfig
    measurement: MeasurementModel
    regression: RegressionConfig
    history: HistoryConfig
    world_config: Any = None  # the world's own table, as its registry entry's config class
    uas_lonlat: tuple[tuple[str, tuple[float, float]], ...] = ()


# `base` never reaches parse_scenario: read_scenario has resolved it
_TOP_KEYS = {f.name for f in dataclasses.fields(ScenarioHead)} - {"base"}
SECTIONS: dict[str, type] = {
    "uas": UASConfig,
    "planner": PlannerConfig,
    "risk": RiskConfig,
    "mission": MissionConfig,
    "measurement": MeasurementModel,
    "regression": RegressionConfig,
    "history": HistoryConfig,
}
LONLAT_KEYS = {"start_lonlat": "start_m", "landing_lonlat": "landing_m", "abort_lonlat": "abort_m"}


# ----------------------------------------------------------------------------------------------
# Generic validation of a TOML table against a frozen dataclass
# ----------------------------------------------------------------------------------------------


def type_name(tp: Any) -> str:
    """A type hint as the error messages and docs/scenario.md name it ("a number", "'a' | 'b'")."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {type_name(args[0])}"
        return f"a list of {len(args)} ({', '.join(type_name(a) for a in args)})"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(type_name(a) for a in typing.get_args(tp) if a is not type(None))
    if dataclasses.is_dataclass(tp):
        return "a table"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _convert(value: Any, tp: Any, key: str, where: str) -> Any:
    """Check `value` against the type hint `tp`, returning it in the dataclass's form."""
    origin = typing.get_origin(tp)
    bad = ScenarioError(f"{where}: '{key}' must be {type_name(tp)}, got {value!r}")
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
        return tuple(
            _convert(v, a, f"{key}[{i}]", where) for i, (v, a) in enumerate(zip(value, args))
        )
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise bad
        return from_table(tp, value, f"{where} [{key}]", strict=False)
    if tp is float:
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
        ):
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
        raise ScenarioError(
            f"{where}: unknown key '{unknown[0]}'; allowed keys are {', '.join(sorted(fields))}"
        )
    optional = set(getattr(cls, "__optional__", ()))
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        has_default = (
            f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        )
        if name not in table:
            if not has_default or (strict and name not in optional):
                raise ScenarioError(
                    f"{where}: missing key '{name}' ({type_name(hints[name])}); add it to the table"
                )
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
        raise ScenarioError(
            f"scenario file {p} does not exist; give the path to a .toml file "
            f"(`rdv-sumo scenarios` lists the shipped ones)"
        )
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{p}: not valid TOML: {err}") from None
    except UnicodeDecodeError as err:
        raise ScenarioError(
            f"{p}: not UTF-8 text (byte {err.start}); save the file as UTF-8 TOML"
        ) from None
    except OSError as err:
        raise ScenarioError(
            f"{p}: cannot be read ({err.strerror}); check the path and its permissions"
        ) from None


DEFAULT_SCENARIO = "berlin_adlershof"
MAX_SEED = 2**31  # seeds are SUMO's --seed and numpy's, both happy below 2³¹


def with_gui(scenario: Scenario, gui: bool, delay_ms: float | None) -> Scenario:
    """The scenario as `--gui` / `--delay MS` run it: with `[sumo] gui_delay_ms` set to the
    delay when one is given (a delay without the GUI, or for a world without one, is an
    error that says so)."""
    if delay_ms is None:
        return scenario
    if not gui:
        raise UserError("--delay MS sets sumo-gui's pace; add --gui to watch the run")
    if not hasattr(scenario.world_config, "gui_delay_ms"):
        raise UserError(
            f"--delay MS paces sumo-gui, and the {scenario.world!r} world of {scenario.name} "
            "has no GUI; choose a SUMO scenario (see `rdv-sumo scenarios`)"
        )
    world_config = dataclasses.replace(scenario.world_config, gui_delay_ms=delay_ms)
    return dataclasses.replace(scenario, world_config=world_config)


def resolve_scenario_path(name_or_path: str | FsPath | None) -> FsPath:
    """A scenario file: a path, or the name of a shipped scenario (`rdv-sumo scenarios`);
    None means the default city map."""
    shipped = shipped_scenarios()
    if name_or_path is None:
        return shipped[DEFAULT_SCENARIO]
    path, why = find_file(str(name_or_path), shipped, "scenario")
    if path is None:
        raise ScenarioError(why)
    return path


def file_of_scenario(scenario: Scenario, text: str, cache_kind: str) -> FsPath:
    """A file a scenario names (`[history] file`, `[regression] calibration`): relative paths
    start at the scenario file's folder, except for a shipped scenario, whose files live in
    the user cache's `cache_kind` folder (nothing is written beside a shipped file)."""
    path = FsPath(text).expanduser()
    if not path.is_absolute():
        if is_shipped(scenario.source):
            return cache_dir(cache_kind) / path.name
        path = FsPath(scenario.source).resolve().parent / path
    return path.resolve()


def merge_tables(base: dict[str, Any], child: dict[str, Any]) -> dict[str, Any]:
    """`base` with `child` written over it: tables merge key by key, the child's values win;
    anything else (numbers, strings, arrays, arrays of tables) the child replaces whole."""
    out = copy.deepcopy(base)
    for key, value in child.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _base_path(base: Any, child: FsPath) -> FsPath:
    """The file that `base = "..."` in `child` names: a path (relative to `child`'s folder)
    when it ends in .toml or has a folder in it, else the name of a shipped scenario."""
    if not isinstance(base, str) or not base:
        raise ScenarioError(
            f"{child}: 'base' must be the name of a shipped scenario or a path to a .toml "
            f"file, got {base!r}"
        )
    if base.endswith(".toml") or "/" in base or "\\" in base:
        path = FsPath(base).expanduser()
        path = path if path.is_absolute() else child.parent / path
        if not path.is_file():
            raise ScenarioError(
                f"{child}: base {base!r} not found: there is no file {path} (a path is "
                f"taken relative to the folder of the file that names it)"
            )
        return path
    shipped = shipped_scenarios()
    if base not in shipped:
        raise ScenarioError(
            f"{child}: base {base!r} is not a shipped scenario ({', '.join(shipped)}); "
            f'for a file of your own give its path, e.g. base = "{base}.toml"'
        )
    return shipped[base]


def read_scenario(path: str | FsPath) -> dict[str, Any]:
    """A scenario file's tables with its `base` chain resolved: each file is merged over the
    one its `base = "..."` names (`merge_tables`), so a scenario says only what differs."""
    path = FsPath(path)
    seen: list[FsPath] = []  # resolved, to recognise a file reached twice
    shown: list[str] = []  # as named, for the message
    layers: list[dict[str, Any]] = []
    while True:
        shown.append(str(path))
        if path.resolve() in seen:
            raise ScenarioError(
                f"{shown[0]}: the scenarios' bases form a cycle: {' -> '.join(shown)}; "
                f"remove one of these 'base' lines"
            )
        seen.append(path.resolve())
        data = read_toml(path)
        layers.append(data)
        if "base" not in data:
            break
        path = _base_path(data.pop("base"), path)
    merged: dict[str, Any] = {}
    for layer in reversed(layers):
        merged = merge_tables(merged, layer)
    return merged


def scenario_description(path: FsPath) -> str:
    """The `description` line of a scenario or sweep file itself, not of its base ('' when it
    has none or cannot be read)."""
    try:
        return str(tomllib.loads(FsPath(path).read_text(encoding="utf-8")).get("description", ""))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return ""


def parse_assignment(text: str, *, flag: str = "--set") -> tuple[str, Any]:
    """One `--set KEY=VALUE`: (key, value), the value read as JSON, else a plain string;
    a UserError naming `flag` when `text` has no ``=`` or no key (`rdv_sumo.api`'s doc)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise UserError(f"{flag} takes KEY=VALUE, e.g. planner.kind=robust; got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value  # a bare string


def load_scenario(path: str | FsPath, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read and validate a scenario file (its `base` chain resolved); `overrides` are dotted
    keys applied first."""
    data = read_scenario(path)
    return parse_scenario(apply_overrides(data, overrides or {}), str(path))


_WARNED: dict = {}  # each warning once per process: a batch parses its scenario per mission


def _line_of(source: str, text: str) -> int:
    """The number of the first line of the file `source` that starts with `text` (0: none)."""
    try:
        lines = FsPath(source).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return 0
    return next((i for i, line in enumerate(lines, 1) if line.strip().startswith(text)), 0)


def parse_scenario(data: dict[str, Any], source: str) -> Scenario:
    where = str(source)
    world = data.get("world")
    if world not in WORLDS:
        raise ScenarioError(
            f"{where}: 'world' must be one of {', '.join(repr(w) for w in WORLDS)}, got {world!r}"
        )
    entry = WORLDS[world]
    world_section = world
    allowed = _TOP_KEYS | set(SECTIONS) | {world_section}
    unknown = sorted(set(data) - allowed)
    if "fleet" in unknown:
        raise ScenarioError(
            f"{where}: a fleet scenario ([fleet] table); run it with `rdv-sumo fleet {where}`"
        )
    if unknown:
        raise ScenarioError(
            f"{where}: unknown key or table '{unknown[0]}'; allowed are "
            f"{', '.join(sorted(allowed))}"
        )
    for key, tp in (("name", str), ("seed", int)):
        if key not in data:
            raise ScenarioError(f"{where}: missing key '{key}' ({type_name(tp)})")
        _convert(data[key], tp, key, where)
    if not 0 <= data["seed"] < MAX_SEED:
        raise ScenarioError(f"{where}: 'seed' must lie in [0, {MAX_SEED}), got {data['seed']}")
    configs: dict[str, Any] = {}
    for section, cls in SECTIONS.items():
        table = data.get(section)
        if not isinstance(table, dict):
            raise ScenarioError(
                f"{where}: missing table [{section}]; every scenario spells out "
                f"[{'], ['.join(SECTIONS)}]"
            )
        table = dict(table)
        if section == "uas":
            lonlat = {k: table.pop(k) for k in list(table) if k in LONLAT_KEYS}
            for k in lonlat:  # placeholder x/y until the world converts lon/lat
                table.setdefault(LONLAT_KEYS[k], [0.0, 0.0])
            uas_lonlat = tuple(
                (LONLAT_KEYS[k], _convert(v, tuple[float, float], k, f"{where} [uas]"))
                for k, v in sorted(lonlat.items())
            )
        configs[section] = from_table(cls, table, f"{where} [{section}]")
    ts, planner = configs["mission"].time_step_s, configs["planner"]
    if ts > planner.dwell_time_s:
        # A leg shorter than one step would be overflown: v₁ is held for a whole step.
        raise ScenarioError(
            f"{where}: [mission] time_step_s = {ts:g} is longer than [planner] "
            f"dwell_time_s = {planner.dwell_time_s:g}; every leg must last at "
            f"least one step: raise dwell_time_s or shorten the step"
        )
    world_table = data.get(world_section)
    if not isinstance(world_table, dict):
        raise ScenarioError(f"{where}: world = '{world}' needs a [{world_section}] table")
    try:  # the files the table names, relative to the scenario file, read and checked
        world_table, notes = entry.prepare_table(world_table, FsPath(where).resolve().parent, ts)
    except UserError as err:
        raise ScenarioError(f"{where} [{world}]: {err}") from None
    for note in notes:  # reported at the file's [world] line, where the user looks
        line = _line_of(where, f"[{world}]")
        warnings.warn_explicit(f"[{world}]: {note}", ScenarioWarning, where, line, registry=_WARNED)
    world_cfg = from_table(
        entry.config_class(), world_table, f"{where} [{world}]", strict=entry.strict
    )
    if uas_lonlat and not entry.geo:
        raise ScenarioError(
            f"{where} [uas]: lon/lat positions need a geo-referenced world "
            f"(a SUMO network); use start_m/landing_m/abort_m on {world!r}"
        )
    kind = configs["history"].kind
    if kind in ("speed_limits", "network") and not entry.route_speed_limits:
        raise ScenarioError(
            f"{where} [history]: kind {kind!r} needs a world with speed "
            f"limits (world = 'sumo'), not {world!r}"
        )
    return Scenario(
        name=data["name"],
        source=where,
        world=world,
        seed=data["seed"],
        world_config=world_cfg,
        uas_lonlat=uas_lonlat,
        **configs,
    )
