"""Background traffic: the driver population (a vType distribution), random trips, and the
user's own route files.

Drivers are drawn with numpy from the configured ranges and written to an additional file; the
background demand of each period is made by SUMO's randomTrips.py (run as a subprocess with the
current interpreter, seeded) and routed and validated by duarouter, which also picks each
vehicle's driver from the distribution.  Every draw is seeded, so a seed fixes the traffic.
The user's route files (`DemandConfig.route_files`) are checked against the network before
SUMO starts and loaded as they are (moved in time by `begin_offset_s`); their vehicles keep
their own vTypes.
"""

from __future__ import annotations

import pathlib
import shutil
import sys
from dataclasses import dataclass
from functools import lru_cache
from xml.sax.saxutils import quoteattr

import numpy as np

from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo import demand_cache
from rdv_sumo.worlds.sumo.config import (
    DemandConfig,
    DriverConfig,
    SumoWorldConfig,
    TargetConfig,
)
from rdv_sumo.worlds.sumo.install import run_sumo_tool, sumo_home, sumo_version
from rdv_sumo.worlds.sumo.net import SumoNetwork
from rdv_sumo.worlds.sumo.user_demand import (
    RouteRefs,
    check_route_file,
    route_refs,
    shift_route_file,
)

BACKGROUND_DISTRIBUTION = "rdv_bg"
TARGET_TYPE = "rdv_target"


@dataclass(frozen=True)
class Driver:
    """One vehicle type: the driver's speed factor (× speed limit), imperfection and headway (s)."""

    type_id: str
    speed_factor: float
    sigma: float
    tau_s: float

    def to_xml(self, drivers: DriverConfig, extra: str = "") -> str:
        # speedDev=0: the heterogeneity comes from the distribution, so each type is one driver.
        return (
            f'<vType id={quoteattr(self.type_id)} vClass="passenger" '
            f'carFollowModel="{drivers.car_following_model}" '
            f'speedFactor="{self.speed_factor:.4f}" speedDev="0" '
            f'sigma="{self.sigma:.4f}" tau="{self.tau_s:.4f}" '
            f'accel="{drivers.accel_mps2:g}" decel="{drivers.decel_mps2:g}"{extra}/>'
        )


def draw_drivers(cfg: DriverConfig, rng: np.random.Generator) -> tuple[Driver, ...]:
    """`cfg.count` drivers: speed factor ~ clipped normal, sigma and tau ~ uniform."""
    factors = np.clip(
        cfg.speed_factor_mean + cfg.speed_factor_std * rng.standard_normal(cfg.count),
        cfg.speed_factor_min,
        cfg.speed_factor_max,
    )
    sigmas = rng.uniform(cfg.sigma_min, cfg.sigma_max, cfg.count)
    taus = rng.uniform(cfg.tau_min_s, cfg.tau_max_s, cfg.count)
    return tuple(
        Driver(f"rdv_driver_{i}", float(f), float(s), float(t))
        for i, (f, s, t) in enumerate(zip(factors, sigmas, taus))
    )


def draw_target_driver(
    drivers: tuple[Driver, ...], target: TargetConfig, rng: np.random.Generator
) -> Driver:
    """One of the population's drivers, chosen by `rng`, with the target's fixed values applied."""
    base = drivers[int(rng.integers(len(drivers)))]
    return Driver(
        TARGET_TYPE,
        base.speed_factor if target.speed_factor is None else target.speed_factor,
        base.sigma if target.sigma is None else target.sigma,
        base.tau_s if target.tau_s is None else target.tau_s,
    )


def write_driver_files(
    work_dir: pathlib.Path, cfg: DriverConfig, drivers: tuple[Driver, ...], target: Driver
) -> tuple[pathlib.Path, pathlib.Path]:
    """The background distribution and the target type as two SUMO additional files."""
    population = work_dir / "drivers.add.xml"
    lines = ["<additional>", f'    <vTypeDistribution id="{BACKGROUND_DISTRIBUTION}">']
    equal = ' probability="1"'  # every driver type equally likely
    lines += ["        " + d.to_xml(cfg, equal) for d in drivers]
    lines += ["    </vTypeDistribution>", "</additional>", ""]
    population.write_text("\n".join(lines), encoding="utf-8")
    target_file = work_dir / "target.add.xml"
    target_file.write_text(
        "<additional>\n    " + target.to_xml(cfg, ' color="255,0,0"') + "\n</additional>\n",
        encoding="utf-8",
    )
    return population, target_file


def period_seed(seed: int, period: int) -> int:
    """randomTrips seed of one demand period, derived from the world seed."""
    return int(np.random.SeedSequence([seed, 0x5EED, period]).generate_state(1)[0] % 2**31)


def generate_background(
    net_path: pathlib.Path,
    demand: DemandConfig,
    population_file: pathlib.Path,
    work_dir: pathlib.Path,
    seed: int,
) -> list[pathlib.Path]:
    """One validated route file per demand period (periods with no vehicles are skipped)."""
    script = sumo_home() / "tools" / "randomTrips.py"
    route_files = []
    # With the user's route files SUMO scales all the demand (--scale), these trips too.
    factor = 1.0 if demand.route_files else demand.scale
    for i, (begin, end, rate) in enumerate(demand.periods):
        rate = rate * factor
        if rate * (end - begin) / 3600.0 < 0.5:  # fewer than half a vehicle: nothing to make
            continue
        routes = work_dir / f"background_{i}.rou.xml"
        trips = work_dir / f"background_{i}.trips.xml"
        vtypes = work_dir / f"background_{i}.vtypes.xml"
        args = [
            sys.executable,
            str(script),
            "--net-file",
            str(net_path),
            "--output-trip-file",
            str(trips),
            "--route-file",
            str(routes),
            # vTypes go to a side file: the routes then only reference the drivers of
            # drivers.add.xml, and several route files can be loaded together.
            "--vtype-output",
            str(vtypes),
            "--additional-files",
            str(population_file),
            "--begin",
            f"{begin:g}",
            "--end",
            f"{end:g}",
            "--insertion-rate",
            f"{rate:g}",
            "--seed",
            str(period_seed(seed, i)),
            "--prefix",
            f"bg{i}_",
            "--trip-attributes",
            f'type="{BACKGROUND_DISTRIBUTION}" departLane="best" departSpeed="max"',
            "--edge-permission",
            "passenger",
            "--fringe-factor",
            f"{demand.fringe_factor:g}",
            "--min-distance",
            f"{demand.min_trip_distance_m:g}",
            "--validate",
            "--remove-loops",
            "--threads",
            "1",
        ]
        if demand.random_depart:
            args.append("--random-depart")
        # cwd: randomTrips and duarouter write side files next to where they run.
        # Cached on disk (demand_cache): same arguments and input bytes, same files.
        demand_cache.run_cached(
            args,
            lambda args=args, i=i: run_sumo_tool(
                args, what=f"randomTrips.py for demand period {i}", cwd=work_dir
            ),
            inputs=[script, net_path, population_file],
            outputs=[trips, routes, vtypes],
            version=sumo_version(),
            tokens={sys.executable: "python{}.{}".format(*sys.version_info[:2])},
        )
        if routes.is_file():
            route_files.append(routes)
    return route_files


# --- the user's route files ----------------------------------------------------------------


@lru_cache(maxsize=64)
def _refs(path: str, digest: str) -> RouteRefs:
    """A route file's references, read once per content (`digest`: the SHA-256 of its bytes,
    so an edited file is read again, never served stale)."""
    return route_refs(pathlib.Path(path))


def check_user_files(network: SumoNetwork, config: SumoWorldConfig) -> None:
    """Raise WorldError unless every additional file exists and every route file exists and
    matches `network` (see `user_demand.check_route_file`)."""
    for name in config.additional_files:
        if not pathlib.Path(name).is_file():
            raise WorldError(
                f"additional file {name} does not exist; check [sumo] additional_files "
                "(or the additional-files of [sumo] config)"
            )
    demand, net = config.demand, network.net
    for name in demand.route_files:
        path = pathlib.Path(name)
        if not path.is_file():
            raise WorldError(
                f"route file {path} does not exist; check [sumo.demand] route_files "
                "(relative paths start at the scenario file)"
            )
        try:
            digest = demand_cache.file_digest(path)
        except OSError as err:
            raise WorldError(f"route file {path} cannot be read ({err.strerror})") from None
        check_route_file(
            path,
            _refs(str(path.resolve()), digest),
            has_edge=net.hasEdge,
            has_junction=net.hasNode,
            network_name=network.path.name,
            random_trips=bool(demand.periods),
        )


_SHIFT_VERSION = "shift-1"  # the cache's version of shift_route_file's output: bump on change


def user_route_files(demand: DemandConfig, work_dir: pathlib.Path) -> list[pathlib.Path]:
    """The route files SUMO loads: the user's own, or with `begin_offset_s` their copies moved
    in time (written to `work_dir`; through the demand cache, keyed on each file's bytes and
    the offset, since a day of traffic takes a while to rewrite)."""
    files = [pathlib.Path(f) for f in demand.route_files]
    if demand.begin_offset_s <= 0:
        return files
    offset = demand.begin_offset_s
    shifted = []
    for i, src in enumerate(files):
        dst = work_dir / f"user_{i}_{src.name.removesuffix('.gz')}"
        demand_cache.run_cached(
            ["shift_route_file", str(src), f"{offset!r}", str(dst)],
            lambda src=src, dst=dst: shift_route_file(src, dst, offset),
            inputs=[src],
            outputs=[dst],
            version=_SHIFT_VERSION,
        )
        shifted.append(dst)
    return shifted


def user_additional_files(names: tuple[str, ...], work_dir: pathlib.Path) -> list[pathlib.Path]:
    """The user's additional files as SUMO loads them: linked into `work_dir` (copied where
    links are not allowed), because SUMO writes the outputs they name (detectors, edgeData)
    relative to the file: into the run's own folder then, not beside the user's file, where
    parallel runs would overwrite each other."""
    out = []
    for i, name in enumerate(names):
        src = pathlib.Path(name)
        dst = work_dir / f"user_{i}_{src.name}"
        try:
            dst.symlink_to(src.resolve())
        except OSError:
            shutil.copyfile(src, dst)
        out.append(dst)
    return out
