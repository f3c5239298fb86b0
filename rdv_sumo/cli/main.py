"""The `rdv-sumo` command line: run | fleet | new | scenarios | sweeps | networks | history |
fit | batch | report | calibrate | animate | export.  Each command calls the Python API
(`rdv_sumo.api`) and adds its defaults for where files go and its printed lines."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from rdv_sumo.api import load_mission_scenario, parse_assignment, run, summary_text
from rdv_sumo.cli import batch, calibrate, fit, fleet, history, new, report, viz
from rdv_sumo.errors import UserError
from rdv_sumo.mission.scenario import DEFAULT_SCENARIO, MAX_SEED, scenario_description, with_gui
from rdv_sumo.shipped import shipped_scenarios, shipped_sweeps
from rdv_sumo.worlds.sumo import demand_cache


def set_arg(text: str) -> tuple[str, object]:
    """`--set KEY=VALUE` (`rdv_sumo.api.parse_assignment`) as an argparse type."""
    try:
        return parse_assignment(text)
    except UserError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_set_option(p: argparse.ArgumentParser) -> None:
    """The scenario overrides of a command: `--set KEY=VALUE`, repeatable."""
    p.add_argument(
        "--set",
        type=set_arg,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a scenario key, e.g. --set planner.kind=robust (repeatable; the value "
        "is read as JSON, else as a string)",
    )


def cmd_run(args: argparse.Namespace) -> int:
    scenario = load_mission_scenario(args.scenario, **dict(args.set))
    scenario = with_gui(scenario, args.gui, args.delay)
    seed = scenario.seed if args.seed is None else args.seed
    out = Path(args.out) if args.out else Path("runs") / f"{scenario.name}-seed{seed}"
    result = run(scenario, seed=seed, gui=args.gui, progress=not args.no_progress)
    written = result.save(out, figures=not args.no_figures)
    print(summary_text(result.summary))
    if result.outcome == "error":
        print(f"rdv-sumo: error: {result.summary['reason']}", file=sys.stderr)
    print(f"results    {out}/: {', '.join(written)}")
    return 2 if result.outcome == "error" else 0


def _listing(items: dict[str, Path]) -> None:
    """One line per shipped file: its name, its `description` line and where it is."""
    width = max((len(n) for n in items), default=0) + 2
    for name, path in items.items():
        print(f"{name:{width}s}{scenario_description(path)}  ({path})")


def cmd_scenarios(args: argparse.Namespace) -> int:
    _listing(shipped_scenarios())
    return 0


def cmd_sweeps(args: argparse.Namespace) -> int:
    _listing(shipped_sweeps())  # a sweep file has a `description` line too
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
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_set_option(run)
    run.set_defaults(func=cmd_run)

    scen = sub.add_parser("scenarios", help="list the scenarios shipped with rdv-sumo (and where)")
    scen.set_defaults(func=cmd_scenarios)

    sweeps = sub.add_parser("sweeps", help="list the example sweeps shipped with rdv-sumo")
    sweeps.set_defaults(func=cmd_sweeps)

    nets = sub.add_parser("networks", help="list the named road networks")
    nets.set_defaults(func=cmd_networks)

    for module in (history, batch, report, viz):
        module.add_cli(sub)
    calibrate.add_cli(sub, add_set_option)
    fit.add_cli(sub, add_set_option)
    fleet.add_cli(sub, seed_arg, add_set_option)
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
