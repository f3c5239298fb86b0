"""map.png, `rdv-sumo animate` and `rdv-sumo export` on real run folders: one Berlin mission in
SUMO and the paper's low-risk road, each run once through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rdv_sumo.cli.main import main
from rdv_sumo.viz.rundata import WAYPOINT_COLUMNS, RunData

ROOT = Path(__file__).resolve().parents[1]
BERLIN = ROOT / "scenarios" / "berlin_adlershof.toml"
LOW = ROOT / "scenarios" / "paper_low_risk.toml"


@pytest.fixture(scope="module")
def berlin_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("berlin")
    assert main(["run", str(BERLIN), "--seed", "0", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["run", str(LOW), "--seed", "0", "--out", str(out)]) == 0
    return out


def _frames(path: Path) -> tuple[int, np.ndarray, np.ndarray]:
    """(frame count, first frame, last frame), reading the video back frame by frame."""
    import imageio.v2 as iio2
    import imageio.v3 as iio

    frames = iio.imiter(path) if path.suffix == ".gif" else iio2.get_reader(str(path), "FFMPEG")
    count, first, last = 0, None, None
    for frame in frames:
        count += 1
        first = frame if first is None else first
        last = frame
    if hasattr(frames, "close"):
        frames.close()
    return count, first, last


def _check_run_folder(out: Path) -> RunData:
    for name in ("summary.json", "log.parquet", "scenario.json", "route.parquet"):
        assert (out / name).is_file(), name
    log = pd.read_parquet(out / "log.parquet")
    for col in WAYPOINT_COLUMNS:
        assert col in log.columns, col
    ok = log["plan_ok"].to_numpy(bool)
    assert np.isfinite(log.loc[ok, list(WAYPOINT_COLUMNS)].to_numpy()).all()
    run = RunData.load(out)
    assert run.route_theta[0] == 0.0 and np.all(np.diff(run.route_theta) > 0)
    return run


# --- SUMO ------------------------------------------------------------------------------------


@pytest.mark.sumo
def test_sumo_run_folder_has_map_scenario_route_and_waypoints(berlin_run):
    run = _check_run_folder(berlin_run)
    data = (berlin_run / "map.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    scenario = json.loads((berlin_run / "scenario.json").read_text())
    assert scenario["world"] == "sumo" and Path(scenario["resolved"]["network_file"]).is_file()
    assert scenario["seed"] == 0 and scenario["uas"]["start_m"] == [1220.0, 1040.0]
    summary = json.loads((berlin_run / "summary.json").read_text())
    assert abs(run.route_theta[-1] - summary["route_length_m"]) < 1e-6
    # the route polyline is where the car drives: p(θ) is SUMO's car position, or level with
    # it when the car is on a neighbouring lane of the edge
    car = run.car_xy[run.car_active]
    theta = run.log["car_theta_true_m"].to_numpy(float)[run.car_active]
    off = np.hypot(*(run.route_position(theta) - car).T)
    assert np.median(off) < 0.01 and off.max() < 4.0
    # the decision's band and waypoints are there for the map
    assert run.decision_band() is not None and run.decision_waypoints() is not None


@pytest.mark.sumo
def test_animate_sumo_run_writes_one_frame_per_step(berlin_run, capsys):
    video = berlin_run / "anim.mp4"
    assert main(["animate", str(berlin_run), "--out", str(video), "--fps", "12"]) == 0
    count, first, last = _frames(video)
    steps = len(pd.read_parquet(berlin_run / "log.parquet"))
    assert count == steps
    h, w = first.shape[:2]
    assert w >= 1280 and h >= 720
    assert not np.array_equal(first, last)  # things move
    assert "frames" in capsys.readouterr().out


@pytest.mark.sumo
def test_export_geojson_lies_inside_the_network(berlin_run):
    from rdv_sumo.viz.map import network_for

    out = berlin_run / "tracks.geojson"
    code = main(
        [
            "export",
            str(berlin_run),
            "--geojson",
            "--start-time",
            "2024-05-17T08:00:00+02:00",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    data = json.loads(out.read_text())
    assert data["type"] == "FeatureCollection"
    kinds = {f["properties"]["kind"] for f in data["features"]}
    assert {"car", "uas", "waypoint", "depot"} <= kinds
    roles = {
        f["properties"].get("role")
        for f in data["features"]
        if f["properties"]["kind"] == "waypoint"
    }
    assert roles == {"pnr", "rdv", "landing", "abort"}
    run = RunData.load(berlin_run)
    lon0, lat0, lon1, lat1 = network_for(run).lonlat_bounds()
    start = pd.Timestamp("2024-05-17T08:00:00+02:00").timestamp()
    sim = run.log["world_time_s"].to_numpy(float)
    n_coords = 0
    for f in data["features"]:
        geom = f["geometry"]
        coords = geom["coordinates"] if geom["type"] == "LineString" else [geom["coordinates"]]
        for c in coords:
            assert lon0 <= c[0] <= lon1 and lat0 <= c[1] <= lat1, c
            assert c[2] == 0
            n_coords += 1
        if f["properties"]["kind"] == "uas":  # trips: [lon, lat, 0, unix time]
            assert [len(c) for c in coords] == [4] * len(run.log)
            np.testing.assert_allclose([c[3] for c in coords], start + sim, atol=1e-3)
            assert np.all(np.diff([c[3] for c in coords]) > 0)
    assert n_coords > len(run.log)


@pytest.mark.sumo
def test_export_on_a_network_without_geo_reference_is_a_one_line_error(
    berlin_run, tmp_path, capsys
):
    # a copy of the run whose network has no projection (the Berlin network, location stripped)
    import re
    import shutil

    run_dir = tmp_path / "nogeo"
    shutil.copytree(berlin_run, run_dir)
    scenario = json.loads((run_dir / "scenario.json").read_text())
    net = Path(scenario["resolved"]["network_file"]).read_text(encoding="utf-8")
    flat = re.sub(r'projParameter="[^"]*"', 'projParameter="!"', net, count=1)
    (tmp_path / "flat.net.xml").write_text(flat, encoding="utf-8")
    code = main(["export", str(run_dir), "--geojson", "--net", str(tmp_path / "flat.net.xml")])
    err = capsys.readouterr().err
    assert code == 2 and "no geo-reference" in err and err.count("\n") == 1
    assert "Traceback" not in err


# --- the paper's road ------------------------------------------------------------------------


def test_paper_run_folder_and_map(paper_run):
    run = _check_run_folder(paper_run)
    assert run.world == "synthetic" and len(run.route) == 2
    assert (paper_run / "map.png").read_bytes()[:4] == b"\x89PNG"


def test_animate_paper_run_as_gif(paper_run):
    gif = paper_run / "anim.gif"
    assert main(["animate", str(paper_run), "--out", str(gif), "--fps", "20"]) == 0
    count, first, _ = _frames(gif)
    assert count == len(pd.read_parquet(paper_run / "log.parquet"))
    assert first.shape[:2] == (720, 1280)


def test_animate_paper_run_as_mp4(paper_run):
    assert main(["animate", str(paper_run)]) == 0
    count, _, _ = _frames(paper_run / "animation.mp4")
    assert count == len(pd.read_parquet(paper_run / "log.parquet"))


def test_export_on_the_synthetic_world_is_a_one_line_error(paper_run, capsys):
    code = main(["export", str(paper_run), "--geojson"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("rdv-sumo: error:") and "geo-reference" in err
    assert not (paper_run / "tracks.geojson").exists()


def test_a_folder_that_is_not_a_run_is_a_one_line_error(tmp_path, capsys):
    assert main(["animate", str(tmp_path)]) == 2
    assert main(["export", str(tmp_path / "missing"), "--geojson"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(line.startswith("rdv-sumo: error:") for line in err)


def test_no_figures_writes_no_map_and_removes_a_stale_one(paper_run, tmp_path):
    import shutil

    out = tmp_path / "again"
    shutil.copytree(paper_run, out)
    assert main(["run", str(LOW), "--seed", "0", "--out", str(out), "--no-figures"]) == 0
    assert not (out / "map.png").exists()
    assert (out / "scenario.json").is_file() and (out / "route.parquet").is_file()


def test_bad_video_name_and_missing_format_are_one_line_errors(paper_run, capsys):
    assert main(["animate", str(paper_run), "--out", str(paper_run / "anim.avi")]) == 2
    assert main(["animate", str(paper_run), "--fps", "0"]) == 2
    with pytest.raises(SystemExit) as exc:  # argparse: --geojson is required
        main(["export", str(paper_run)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 3 and all(line.startswith("rdv-sumo: error:") for line in err)
    assert ".gif" in err[0] and "--fps" in err[1] and "--geojson" in err[2]
    assert not (paper_run / "anim.avi").exists()


def test_viz_errors_are_user_errors():
    from rdv_sumo.errors import UserError
    from rdv_sumo.viz.animate import AnimationError
    from rdv_sumo.viz.export import ExportError
    from rdv_sumo.viz.network import NetworkFileError
    from rdv_sumo.viz.rundata import RunFolderError

    for cls in (AnimationError, ExportError, NetworkFileError, RunFolderError):
        assert issubclass(cls, UserError)


def test_layers_mission_never_imports_viz_and_viz_never_imports_batch():
    """Read from the import statements: the mission layer draws nothing, the figures know no
    batch (the report hands them data frames)."""
    import ast

    def imported(folder: str) -> set[str]:
        names = set()
        for f in (ROOT / "rdv_sumo" / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
                if isinstance(node, ast.ImportFrom) and node.module:
                    names.add(node.module)
                elif isinstance(node, ast.Import):
                    names.update(a.name for a in node.names)
        return names

    assert not {m for m in imported("mission") if m.startswith(("rdv_sumo.viz", "matplotlib"))}
    assert not {m for m in imported("viz") if m.startswith(("rdv_sumo.batch", "rdv_sumo.cli"))}
    assert not {m for m in imported("core") if m.startswith("matplotlib")}


def test_report_figures_from_data_frames():
    """viz.report draws what batch.report computed, in the shared colours."""
    import pandas as pd

    from rdv_sumo.viz import style
    from rdv_sumo.viz.report import rates_figure, rho_figure

    rates = pd.DataFrame(
        [
            (panel, value, o, o, 10, 0.5, 0.2, 0.8)
            for panel in ("base = a", "base = b")
            for value in ("risk_aware", "pursuit")
            for o in ("rendezvous", "abort", "failure")
        ],
        columns=["panel", "value", "outcome", "outcome_label", "ran", "rate", "lo", "hi"],
    )
    fig = rates_figure(rates, "planner.kind")
    assert len(fig.axes) == 2 and fig.axes[0].get_title() == "base = a"
    bars = fig.axes[0].patches
    assert len(bars) == 6
    assert bars[0].get_facecolor()[:3] == pytest.approx(
        tuple(int(style.OUTCOME_COLORS["rendezvous"][i : i + 2], 16) / 255 for i in (1, 3, 5))
    )
    points = pd.DataFrame(
        [("", "risk_aware", "rendezvous", 50.0), ("", "pursuit", "abort", 300.0)],
        columns=["panel", "series", "outcome", "rho_J"],
    )
    panels = pd.DataFrame([("", 200.0)], columns=["panel", "threshold_J"])
    fig = rho_figure(points, panels, ("risk_aware", "pursuit"), ("rendezvous", "abort", "failure"))
    (ax,) = fig.axes
    assert len(ax.collections) == 2 and ax.get_lines()[0].get_ydata()[0] == 200.0
