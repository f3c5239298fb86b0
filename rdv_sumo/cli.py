"""The `rdv-sumo` command line: run | history | batch | report | networks."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from .scenario import ScenarioError, default_scenario_path, load_scenario, run_scenario
from .worlds.base import WorldError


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
        lines.append(f"network    {summary['network']}  (SUMO time {_fmt(summary.get('sumo_time_s'), ' s')})")
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    from .outputs import write_run

    path = Path(args.scenario) if args.scenario else default_scenario_path()
    scenario = load_scenario(path)
    seed = scenario.seed if args.seed is None else args.seed
    out = Path(args.out) if args.out else Path("runs") / f"{scenario.name}-seed{seed}"
    result = run_scenario(scenario, seed, gui=args.gui)
    figures = {}
    if result.log and not args.no_figures:
        from . import plots

        figures = plots.mission_figures(result, scenario.regression.make_basis(),
                                        scenario.risk.max_risk_J, scenario.uas.reserve_energy_J)
    written = write_run(out, result.summary, result.log, figures)
    if figures:
        from . import plots

        plots.close(figures)
    print(human_summary(result.summary))
    if result.summary["outcome"] == "error":
        print(f"rdv-sumo: error: {result.summary['reason']}", file=sys.stderr)
    print(f"results    {out}/: {', '.join(written)}")
    return 2 if result.summary["outcome"] == "error" else 0


def cmd_networks(args: argparse.Namespace) -> int:
    from .networks import list_networks, network_description

    for name in list_networks():
        print(f"{name:18s} {network_description(name)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rdv-sumo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run one rendezvous mission")
    run.add_argument("scenario", nargs="?", help="scenario TOML (default: scenarios/berlin_adlershof.toml)")
    run.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    run.add_argument("--out", default=None, help="output directory (default: runs/NAME-seedN)")
    run.add_argument("--gui", action="store_true", help="show the mission in sumo-gui")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.set_defaults(func=cmd_run)

    nets = sub.add_parser("networks", help="list the named road networks")
    nets.set_defaults(func=cmd_networks)

    from . import batch, history, report

    for module in (history, batch, report):
        module.add_cli(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ScenarioError, WorldError) as err:
        print(f"rdv-sumo: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # an output directory that cannot be written, a full disk, ...
        print(f"rdv-sumo: error: {err.strerror or err}: {err.filename or ''}; choose another "
              f"--out directory", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rdv-sumo: interrupted; files already written are complete", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
