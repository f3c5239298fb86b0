"""`rdv-sumo new FILE.toml --network NET|NAME`: a complete scenario for a road network."""

from __future__ import annotations

import argparse
import pathlib
from collections.abc import Callable

import numpy as np

from rdv_sumo.errors import UserError

# Random streams of `new`, derived from its --seed.
_STREAM_ROUTE, _STREAM_DEPOT = 1, 2


def _pair(flag: str, names: str) -> Callable[[str], tuple[str, str]]:
    def parse(text: str) -> tuple[str, str]:
        parts = [p.strip() for p in text.split(",")]
        if len(parts) != 2 or not all(parts):
            raise argparse.ArgumentTypeError(f"{flag} must be {names}, got {text!r}")
        return parts[0], parts[1]

    return parse


def _numbers(flag: str, names: str) -> Callable[[str], tuple[float, float]]:
    pair = _pair(flag, names)

    def parse(text: str) -> tuple[float, float]:
        a, b = pair(text)
        try:
            return float(a), float(b)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{flag} must be {names} (two numbers), got {text!r}"
            ) from None

    return parse


def add_cli(sub: argparse._SubParsersAction, seed_arg: Callable[[str], int]) -> None:
    p = sub.add_parser(
        "new",
        help="write a complete scenario for a road network",
        description="Write a complete, commented scenario file for a SUMO network (a registry "
        "NAME, see `rdv-sumo networks`, or a .net.xml path) or a .sumocfg: the target car's "
        "route (drawn by --seed when not given: 1.5-3 km of roads for cars) and the UAS depot "
        "(300-500 m beside the route's first third when not given).  Then `rdv-sumo run "
        "FILE.toml` flies it.",
    )
    p.add_argument("file", help="the scenario file to write (FILE.toml)")
    p.add_argument("--network", metavar="NET|NAME", help="network NAME or path to a .net.xml(.gz)")
    p.add_argument(
        "--sumocfg",
        metavar="FILE",
        help="a SUMO configuration (.sumocfg): its network, route and additional files "
        "become the scenario's (then --network is not needed)",
    )
    p.add_argument(
        "--route",
        type=_pair("--route", "FROM_EDGE,TO_EDGE"),
        metavar="FROM_EDGE,TO_EDGE",
        help="the target car's origin and destination edges (default: drawn by --seed)",
    )
    depot = p.add_mutually_exclusive_group()
    depot.add_argument(
        "--depot",
        type=_numbers("--depot", "LON,LAT"),
        metavar="LON,LAT",
        help="the UAS depot as longitude,latitude (geo-referenced networks)",
    )
    depot.add_argument(
        "--depot-xy",
        type=_numbers("--depot-xy", "X,Y"),
        metavar="X,Y",
        help="the UAS depot in network metres",
    )
    p.add_argument("--seed", type=seed_arg, default=0, help="seed of the draws (default 0)")
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    p.set_defaults(func=cmd_new)


def cmd_new(args: argparse.Namespace) -> int:
    # SUMO is loaded only for this command.
    from rdv_sumo.mission.scenario import load_scenario
    from rdv_sumo.worlds.sumo import scenario_new as sn
    from rdv_sumo.worlds.sumo.net import load_network
    from rdv_sumo.worlds.sumo.networks import list_networks, network_spread, resolve_network
    from rdv_sumo.worlds.sumo.user_demand import read_sumocfg

    out = pathlib.Path(args.file)
    if out.suffix != ".toml":
        raise UserError(f"the scenario file must end in .toml, got {out}")
    if out.exists() and not args.force:
        raise UserError(f"{out} exists; choose another file or add --force to overwrite it")
    folder = out.resolve().parent

    network_arg: str | None = args.network
    config_text: str | None = None
    begin_offset_s = 0.0
    if args.sumocfg:
        cfg = read_sumocfg(pathlib.Path(args.sumocfg))
        config_text = sn.relative_to(cfg.path, folder)
        begin_offset_s = cfg.begin_s or 0.0
        if cfg.net_file is not None:
            if network_arg is not None and resolve_network(network_arg) != cfg.net_file:
                raise UserError(
                    f"--network {network_arg} is not the network of --sumocfg {args.sumocfg} "
                    f"({cfg.net_file}); leave --network out"
                )
            net_path, network_arg = cfg.net_file, None
        elif network_arg is None:
            raise UserError(f"{cfg.path} names no net-file; give --network NET|NAME")
        else:
            net_path = resolve_network(network_arg)
    elif network_arg is None:
        raise UserError("give --network NET|NAME (or --sumocfg FILE.sumocfg)")
    else:
        net_path = resolve_network(network_arg)
    named = network_arg is not None and network_arg in list_networks()
    network_text = None
    if network_arg is not None:
        network_text = network_arg if named else str(net_path)
    network = load_network(net_path)

    if args.route:
        route = sn.given_route(network, *args.route)
    else:
        route = sn.draw_route(network, np.random.default_rng([args.seed, _STREAM_ROUTE]))
    if args.depot or args.depot_xy:
        depot = sn.given_depot(network, lonlat=args.depot, xy_m=args.depot_xy)
    else:
        depot = sn.draw_depot(network, route, np.random.default_rng([args.seed, _STREAM_DEPOT]))
    scenario = sn.NewScenario(
        name=out.name.removesuffix(".toml"),
        seed=args.seed,
        network=network_text,
        config=config_text,
        network_label=network_arg if named else net_path.name,
        route=route,
        route_note=sn.route_note(route, drawn=not args.route, seed=args.seed),
        depot_xy_m=depot,
        depot_note=sn.depot_note(network, route, depot),
        calibrated=named and network_spread(str(network_arg)) is not None,
        begin_offset_s=begin_offset_s,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(sn.scenario_text(scenario), encoding="utf-8")
    load_scenario(out)  # what was written must load (a failure here is a bug, not the user's)
    print(f"wrote {out}: route {scenario.route_note}")
    print(f"UAS depot ({depot[0]:.0f}, {depot[1]:.0f}) m, {scenario.depot_note}")
    if not scenario.calibrated:
        print(f"make its traffic's calibration once with `rdv-sumo fit {out}`")
    print(f"run it with `rdv-sumo run {out}`")
    return 0
