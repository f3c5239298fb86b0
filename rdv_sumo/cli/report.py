"""`rdv-sumo report`: outcome rates of a batch, per group, with intervals and figures."""

from __future__ import annotations

import argparse
from typing import Any

from rdv_sumo.api import report
from rdv_sumo.batch.report import __doc__ as REPORT_DOC
from rdv_sumo.batch.report import parse_reference


def cmd_report(args: argparse.Namespace) -> int:
    reference: Any = "default"
    if args.reference is not None:
        reference = None if args.reference.lower() == "none" else parse_reference(args.reference)
    made = report(
        args.dir, by=args.by, reference=reference, figures=not args.no_figures, out=args.out
    )
    print(made.text, end="")
    print(f"\nwritten    {', '.join(str(p) for p in made.files)}")
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register the `report` subcommand."""
    p = sub.add_parser(
        "report",
        help="outcome rates of a batch, per group, with plots",
        description=REPORT_DOC.split("\n\n")[0],
    )
    p.add_argument("dir", help="a batch results directory (rdv-sumo batch --out DIR)")
    p.add_argument(
        "--by",
        nargs="+",
        default=None,
        metavar="KEY",
        help="group by these columns (default: the swept parameters but the seed)",
    )
    p.add_argument(
        "--reference",
        default=None,
        metavar="KEY=VALUE",
        help="compare this group with the others (default: planner.kind=risk_aware "
        "when swept; 'none' for no comparison)",
    )
    p.add_argument(
        "--out", default=None, metavar="DIR2", help="where to write (default: DIR/report)"
    )
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.set_defaults(func=cmd_report)
