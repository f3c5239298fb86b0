"""Sweep files: parsing and expansion into tasks (pure: no processes, no files written).

Sweep files
-----------
A sweep file (TOML) names the base scenario(s) and the parameters to vary::

    name = "baselines"            # optional; default: the sweep file's stem
    base = ["../scenarios/paper_high_risk.toml", "../scenarios/berlin_adlershof.toml"]

    [fixed]                       # optional: the same value for every mission (not a column)
    "mission.max_duration_s" = 600.0

    [grid]                        # the Cartesian product of every list
    "planner.kind" = ["risk_aware", "risk_neutral", "robust", "prior_only", "pursuit"]
    seed = { start = 0, count = 20 }      # or a list: seed = [0, 1, 2]

    [[cases]]                     # optional: an explicit list of points, crossed with [grid]
    "measurement.speed_noise_std_mps" = 3.0
    [[cases]]
    "measurement.speed_noise_std_mps" = 6.0
    "risk.max_risk_J" = 300.0

- Keys are scenario keys; dotted keys address nested tables (``"sumo.demand.scale"``), and a
  TOML sub-table (``[grid.planner]`` with ``kind = [...]``) means the same as the dotted key.
- Two keys are not scenario overrides. ``base`` is the scenario file, relative to the sweep
  file or absolute, or the name of a shipped scenario (``base = "paper_high_risk"``, see
  ``rdv-sumo scenarios``); ``seed`` is the mission seed (default: the base scenario's ``seed``).
- ``base`` at the top of the file is a string (every mission) or a list (one more axis of the
  grid, the same as ``[grid] base = [...]``); a case may name its own ``base``.
- In ``[grid]`` every value is the list of values to take (a list-valued parameter takes a
  list of lists).  Each ``[[cases]]`` table is one point; with a ``[grid]`` as well, every case
  is combined with every grid point (a key may not be in both).
- A mission is the base file with ``[fixed]`` and then the point's keys applied.  Every mission
  is validated like a scenario file before anything runs, so a misspelt key or a bad value
  stops the batch at once, naming the point.
- A sweep of fleet scenarios (bases with a ``[fleet]`` table) runs one fleet per task, and its
  rows hold the fleet's summary (``rdv_sumo.fleet.records``) instead of a mission's; fleet
  keys are swept like any other (``"fleet.order_rate_per_h" = [60.0, 120.0]``).  A sweep runs
  missions or fleets, not both.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rdv_sumo.fleet.config import parse_fleet_scenario
from rdv_sumo.fleet.records import fleet_summary_columns
from rdv_sumo.mission.records import summary_columns
from rdv_sumo.mission.scenario import (
    ScenarioError,
    apply_overrides,
    parse_scenario,
    read_scenario,
    read_toml,
)
from rdv_sumo.outputs import canonical_json
from rdv_sumo.shipped import find_file, shipped_scenarios, shipped_sweeps

__all__ = [
    "SPECIAL_KEYS",
    "FLEET_SUMMARY_COLUMNS",
    "SUMMARY_COLUMNS",
    "TAIL_COLUMNS",
    "Sweep",
    "SweepError",
    "Task",
    "flatten_table",
    "load_sweep",
    "parse_sweep",
    "resolve_base",
    "resolve_sweep_path",
    "task_id_for",
]

SPECIAL_KEYS = ("base", "seed")
_SWEEP_KEYS = {"name", "description", "base", "fixed", "grid", "cases"}

# The columns of a result row (written by rdv_sumo.batch.rows): the summary's come from its one
# schema, rdv_sumo.mission.records; Sweep.columns() and the check that no swept key names a
# result column need them here.
SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = summary_columns()
FLEET_SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = fleet_summary_columns()
TAIL_COLUMNS: tuple[tuple[str, str], ...] = (
    ("extra_json", "string"),
    ("error", "string"),
    ("traceback", "string"),
    ("wall_time_s", "float64"),
)


class SweepError(ScenarioError):
    """A sweep file is wrong; the message names the file, the key or the point, and the fix."""


@dataclass(frozen=True, eq=True)
class Task:
    """One mission of a sweep; plain data, sent as is to a worker."""

    task_id: str
    base: str  # the base scenario as written in the sweep
    source: str  # the base file's resolved path (scenario messages name it)
    seed: int
    params: dict[str, Any]  # column -> value: base, seed and every swept key
    overrides: dict[str, Any]  # dotted key -> value applied to the base ([fixed] + point)
    scenario: dict[str, Any] = field(repr=False)  # the effective scenario table
    # How to run it, not what it is (not in the task id, the row or sweep.json): True turns the
    # demand cache off in the worker, which may be a remote Dask worker that does not share the
    # environment of the process that runs the batch (rdv_sumo.batch.run.run_batch sets it).
    no_cache: bool = False
    # Where the worker writes the mission's run folder (summary.json, log.parquet), or None:
    # `rdv-sumo batch --keep-logs` and `rdv-sumo calibrate` (a path all workers can reach).
    run_dir: str | None = None

    @property
    def is_fleet(self) -> bool:
        """A fleet run (the scenario has a [fleet] table), not one mission."""
        return isinstance(self.scenario.get("fleet"), dict)

    @property
    def summary_columns(self) -> tuple[tuple[str, str], ...]:
        """The summary columns of this task's row: a fleet's or a mission's."""
        return FLEET_SUMMARY_COLUMNS if self.is_fleet else SUMMARY_COLUMNS

    @property
    def run_label(self) -> str:
        """The run folder's name: the scenario, what else the sweep varies (a short hash of
        it), and the seed, as `<label>-<seed>`, so folders of one setting share a label."""
        others = {k: v for k, v in self.params.items() if k != "seed"}
        name = str(self.scenario.get("name", "mission"))
        if len(others) > 1 or (others and set(others) != {"base"}):
            digest = hashlib.sha256(canonical_json(others).encode()).hexdigest()[:8]
            name = f"{name}_{digest}"
        return f"{name}-{self.seed}"


@dataclass(frozen=True)
class Sweep:
    name: str
    path: str | None
    fixed: dict[str, Any]
    parameters: dict[str, str]  # column -> "string" | "int64" | "float64" | "bool" | "json"
    tasks: tuple[Task, ...]
    bases: dict[str, dict[str, Any]]  # base as written -> {"path", "name", "data"}

    def columns(self) -> list[tuple[str, str]]:
        """Every row's columns with their types, in order."""
        summary = self.tasks[0].summary_columns if self.tasks else SUMMARY_COLUMNS
        return (
            [("task_id", "string")]
            + list(self.parameters.items())
            + list(summary)
            + list(TAIL_COLUMNS)
        )

    @property
    def is_fleet(self) -> bool:
        """Its tasks are fleet runs (a sweep is all fleets or all missions)."""
        return bool(self.tasks) and self.tasks[0].is_fleet


def task_id_for(scenario: dict[str, Any], seed: int) -> str:
    """Deterministic id of a mission: its effective scenario table (without description and
    seed) and its seed."""
    table = {k: v for k, v in scenario.items() if k not in ("description", "seed")}
    digest = hashlib.sha256(canonical_json({"scenario": table, "seed": seed}).encode()).hexdigest()
    return digest[:16]


def flatten_table(
    table: dict[str, Any], where: str, prefix: str = "", keep_tables: Sequence[str] = ()
) -> dict[str, Any]:
    """{"planner": {"kind": x}} -> {"planner.kind": x}; tables named in keep_tables stay."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and dotted not in keep_tables:
            if not value:
                raise SweepError(f"{where}: table '{dotted}' is empty")
            inner = flatten_table(value, where, f"{dotted}.", keep_tables)
        else:
            inner = {dotted: value}
        for k, v in inner.items():
            if k in out:
                raise SweepError(
                    f"{where}: key '{k}' is given twice (as a dotted key and in "
                    "a sub-table); keep one"
                )
            out[k] = v
    return out


def _seed_values(value: Any, where: str) -> list[int]:
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"start", "count"})
        if unknown or "count" not in value:
            raise SweepError(f"{where}: a seed range is {{ start = 0, count = 20 }}, got {value!r}")
        start, count = value.get("start", 0), value["count"]
        if (
            not all(isinstance(v, int) and not isinstance(v, bool) for v in (start, count))
            or start < 0
            or count < 1
        ):
            raise SweepError(
                f"{where}: seed range start must be an integer >= 0 and count >= 1, got {value!r}"
            )
        return list(range(start, start + count))
    if not isinstance(value, list) or not value:
        raise SweepError(
            f"{where}: 'seed' must be a non-empty list of integers or a range "
            f"{{ start = 0, count = 20 }}, got {value!r}"
        )
    for v in value:
        _check_seed(v, where)
    return list(value)


def _check_seed(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise SweepError(f"{where}: a seed must be an integer >= 0, got {value!r}")
    return value


def _column_type(values: Iterable[Any]) -> str:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return "bool"
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return "int64"
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return "float64"
    if all(isinstance(v, str) for v in present):
        return "string"
    return "json"


def _describe_point(point: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in point.items()) or "(the base scenario)"


def resolve_sweep_path(name_or_path: str | Path) -> Path:
    """A sweep file: a path, or the name of a shipped sweep (`rdv-sumo sweeps`)."""
    path, why = find_file(str(name_or_path), shipped_sweeps(), "sweep")
    if path is None:
        raise SweepError(why)
    return path


def resolve_base(base: str, base_dir: str | Path) -> Path | None:
    """A sweep's base scenario: a file (relative to the sweep file, or absolute), else the
    name of a shipped scenario; None when it is neither."""
    path = Path(base).expanduser()
    path = path if path.is_absolute() else Path(base_dir) / path
    if path.is_file():
        return path
    stem = base[:-5] if base.endswith(".toml") else base
    if "/" not in base and "\\" not in base:
        return shipped_scenarios().get(stem)
    return None


def load_sweep(path: str | Path, validate: bool = True) -> Sweep:
    """Read, expand and (by default) validate a sweep file (a path, or a shipped sweep's
    name)."""
    p = resolve_sweep_path(path)
    try:
        data = read_toml(p)
    except ScenarioError as err:
        raise SweepError(str(err)) from None
    return parse_sweep(
        data,
        p.resolve().parent,
        where=str(p),
        default_name=p.stem,
        path=str(p.resolve()),
        validate=validate,
    )


def parse_sweep(
    data: dict[str, Any],
    base_dir: str | Path,
    where: str = "sweep",
    default_name: str = "sweep",
    path: str | None = None,
    validate: bool = True,
) -> Sweep:
    """Expand a parsed sweep table into its tasks (see the module docstring for the format).

    base_dir: where relative `base` paths start.  validate: check every distinct scenario
    with the scenario schema (raises SweepError naming the point).
    """
    unknown = sorted(set(data) - _SWEEP_KEYS)
    if unknown:
        raise SweepError(
            f"{where}: unknown key or table '{unknown[0]}'; a sweep has "
            f"{', '.join(sorted(_SWEEP_KEYS))}"
        )
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise SweepError(f"{where}: 'name' must be a non-empty string, got {name!r}")

    fixed_table = data.get("fixed", {})
    if not isinstance(fixed_table, dict):
        raise SweepError(f"{where}: [fixed] must be a table of key = value")
    fixed = flatten_table(fixed_table, f"{where} [fixed]")
    if "base" in fixed:
        raise SweepError(f"{where} [fixed]: put 'base' at the top of the sweep file")
    if "seed" in fixed:
        _check_seed(fixed["seed"], f"{where} [fixed]")

    grid_table = data.get("grid", {})
    if not isinstance(grid_table, dict):
        raise SweepError(f"{where}: [grid] must be a table of key = [values]")
    grid = flatten_table(grid_table, f"{where} [grid]", keep_tables=("seed",))
    axes: dict[str, list[Any]] = {}
    top_base = data.get("base")
    if isinstance(top_base, list):
        if "base" in grid:
            raise SweepError(f"{where}: 'base' is a list at the top and in [grid]; give it once")
        axes["base"] = top_base
        top_base = None
    elif top_base is not None and not isinstance(top_base, str):
        raise SweepError(
            f"{where}: 'base' must be a scenario file path or a list of them, got {top_base!r}"
        )
    for key, values in grid.items():
        w = f"{where} [grid]"
        if key == "seed":
            axes[key] = _seed_values(values, w)
            continue
        if not isinstance(values, list) or not values:
            raise SweepError(
                f"{w}: '{key}' must be a non-empty list of the values to take "
                f"(got {values!r}); a single value goes in [fixed] or in brackets"
            )
        axes[key] = values
    for key in fixed:
        if key in axes:
            raise SweepError(f"{where}: '{key}' is in [fixed] and swept; keep one")
    if "base" in axes:
        for b in axes["base"]:
            if not isinstance(b, str):
                raise SweepError(f"{where}: every base must be a scenario file path, got {b!r}")

    raw_cases = data.get("cases", [])
    if not isinstance(raw_cases, list) or not all(isinstance(c, dict) for c in raw_cases):
        raise SweepError(f"{where}: cases must be an array of tables ([[cases]])")
    cases: list[dict[str, Any]] = []
    for i, case in enumerate(raw_cases):
        w = f"{where} [[cases]] #{i + 1}"
        flat = flatten_table(case, w)
        for key, value in flat.items():
            if key in axes:
                raise SweepError(f"{w}: '{key}' is also swept in [grid]; keep one")
            if key in fixed:
                raise SweepError(f"{w}: '{key}' is also in [fixed]; keep one")
            if key == "seed":
                _check_seed(value, w)
            if key == "base" and not isinstance(value, str):
                raise SweepError(f"{w}: 'base' must be a scenario file path, got {value!r}")
        cases.append(flat)

    swept: list[str] = []
    for key in itertools.chain(axes, *(c.keys() for c in cases)):
        if key not in swept:
            swept.append(key)
    param_keys = [k for k in swept if k not in SPECIAL_KEYS]

    points: list[dict[str, Any]] = []
    for combo in itertools.product(*axes.values()):
        grid_point = dict(zip(axes, combo))
        for case in cases or [{}]:
            points.append({**grid_point, **case})

    bases: dict[str, dict[str, Any]] = {}
    tasks: list[Task] = []
    seen: dict[str, dict[str, Any]] = {}
    validated: set[str] = set()
    kinds: dict[str, str] = {}  # "fleet" | "mission" -> the first base of that kind
    for point in points:
        base = point.get("base", top_base)
        if base is None:
            raise SweepError(
                f"{where}: no base scenario for the point {_describe_point(point)}; "
                'set base = "path/to/scenario.toml" at the top of the sweep'
            )
        if base not in bases:
            bpath = resolve_base(base, base_dir)
            if bpath is None:
                raise SweepError(
                    f"{where}: base scenario {base!r} not found (looked for "
                    f"{Path(base_dir) / Path(base).expanduser()}); give a scenario file, "
                    f"relative to the sweep file, or the name of a shipped scenario: "
                    f"{', '.join(shipped_scenarios())}"
                )
            try:
                bdata = read_scenario(bpath)
            except ScenarioError as err:
                raise SweepError(f"{where}: base {base!r}: {err}") from None
            bases[base] = {"path": str(bpath.resolve()), "name": bdata.get("name"), "data": bdata}
        binfo = bases[base]
        overrides = {**fixed, **{k: v for k, v in point.items() if k not in SPECIAL_KEYS}}
        overrides.pop("seed", None)
        seed = point.get("seed", fixed.get("seed", binfo["data"].get("seed", 0)))
        seed = _check_seed(seed, f"{where}: point {_describe_point(point)}")
        try:
            scenario = apply_overrides(binfo["data"], overrides)
        except ScenarioError as err:
            raise SweepError(f"{where}: point {_describe_point(point)}: {err}") from None
        table_id = task_id_for(scenario, 0)
        kind = "fleet" if isinstance(scenario.get("fleet"), dict) else "mission"
        kinds.setdefault(kind, base)
        if len(kinds) > 1:
            raise SweepError(
                f"{where}: base {kinds['fleet']!r} is a fleet scenario and "
                f"{kinds['mission']!r} is not; a sweep runs fleets or missions, "
                "not both: split it in two"
            )
        if validate and table_id not in validated:
            try:
                parse = parse_fleet_scenario if kind == "fleet" else parse_scenario
                parse(copy.deepcopy(scenario), binfo["path"])
            except ScenarioError as err:
                raise SweepError(
                    f"{where}: point {_describe_point(point)} is not a valid scenario: {err}"
                ) from None
            validated.add(table_id)
        tid = task_id_for(scenario, seed)
        if tid in seen:
            raise SweepError(
                f"{where}: the points {_describe_point(seen[tid])} and "
                f"{_describe_point(point)} are the same mission (same scenario "
                "values and seed); remove one"
            )
        seen[tid] = point
        params = {"base": base, "seed": seed, **{k: point.get(k) for k in param_keys}}
        tasks.append(Task(tid, base, binfo["path"], seed, params, overrides, scenario))

    parameters = {"base": "string", "seed": "int64"}
    for key in param_keys:
        parameters[key] = _column_type(t.params[key] for t in tasks)
    result = FLEET_SUMMARY_COLUMNS if "fleet" in kinds else SUMMARY_COLUMNS
    clash = sorted(
        set(parameters) & ({c for c, _ in result} | {c for c, _ in TAIL_COLUMNS} | {"task_id"})
    )
    if clash:
        raise SweepError(f"{where}: '{clash[0]}' cannot be swept: it names a result column")
    return Sweep(name, path, fixed, parameters, tuple(tasks), bases)
