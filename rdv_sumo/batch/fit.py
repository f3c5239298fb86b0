"""`rdv-sumo fit`: make a network and its traffic ready for the calibrated model, as a user does
on a new map; it writes one calibration file (`rdv_sumo.mission.calibration`).

Stages, each kept in the work folder as it ends (a run that stops goes on where it was: a
stage that ended is read back, a half-flown block of missions goes on from its last mission):

1. history: for `[history] kind = "network"`, the network speed table (made on first use into
   the user cache, `rdv_sumo.mission.network_profiles`); nothing for the speed limits.
2. spread: σ²_proc(T) from probe cars on `routes` random routes × `runs_per_route` SUMO runs,
   the missions' predictor replayed on their traces with the profile the missions predict
   with (the network table's, or the speed limits), `history.make.make_network_spread`.
3. shape, in rounds (the plans depend on the bound, so the bound is fitted on plans made with
   it): round r flies block r of the fitting seeds with the calibration of round r − 1 (round
   1: the spread and a Gaussian) and fits the residual shape, and the decision's own, on its
   plans (`batch.calibrate.fit_shape`); each mission ends once those plans can be scored
   (`[mission] end_when_scored`).  Block r is flown after every fit before it and is
   fitted on by none of them, so its coverage (95 %, every deciding-phase plan) measures
   round r − 1's calibration on held-out seeds.  The rounds stop once that held-out coverage
   lies within `tolerance` of 95 % or moves by less than `tolerance` from one round to the
   next, or after `rounds`.  The file takes the shape whose held-out coverage came nearest
   95 %, over all plans and at the decision (the sum of the two distances; the iteration
   need not settle: a shape fitted on plans made with a wide bound can under-cover once the
   plans are made with it).
4. evaluate: the written file flown once on evaluation seeds (≥ 1000, never fitted on), whole
   missions: the coverage at the decision with its Wilson interval, the widths, the CRPS and
   the missions' outcomes.

Fitting seeds lie below 1000: the blocks are consecutive, block r = [start + (r − 1)·n,
start + r·n) for `fit_seeds` = [start, start + n).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rdv_sumo.batch.calibrate import (
    CalibrationError,
    calibration_report,
    collect,
    fit_shape,
    read_runs,
)
from rdv_sumo.batch.run import fly_seeds
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.errors import UserError
from rdv_sumo.history.make import HistoryError, make_network_spread, spread_meta
from rdv_sumo.mission.calibration import (
    Calibration,
    cache_path,
    calibration_key,
    explicit_path,
    read_calibration,
    traffic_key,
    write_calibration,
)
from rdv_sumo.mission.network_profiles import compose_for_world, table_for_mission
from rdv_sumo.mission.profiles import network_spread_requests
from rdv_sumo.mission.scenario import Scenario, ScenarioError, load_scenario
from rdv_sumo.outputs import atomic_path, jsonable
from rdv_sumo.shipped import cache_dir, is_shipped
from rdv_sumo.worlds.registry import WORLDS

FIRST_EVALUATION_SEED = 1000
NOMINAL = 0.95  # the bound's level the rounds are judged by
FIT_VERSION = 2  # bump when a stage computes otherwise: no work folder of before is read back


class FitError(UserError):
    """Settings that cannot make a fit, or a stage that failed."""


@dataclass(frozen=True)
class FitSettings:
    """How much `rdv-sumo fit` measures.

    Attributes:
        routes: random routes the probe cars of the spread drive.
        runs_per_route: SUMO runs per route (5 probes each).
        fit_seeds: the first round's block of fitting seeds; later rounds fly the next blocks
            of the same length (all below 1000).
        rounds: at most this many fly-and-refit rounds.
        tolerance: the rounds stop when the held-out coverage moves by less than this.
        eval_seeds: the evaluation seeds (≥ 1000) the written file is flown on once.
    """

    routes: int = 12
    runs_per_route: int = 2
    fit_seeds: range = range(200, 260)
    rounds: int = 4
    tolerance: float = 0.01
    eval_seeds: range = range(1000, 1100)

    def __post_init__(self) -> None:
        if self.routes < 1 or self.runs_per_route < 1 or self.rounds < 1:
            raise FitError("--routes, --runs and --rounds must be at least 1")
        if len(self.fit_seeds) < 1 or self.fit_seeds.step != 1:
            raise FitError("--fit-seeds must be a range A:B with A < B")
        last = self.block(self.rounds).stop
        if self.fit_seeds.start < 0 or last > FIRST_EVALUATION_SEED:
            raise FitError(
                f"the {self.rounds} rounds of --fit-seeds {_text(self.fit_seeds)} would fly seeds "
                f"up to {last - 1}; fitting seeds lie below {FIRST_EVALUATION_SEED} (the "
                "evaluation's): give a lower or shorter block, or fewer --rounds"
            )
        if len(self.eval_seeds) < 1 or min(self.eval_seeds) < FIRST_EVALUATION_SEED:
            raise FitError(
                f"--eval-seeds must be seeds ≥ {FIRST_EVALUATION_SEED}, which no fit uses; got "
                f"{_text(self.eval_seeds)}"
            )
        if not 0 < self.tolerance < 1:
            raise FitError(f"--tolerance must lie in (0, 1), got {self.tolerance}")

    def block(self, r: int) -> range:
        """The fitting seeds of round r (1-based)."""
        n = len(self.fit_seeds)
        start = self.fit_seeds.start + (r - 1) * n
        return range(start, start + n)


def _text(seeds: range) -> str:
    return f"{seeds.start}:{seeds.stop}"


@dataclass
class FitResult:
    """What `fit` made: the calibration, where it is, and the report of every stage.

    Attributes:
        calibration: the spread and shape written.
        file: the calibration file.
        report: stages (wall time of each), rounds (held-out coverage), evaluation scores.
    """

    calibration: Calibration
    file: Path
    report: dict[str, Any] = field(default_factory=dict)


def _world(scenario: Scenario) -> Any:
    """The scenario's world, not started (its network, route and geometry)."""
    return WORLDS[scenario.world].make(
        scenario.world_config,
        scenario.seed,
        scenario.mission.time_step_s,
        scenario.measurement,
        profile=None,
    )


class _Stages:
    """The work folder: one JSON per stage that ended (with its wall time)."""

    def __init__(self, folder: Path, echo: Callable[[str], None]) -> None:
        self.folder = folder
        self.echo = echo
        folder.mkdir(parents=True, exist_ok=True)

    def claim(self, what: dict[str, Any]) -> None:
        """Mark the folder as this fit's; refuse one that holds another fit's stages."""
        path = self.folder / "fit.json"
        text = json.dumps(jsonable(what), indent=2, sort_keys=True) + "\n"
        if path.is_file() and json.loads(path.read_text()) != json.loads(text):
            raise FitError(
                f"the work folder {self.folder} holds a fit with other traffic, settings or "
                "--set changes; give another --work folder, or delete it to start again"
            )
        with atomic_path(path) as tmp:
            tmp.write_text(text)

    def run(self, name: str, make: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        path = self.folder / f"{name}.json"
        if path.is_file():
            done = json.loads(path.read_text())
            self.echo(f"{name:10s} done before ({done['wall_s']:.0f} s), read from {path}")
            return done
        start = time.perf_counter()
        result = make()
        result["wall_s"] = round(time.perf_counter() - start, 1)
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(jsonable(result), indent=2, sort_keys=True) + "\n")
        return result


def fit(
    scenario_path: Path,
    overrides: dict[str, Any] | None = None,
    *,
    settings: FitSettings | None = None,
    out: Path | None = None,
    work: Path | None = None,
    workers: int | None = None,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> FitResult:
    """Fit the calibration of a scenario's network and traffic (the module docstring) and
    write it to `out` (default: `[regression] calibration`, else the user cache, where the
    scenario's missions find it)."""
    settings = settings or FitSettings()
    overrides = dict(overrides or {})
    scenario = load_scenario(scenario_path, overrides)
    if scenario.world != "sumo":
        raise FitError(
            f"{scenario.source}: `rdv-sumo fit` fits a SUMO network's traffic; this scenario's "
            f"world is {scenario.world!r}"
        )
    world = _world(scenario)
    key = calibration_key(scenario, world)
    target = out or explicit_path(scenario) or cache_path(scenario, world)
    stages = _work_folder(world, key, settings, overrides, work, echo)
    folder = stages.folder
    echo(f"fit        {scenario.source} on {world.network_path.name}; work folder {folder}")
    start = time.perf_counter()
    report: dict[str, Any] = {"stages": {}}
    history = stages.run("history", lambda: _history_stage(scenario, world))
    report["stages"]["history"] = history["wall_s"]
    spread = stages.run("spread", lambda: _spread_stage(scenario, settings, workers, progress))
    report["stages"]["spread"] = spread["wall_s"]
    echo(
        f"spread     q = {spread['speed_var_m2ps2']:.2f} (m/s)², τ = "
        f"{spread['correlation_time_s']:.1f} s from {spread['probes']} probes"
    )
    meta = _meta(scenario, world, key, settings, overrides)
    cal = Calibration(
        ProcessSpread(spread["speed_var_m2ps2"], spread["correlation_time_s"]), None, meta
    )
    fly = _Flights(scenario_path, overrides, folder, workers, progress)
    cal, rounds = _rounds(stages, fly, cal, settings, echo, report)
    report["rounds"] = rounds
    cal = dataclasses.replace(cal, meta={**cal.meta, "rounds": rounds})
    write_calibration(target, cal)
    echo(f"written    {target}")

    # named by what it flies: a file fitted again is evaluated again
    d = cal.to_dict()
    flown = json.dumps({"spread": d["spread"], "shape": d["shape"]})
    name = f"evaluate-{hashlib.sha256(flown.encode()).hexdigest()[:12]}"
    evaluation = stages.run(name, lambda: _evaluate(fly, target, settings.eval_seeds, name))
    report["stages"]["evaluate"] = evaluation.pop("wall_s")
    report["evaluation"] = evaluation
    report["evaluation_seeds"] = _text(settings.eval_seeds)
    report["wall_s"] = round(time.perf_counter() - start, 1)
    cal = dataclasses.replace(cal, meta={**cal.meta, "evaluation": evaluation})
    write_calibration(target, cal)
    return FitResult(read_calibration(target), target, report)


def _work_folder(
    world: Any,
    key: str,
    settings: FitSettings,
    overrides: dict[str, Any],
    work: Path | None,
    echo: Callable[[str], None],
) -> _Stages:
    """One work folder per traffic, settings, scenario changes and fit version (`work`, or
    in the user cache): a stage is read back only by the fit that made it."""
    what = {
        "key": key,
        "settings": _settings(settings),
        "overrides": overrides,
        "fit_version": FIT_VERSION,
    }
    run_key = hashlib.sha256(json.dumps(jsonable(what), sort_keys=True).encode()).hexdigest()
    stem = world.network_path.name.split(".")[0]
    stages = _Stages(work or cache_dir("fits") / f"{stem}-{run_key[:16]}", echo)
    stages.claim(what)
    return stages


def _evaluate(fly: _Flights, target: Path, seeds: range, name: str) -> dict[str, Any]:
    """The written file flown on the evaluation seeds: scores and outcomes."""
    fc, outcomes = fly(target, seeds, name)
    if fc is None:  # every car left its route before a plan could be scored
        empty = {"all_plans": {}, "at_decision": {}, "by_horizon_tercile": []}
        return {"runs": sum(outcomes.values()), **empty, "outcomes": outcomes}
    return {**_scores(fc), "outcomes": outcomes}


def _settings(settings: FitSettings) -> dict[str, Any]:
    return {
        "routes": settings.routes,
        "runs_per_route": settings.runs_per_route,
        "fit_seeds": _text(settings.fit_seeds),
        "rounds": settings.rounds,
        "tolerance": settings.tolerance,
        "eval_seeds": _text(settings.eval_seeds),
    }


def _meta(
    scenario: Scenario,
    world: Any,
    key: str,
    settings: FitSettings,
    overrides: dict[str, Any],
) -> dict[str, Any]:
    from rdv_sumo.worlds.sumo.install import sumo_version

    sets = "".join(
        f" --set {k}={v if isinstance(v, str) else json.dumps(v)}"
        for k, v in sorted(overrides.items())
    )

    return {
        "key": key,
        "fitted_for": traffic_key(scenario, world),
        "network": scenario.world_config.network,
        "network_file": world.network_path.name,
        "sumo_version": sumo_version(),
        "command": f"rdv-sumo fit {_shown(scenario)}{sets}",
        "scenario": scenario.name,
        "settings": _settings(settings),
    }


def _shown(scenario: Scenario) -> str:
    """The scenario as a user names it: a shipped one by its name."""
    return scenario.name if is_shipped(scenario.source) else str(scenario.source)


def _history_stage(scenario: Scenario, world: Any) -> dict[str, Any]:
    if scenario.history.kind != "network":
        return {"kind": scenario.history.kind}
    _, path = table_for_mission(scenario, world)
    return {"kind": "network", "table": str(path)}


def _spread_stage(
    scenario: Scenario, settings: FitSettings, workers: int | None, progress: bool
) -> dict[str, Any]:
    profile = None
    if scenario.history.kind == "network":

        def profile(s: Scenario, w: Any) -> Any:
            table, _ = table_for_mission(s, w, progress=False)
            return compose_for_world(s, w, table)

    requests = network_spread_requests(scenario, settings.routes, profile)
    try:
        spread, probes = make_network_spread(
            requests,
            runs_per_route=settings.runs_per_route,
            seed=0,
            workers=workers,
            progress=progress,
        )
    except (HistoryError, ValueError) as err:
        raise ScenarioError(
            f"{scenario.source}: the process spread cannot be fitted ({err}); give more "
            "--routes or --runs"
        ) from None
    return {
        **spread_meta(spread, "network", held_out="the missions' own profile, not fitted"),
        "probes": probes,
        "routes": settings.routes,
        "runs_per_route": settings.runs_per_route,
    }


@dataclass(frozen=True)
class _Flights:
    """Flies the scenario on seeds with a given calibration file, in the work folder."""

    scenario_path: Path
    overrides: dict[str, Any]
    folder: Path
    workers: int | None
    progress: bool

    def __call__(
        self, calibration: Path, seeds: range, name: str, *, cut: bool = False
    ) -> tuple[Any, dict[str, int]]:
        """The forecasts of the missions and their outcomes; `cut`: each ends once its deciding plans can be
        scored (`[mission] end_when_scored`: the same forecasts, a fraction of the flight)."""
        fixed = {**self.overrides, "regression.calibration": str(calibration.resolve())}
        if cut:
            fixed["mission.end_when_scored"] = True
        runs = fly_seeds(
            self.scenario_path,
            seeds,
            self.folder / name,
            name=f"fit-{name}",
            fixed=fixed,
            workers=self.workers,
            progress=self.progress,
        )
        flown = list(read_runs(runs))
        outcomes = dict(sorted(Counter(s.get("outcome") or "error" for _, s, _ in flown).items()))
        try:
            return collect(flown), outcomes
        except CalibrationError:  # no plan of these missions could be scored
            return None, outcomes


def _rounds(
    stages: _Stages,
    fly: _Flights,
    cal: Calibration,
    settings: FitSettings,
    echo: Callable[[str], None],
    report: dict[str, Any],
) -> tuple[Calibration, list[dict[str, Any]]]:
    """The fly-and-refit rounds (the module docstring): the calibration whose held-out
    coverage came nearest the nominal 95 %, and each round's entry for the report."""
    rounds: list[dict[str, Any]] = []
    shapes: list[ResidualShape] = []
    for r in range(1, settings.rounds + 1):
        flown_with = stages.folder / f"calibration-{r - 1}.json"
        write_calibration(flown_with, cal)
        done = stages.run(f"round-{r}", lambda r=r, f=flown_with: _round(fly, f, settings, r))
        report["stages"][f"round_{r}"] = done["wall_s"]
        c = done["all_plans"]["coverage_95"]
        rounds.append(
            {
                "round": r,
                "seeds": _text(settings.block(r)),
                "flown_with": "spread, Gaussian" if r == 1 else f"round {r - 1}'s shape",
                "coverage_95_all_plans": c,
                "coverage_95_at_decision": done["at_decision"]["coverage_95"]["coverage"],
            }
        )
        echo(
            f"round {r}    seeds {_text(settings.block(r))}: 95 % coverage {c:.3f} over "
            f"{done['all_plans']['forecasts']} plans ({rounds[-1]['flown_with']}), "
            f"{done['at_decision']['coverage_95']['coverage']:.3f} at the decision"
        )
        shapes.append(ResidualShape.from_dict(done["shape"]))
        cal = dataclasses.replace(cal, shape=shapes[-1])
        if r >= 2:  # round r − 1's shape, flown on block r
            rounds[-2]["held_out_coverage_95"] = c
            rounds[-2]["held_out_coverage_95_at_decision"] = rounds[-1]["coverage_95_at_decision"]
            held = [x["held_out_coverage_95"] for x in rounds[:-1]]
            near = abs(held[-1] - NOMINAL) <= settings.tolerance
            if near or (len(held) >= 2 and abs(held[-1] - held[-2]) < settings.tolerance):
                break
    measured = [x for x in rounds if "held_out_coverage_95" in x]
    if measured:  # the nearest to 95 %, over all plans and at the decision; on a tie the later
        best = min(measured[::-1], key=_miss)
        cal = dataclasses.replace(cal, shape=shapes[best["round"] - 1])
        best["chosen"] = True
        echo(
            f"chosen     round {best['round']}'s shape: held-out 95 % coverage "
            f"{best['held_out_coverage_95']:.3f} over all plans, "
            f"{best['held_out_coverage_95_at_decision']:.3f} at the decision"
        )
    return cal, rounds


def _miss(entry: dict[str, Any]) -> float:
    """How far a round's shape covered from 95 % on held-out seeds: over all deciding plans
    and at the decision (the risk check's own bound), summed."""
    return abs(entry["held_out_coverage_95"] - NOMINAL) + abs(
        entry["held_out_coverage_95_at_decision"] - NOMINAL
    )


def _round(fly: _Flights, flown_with: Path, settings: FitSettings, r: int) -> dict[str, Any]:
    """Round r: block r flown with `flown_with` (cut missions), the shape fitted on them."""
    fc, _ = fly(flown_with, settings.block(r), f"round-{r}", cut=True)
    scored = len(fc.table) if fc is not None else 0
    bins = min(6, scored // 20)  # 20 residuals a horizon bin at least
    if bins < 1:
        raise FitError(
            f"round {r} scored {scored} plans of {len(settings.block(r))} missions, too few "
            "for a residual shape; give a longer --fit-seeds block"
        )
    return {"shape": fit_shape(fc, bins).to_dict(), **_scores(fc)}


def _scores(fc: Any) -> dict[str, Any]:
    """The parts of a calibration report a fit keeps (coverage 95 % as one number)."""
    rep = calibration_report(fc)

    def part(s: dict[str, Any] | None) -> dict[str, Any]:
        if not s:
            return {}
        return {
            "forecasts": s["forecasts"],
            "coverage_95": s["coverage_95"],
            "width_95_m": s["width_95_m"],
            "crps_m": s["crps_m"],
            "pit_ratio_min": s["pit_ratio_min"],
            "pit_ratio_max": s["pit_ratio_max"],
        }

    all_plans = part(rep["all_plans"])
    return {
        "runs": rep["runs"],
        "all_plans": {**all_plans, "coverage_95": all_plans["coverage_95"]["coverage"]}
        if all_plans
        else {},
        "at_decision": part(rep["at_decision"]),
        "by_horizon_tercile": [part(t) for t in rep["by_horizon_tercile"]],
    }
