"""The `rdv-sumo` command line: run | fleet | new | scenarios | networks | history | batch |
report | calibrate | animate | export."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from rdv_sumo.cli import batch, calibrate, fleet, history, new, report, viz
from rdv_sumo.errors import UserError
from rdv_sumo.mission.build import run_scenario
from rdv_sumo.mission.scenario import (
    DEFAULT_SCENARIO,
    MAX_SEED,
    load_scenario,
    resolve_scenario_path,
    scenario_description,
    with_gui,
)
from rdv_sumo.outputs import write_run
from rdv_sumo.shipped import shipped_scenarios
from rdv_sumo.worlds.sumo import demand_cache


def _fmt(value: object, unit: str = "", digits: int = 1) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def human_summary(summary: dict) -> str:
    lines = [
        f"scenario   {summary.get('scenario')}  (seed {summary.get('seed')}, "
        f"planner {summary.get('planner_kind')})",
        f"outcome    {summary.get('outcome')}  — {summary.get('reason', '')}",
        f"decision   {summary.get('decision')} at t = {_fmt(summary.get('decision_time_s'), ' s')}, "
        f"ρ = {_fmt(summary.get('rho_at_decision_J'), ' J')}",
        f"energy     {_fmt(summary.get('energy_left_J'), ' J', 0)} left "
        f"(minimum {_fmt(summary.get('min_energy_J'), ' J', 0)})",
    ]
    if "network" in summary:
        lines.append(
            f"network    {summary['network']}  (SUMO time {_fmt(summary.get('sumo_time_s'), ' s')})"
        )
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:

    scenario = with_gui(load_scenario(resolve_scenario_path(args.scenario)), args.gui, args.delay)
    seed = scenario.seed if args.seed is None else args.seed
    out = Path(args.out) if args.out else Path("runs") / f"{scenario.name}-seed{seed}"
    result = run_scenario(scenario, seed, gui=args.gui)
    figures = {}
    if result.log and not args.no_figures:
        from rdv_sumo.viz.map import map_figure
        from rdv_sumo.viz.mission import mission_figures
        from rdv_sumo.viz.rundata import RunData

        figures = mission_figures(
            result,
            scenario.regression.make_basis(),
            scenario.risk.max_risk_J,
            scenario.uas.reserve_energy_J,
        )
        figures["map.png"] = map_figure(
            RunData.from_memory(result.summary, result.log, result.run_files)
        )
    written = write_run(out, result.summary, result.log, figures, result.run_files)
    print(human_summary(result.summary))
    if result.summary["outcome"] == "error":
        print(f"rdv-sumo: error: {result.summary['reason']}", file=sys.stderr)
    print(f"results    {out}/: {', '.join(written)}")
    return 2 if result.summary["outcome"] == "error" else 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    for name, path in shipped_scenarios().items():
        print(f"{name:26s} {scenario_description(path)}")
    return 0


def cmd_networks(args: argparse.Namespace) -> int:
    from rdv_sumo.worlds.sumo.networks import list_networks, network_description

    for name in list_networks():
        print(f"{name:18s} {network_description(name)}")
    return 0


def seed_arg(text: str) -> int:
    """A seed on the command line: a whole number in [0, 2³¹)."""
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed must be a whole number, got {text!r}") from None
    if not 0 <= seed < MAX_SEED:
        raise argparse.ArgumentTypeError(f"--seed must lie in [0, {MAX_SEED}), got {seed}")
    return seed


def delay_arg(text: str) -> float:
    """--delay on the command line: milliseconds in [0, 10000]."""
    try:
        delay = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--delay must be a number of ms, got {text!r}") from None
    if not 0.0 <= delay <= 10000.0:
        raise argparse.ArgumentTypeError(f"--delay must lie in [0, 10000] ms, got {text}")
    return delay


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: `rdv-sumo: error: …`, exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"rdv-sumo: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:

    parser = _Parser(prog="rdv-sumo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run one rendezvous mission")
    run.add_argument(
        "scenario",
        nargs="?",
        help="scenario TOML file or the name of a shipped scenario "
        f"(default: {DEFAULT_SCENARIO}; see `rdv-sumo scenarios`)",
    )
    run.add_argument("--seed", type=seed_arg, default=None, help="seed (default: the scenario's)")
    run.add_argument("--out", default=None, help="output directory (default: runs/NAME-seedN)")
    run.add_argument("--gui", action="store_true", help="show the mission in sumo-gui")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.set_defaults(func=cmd_run)

    scen = sub.add_parser("scenarios", help="list the scenarios shipped with rdv-sumo")
    scen.set_defaults(func=cmd_scenarios)

    nets = sub.add_parser("networks", help="list the named road networks")
    nets.set_defaults(func=cmd_networks)

    for module in (history, batch, report, calibrate, viz):
        module.add_cli(sub)
    fleet.add_cli(sub, seed_arg)
    for name in ("run", "fleet"):  # the commands with --gui
        sub.choices[name].add_argument(
            "--delay",
            type=delay_arg,
            default=None,
            metavar="MS",
            help="with --gui: wall-clock ms per simulation step once the car has departed "
            "(default: [sumo] gui_delay_ms, else 100 ms per simulated second)",
        )
    new.add_cli(sub, seed_arg)
    for name in ("run", "history", "batch", "fleet"):  # the commands that generate SUMO demand
        sub.choices[name].add_argument(
            "--no-cache",
            action="store_true",
            help="regenerate the background demand and routes instead of reusing them from "
            "~/.cache/rdv-sumo/demand (or $RDV_SUMO_CACHE/demand)",
        )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # --no-cache is the environment variable RDV_SUMO_NO_CACHE for the command's time, so that
    # local worker processes inherit it; batch tasks also carry it (Task.no_cache) to Dask.
    off = demand_cache.disabled() if getattr(args, "no_cache", False) else contextlib.nullcontext()
    try:
        with off:
            return int(args.func(args))
    except UserError as err:
        print(f"rdv-sumo: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # an output directory that cannot be written, a full disk, ...
        print(
            f"rdv-sumo: error: {err.strerror or err}: {err.filename or ''}; choose another "
            f"--out directory",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("rdv-sumo: interrupted; files already written are complete", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
