"""`rdv-sumo calibrate`: how well the risk check's bound covers the car, on fresh seeds or on the
run folders of earlier missions (see `rdv_sumo.batch.calibrate`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rdv_sumo.batch.calibrate import (
    calibration_report,
    collect,
    fit_shape,
    format_report,
    read_runs,
    shape_toml,
)
from rdv_sumo.batch.run import default_workers, run_batch
from rdv_sumo.batch.sweep import parse_sweep
from rdv_sumo.mission.scenario import resolve_scenario_path
from rdv_sumo.outputs import atomic_path, jsonable, write_figure

EVALUATION_SEEDS = "1000:1300"  # never used by a test or a fit
FIT_SEEDS = "200:400"  # --fit-shape's default: a seed stream of its own
FIRST_EVALUATION_SEED = 1000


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


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value  # a bare string


def cmd_calibrate(args: argparse.Namespace) -> int:
    target = Path(args.target)
    if args.seeds is None:
        args.seeds = seed_range(FIT_SEEDS if args.fit_shape else EVALUATION_SEEDS)
    if args.fit_shape and not target.is_dir() and max(args.seeds) >= FIRST_EVALUATION_SEED:
        print(
            f"rdv-sumo calibrate: error: --fit-shape fits on seeds of its own; seeds ≥ "
            f"{FIRST_EVALUATION_SEED} are evaluation seeds, never fitted on (try --seeds {FIT_SEEDS})",
            file=sys.stderr,
        )
        return 2
    if target.is_dir():
        out = Path(args.out) if args.out else target
        runs = target
    else:
        path = resolve_scenario_path(args.target)
        out = Path(args.out) if args.out else Path("runs") / f"calibrate-{path.stem}"
        data = {
            "name": f"calibrate-{path.stem}",
            "base": str(path.resolve()),
            "grid": {"seed": args.seeds},
            "fixed": dict(args.set),
        }
        sweep = parse_sweep(data, Path.cwd(), where="rdv-sumo calibrate")
        stats = run_batch(
            sweep,
            out,
            workers=args.workers or default_workers(),
            progress=not args.no_progress,
            keep_logs=True,
        )
        print(f"{stats.ran} missions run, {stats.skipped} already in {out}", file=sys.stderr)
        runs = out / "runs"
    fc = collect(read_runs(runs))
    report = calibration_report(fc)
    folder = out / "calibration"
    files = [folder / "calibration.json"]
    with atomic_path(files[0]) as tmp:
        tmp.write_text(json.dumps(jsonable(report), indent=2, sort_keys=True) + "\n")
    if args.fit_shape:
        shape = fit_shape(fc)
        files.append(folder / "shape.json")
        with atomic_path(files[-1]) as tmp:
            tmp.write_text(json.dumps(shape.to_dict(), indent=2) + "\n")
        network = next(read_runs(runs))[1].get("network") or "NETWORK"
        print(
            "# the residual shape, for the network's entry in networks/registry.toml:\n"
            + shape_toml(shape, network)
        )
    if not args.no_figures:
        from rdv_sumo.viz.calibration import pit_figure, reliability_figure

        f = fc.table
        write_figure(
            folder / "reliability.png",
            reliability_figure({"deciding-phase plans": f, "at the decision": f[f["at_decision"]]}),
        )
        write_figure(folder / "pit.png", pit_figure(f))
        files += [folder / "reliability.png", folder / "pit.png"]
    print(format_report(report))
    print(f"written    {', '.join(str(p) for p in files)}")
    print(json.dumps(jsonable(report), sort_keys=True, separators=(",", ":")))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register the `calibrate` subcommand."""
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
        help=f"seeds to fly a scenario on (default {EVALUATION_SEEDS}: evaluation "
        f"seeds, never used by a test or a fit; with --fit-shape {FIT_SEEDS})",
    )
    p.add_argument(
        "--fit-shape",
        action="store_true",
        help="also fit the residual shape of the calibrated model on these runs (split "
        "conformal: on seeds below 1000) and print its networks/registry.toml entry",
    )
    p.add_argument(
        "--set",
        type=_override,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a scenario override, e.g. --set predictor.model=paper (repeatable)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="where missions and results go (default: runs/calibrate-NAME, or the folder given)",
    )
    p.add_argument("--workers", type=int, default=None, help="parallel missions (default: CPUs)")
    p.add_argument("--no-figures", action="store_true", help="no reliability and PIT figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_calibrate)
