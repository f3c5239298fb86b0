"""`rdv-sumo export RUN_DIR --geojson`: the car's and the UAS's tracks for map tools.

A GeoJSON FeatureCollection (RFC 7946, WGS84 lon/lat):

- two LineStrings, the car's track (while on its route) and the UAS's, with coordinates
  ``[lon, lat, 0, unix_time]``: the "trips" form kepler.gl's and deck.gl's trip layers read;
  unix_time = start time + SUMO simulation time (the log's world_time_s), in seconds;
- Points (``[lon, lat, 0]``) for the depot, the four waypoints planned at the decision (PNR,
  RDV, landing, abort) and the rendezvous, each with its role and time in its properties.

A fleet run's folder (`rdv-sumo fleet --out DIR`) exports the same way (`fleet_geojson`): a
LineString per drone flight and per mission's car, Points for the depots and for every order's
destination (with its outcome and times).

Only runs on a geo-referenced SUMO network can be exported; anything else is an ExportError,
a UserError (the CLI prints it on one line and exits with code 2).
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from rdv_sumo.outputs import atomic_path
from rdv_sumo.viz import style
from rdv_sumo.viz.fleetdata import FleetRunData
from rdv_sumo.viz.map import network_for
from rdv_sumo.viz.network import NetworkView, load_network_view
from rdv_sumo.viz.rundata import RunData, RunFolderError

DEFAULT_START_TIME = "2024-01-01T00:00:00+00:00"  # SUMO time 0; so SUMO time is time of day


class ExportError(RunFolderError):
    """The run cannot be exported as asked."""


def parse_start_time(text: str) -> datetime:
    """An ISO 8601 date-time; without a zone it is UTC."""
    try:
        t = datetime.fromisoformat(text)
    except ValueError:
        raise ExportError(
            f"--start-time {text!r} is not an ISO 8601 date-time; write e.g. "
            "2024-05-17T08:30:00+02:00"
        ) from None
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


def tracks_geojson(
    run: RunData,
    start_time: datetime | str = DEFAULT_START_TIME,
    net_file: str | Path | None = None,
) -> dict[str, Any]:
    if isinstance(start_time, str):
        start_time = parse_start_time(start_time)
    where = run.run_dir or "the run"
    if run.world != "sumo":
        raise ExportError(
            f"{where} flew on the synthetic road (world = '{run.world}'), which has "
            "no geo-reference; GeoJSON export needs a SUMO run on a geo-referenced "
            "network"
        )
    net = _geo_network(network_for(run, net_file), where)
    t0 = start_time.timestamp()
    log = run.log
    sim = (log["world_time_s"] if "world_time_s" in log else log["time_s"]).to_numpy(float)
    unix = t0 + sim

    def lonlat(xy: np.ndarray) -> np.ndarray:
        lon, lat = net.xy_to_lonlat(xy[:, 0], xy[:, 1])
        return np.stack([lon, lat], axis=1)

    def line(xy: np.ndarray, times: np.ndarray) -> list[list[float]]:
        ll = lonlat(xy)
        return [
            [round(float(a), 7), round(float(b), 7), 0, round(float(t), 3)]
            for (a, b), t in zip(ll, times)
        ]

    def point(xy: np.ndarray) -> list[float]:
        ((a, b),) = lonlat(np.asarray(xy, float).reshape(1, 2))
        return [round(float(a), 7), round(float(b), 7), 0]

    s = run.summary
    common = {
        "scenario": s.get("scenario"),
        "seed": s.get("seed"),
        "planner_kind": s.get("planner_kind"),
        "outcome": s.get("outcome"),
    }
    active = run.car_active
    features: list[dict[str, Any]] = []
    if active.sum() >= 2:
        features.append(
            _feature(
                "LineString",
                line(run.car_xy[active], unix[active]),
                {"id": "car", "kind": "car", "color": style.CAR_COLOR, **common},
            )
        )
    features.append(
        _feature(
            "LineString",
            line(run.uas_xy, unix),
            {
                "id": "uas",
                "kind": "uas",
                "color": style.UAS_COLOR,
                "phases": [str(p) for p in run.phases],
                **common,
            },
        )
    )
    depot = run.uas_point("start_m")
    if depot is not None:
        features.append(_feature("Point", point(depot), {"id": "depot", "kind": "depot"}))
    i = run.decision_index
    wp = run.decision_waypoints()
    if wp is not None and i is not None:
        for (role, _, color, name), xy in zip(style.WAYPOINTS, wp):
            features.append(
                _feature(
                    "Point",
                    point(xy),
                    {
                        "id": f"waypoint_{role}",
                        "kind": "waypoint",
                        "role": role,
                        "name": name,
                        "color": color,
                        "planned_at_unix": round(float(unix[i]), 3),
                        "planned_at_mission_s": float(run.times[i]),
                    },
                )
            )
    capture = run.capture_xy()
    if capture is not None:
        t = s.get("rendezvous_time_s")
        features.append(
            _feature(
                "Point",
                point(capture),
                {"id": "rendezvous", "kind": "rendezvous", "mission_time_s": t},
            )
        )
    return {
        "type": "FeatureCollection",
        "features": features,
        "properties": {
            **common,
            "network": s.get("network"),
            "start_time": start_time.isoformat(),
            "time": "coordinate 4 = start_time + SUMO simulation time, unix s",
        },
    }


def fleet_geojson(
    fleet: FleetRunData,
    start_time: datetime | str = DEFAULT_START_TIME,
    net_file: str | Path | None = None,
) -> dict[str, Any]:
    """A fleet run as GeoJSON: every drone flight and every mission's car as trips
    (``[lon, lat, 0, unix_time]``, unix_time = start time + SUMO time), the depots and the
    orders' destinations as Points."""
    if isinstance(start_time, str):
        start_time = parse_start_time(start_time)
    net = _geo_network(load_network_view(fleet.network_file(net_file)), fleet.run_dir)
    t0 = start_time.timestamp() + fleet.sumo_offset_s  # fleet clock -> unix time

    def line(xy: np.ndarray, times: np.ndarray) -> list[list[float]]:
        lon, lat = net.xy_to_lonlat(xy[:, 0], xy[:, 1])
        return [
            [round(float(a), 7), round(float(b), 7), 0, round(float(t0 + t), 3)]
            for a, b, t in zip(lon, lat, times, strict=True)
        ]

    def point(x: float, y: float) -> list[float]:
        lon, lat = net.xy_to_lonlat(np.array([x]), np.array([y]))
        return [round(float(lon[0]), 7), round(float(lat[0]), 7), 0]

    features: list[dict[str, Any]] = []
    for drone, order, g in fleet.flights():
        if len(g) >= 2:
            features.append(
                _feature(
                    "LineString",
                    line(g[["x_m", "y_m"]].to_numpy(float), g["time_s"].to_numpy(float)),
                    {
                        "id": f"{drone}/order{order}",
                        "kind": "uas",
                        "drone": drone,
                        "order_id": order,
                        "car": str(g["car"].iloc[0]),
                        "color": style.UAS_COLOR,
                    },
                )
            )
    for car in fleet.cars():
        if len(car.times_s) >= 2:
            features.append(
                _feature(
                    "LineString",
                    line(car.xy_m, car.times_s),
                    {
                        "id": f"{car.car}/{car.mission}",
                        "kind": "car",
                        "car": car.car,
                        "mission": car.mission,
                        "color": style.CAR_COLOR,
                    },
                )
            )
    for name, (x, y) in fleet.depots.items():
        features.append(_feature("Point", point(x, y), {"id": name, "kind": "depot"}))
    for o in fleet.orders.to_dict("records"):
        times = {
            k: (round(t0 + float(o[k]), 3) if np.isfinite(o[k]) else None)
            for k in ("release_time_s", "drop_time_s", "delivery_time_s")
        }
        features.append(
            _feature(
                "Point",
                point(o["destination_x_m"], o["destination_y_m"]),
                {
                    "id": f"order{o['order_id']}",
                    "kind": "destination",
                    "order_id": int(o["order_id"]),
                    "depot": o["depot"],
                    "outcome": o["outcome"],
                    "car": o["car"],
                    "drone": o["drone"],
                    **{k.replace("_time_s", "_unix"): v for k, v in times.items()},
                },
            )
        )
    s = fleet.summary
    return {
        "type": "FeatureCollection",
        "features": features,
        "properties": {
            "scenario": s.get("scenario"),
            "seed": s.get("seed"),
            "network": s.get("world", {}).get("network"),
            "start_time": start_time.isoformat(),
            "time": "coordinate 4 = start_time + SUMO simulation time, unix s",
        },
    }


def _geo_network(net: NetworkView, where: Any) -> NetworkView:
    if not net.geo_referenced:
        raise ExportError(
            f"network {net.path.name} of {where} has no geo-reference (no projection in its "
            "<location>); GeoJSON export needs a geo-referenced network (an OpenStreetMap one "
            "such as berlin_adlershof)"
        )
    return net


def _feature(kind: str, coordinates: Any, properties: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": "Feature",
        "geometry": {"type": kind, "coordinates": coordinates},
        "properties": properties,
    }


def write_geojson(data: dict[str, Any], out: str | Path) -> Path:
    """Write atomically (a temporary file in the same folder, renamed into place)."""
    out = Path(out)
    text = json.dumps(data, allow_nan=False, ensure_ascii=False, separators=(",", ":")) + "\n"
    with atomic_path(out) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return out


__all__ = [
    "DEFAULT_START_TIME",
    "ExportError",
    "parse_start_time",
    "tracks_geojson",
    "write_geojson",
]
