"""`rdv-sumo calibrate`: how well the risk check's bound covers the car, on fresh seeds or on the
run folders of earlier missions (see `rdv_sumo.batch.calibrate`)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

from rdv_sumo.api import EVALUATION_SEEDS, FIT_SEEDS, calibrate
from rdv_sumo.mission.scenario import resolve_scenario_path
from rdv_sumo.outputs import jsonable


def seed_range(text: str) -> list[int]:
    """'A:B' (A ≤ seed < B) or 'A,B,C'."""
    try:
        if ":" in text:
            a, b = (int(x) for x in text.split(":", 1))
            seeds = list(range(a, b))
        else:
            seeds = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds takes A:B or A,B,C, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"--seeds must name seeds ≥ 0, got {text!r}")
    return seeds


def _range(seeds: range) -> str:
    return f"{seeds.start}:{seeds.stop}"


def cmd_calibrate(args: argparse.Namespace) -> int:
    target = Path(args.target)
    if target.is_dir():
        out = Path(args.out) if args.out else target
    else:
        stem = resolve_scenario_path(args.target).stem
        out = Path(args.out) if args.out else Path("runs") / f"calibrate-{stem}"
    result = calibrate(
        args.target,
        seeds=args.seeds,
        out=out,
        workers=args.workers,
        fit_shape=args.fit_shape,
        figures=not args.no_figures,
        progress=not args.no_progress,
        route_changed=args.route_changed,
        **dict(args.set),
    )
    if result.shape is not None:
        print(
            "# the residual shape, for the network's entry in networks/registry.toml:\n"
            + result.shape_toml()
        )
    print(result.text)
    # the scores as one line of JSON, for scripts; then what was written, and where
    print(json.dumps(jsonable(result.report), sort_keys=True, separators=(",", ":")))
    print(f"written    {', '.join(str(p) for p in result.files)}")
    return 0


def add_cli(
    sub: argparse._SubParsersAction, add_set_option: Callable[[argparse.ArgumentParser], None]
) -> None:
    """Register the `calibrate` subcommand (`add_set_option`: its `--set KEY=VALUE`)."""
    p = sub.add_parser(
        "calibrate",
        help="coverage, PIT and CRPS of the predicted car position",
        description=__doc__,
    )
    p.add_argument(
        "target",
        help="a scenario (file or shipped name) to fly on --seeds, or a "
        "folder of run folders (rdv-sumo run --out, batch --keep-logs DIR)",
    )
    p.add_argument(
        "--seeds",
        type=seed_range,
        default=None,
        help=f"seeds to fly a scenario on (default {_range(EVALUATION_SEEDS)}: evaluation "
        f"seeds, never used by a test or a fit; with --fit-shape {_range(FIT_SEEDS)})",
    )
    p.add_argument(
        "--fit-shape",
        action="store_true",
        help="also fit the residual shape of the calibrated model on these runs (split "
        "conformal: on seeds below 1000) and print its networks/registry.toml entry",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="where missions and results go (default: runs/calibrate-NAME, or the folder given)",
    )
    p.add_argument(
        "--route-changed",
        action="store_true",
        help="score only the missions whose car changed route before they decided",
    )
    p.add_argument("--workers", type=int, default=None, help="parallel missions (default: CPUs)")
    p.add_argument("--no-figures", action="store_true", help="no reliability and PIT figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_set_option(p)
    p.set_defaults(func=cmd_calibrate)
