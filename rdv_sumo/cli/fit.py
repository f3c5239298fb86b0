"""`rdv-sumo fit SCENARIO`: fit everything the calibrated model reads for a scenario's network
and traffic (the history, the process spread, the residual shapes) and write one calibration
file, then fly it once on evaluation seeds (see `rdv_sumo.batch.fit`)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

from rdv_sumo.api import fit
from rdv_sumo.batch.fit import FitSettings
from rdv_sumo.cli.calibrate import seed_range
from rdv_sumo.outputs import jsonable

_DEFAULTS = FitSettings()


def _range(flag: str) -> Callable[[str], range]:
    def parse(text: str) -> range:
        seeds = seed_range(text)
        if ":" not in text:
            raise argparse.ArgumentTypeError(f"{flag} takes a range A:B, got {text!r}")
        return range(seeds[0], seeds[-1] + 1)

    return parse


def cmd_fit(args: argparse.Namespace) -> int:
    result = fit(
        args.scenario,
        out=Path(args.out) if args.out else None,
        work=Path(args.work) if args.work else None,
        routes=args.routes,
        runs=args.runs,
        fit_seeds=args.fit_seeds,
        rounds=args.rounds,
        eval_seeds=args.eval_seeds,
        workers=args.workers,
        progress=not args.no_progress,
        **dict(args.set),
    )
    for line in evaluation_lines(result.report):
        print(line)
    print(f"file       {result.file}")
    # the report as one line of JSON, for scripts (wall time of the fit and of each stage)
    print(json.dumps(jsonable(result.report), sort_keys=True, separators=(",", ":")))
    return 0


def evaluation_lines(report: dict) -> list[str]:
    """The evaluation as `rdv-sumo fit` prints it: coverage at the decision with its Wilson
    interval, the widths and the CRPS, then the stages' wall times."""
    ev = report["evaluation"]
    outcomes = ", ".join(f"{k} {v}" for k, v in ev.get("outcomes", {}).items())
    lines = [f"evaluation seeds {report['evaluation_seeds']}, {ev['runs']} missions: {outcomes}"]
    dec = ev.get("at_decision") or {}
    if dec:
        c = dec["coverage_95"]
        lines.append(
            f"decision   95 % coverage {c['coverage']:.3f} [{c['wilson_lo']:.3f}, "
            f"{c['wilson_hi']:.3f}] of {c['n']}, "
            f"width {dec['width_95_m']:.1f} m, CRPS {dec['crps_m']:.2f} m"
        )
    if not dec:
        lines.append("decision   no plan at a decision could be scored (see the outcomes)")
    a = ev.get("all_plans") or {}
    if a:
        lines.append(
            f"all plans  95 % coverage {a['coverage_95']:.3f} of {a['forecasts']}, width "
            f"{a['width_95_m']:.1f} m, CRPS {a['crps_m']:.2f} m"
        )
    stages = ", ".join(f"{k} {v:.0f} s" for k, v in report["stages"].items())
    lines.append(f"time       {report['wall_s']:.0f} s ({stages})")
    return lines


def add_cli(
    sub: argparse._SubParsersAction, add_set_option: Callable[[argparse.ArgumentParser], None]
) -> None:
    """Register the `fit` subcommand (`add_set_option`: its `--set KEY=VALUE`)."""
    p = sub.add_parser(
        "fit",
        help="make a network and its traffic ready for the calibrated model",
        description=__doc__,
    )
    p.add_argument("scenario", help="a SUMO scenario (file or shipped name)")
    p.add_argument(
        "--out",
        default=None,
        help="the calibration file (default: the scenario's [regression] calibration, else "
        "the user cache, where its missions find it)",
    )
    p.add_argument(
        "--work",
        default=None,
        help="where the stages and their missions are kept (default: the user cache's fits/); "
        "a fit run again goes on from there",
    )
    d = _DEFAULTS
    for flag, default, what in (
        ("--routes", d.routes, "random routes for the spread's probes"),
        ("--runs", d.runs_per_route, "SUMO runs per route"),
        ("--rounds", d.rounds, "fly-and-refit rounds at most"),
    ):
        p.add_argument(flag, type=int, default=default, help=f"{what} (default {default})")
    for flag, default, what in (
        (
            "--fit-seeds",
            d.fit_seeds,
            "the first round's fitting seeds, all below 1000; later rounds fly the next blocks",
        ),
        ("--eval-seeds", d.eval_seeds, "evaluation seeds, ≥ 1000"),
    ):
        p.add_argument(
            flag,
            type=_range(flag),
            default=default,
            metavar="A:B",
            help=f"{what} (default {default.start}:{default.stop})",
        )
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: CPUs)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_set_option(p)
    p.set_defaults(func=cmd_fit)
