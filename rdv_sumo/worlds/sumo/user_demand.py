"""Demand a SUMO user already has: route files and a `.sumocfg`, read and checked before SUMO runs.

Three jobs, all plain XML (ElementTree, no SUMO import):

* `read_sumocfg`: the network, route and additional files a `.sumocfg` names (resolved against
  the `.sumocfg`'s folder, each checked to exist) and its begin, end and step length;
* `check_route_file`: a route file refers only to edges and junctions of the network (so a route
  file of another network is refused before SUMO starts, naming the first unknown edge) and uses
  none of the ids this package gives its own vehicles, routes and types;
* `shift_route_file`: a copy of a route file with every time moved `offset_s` earlier, so that
  simulation time 0 is the route file's time `offset_s` (vehicles that would depart before it
  are left out; flows are cut).

Times in these files may be seconds or SUMO's "[D:]HH:MM:SS"; values that are not times
("triggered", "now", "begin") are kept as they are.
"""

from __future__ import annotations

import gzip
import math
import pathlib
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO

from rdv_sumo.worlds.base import WorldError

RESERVED_PREFIX = "rdv_"  # this package's vehicles, routes and vTypes (rdv_target, rdv_probe_…)
FLEET_PREFIX = "ride_"  # the fleet's ride-share cars
_RANDOM_TRIPS_ID = re.compile(r"bg\d+_")  # randomTrips' vehicles (demand.generate_background)
_VEHICLE_TAGS = {"vehicle", "trip", "flow", "person", "personFlow", "container", "containerFlow"}
_ID_TAGS = _VEHICLE_TAGS | {"route", "vType", "vTypeDistribution", "routeDistribution"}
_EDGE_LIST_ATTRS = ("edges", "via")  # space-separated edge ids
_EDGE_ATTRS = ("from", "to", "edge")
_JUNCTION_ATTRS = ("fromJunction", "toJunction", "viaJunctions")
_DEPART_TAGS = {"vehicle", "trip", "person", "container"}
_FLOW_TAGS = {"flow", "personFlow", "containerFlow"}
_ROOTS = {"routes", "additional"}


@dataclass(frozen=True)
class SumoCfg:
    """What a `.sumocfg` names: absolute paths of its files, and its times (s) when it sets them."""

    path: pathlib.Path
    net_file: pathlib.Path | None
    route_files: tuple[pathlib.Path, ...]
    additional_files: tuple[pathlib.Path, ...]
    begin_s: float | None
    end_s: float | None
    step_length_s: float | None


def parse_time_s(text: str) -> float | None:
    """SUMO time text as seconds ("12.5", "01:00:00", "1:02:00:00"); None when it is no time."""
    text = text.strip()
    try:
        value = float(text)
    except ValueError:
        parts = text.split(":")
        if not 3 <= len(parts) <= 4:
            return None
        try:
            numbers = [float(p) for p in parts]
        except ValueError:
            return None
        value = 0.0
        for number, unit_s in zip(reversed(numbers), (1.0, 60.0, 3600.0, 86400.0)):
            value += number * unit_s
    return value if math.isfinite(value) else None


def _open(path: pathlib.Path) -> IO[bytes]:
    return gzip.open(path, "rb") if path.name.endswith(".gz") else open(path, "rb")


def _parse_error(path: pathlib.Path, what: str, err: Exception) -> WorldError:
    return WorldError(f"{what} {path} is not valid XML ({err}); fix the file or give another")


# --- the .sumocfg ----------------------------------------------------------------------------


def read_sumocfg(path: pathlib.Path) -> SumoCfg:
    """The files and times a `.sumocfg` names; a file it names that does not exist is an error
    naming the `.sumocfg` and the missing path."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise WorldError(f"SUMO configuration {path} does not exist; check [sumo] config")
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as err:
        raise _parse_error(path, "SUMO configuration", err) from None

    def value(name: str) -> str | None:
        for el in root.iter(name):
            if el.get("value") is not None:
                return el.get("value")
        return None

    def files(name: str) -> tuple[pathlib.Path, ...]:
        text = value(name) or ""
        out = []
        # SUMO separates file lists by commas (spaces are taken too)
        for item in filter(None, re.split(r"[,\s]+", text)):
            p = pathlib.Path(item).expanduser()
            p = p if p.is_absolute() else path.parent / p
            if not p.is_file():
                raise WorldError(
                    f"SUMO configuration {path} names {name} {item!r}, which does not exist "
                    f"(looked for {p}); restore the file or remove it from the configuration"
                )
            out.append(p.resolve())
        return tuple(out)

    def time(name: str) -> float | None:
        text = value(name)
        if text is None:
            return None
        seconds = parse_time_s(text)
        if seconds is None:
            raise WorldError(f"SUMO configuration {path}: {name} {text!r} is not a time in s")
        return seconds

    nets = files("net-file")
    return SumoCfg(
        path=path.resolve(),
        net_file=nets[0] if nets else None,
        route_files=files("route-files"),
        additional_files=files("additional-files"),
        begin_s=time("begin"),
        end_s=time("end"),
        step_length_s=time("step-length"),
    )


def sumocfg_mismatches(
    cfg: SumoCfg, *, step_s: float, begin_s: float, warmup_s: float
) -> list[str]:
    """Where the `.sumocfg`'s times differ from the scenario's (the scenario's win), one
    message each naming both values."""
    name = cfg.path.name
    out = []
    if cfg.step_length_s is not None and not math.isclose(cfg.step_length_s, step_s):
        out.append(
            f"{name} sets step-length = {cfg.step_length_s:g} s; the scenario's "
            f"[mission] time_step_s = {step_s:g} s is used"
        )
    if cfg.begin_s is not None and not math.isclose(cfg.begin_s, begin_s):
        out.append(
            f"{name} sets begin = {cfg.begin_s:g} s; the scenario's [sumo.demand] "
            f"begin_offset_s = {begin_s:g} s is used (set begin_offset_s = {cfg.begin_s:g} to "
            "start where the configuration does)"
        )
    if cfg.end_s is not None and cfg.end_s < begin_s + warmup_s:
        out.append(
            f"{name} sets end = {cfg.end_s:g} s, before the scenario's target car departs "
            f"(begin_offset_s + warmup_s = {begin_s + warmup_s:g} s); SUMO runs on for as long "
            "as the mission needs, with no more demand from the configuration's files"
        )
    return out


# --- route files ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RouteRefs:
    """What a route file refers to: edge and junction ids, and the ids it defines."""

    root: str
    edges: tuple[str, ...]  # in file order, each once
    junctions: tuple[str, ...]
    ids: tuple[tuple[str, str], ...]  # (tag, id)


def route_refs(path: pathlib.Path) -> RouteRefs:
    """Read a route file (or an additional file with routes) once, streaming."""
    edges: dict[str, None] = {}
    junctions: dict[str, None] = {}
    ids: list[tuple[str, str]] = []
    root = ""
    try:
        with _open(path) as fh:
            for event, el in ET.iterparse(fh, events=("start", "end")):
                if event == "end":  # read: let go of it (a day of traffic is large)
                    el.clear()
                    continue
                tag = el.tag
                if not root:
                    root = tag
                    continue
                for attr in _EDGE_LIST_ATTRS:
                    for e in (el.get(attr) or "").split():
                        edges.setdefault(e)
                for attr in _EDGE_ATTRS:
                    if el.get(attr):
                        edges.setdefault(el.get(attr))  # type: ignore[arg-type]
                if tag == "stop" and el.get("lane"):
                    edges.setdefault(el.get("lane").rsplit("_", 1)[0])  # type: ignore[union-attr]
                for attr in _JUNCTION_ATTRS:
                    for j in (el.get(attr) or "").split():
                        junctions.setdefault(j)
                if tag in _ID_TAGS and el.get("id") is not None:
                    ids.append((tag, el.get("id")))  # type: ignore[arg-type]
    except (ET.ParseError, OSError, EOFError) as err:
        raise _parse_error(path, "route file", err) from None
    return RouteRefs(root, tuple(edges), tuple(junctions), tuple(ids))


def check_route_file(
    path: pathlib.Path,
    refs: RouteRefs,
    *,
    has_edge: Callable[[str], bool],
    has_junction: Callable[[str], bool],
    network_name: str,
    random_trips: bool,
) -> None:
    """Raise WorldError when the file is no route file, refers to an edge or junction that
    `network_name` does not have, or uses an id this package reserves (`random_trips`: the
    randomTrips vehicles' `bgN_` ids are in use too)."""
    if refs.root not in _ROOTS:
        raise WorldError(
            f"route file {path} is not a SUMO route file (its root element is <{refs.root}>, "
            "expected <routes>); give .rou.xml files in [sumo.demand] route_files"
        )
    unknown = [e for e in refs.edges if not has_edge(e)]
    if unknown:
        raise WorldError(
            f"route file {path} does not match network {network_name}: edge {unknown[0]!r} "
            f"is not in the network ({len(unknown)} unknown edge"
            f"{'s' if len(unknown) > 1 else ''}); give route files made for {network_name}, "
            "or the network they were made for"
        )
    unknown = [j for j in refs.junctions if not has_junction(j)]
    if unknown:
        raise WorldError(
            f"route file {path} does not match network {network_name}: junction "
            f"{unknown[0]!r} is not in the network; give route files made for {network_name}"
        )
    for tag, id_ in refs.ids:
        taken = id_.startswith(RESERVED_PREFIX) or (
            tag in _VEHICLE_TAGS
            and (id_.startswith(FLEET_PREFIX) or (random_trips and _RANDOM_TRIPS_ID.match(id_)))
        )
        if taken:
            raise WorldError(
                f"route file {path}: <{tag} id={id_!r}> uses an id prefix this package gives "
                f"its own cars, routes and types ({RESERVED_PREFIX}…, {FLEET_PREFIX}…"
                f"{', bgN_…' if random_trips else ''}); rename it in the file"
            )


def shift_route_file(src: pathlib.Path, dst: pathlib.Path, offset_s: float) -> int:
    """Write `src` to `dst` with every time `offset_s` earlier; returns the vehicles, persons
    and flows kept.  Those departing (flows: ending) before `offset_s` are left out, a flow that
    began before it begins at 0."""
    try:
        with _open(src) as fh:
            tree = ET.parse(fh)
    except (ET.ParseError, OSError, EOFError) as err:
        raise _parse_error(src, "route file", err) from None
    root = tree.getroot()
    kept = 0
    for el in list(root):
        if el.tag in _DEPART_TAGS:
            depart = parse_time_s(el.get("depart", ""))
            if depart is not None:
                if depart < offset_s:
                    root.remove(el)
                    continue
                el.set("depart", f"{depart - offset_s:g}")
            kept += 1
        elif el.tag in _FLOW_TAGS:
            begin = parse_time_s(el.get("begin", "0"))
            end = parse_time_s(el.get("end", "")) if el.get("end") else None
            if end is not None and end <= offset_s:
                root.remove(el)
                continue
            if begin is not None:  # "triggered" and the like stay as they are
                el.set("begin", f"{max(0.0, begin - offset_s):g}")
            if end is not None:
                el.set("end", f"{end - offset_s:g}")
            kept += 1
        for stop in el.iter("stop"):  # absolute times of a stop move with its vehicle
            for attr in ("until", "arrival", "started", "ended"):
                t = parse_time_s(stop.get(attr, ""))
                if t is not None:
                    stop.set(attr, f"{t - offset_s:g}")
    tree.write(dst, encoding="UTF-8", xml_declaration=True)
    return kept
