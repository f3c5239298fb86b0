"""A SUMO user's own demand (route files, a .sumocfg) and `rdv-sumo new`: every input that can
be wrong refused with a message naming it, and a scenario made for a network that is not in
the registry runs end to end on route files made by SUMO's own tools."""

from __future__ import annotations

import json
import pathlib
import sys
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from rdv_sumo.cli.main import main
from rdv_sumo.mission.scenario import ScenarioError, ScenarioWarning, load_scenario
from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo.config import prepare_table
from rdv_sumo.worlds.sumo.user_demand import (
    check_route_file,
    parse_time_s,
    read_sumocfg,
    route_refs,
    shift_route_file,
    sumocfg_mismatches,
)

from conftest import fails

REPO = pathlib.Path(__file__).resolve().parent.parent
BERLIN = REPO / "scenarios" / "berlin_adlershof.toml"


def _routes(path: pathlib.Path, body: str) -> pathlib.Path:
    path.write_text(f'<?xml version="1.0"?>\n<routes>\n{body}\n</routes>\n', encoding="utf-8")
    return path


def _sumocfg(path: pathlib.Path, **values: str) -> pathlib.Path:
    """A .sumocfg with the given options (key with '_' for '-'), input and time sections."""
    items = {k.replace("_", "-"): v for k, v in values.items()}
    input_keys = ("net-file", "route-files", "additional-files")
    lines = ["<configuration>", "    <input>"]
    lines += [f'        <{k} value="{v}"/>' for k, v in items.items() if k in input_keys]
    lines += ["    </input>", "    <time>"]
    lines += [f'        <{k} value="{v}"/>' for k, v in items.items() if k not in input_keys]
    lines += ["    </time>", "</configuration>", ""]
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def _berlin_with(
    tmp_path: pathlib.Path, name: str, sumo_lines: str, demand_lines: str = ""
) -> pathlib.Path:
    """berlin_adlershof.toml with lines added to [sumo] and [sumo.demand] and no randomTrips
    periods, in tmp_path."""
    text = BERLIN.read_text(encoding="utf-8").replace("periods = [[0.0, 3600.0, 1200.0]]\n", "")
    text = text.replace('network = "berlin_adlershof"\n', sumo_lines + "\n")
    text = text.replace("[sumo.demand]\n", "[sumo.demand]\n" + demand_lines + "\n")
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --- pure: times, .sumocfg, route files ------------------------------------------------------


def test_sumo_times_in_seconds_and_clock_format():
    assert parse_time_s("12.5") == 12.5
    assert parse_time_s("01:00:30") == 3630.0
    assert parse_time_s("1:00:00:00") == 86400.0
    assert parse_time_s("triggered") is None and parse_time_s("now") is None


def test_a_sumocfg_is_read_relative_to_itself(tmp_path):
    (tmp_path / "in").mkdir()
    for name in ("net.net.xml", "a.rou.xml", "b.rou.xml", "x.add.xml"):
        (tmp_path / "in" / name).write_text("<x/>")
    cfg = read_sumocfg(
        _sumocfg(
            tmp_path / "in" / "s.sumocfg",
            net_file="net.net.xml",
            route_files="a.rou.xml,b.rou.xml",
            additional_files="x.add.xml",
            begin="07:00:00",
            end="30000",
            step_length="0.5",
        )
    )
    assert cfg.net_file == (tmp_path / "in" / "net.net.xml").resolve()
    assert [p.name for p in cfg.route_files] == ["a.rou.xml", "b.rou.xml"]
    assert [p.name for p in cfg.additional_files] == ["x.add.xml"]
    assert (cfg.begin_s, cfg.end_s, cfg.step_length_s) == (25200.0, 30000.0, 0.5)
    notes = sumocfg_mismatches(cfg, step_s=1.0, begin_s=0.0, warmup_s=300.0)
    assert any("step-length = 0.5 s" in n and "time_step_s = 1 s" in n for n in notes)
    assert any("begin = 25200 s" in n and "begin_offset_s = 0 s" in n for n in notes)
    assert sumocfg_mismatches(cfg, step_s=0.5, begin_s=25200.0, warmup_s=300.0) == []


def test_a_sumocfg_naming_a_missing_file_is_refused_naming_it(tmp_path):
    (tmp_path / "net.net.xml").write_text("<net/>")
    cfg = _sumocfg(tmp_path / "s.sumocfg", net_file="net.net.xml", route_files="gone.rou.xml")
    with pytest.raises(WorldError, match=r"s\.sumocfg names route-files 'gone\.rou\.xml'"):
        read_sumocfg(cfg)
    # the same through a scenario file: the scenario, the .sumocfg and the missing path
    scenario = _berlin_with(tmp_path, "s.toml", 'config = "s.sumocfg"')
    with pytest.raises(ScenarioError, match=r"s\.toml \[sumo\].*s\.sumocfg.*gone\.rou\.xml"):
        load_scenario(scenario)


def test_the_a10kw_game_sumocfg_gives_its_network_and_all_its_files(tmp_path):
    from rdv_sumo.worlds.sumo.install import sumo_home

    game = sumo_home() / "tools" / "game" / "A10KW.sumocfg"
    if not game.is_file():
        pytest.skip("this SUMO has no A10KW game")
    scenario = _berlin_with(tmp_path, "a10.toml", f'config = "{game.as_posix()}"')
    with pytest.warns(ScenarioWarning, match=r"step-length = 0\.5 s"):
        cfg = load_scenario(scenario).world_config
    assert pathlib.Path(cfg.network) == (game.parent / "A10KW" / "osm.net.xml").resolve()
    assert len(cfg.demand.route_files) == 7 and cfg.demand.periods == ()
    assert [pathlib.Path(f).name for f in cfg.additional_files] == [
        "input_additional.add.xml",
        "osm.poly.xml",
    ]


def test_network_and_a_sumocfg_naming_one_are_refused_together(tmp_path):
    (tmp_path / "net.net.xml").write_text("<net/>")
    _sumocfg(tmp_path / "s.sumocfg", net_file="net.net.xml")
    with pytest.raises(WorldError, match="remove one of them"):
        prepare_table({"network": "grid", "config": "s.sumocfg"}, folder=tmp_path, time_step_s=1.0)


def test_route_files_are_relative_to_the_scenario_and_replace_random_trips(tmp_path):
    _routes(tmp_path / "mine.rou.xml", "")
    table, notes = prepare_table(
        {"network": "grid", "demand": {"route_files": ["mine.rou.xml"]}},
        folder=tmp_path,
        time_step_s=1.0,
    )
    assert table["demand"]["route_files"] == [str((tmp_path / "mine.rou.xml").resolve())]
    assert table["demand"]["periods"] == [] and notes == []
    # randomTrips beside them when asked for
    table, _ = prepare_table(
        {"demand": {"route_files": ["mine.rou.xml"], "periods": [[0, 60, 100]]}},
        folder=tmp_path,
        time_step_s=1.0,
    )
    assert table["demand"]["periods"] == [[0, 60, 100]]
    # a scenario without route files is left as it is
    plain = {"network": "grid", "demand": {"scale": 2.0}}
    assert prepare_table(plain, folder=tmp_path, time_step_s=1.0) == (plain, [])


def test_a_sumocfg_step_that_differs_is_a_warning_naming_both(tmp_path):
    (tmp_path / "net.net.xml").write_text("<net/>")
    _routes(tmp_path / "r.rou.xml", "")
    _sumocfg(
        tmp_path / "s.sumocfg", net_file="net.net.xml", route_files="r.rou.xml", step_length="0.2"
    )
    scenario = _berlin_with(tmp_path, "s.toml", 'config = "s.sumocfg"')
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sc = load_scenario(scenario)
    messages = [str(w.message) for w in caught if issubclass(w.category, ScenarioWarning)]
    assert len(messages) == 1 and "step-length = 0.2 s" in messages[0]
    assert "time_step_s = 1 s" in messages[0]
    cfg = sc.world_config
    assert cfg.network == str((tmp_path / "net.net.xml").resolve())
    assert cfg.demand.route_files == (str((tmp_path / "r.rou.xml").resolve()),)
    assert cfg.demand.periods == ()


def test_route_file_checks_name_the_file_the_edge_and_the_network(tmp_path):
    path = _routes(
        tmp_path / "r.rou.xml",
        '<vehicle id="v0" depart="0"><route edges="a b"/></vehicle>\n'
        '<trip id="t0" depart="1" from="a" to="zz"/>\n'
        '<flow id="f0" begin="0" end="60" period="10" from="b" to="a"/>',
    )
    refs = route_refs(path)
    assert refs.edges == ("a", "b", "zz")
    known = {"a", "b"}.__contains__
    with pytest.raises(
        WorldError, match=r"r\.rou\.xml does not match network my\.net\.xml: edge 'zz'"
    ):
        check_route_file(
            path,
            refs,
            has_edge=known,
            has_junction=known,
            network_name="my.net.xml",
            random_trips=False,
        )
    clash = _routes(tmp_path / "c.rou.xml", '<vehicle id="rdv_target" depart="0" route="r"/>')
    with pytest.raises(WorldError, match="rdv_target.*rename it"):
        check_route_file(
            clash,
            route_refs(clash),
            has_edge=known,
            has_junction=known,
            network_name="n",
            random_trips=False,
        )
    random_id = _routes(tmp_path / "b.rou.xml", '<trip id="bg0_7" depart="0" from="a" to="b"/>')
    check_route_file(  # free while no randomTrips run beside the file
        random_id,
        route_refs(random_id),
        has_edge=known,
        has_junction=known,
        network_name="n",
        random_trips=False,
    )
    with pytest.raises(WorldError, match="bg0_7"):
        check_route_file(
            random_id,
            route_refs(random_id),
            has_edge=known,
            has_junction=known,
            network_name="n",
            random_trips=True,
        )
    net = tmp_path / "x.net.xml"
    net.write_text("<net/>")
    with pytest.raises(WorldError, match="not a SUMO route file"):
        check_route_file(
            net,
            route_refs(net),
            has_edge=known,
            has_junction=known,
            network_name="n",
            random_trips=False,
        )


def test_a_begin_offset_moves_the_route_files_in_time(tmp_path):
    src = _routes(
        tmp_path / "r.rou.xml",
        '<vehicle id="early" depart="50"><route edges="a"/></vehicle>\n'
        '<vehicle id="late" depart="130"><route edges="a"/><stop edge="a" until="200"/></vehicle>\n'
        '<flow id="cut" begin="60" end="400" period="10" from="a" to="a"/>\n'
        '<flow id="over" begin="0" end="90" period="10" from="a" to="a"/>',
    )
    dst = tmp_path / "shifted.rou.xml"
    assert shift_route_file(src, dst, 100.0) == 2
    refs = {el.get("id"): el for el in ET.parse(dst).getroot()}
    assert set(refs) == {"late", "cut"}
    assert refs["late"].get("depart") == "30" and refs["late"].find("stop").get("until") == "100"
    assert (refs["cut"].get("begin"), refs["cut"].get("end")) == ("0", "300")


# --- with SUMO -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sumo_files(tmp_path_factory: pytest.TempPathFactory):
    """A 5 x 5 netgenerate grid with guessed traffic lights (not in the registry), route files
    made for it by randomTrips.py and duarouter, and a second network they do not fit."""
    from rdv_sumo.worlds.sumo.install import run_sumo_tool, sumo_binary, sumo_home

    root = tmp_path_factory.mktemp("user-demand")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RDV_SUMO_CACHE", str(root / "cache"))
        net = root / "town.net.xml"
        run_sumo_tool(
            [
                sumo_binary("netgenerate"),
                "--grid",
                "--grid.number",
                "5",
                "--grid.length",
                "250",
                "--default.lanenumber",
                "1",
                "--tls.guess",
                "true",
                "--output-file",
                str(net),
                "--no-warnings",
                "true",
            ],
            what="netgenerate",
        )
        spider = root / "spider.net.xml"
        run_sumo_tool(
            [
                sumo_binary("netgenerate"),
                "--spider",
                "--spider.arm-number",
                "4",
                "--spider.circle-number",
                "3",
                "--output-file",
                str(spider),
                "--no-warnings",
                "true",
            ],
            what="netgenerate",
        )
        routes = root / "town.rou.xml"
        run_sumo_tool(
            [
                sys.executable,
                str(sumo_home() / "tools" / "randomTrips.py"),
                "--net-file",
                str(net),
                "--route-file",
                str(routes),
                "--output-trip-file",
                str(root / "town.trips.xml"),
                "--end",
                "900",
                "--period",
                "4",
                "--seed",
                "7",
                "--prefix",
                "veh",
                "--fringe-factor",
                "5",
                "--validate",
            ],
            what="randomTrips.py",
            cwd=root,
        )
        yield {"root": root, "net": net, "spider": spider, "routes": routes}


@pytest.mark.sumo
def test_route_file_demand_fills_the_network_and_scale_thins_it(sumo_files):
    from rdv_sumo.core.measurement import MeasurementModel
    from rdv_sumo.worlds.sumo.config import DemandConfig, SumoWorldConfig, TargetConfig
    from rdv_sumo.worlds.sumo.world import SumoWorld

    def cars(scale: float) -> int:
        cfg = SumoWorldConfig(
            network=str(sumo_files["net"]),
            warmup_s=240.0,
            demand=DemandConfig(
                periods=(),
                route_files=(str(sumo_files["routes"]),),
                scale=scale,
                begin_offset_s=60.0,
            ),
            target=TargetConfig(origin_edge="A0B0", destination_edge="E4D4"),
        )
        with SumoWorld(cfg, 3, 1.0, MeasurementModel(speed_noise_std_mps=1.0)) as world:
            sim = world.start()
            ids = sim.vehicle.getIDList()
            assert all(i.startswith("veh") for i in ids)  # the file's own vehicles only
            world.add_car("rdv_target", "rdv_target")  # TraCI's cars are not scaled away
            sim.simulationStep()
            assert "rdv_target" in sim.vehicle.getIDList()
            return len(ids)

    full, thin = cars(1.0), cars(0.25)
    assert full > 20 and 0 < thin < 0.5 * full


@pytest.mark.sumo
def test_a_route_file_of_another_network_is_refused_naming_the_edge(sumo_files, tmp_path):
    scenario = _berlin_with(
        tmp_path,
        "wrong.toml",
        f'network = "{sumo_files["spider"].as_posix()}"',
        f'route_files = ["{sumo_files["routes"].as_posix()}"]',
    )
    scenario.write_text(
        scenario.read_text()
        .replace('origin_edge = "-143308562#6"\n', "")
        .replace('destination_edge = "-314415495#0"\n', "")
    )
    out = tmp_path / "run"
    assert main(["run", str(scenario), "--out", str(out), "--no-figures"]) == 2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "error"
    assert "town.rou.xml does not match network spider.net.xml: edge '" in summary["reason"]


@pytest.mark.sumo
def test_a_changed_route_file_is_checked_again(sumo_files, tmp_path):
    from rdv_sumo.worlds.sumo.config import DemandConfig, SumoWorldConfig
    from rdv_sumo.worlds.sumo.demand import check_user_files
    from rdv_sumo.worlds.sumo.net import load_network

    network = load_network(sumo_files["net"])
    path = _routes(tmp_path / "r.rou.xml", '<trip id="t" depart="0" from="A0B0" to="B0C0"/>')
    cfg = SumoWorldConfig(
        network=str(sumo_files["net"]),
        demand=DemandConfig(periods=(), route_files=(str(path),)),
    )
    check_user_files(network, cfg)
    _routes(path, '<trip id="t" depart="0" from="A0B0" to="nowhere"/>')
    with pytest.raises(WorldError, match="edge 'nowhere'"):
        check_user_files(network, cfg)
    missing = SumoWorldConfig(network=str(sumo_files["net"]), additional_files=("gone.add.xml",))
    with pytest.raises(WorldError, match="additional file gone.add.xml does not exist"):
        check_user_files(network, missing)


@pytest.fixture(scope="module")
def one_way(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A one-way street a → b → c: edge 'bc' cannot lead back to 'ab'."""
    from rdv_sumo.worlds.sumo.install import run_sumo_tool, sumo_binary

    root = tmp_path_factory.mktemp("one-way")
    (root / "n.nod.xml").write_text(
        '<nodes><node id="a" x="0" y="0"/><node id="b" x="200" y="0"/>'
        '<node id="c" x="400" y="0"/></nodes>'
    )
    (root / "e.edg.xml").write_text(
        '<edges><edge id="ab" from="a" to="b" numLanes="1" speed="13.9"/>'
        '<edge id="bc" from="b" to="c" numLanes="1" speed="13.9"/></edges>'
    )
    net = root / "oneway.net.xml"
    run_sumo_tool(
        [
            sumo_binary("netconvert"),
            "--node-files",
            str(root / "n.nod.xml"),
            "--edge-files",
            str(root / "e.edg.xml"),
            "--output-file",
            str(net),
            "--no-warnings",
            "true",
        ],
        what="netconvert",
    )
    return net


@pytest.mark.sumo
def test_new_with_a_route_that_cannot_connect_is_refused_naming_both_edges(
    one_way, tmp_path, capsys
):
    line = fails(
        ["new", str(tmp_path / "x.toml"), "--network", str(one_way), "--route", "bc,ab"], capsys
    )
    assert "no road for cars leads from edge 'bc' to edge 'ab'" in line
    assert not (tmp_path / "x.toml").exists()
    line = fails(
        ["new", str(tmp_path / "x.toml"), "--network", str(one_way), "--route", "ab,zz"], capsys
    )
    assert "'zz' does not exist" in line
    line = fails(
        [
            "new",
            str(tmp_path / "x.toml"),
            "--network",
            str(one_way),
            "--route",
            "ab,bc",
            "--depot",
            "13.4,52.5",
        ],
        capsys,
    )
    assert "not geo-referenced" in line and "--depot-xy" in line
    line = fails(["new", str(tmp_path / "x.toml"), "--network", str(one_way)], capsys)
    assert "no route of 1.5–3 km" in line and "--route" in line


def test_new_needs_a_network_and_one_depot(tmp_path, capsys):
    assert "give --network" in fails(["new", str(tmp_path / "x.toml")], capsys)
    line = fails(
        [
            "new",
            str(tmp_path / "x.toml"),
            "--network",
            "grid",
            "--depot",
            "1,2",
            "--depot-xy",
            "1,2",
        ],
        capsys,
    )
    assert "not allowed with argument" in line
    assert "X,Y" in fails(
        ["new", str(tmp_path / "x.toml"), "--network", "grid", "--depot-xy", "1"], capsys
    )


@pytest.mark.sumo
def test_new_then_fit_then_run_on_a_netgenerate_network_with_route_file_demand(
    sumo_files, capsys, monkeypatch
):
    root = sumo_files["root"]
    monkeypatch.setenv("RDV_SUMO_CACHE", str(root / "cache"))  # the fit writes there
    _sumocfg(
        root / "town.sumocfg",
        net_file=sumo_files["net"].name,
        route_files=sumo_files["routes"].name,
    )
    scenario = root / "scenarios" / "town.toml"
    assert main(["new", str(scenario), "--sumocfg", str(root / "town.sumocfg"), "--seed", "1"]) == 0
    text = scenario.read_text()
    assert 'config = "../town.sumocfg"' in text and "network =" not in text.split("[sumo]")[1]
    sc = load_scenario(scenario)
    cfg = sc.world_config
    assert cfg.demand.route_files == (str(sumo_files["routes"].resolve()),)
    # the depot lies 300-500 m from the route, inside the network
    from rdv_sumo.worlds.sumo.net import load_network
    from rdv_sumo.worlds.sumo.route import build_route_geometry, choose_route

    network = load_network(sumo_files["net"].resolve())
    edges = choose_route(network, cfg.target, np.random.default_rng(0))
    path = build_route_geometry(network, tuple(edges)).path
    assert 1500.0 <= path.length_m <= 3100.0
    xy = np.asarray(path.position(np.linspace(0, path.length_m, 400)))
    depot = np.asarray(sc.uas.start_m)
    assert 295.0 <= np.min(np.hypot(*(xy - depot).T)) <= 505.0
    # the same seed writes the same file
    again = root / "scenarios" / "again.toml"
    main(["new", str(again), "--sumocfg", str(root / "town.sumocfg"), "--seed", "1"])
    assert again.read_text().split("[history]")[1] == text.split("[history]")[1]
    capsys.readouterr()
    out = root / "run"
    # as a user does: the calibrated model needs the fit first, which the error names
    line = fails(["run", str(scenario), "--out", str(out), "--no-figures", "--no-progress"], capsys)
    assert f"fit it with `rdv-sumo fit {scenario}`" in line
    small = ["--routes", "1", "--runs", "1", "--fit-seeds", "200:203", "--rounds", "1"]
    fitted = [*small, "--eval-seeds", "1000:1003", "--work", str(root / "fit"), "--no-progress"]
    assert main(["fit", str(scenario), *fitted]) == 0
    assert main(["run", str(scenario), "--out", str(out), "--no-figures"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] in ("rendezvous", "abort"), summary["reason"]
    assert summary["route_origin_edge"] == cfg.target.origin_edge
    assert (
        summary["residual_shape"]
        == json.loads((root / "fit" / "round-1.json").read_text())["shape"]
    )


@pytest.mark.sumo
def test_history_probes_drive_among_the_route_file_demand(sumo_files):
    from rdv_sumo.history.probes import ProbeRun, ProbeSetup, run_probes
    from rdv_sumo.worlds.sumo.config import DemandConfig, SumoWorldConfig

    cfg = SumoWorldConfig(
        network=str(sumo_files["net"]),
        warmup_s=120.0,
        demand=DemandConfig(periods=(), route_files=(str(sumo_files["routes"]),)),
    )
    route = ("A0B0", "B0C0", "C0D0")
    traces = run_probes(ProbeSetup(cfg, route, 1.0, 120.0), ProbeRun(0, 5, 0, (120.0, 130.0)))
    assert set(traces["probe"]) == {0, 1} and traces["theta_m"].max() > 400.0


def test_moved_route_files_are_cached_by_their_bytes(tmp_path, monkeypatch):
    from rdv_sumo.worlds.sumo.config import DemandConfig
    from rdv_sumo.worlds.sumo.demand import user_route_files

    monkeypatch.setenv("RDV_SUMO_CACHE", str(tmp_path / "cache"))
    src = _routes(tmp_path / "r.rou.xml", '<vehicle id="v" depart="150" route="x"/>')
    demand = DemandConfig(periods=(), route_files=(str(src),), begin_offset_s=100.0)

    def departs() -> list[str]:
        work = tmp_path / f"work{len(list(tmp_path.glob('work*')))}"
        work.mkdir()
        (out,) = user_route_files(demand, work)
        return [el.get("depart") for el in ET.parse(out).getroot()]

    assert departs() == ["50"]
    assert departs() == ["50"]  # from the cache
    assert len(list((tmp_path / "cache" / "demand").iterdir())) == 1
    _routes(src, '<vehicle id="v" depart="170" route="x"/>')  # edited: not served stale
    assert departs() == ["70"]


@pytest.mark.sumo
def test_new_with_a_network_path_a_given_route_and_depot(sumo_files, tmp_path, capsys):
    scenario = tmp_path / "given.toml"
    argv = ["new", str(scenario), "--network", str(sumo_files["net"]), "--route", "A0B0,E4D4"]
    assert main([*argv, "--depot-xy", "500,480"]) == 0
    sc = load_scenario(scenario)
    cfg = sc.world_config
    assert cfg.network == str(sumo_files["net"].resolve()) and cfg.config is None
    assert (cfg.target.origin_edge, cfg.target.destination_edge) == ("A0B0", "E4D4")
    assert sc.uas.start_m == sc.uas.landing_m == (500.0, 480.0)
    assert cfg.demand.periods and not cfg.demand.route_files  # randomTrips by default
    assert sc.regression.model == "calibrated"
    assert f"`rdv-sumo fit {scenario}`" in capsys.readouterr().out  # a network of one's own
    assert "exists" in fails([*argv, "--depot-xy", "500,480"], capsys)
    assert "outside network" in fails([*argv, "--depot-xy", "5000,480", "--force"], capsys)
