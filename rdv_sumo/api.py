"""The Python API: the entry points a script or a notebook needs, re-exported by `rdv_sumo`.

    import rdv_sumo as rs

    scenario = rs.load_scenario("paper_high_risk", **{"risk.max_risk_J": 600.0})
    result = rs.run(scenario, seed=1)
    result.summary["outcome"], result.log["energy_J"].min()
    result.plot_map()

Every function here is what the matching `rdv-sumo` command calls; the command line only adds
its defaults for where files go and its printed lines.  `run`, `run_fleet` and `calibrate`
write nothing unless given a folder (`out=...`) or until a result is saved (`.save(folder)`);
`batch` and `calibrate` fly their missions in a temporary folder when given none.  `report`
and `history` exist to write files (the report into the batch folder, the profile where the
scenario's missions look for it).

Errors a user can fix raise `rdv_sumo.UserError` (a ValueError) whose message names the
problem and the fix.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rdv_sumo.errors import UserError

if TYPE_CHECKING:  # the heavy modules are imported when a function runs, not on import
    import pandas as pd

    from rdv_sumo.batch.fit import FitResult
    from rdv_sumo.batch.report import Report
    from rdv_sumo.batch.run import BatchStats
    from rdv_sumo.batch.sweep import Sweep
    from rdv_sumo.core.shape import ResidualShape
    from rdv_sumo.fleet.config import FleetScenario
    from rdv_sumo.fleet.run import FleetResult
    from rdv_sumo.history.store import History
    from rdv_sumo.mission.loop import MissionResult
    from rdv_sumo.mission.scenario import Scenario

__all__ = [
    "BatchResult",
    "CalibrationResult",
    "FleetRunResult",
    "MissionRun",
    "batch",
    "calibrate",
    "fit",
    "history",
    "load_scenario",
    "load_sweep",
    "parse_assignment",
    "report",
    "run",
    "run_fleet",
    "scenarios",
    "sweeps",
]

PathLike = str | os.PathLike


# ----------------------------------------------------------------------------------------------
# Finding and loading scenarios and sweeps
# ----------------------------------------------------------------------------------------------


def scenarios() -> dict[str, Path]:
    """The scenarios shipped with rdv-sumo.

    Returns:
        dict: name → path of the scenario file, sorted by name (`rdv-sumo scenarios`).

    Example:
        >>> import rdv_sumo as rs
        >>> "paper_high_risk" in rs.scenarios()
        True
    """
    from rdv_sumo.shipped import shipped_scenarios

    return shipped_scenarios()


def sweeps() -> dict[str, Path]:
    """The example sweeps shipped with rdv-sumo.

    Returns:
        dict: name → path of the sweep file, sorted by name (`rdv-sumo sweeps`).

    Example:
        >>> import rdv_sumo as rs
        >>> "example" in rs.sweeps()
        True
    """
    from rdv_sumo.shipped import shipped_sweeps

    return shipped_sweeps()


def parse_assignment(text: str, *, flag: str = "--set") -> tuple[str, Any]:
    """One `--set KEY=VALUE` of the command line: the value is read as JSON (numbers, true,
    lists, quoted strings), and anything that is not JSON is a plain string.

    Args:
        text: ``"KEY=VALUE"``, KEY a dotted scenario key such as ``planner.kind``.
        flag: the option named in the error message.

    Returns:
        tuple: (key, value).

    Raises:
        UserError: `text` has no ``=`` or no key.

    Example:
        >>> import rdv_sumo as rs
        >>> rs.parse_assignment("risk.max_risk_J=250")
        ('risk.max_risk_J', 250)
        >>> rs.parse_assignment("planner.kind=robust")
        ('planner.kind', 'robust')
    """
    from rdv_sumo.mission.scenario import parse_assignment as parse

    return parse(text, flag=flag)


def _dotted(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Nested tables ({"planner": {"kind": "robust"}}) as dotted keys, as sweeps read them."""
    from rdv_sumo.batch.sweep import flatten_table

    return flatten_table(dict(overrides), "overrides")


def load_scenario(
    name_or_path: PathLike | None = None, /, **overrides: Any
) -> Scenario | FleetScenario:
    """Read and validate a scenario: a shipped one by name, or a TOML file.

    Args:
        name_or_path: a shipped scenario's name (see `scenarios()`) or the path of a scenario
            file; None means the default city map, ``berlin_adlershof``.
        **overrides: scenario keys to change, as the command line's ``--set KEY=VALUE``:
            dotted keys (``**{"planner.kind": "robust"}``) or tables
            (``planner={"kind": "robust"}``); ``seed=3`` sets the scenario's seed.

    Returns:
        Scenario: the validated scenario (frozen dataclasses, one per table: ``.uas``,
        ``.planner``, ``.risk``, ...), or a FleetScenario (``.scenario``, ``.fleet``) for a
        file with a ``[fleet]`` table.

    Raises:
        UserError: an unknown name, a missing file, an unknown key or a bad value; the
            message names the file, the key and what is allowed.

    Example:
        >>> import rdv_sumo as rs
        >>> s = rs.load_scenario("paper_high_risk", **{"regression.model": "paper"})
        >>> s.regression.model, s.world
        ('paper', 'synthetic')
        >>> rs.load_scenario("paper_low_risk", planner={"kind": "robust"}).planner.kind
        'robust'
    """
    from rdv_sumo.fleet.config import load_fleet_scenario
    from rdv_sumo.mission.scenario import load_scenario as load
    from rdv_sumo.mission.scenario import read_toml, resolve_scenario_path

    path = resolve_scenario_path(name_or_path)
    dotted = _dotted(overrides)
    if isinstance(read_toml(path).get("fleet"), dict):
        return load_fleet_scenario(path, dotted)
    return load(path, dotted)


def load_mission_scenario(
    scenario: Scenario | FleetScenario | PathLike | None, /, **overrides: Any
) -> Scenario:
    """`load_scenario` for one mission: a fleet scenario is refused, naming what runs it."""
    from rdv_sumo.fleet.config import FleetScenario

    if scenario is None or isinstance(scenario, (str, os.PathLike)):
        scenario = load_scenario(scenario, **overrides)
    if isinstance(scenario, FleetScenario):
        source = scenario.scenario.source
        raise UserError(
            f"{source}: a fleet scenario ([fleet] table); run it with `rdv-sumo fleet "
            f"{source}` (in Python: rs.run_fleet)"
        )
    return scenario


def load_fleet_scenario(scenario: FleetScenario | PathLike, /, **overrides: Any) -> FleetScenario:
    """`load_scenario` for a fleet: a scenario without a [fleet] table is refused, naming
    what a fleet scenario needs."""
    from rdv_sumo.fleet.config import FleetScenario
    from rdv_sumo.fleet.config import load_fleet_scenario as load
    from rdv_sumo.mission.scenario import resolve_scenario_path

    if isinstance(scenario, FleetScenario):
        if overrides:
            raise UserError(
                "overrides go with a scenario's name or file; for a loaded FleetScenario, "
                "load it with rs.load_scenario(name, **overrides)"
            )
        return scenario
    return load(resolve_scenario_path(scenario), _dotted(overrides))


def load_sweep(name_or_path: PathLike) -> Sweep:
    """Read, expand and validate a sweep: a shipped one by name, or a TOML file.

    Args:
        name_or_path: a shipped sweep's name (see `sweeps()`) or the path of a sweep file
            (the format is in `rdv_sumo.batch.sweep`).

    Returns:
        Sweep: ``.name``, ``.parameters`` (the swept keys) and ``.tasks`` (one per mission).

    Raises:
        UserError: a missing file, a bad key, or a point that is not a valid scenario.

    Example:
        >>> import rdv_sumo as rs
        >>> sweep = rs.load_sweep("example")
        >>> len(sweep.tasks), list(sweep.parameters)
        (6, ['base', 'seed', 'planner.kind'])
    """
    from rdv_sumo.batch.sweep import load_sweep as load
    from rdv_sumo.batch.sweep import resolve_sweep_path

    return load(resolve_sweep_path(name_or_path))


# ----------------------------------------------------------------------------------------------
# One mission
# ----------------------------------------------------------------------------------------------


def summary_text(summary: Mapping[str, Any]) -> str:
    """The summary of one mission as the lines `rdv-sumo run` prints."""

    def fmt(value: object, unit: str = "", digits: int = 1) -> str:
        if value is None:
            return "—"
        if isinstance(value, float):
            return f"{value:.{digits}f}{unit}"
        return f"{value}{unit}"

    s = summary
    lines = [
        f"scenario   {s.get('scenario')}  (seed {s.get('seed')}, planner {s.get('planner_kind')})",
        f"outcome    {s.get('outcome')}  — {s.get('reason', '')}",
        f"decision   {s.get('decision')} at t = {fmt(s.get('decision_time_s'), ' s')}, "
        f"ρ = {fmt(s.get('rho_at_decision_J'), ' J')}",
        f"energy     {fmt(s.get('energy_left_J'), ' J', 0)} left "
        f"(minimum {fmt(s.get('min_energy_J'), ' J', 0)})",
    ]
    if "network" in s:
        lines.append(f"network    {s['network']}  (SUMO time {fmt(s.get('sumo_time_s'), ' s')})")
    return "\n".join(lines)


@dataclass
class MissionRun:
    """One flown mission, in memory: what `run` returns.

    Attributes:
        scenario: the Scenario that was flown.
        seed: the seed it was flown with.
        result: the mission's own record (`rdv_sumo.mission.loop.MissionResult`).
    """

    scenario: Scenario
    seed: int
    result: MissionResult
    _log: Any = field(default=None, repr=False)

    @property
    def summary(self) -> dict[str, Any]:
        """The summary.json entries: ``outcome`` ("rendezvous", "abort", "failure" or
        "error"), ``reason``, ``decision``, ``decision_time_s``, ``energy_left_J``, ..."""
        return self.result.summary

    @property
    def outcome(self) -> str:
        """The outcome: "rendezvous", "abort", "failure", or "error" (see summary["reason"])."""
        return str(self.summary["outcome"])

    @property
    def log(self) -> pd.DataFrame:
        """The log.parquet table: one row per time step (``time_s``, ``phase``, ``energy_J``,
        the UAS and car positions, the plan's waypoints, the prediction ...); empty when the
        mission could not fly."""
        if self._log is None:
            import pandas as pd

            self._log = pd.DataFrame(self.result.log)
        return self._log

    def _run_data(self) -> Any:
        from rdv_sumo.viz.rundata import RunData

        return RunData.from_memory(self.summary, self.result.log, self.result.run_files)

    def plot_map(self) -> Any:
        """The map of the mission (map.png): the road, the UAS's track by phase, the car, the
        plan and the predicted band at the decision.

        Returns:
            matplotlib.figure.Figure: the figure (a notebook shows it; ``.savefig(path)``).

        Example:
            >>> import rdv_sumo as rs
            >>> fig = rs.run("paper_low_risk", progress=False).plot_map()
            >>> fig.savefig("map.png")
        """
        from rdv_sumo.viz.map import map_figure

        return map_figure(self._run_data())

    def figures(self) -> dict[str, Any]:
        """Every figure of the run folder, by file name: energy.png, distance.png, fit.png
        and map.png (matplotlib Figures); empty when the mission could not fly."""
        if not self.result.log:
            return {}
        from rdv_sumo.viz.mission import mission_figures

        s = self.scenario
        figures = mission_figures(
            self.result, s.regression.make_basis(), s.risk.max_risk_J, s.uas.reserve_energy_J
        )
        figures["map.png"] = self.plot_map()
        return figures

    def save(self, out: PathLike, *, figures: bool = True) -> list[str]:
        """Write the run folder `rdv-sumo run --out` writes: summary.json, log.parquet,
        scenario.json, route.parquet and (with `figures`) the PNG figures.  Each file is
        written atomically and summary.json last, so a folder with a summary is complete.

        Args:
            out: the folder (made if missing; files of an earlier run in it are replaced).
            figures: also draw and write the figures.

        Returns:
            list: the names of the files written, summary.json first.

        Example:
            >>> import rdv_sumo as rs
            >>> rs.run("paper_low_risk", progress=False).save("out/paper_low_risk")[:2]
            ['summary.json', 'log.parquet']
        """
        from rdv_sumo.outputs import write_run

        r = self.result
        return write_run(
            Path(out), r.summary, r.log, self.figures() if figures else {}, r.run_files
        )

    def __str__(self) -> str:
        return summary_text(self.summary)


def run(
    scenario: Scenario | PathLike | None = None,
    *,
    seed: int | None = None,
    gui: bool = False,
    out: PathLike | None = None,
    figures: bool = True,
    progress: bool = True,
) -> MissionRun:
    """Fly one rendezvous mission.

    Args:
        scenario: a Scenario (`load_scenario`), a shipped scenario's name or a scenario file;
            None means the default city map.
        seed: the mission's seed (default: the scenario's).
        gui: show the mission in sumo-gui (SUMO worlds).
        out: also write the run folder there (as `MissionRun.save`); None writes nothing.
        figures: with `out`, also write the PNG figures.
        progress: show a progress bar of the mission time flown (its end is the scenario's
            ``max_duration_s``; most missions land before it).

    Returns:
        MissionRun: ``.summary`` (dict), ``.log`` (a pandas DataFrame, one row per step),
        ``.plot_map()`` (a matplotlib Figure) and ``.save(folder)``.  A scenario that cannot
        be flown (a bad edge id, a start off the map) gives outcome "error" with the reason
        in ``summary["reason"]``.

    Example:
        >>> import rdv_sumo as rs
        >>> result = rs.run("paper_high_risk", seed=1, progress=False)
        >>> result.summary["outcome"], result.summary["decision"]  # ρ above the threshold
        ('abort', 'abort')
        >>> result.log[["time_s", "phase", "energy_J", "rho_J"]].tail(1)  # doctest: +SKIP
    """
    from rdv_sumo.mission.build import run_scenario

    s = load_mission_scenario(scenario)
    seed = s.seed if seed is None else seed
    with _time_bar(s.mission.max_duration_s, "mission (s flown)", progress) as on_step:
        done = MissionRun(s, seed, run_scenario(s, seed, gui=gui, on_step=on_step))
    if out is not None:
        done.save(out, figures=figures)
    return done


# ----------------------------------------------------------------------------------------------
# A fleet
# ----------------------------------------------------------------------------------------------


def fleet_summary_text(s: Mapping[str, Any]) -> str:
    """The summary of a fleet run as the lines `rdv-sumo fleet` prints."""
    return "\n".join(
        [
            f"scenario   {s['scenario']}  (seed {s['seed']}; {s['cars']} cars, "
            f"{s['drones']} drones at {s['depots']} depots)",
            f"orders     {s['orders']}: {s['delivered']} delivered, {s['aborted']} aborted, "
            f"{s['missed']} missed, {s['failed']} failed, {s['open']} open",
            f"rate       {s['deliveries_per_hour']:.0f} deliveries/h; utilisation "
            f"{s['drone_utilisation']:.2f}; at most {s['concurrent_missions_max']} missions at once",
            f"battery    {s['battery_failures']} failures",
            f"errors     {s['mission_errors']} mission(s) raised",
        ]
    )


@dataclass
class FleetRunResult:
    """One fleet run, in memory: what `run_fleet` returns.

    Attributes:
        scenario: the FleetScenario that was run.
        seed: its seed.
        result: the run's own record (`rdv_sumo.fleet.run.FleetResult`).
    """

    scenario: FleetScenario
    seed: int
    result: FleetResult

    @property
    def summary(self) -> dict[str, Any]:
        """The summary.json entries: orders by outcome, deliveries_per_hour,
        drone_utilisation, battery_failures, ..."""
        return self.result.summary.to_dict()

    @property
    def orders(self) -> pd.DataFrame:
        """orders.parquet: one row per order (release time, status, drone, car, ...)."""
        import pandas as pd

        return pd.DataFrame([_asdict(r) for r in self.result.orders])

    @property
    def tracks(self) -> pd.DataFrame:
        """tracks.parquet: one row per drone and step (position, phase, energy, ...)."""
        import pandas as pd

        return pd.DataFrame([_asdict(r) for r in self.result.tracks])

    def plot_map(self) -> Any:
        """The fleet's map (map.png): lanes, drone tracks, depots, destinations by outcome.

        Returns:
            matplotlib.figure.Figure: the figure.

        Example:
            >>> import rdv_sumo as rs
            >>> fleet = rs.run_fleet("berlin_fleet", **{"fleet.duration_s": 30.0})  # doctest: +SKIP
            >>> fleet.plot_map().savefig("fleet_map.png")  # doctest: +SKIP
        """
        from rdv_sumo.viz.fleet import fleet_map

        r = self.result
        return fleet_map(self.orders, self.tracks, r.depots, r.network_file)

    def plot_timeline(self) -> Any:
        """The fleet's timeline (timeline.png): drones airborne per step and the orders
        released, dropped and delivered.

        Returns:
            matplotlib.figure.Figure: the figure.
        """
        from rdv_sumo.viz.fleet import fleet_timeline

        return fleet_timeline(self.orders, self.tracks)

    def save(self, out: PathLike, *, figures: bool = True) -> list[str]:
        """Write the run folder `rdv-sumo fleet --out` writes: orders.parquet,
        tracks.parquet, scenario.json, missions/ (one run folder per mission), map.png and
        timeline.png (with `figures`), summary.json last.

        Args:
            out: the folder (made if missing).
            figures: also draw and write map.png and timeline.png.

        Returns:
            list: the names written, summary.json first.
        """
        from rdv_sumo.fleet.records import write_fleet_run
        from rdv_sumo.outputs import write_figure

        def draw(folder: Path, orders: pd.DataFrame, tracks: pd.DataFrame) -> list[str]:
            for name in ("map.png", "timeline.png"):
                (folder / name).unlink(missing_ok=True)
            if not figures or not len(tracks):
                return []
            from rdv_sumo.viz.fleet import fleet_map, fleet_timeline

            r = self.result
            write_figure(folder / "map.png", fleet_map(orders, tracks, r.depots, r.network_file))
            write_figure(folder / "timeline.png", fleet_timeline(orders, tracks))
            return ["map.png", "timeline.png"]

        r = self.result
        return write_fleet_run(
            Path(out), r.orders, r.tracks, r.summary, draw, r.missions, r.as_flown
        )

    def __str__(self) -> str:
        return fleet_summary_text(self.summary)


def _asdict(record: Any) -> dict[str, Any]:
    import dataclasses

    return dataclasses.asdict(record)


def run_fleet(
    scenario: FleetScenario | PathLike = "berlin_fleet",
    *,
    seed: int | None = None,
    gui: bool = False,
    out: PathLike | None = None,
    figures: bool = True,
    progress: bool = True,
    strict: bool = False,
    **overrides: Any,
) -> FleetRunResult:
    """Run a fleet: ride-share cars, depots of drones and orders in one SUMO simulation.

    Args:
        scenario: a FleetScenario (`load_scenario` of a file with a ``[fleet]`` table), a
            shipped fleet scenario's name (``berlin_fleet``) or a file.
        seed: the run's seed (default: the scenario's).
        gui: show the run in sumo-gui.
        out: also write the run folder there (as `FleetRunResult.save`); None writes nothing.
        figures: with `out`, also write map.png and timeline.png.
        progress: show a progress bar of the simulated time, with the drones airborne and the
            orders delivered.
        strict: a mission that raises stops the run with its exception (default: it is
            counted in the summary's ``mission_errors`` and the other drones fly on).
        **overrides: scenario keys to change when `scenario` is a name or a file, as in
            `load_scenario` (``**{"fleet.duration_s": 60.0}``).

    Returns:
        FleetRunResult: ``.summary`` (dict), ``.orders`` and ``.tracks`` (DataFrames),
        ``.plot_map()``, ``.plot_timeline()`` and ``.save(folder)``.

    Example:
        >>> import rdv_sumo as rs
        >>> small = {"fleet.cars": 40, "fleet.duration_s": 60.0, "fleet.order_rate_per_h": 300.0}
        >>> fleet = rs.run_fleet("berlin_fleet", seed=1000, **small)  # doctest: +SKIP
        >>> fleet.orders["outcome"].value_counts()  # doctest: +SKIP
    """
    from rdv_sumo.fleet.run import FleetRun

    fs = load_fleet_scenario(scenario, **overrides)
    seed = fs.scenario.seed if seed is None else seed
    result = FleetRun(fs, seed, gui=gui, strict=strict, progress=progress).run()
    done = FleetRunResult(fs, seed, result)
    if out is not None:
        done.save(out, figures=figures)
    return done


@contextlib.contextmanager
def _time_bar(total_s: float, desc: str, enabled: bool) -> Iterator[Any]:
    """A progress bar of simulated seconds up to `total_s`; yields its `on_step(t_s)` (None
    when disabled).  A run that ends early closes it where it stopped."""
    if not enabled:
        yield None
        return
    from rdv_sumo.pool import progress_bar

    bar = progress_bar(round(total_s), "s", mininterval=0.5, desc=desc)

    def on_step(t_s: float) -> None:
        bar.update(max(0, min(round(t_s), bar.total) - bar.n))

    try:
        yield on_step
        if bar.n:  # ended before total_s, as most runs do: the bar shows it complete
            bar.total = bar.n
            bar.refresh()
    finally:
        bar.close()


# ----------------------------------------------------------------------------------------------
# Batches and their reports
# ----------------------------------------------------------------------------------------------


@dataclass
class BatchResult:
    """A sweep's missions, run: what `batch` returns.

    Attributes:
        sweep: the Sweep that was run.
        out_dir: the batch folder (rows/, sweep.json, runs/ with `keep_logs`); a temporary
            folder, removed with this object, when `batch` was given none.
        stats: missions run and skipped, outcomes, wall time.
    """

    sweep: Sweep
    out_dir: Path
    stats: BatchStats
    _tmp: Any = field(default=None, repr=False)

    @property
    def rows(self) -> pd.DataFrame:
        """One row per mission of the sweep: the swept parameters and the mission's summary."""
        from rdv_sumo.batch.report import load_results

        return load_results(self.out_dir)[0]

    def report(self, **options: Any) -> Report:
        """The report of this batch (see `report`; `options` are its keyword arguments)."""
        return report(self.out_dir, **options)

    def save(self, out: PathLike) -> Path:
        """Copy the batch folder to `out` (which must not exist yet), e.g. to keep a batch
        that ran in a temporary folder.

        Returns:
            Path: `out`.
        """
        target = Path(out)
        if target.exists():
            raise UserError(f"{target} exists already; give a new folder to copy the batch to")
        partial = target.with_name(f".{target.name}.partial")
        shutil.rmtree(partial, ignore_errors=True)
        # copied beside the target and renamed: no half-copied batch folder under its name
        shutil.copytree(self.out_dir, partial, ignore=shutil.ignore_patterns(".batch.lock"))
        partial.rename(target)
        return target


def batch(
    sweep: Sweep | PathLike,
    *,
    out: PathLike | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    keep_logs: bool = False,
    retry_errors: bool = False,
    progress: bool = True,
) -> BatchResult:
    """Run every mission of a sweep in parallel, one result row per mission (resumable:
    the missions that already have a row in `out` are skipped).

    Args:
        sweep: a Sweep (`load_sweep`), a shipped sweep's name (see `sweeps()`) or a file.
        out: the batch folder; None runs in a temporary folder that lives as long as the
            result (``.save(folder)`` keeps it).
        workers: local worker processes (default: one per CPU).
        scheduler: the address of a Dask cluster to run on instead (``tcp://host:8786``).
        keep_logs: also keep each mission's run folder under ``out/runs/`` (for `calibrate`).
        retry_errors: run again the missions whose row has outcome "error".
        progress: show a progress bar.

    Returns:
        BatchResult: ``.rows`` (a DataFrame), ``.stats``, ``.out_dir`` and ``.report()``.

    Raises:
        UserError: a bad sweep, ``workers < 1``, an output folder in use, no cluster.

    Example:
        >>> import rdv_sumo as rs
        >>> done = rs.batch("example", workers=2)  # doctest: +SKIP
        >>> done.rows.groupby("planner.kind")["outcome"].value_counts()  # doctest: +SKIP
        >>> print(done.report(figures=False).text)  # doctest: +SKIP
    """
    from rdv_sumo.batch.engines import BatchError, DaskEngine, LocalEngine
    from rdv_sumo.batch.run import default_workers, run_batch
    from rdv_sumo.batch.sweep import Sweep

    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    if workers is not None and workers < 1:
        raise BatchError(f"--workers must be at least 1, got {workers}")
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix=f"rdv-sumo-{sweep.name}-")
        out = tmp.name
    engine = DaskEngine(scheduler) if scheduler else LocalEngine(workers or default_workers())
    stats = run_batch(
        sweep,
        out,
        progress=progress,
        retry_errors=retry_errors,
        engine=engine,
        keep_logs=keep_logs,
    )
    return BatchResult(sweep, Path(out), stats, tmp)


def report(
    batch_dir: PathLike | BatchResult,
    *,
    by: Sequence[str] | None = None,
    reference: tuple[str, Any] | str | None = "default",
    figures: bool = True,
    out: PathLike | None = None,
) -> Report:
    """Outcome rates of a batch, per group, with Wilson intervals, and the reference planner
    against each alternative (`rdv-sumo report`).

    Args:
        batch_dir: a batch folder (`batch`'s ``out``) or a BatchResult.
        by: the columns to group by (default: the swept parameters but the seed).
        reference: ``(key, value)`` to compare with the other values of `key`; "default"
            compares ``planner.kind = risk_aware`` when the sweep varies the planner; None
            compares nothing.
        figures: also draw the figures.
        out: where report.txt, the CSV tables and the figures go (default:
            ``batch_dir/report``).

    Returns:
        Report: ``.text`` (what the command prints), ``.groups`` and ``.comparison``
        (DataFrames), ``.files`` (the paths written).

    Example:
        >>> import rdv_sumo as rs
        >>> r = rs.report("runs/example", figures=False)  # doctest: +SKIP
        >>> r.groups[["planner.kind", "success"]]  # doctest: +SKIP
    """
    from rdv_sumo.batch.report import build_report

    if isinstance(batch_dir, BatchResult):
        batch_dir = batch_dir.out_dir
    return build_report(batch_dir, by=by, reference=reference, figures=figures, report_dir=out)


# ----------------------------------------------------------------------------------------------
# Calibration and history
# ----------------------------------------------------------------------------------------------

EVALUATION_SEEDS = range(1000, 1300)  # never used by a test or a fit
FIT_SEEDS = range(200, 400)  # fit_shape's default: a seed stream of its own
FIRST_EVALUATION_SEED = 1000


@dataclass
class CalibrationResult:
    """How well the risk check's bound covers the car: what `calibrate` returns.

    Attributes:
        report: the scores (coverage per level with Wilson intervals, PIT histogram, CRPS),
            as calibration.json holds them.
        forecasts: one row per scored plan (horizon_s, mean_m, sd_m, truth_m, pit, ...).
        shape: the fitted residual shape (with ``fit_shape``), else None.
        files: the paths written (empty when no `out` was given).
    """

    report: dict[str, Any]
    forecasts: pd.DataFrame
    shape: ResidualShape | None = None
    files: list[Path] = field(default_factory=list)
    network: str = ""

    @property
    def text(self) -> str:
        """The report as `rdv-sumo calibrate` prints it."""
        from rdv_sumo.batch.calibrate import format_report

        return format_report(self.report)

    def shape_toml(self) -> str:
        """The fitted shape as the network's entry of networks/registry.toml."""
        from rdv_sumo.batch.calibrate import shape_toml

        if self.shape is None:
            raise UserError("no residual shape was fitted; call calibrate(..., fit_shape=True)")
        return shape_toml(self.shape, self.network or "NETWORK")


def calibrate(
    target: PathLike | None = None,
    *,
    seeds: Sequence[int] | None = None,
    out: PathLike | None = None,
    workers: int | None = None,
    fit_shape: bool = False,
    figures: bool = True,
    progress: bool = True,
    route_changed: bool = False,
    **overrides: Any,
) -> CalibrationResult:
    """Coverage, PIT and CRPS of the predicted car position: on fresh seeds of a scenario,
    or on the run folders of missions already flown (`rdv-sumo calibrate`).

    Args:
        target: a scenario (its name or file) to fly on `seeds`, or a folder of run folders
            (a `run`'s ``out``, a fleet run's folder, a `batch` folder made with
            ``keep_logs=True``).
        seeds: the seeds to fly a scenario on (default 1000–1299, evaluation seeds that no
            test or fit uses; with `fit_shape`, 200–399).
        out: where the missions (runs/) and the results (calibration/) go; None keeps the
            missions in a temporary folder and writes nothing.
        workers: parallel missions (default: one per CPU).
        fit_shape: also fit the residual shape of the calibrated model on these runs.
        figures: with `out`, also write reliability.png and pit.png.
        progress: show a progress bar while missions fly.
        route_changed: score only the missions whose car changed route before they decided
            (and decided on the new route), e.g. those of `sweeps/reroute.toml`.
        **overrides: scenario keys to change for a scenario target, as in `load_scenario`.

    Returns:
        CalibrationResult: ``.report`` (dict), ``.text``, ``.forecasts`` (a DataFrame),
        ``.shape``, ``.files``.

    Raises:
        UserError: no run folders (a batch without ``keep_logs``), nothing scoreable, or
            `fit_shape` on evaluation seeds.

    Example:
        >>> import rdv_sumo as rs
        >>> cal = rs.calibrate("paper_high_risk", seeds=range(1000, 1020))  # doctest: +SKIP
        >>> cal.report["all_plans"]["coverage_95"]["coverage"]  # doctest: +SKIP
    """
    from rdv_sumo.batch.calibrate import (
        calibration_report,
        collect,
        decided_on_a_changed_route,
        read_runs,
    )
    from rdv_sumo.batch.calibrate import fit_shape as fit
    from rdv_sumo.batch.run import default_workers, fly_seeds
    from rdv_sumo.mission.scenario import resolve_scenario_path
    from rdv_sumo.outputs import atomic_path, jsonable, write_figure

    folder = Path(target) if target is not None else None
    is_runs = folder is not None and folder.is_dir()
    if seeds is None:
        seeds = FIT_SEEDS if fit_shape else EVALUATION_SEEDS
    seeds = list(seeds)
    if fit_shape and not is_runs and max(seeds) >= FIRST_EVALUATION_SEED:
        raise UserError(
            f"--fit-shape fits on seeds of its own; seeds ≥ {FIRST_EVALUATION_SEED} are "
            f"evaluation seeds, never fitted on (try --seeds {FIT_SEEDS.start}:{FIT_SEEDS.stop})"
        )
    tmp = None
    if is_runs:
        runs = folder
    else:
        path = resolve_scenario_path(target)
        if out is None:
            tmp = tempfile.TemporaryDirectory(prefix=f"rdv-sumo-calibrate-{path.stem}-")
        runs = fly_seeds(
            path,
            seeds,
            Path(out) if out is not None else Path(tmp.name),
            name=f"calibrate-{path.stem}",
            fixed=_dotted(overrides),
            workers=workers or default_workers(),
            progress=progress,
        )
    try:
        found = read_runs(runs)
        if route_changed:
            found = (run for run in found if decided_on_a_changed_route(run[1]))
        fc = collect(found)
        result = CalibrationResult(calibration_report(fc), fc.table)
        if fit_shape:
            result.shape = fit(fc)
            result.network = next(read_runs(runs))[1].get("network") or "NETWORK"
    finally:
        if tmp is not None:
            tmp.cleanup()
    if out is None:
        return result
    where = Path(out) / "calibration"
    result.files.append(where / "calibration.json")
    with atomic_path(result.files[-1]) as f:
        f.write_text(json.dumps(jsonable(result.report), indent=2, sort_keys=True) + "\n")
    if result.shape is not None:
        result.files.append(where / "shape.json")
        with atomic_path(result.files[-1]) as f:
            f.write_text(json.dumps(result.shape.to_dict(), indent=2) + "\n")
    if figures:
        from rdv_sumo.viz.calibration import pit_figure, reliability_figure

        t = fc.table
        write_figure(
            where / "reliability.png",
            reliability_figure({"deciding-phase plans": t, "at the decision": t[t["at_decision"]]}),
        )
        write_figure(where / "pit.png", pit_figure(t))
        result.files += [where / "reliability.png", where / "pit.png"]
    return result


def fit(
    scenario: PathLike,
    *,
    out: PathLike | None = None,
    work: PathLike | None = None,
    routes: int = 12,
    runs: int = 2,
    fit_seeds: Sequence[int] = range(200, 260),
    rounds: int = 4,
    eval_seeds: Sequence[int] = range(1000, 1100),
    workers: int | None = None,
    progress: bool = True,
    **overrides: Any,
) -> FitResult:
    """Make a network and its traffic ready for the calibrated model (`rdv-sumo fit`): the
    network history (`[history] kind = "network"`), the process spread and the residual
    shapes, refitted over rounds of missions on fitting seeds, written as one calibration
    file that the scenario's missions find by themselves; then flown once on evaluation seeds.

    Args:
        scenario: a SUMO scenario (its name or file).
        out: the calibration file (default: the scenario's ``[regression] calibration``,
            else the user cache, keyed by the network's bytes and the traffic).
        work: where the stages and their missions are kept (default: the user cache's
            fits/); a fit called again goes on from there.
        routes: random routes the spread's probe cars drive.
        runs: SUMO runs per route.
        fit_seeds: the first round's block of fitting seeds (a range below 1000); the later
            rounds fly the next blocks of the same length.
        rounds: fly-and-refit rounds at most.
        eval_seeds: the evaluation seeds (a range, ≥ 1000).
        workers: parallel processes (default: one per CPU).
        progress: show progress bars.
        **overrides: scenario keys to change, as in `load_scenario`.

    Returns:
        FitResult: ``.calibration`` (spread, shape, meta), ``.file``, ``.report`` (the
        stages' wall times, the rounds' held-out coverage, the evaluation's scores).

    Example:
        >>> import rdv_sumo as rs
        >>> f = rs.fit("berlin_adlershof", **{"history.kind": "network"})  # doctest: +SKIP
        >>> f.report["evaluation"]["at_decision"]["coverage_95"]["coverage"]  # doctest: +SKIP
    """
    from rdv_sumo.batch.fit import FitSettings
    from rdv_sumo.batch.fit import fit as run_fit
    from rdv_sumo.mission.scenario import resolve_scenario_path

    settings = FitSettings(
        routes=routes,
        runs_per_route=runs,
        fit_seeds=_seed_range(fit_seeds, "fit_seeds"),
        rounds=rounds,
        eval_seeds=_seed_range(eval_seeds, "eval_seeds"),
    )
    return run_fit(
        resolve_scenario_path(scenario),
        _dotted(overrides),
        settings=settings,
        out=Path(out) if out is not None else None,
        work=Path(work) if work is not None else None,
        workers=workers,
        progress=progress,
    )


def _seed_range(seeds: Sequence[int], name: str) -> range:
    seeds = list(seeds)
    if not seeds or seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise UserError(f"{name} must be consecutive seeds (a range), got {seeds[:5]}…")
    return range(seeds[0], seeds[0] + len(seeds))


def history(
    scenario: Scenario | PathLike,
    *,
    out: PathLike | None = None,
    runs: int | None = None,
    seed: int | None = None,
    workers: int | None = None,
    probes_per_run: int | None = None,
    probe_spacing_s: float | None = None,
    plot: bool = True,
    progress: bool = True,
) -> History:
    """Learn a scenario's historical speed profile from SUMO traffic (`rdv-sumo history`):
    probe cars on its route over `runs` SUMO runs, the profile θ̇_h per time-of-day bin and
    the regression prior fitted to them, written as one Parquet file (and a PNG beside it).

    Args:
        scenario: a SUMO scenario (Scenario, shipped name or file).
        out: the Parquet file (default: the scenario's ``[history] file``, else
            profiles/NAME.parquet where the scenario's missions look for it).
        runs: SUMO runs, each with its own seed and departure time (default 20).
        seed: the runs' base seed (default: the scenario's).
        workers: parallel SUMO processes (default: one per CPU, at most one per run).
        probes_per_run: probe cars per run (default 5).
        probe_spacing_s: seconds between the probes' departures in a run (default 60).
        plot: also write the figure (same name, .png).
        progress: show a progress bar.

    Returns:
        History: ``.traces`` (a DataFrame), ``.bins``, ``.meta``, ``.tabulated(b)`` and
        ``.prior(b)`` of each bin.

    Example:
        >>> import rdv_sumo as rs
        >>> h = rs.history("berlin_adlershof_history", runs=2)  # doctest: +SKIP
        >>> h.meta["runs"]  # doctest: +SKIP
        2
    """
    from rdv_sumo.history.make import (
        DEFAULT_PROBE_SPACING_S,
        DEFAULT_PROBES_PER_RUN,
        DEFAULT_RUNS,
    )
    from rdv_sumo.history.probes import default_workers
    from rdv_sumo.mission.profiles import default_output_path, make_and_write
    from rdv_sumo.mission.scenario import ScenarioError
    from rdv_sumo.viz.history import write_history_plot

    s = load_mission_scenario(scenario)
    runs = DEFAULT_RUNS if runs is None else runs
    probes_per_run = DEFAULT_PROBES_PER_RUN if probes_per_run is None else probes_per_run
    spacing = DEFAULT_PROBE_SPACING_S if probe_spacing_s is None else probe_spacing_s
    workers = default_workers(runs) if workers is None else workers
    for name, value in (("--runs", runs), ("--workers", workers), ("--probes", probes_per_run)):
        if value < 1:
            raise ScenarioError(f"{name} must be at least 1, got {value}")
    if not (spacing >= 0 and math.isfinite(spacing)):
        raise ScenarioError(
            f"--probe-spacing must be a non-negative number of seconds, got {spacing}"
        )
    path = Path(out) if out is not None else default_output_path(s)
    made = make_and_write(
        s,
        path,
        runs=runs,
        seed=seed,
        workers=workers,
        probes_per_run=probes_per_run,
        probe_spacing_s=spacing,
        progress=progress,
    )
    if plot:
        write_history_plot(path.with_suffix(".png"), made)
    return made
