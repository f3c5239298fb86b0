"""The demand cache: keys, concurrent writers, bad entries, and missions that do not change."""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys
import textwrap
import time

import pytest

from rdv_sumo.worlds.sumo import demand_cache as dc

REPO = pathlib.Path(__file__).resolve().parent.parent
BERLIN = REPO / "scenarios" / "berlin_adlershof.toml"


@pytest.fixture(autouse=True)
def cache_env(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> pathlib.Path:
    """A private, empty cache root for each test; the cache on."""
    monkeypatch.setenv(dc.CACHE_ENV_VAR, str(tmp_path / "cache"))
    monkeypatch.delenv(dc.NO_CACHE_ENV_VAR, raising=False)
    return tmp_path / "cache" / "demand"


def _inputs(tmp_path: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path]:
    net, add = tmp_path / "in" / "net.xml", tmp_path / "in" / "drivers.add.xml"
    net.parent.mkdir(exist_ok=True)
    net.write_bytes(b"<net>road</net>\n")
    add.write_bytes(b"<additional/>\n")
    return net, add


def _args(net: pathlib.Path, add: pathlib.Path, out: pathlib.Path, seed: str = "7") -> list[str]:
    return [
        "tool",
        "--net-file",
        str(net),
        "--additional-files",
        f"{add},{net}",
        "--route-file",
        str(out / "bg_0.rou.xml"),
        "--seed",
        seed,
    ]


def _key(net, add, out, seed="7", version="1.28.0") -> str:
    return dc.cache_key(_args(net, add, out, seed), [net, add], [out / "bg_0.rou.xml"], version)


# --- the key ---------------------------------------------------------------------------------


def test_key_changes_with_every_argument_input_byte_and_version(tmp_path: pathlib.Path) -> None:
    net, add = _inputs(tmp_path)
    work = tmp_path / "work-a"
    base = _key(net, add, work)
    assert base == _key(net, add, work)
    assert _key(net, add, work, seed="8") != base
    assert _key(net, add, work, version="1.29.0") != base
    out = [work / "bg_0.rou.xml"]
    args = _args(net, add, work)
    for i in range(len(args)):  # any one argument changed
        changed = args[:i] + [args[i] + "x"] + args[i + 1 :]
        assert dc.cache_key(changed, [net, add], out, "1.28.0") != base, args[i]
    assert dc.cache_key(args + ["--flag"], [net, add], out, "1.28.0") != base
    # One byte of an input (same size, same path) changes the key.
    for f in (net, add):
        original = f.read_bytes()
        f.write_bytes(original[:-2] + b"X" + original[-1:])
        assert _key(net, add, work) != base
        f.write_bytes(original)
    assert _key(net, add, work) == base


def test_key_ignores_the_work_dir_and_input_paths(tmp_path: pathlib.Path) -> None:
    net, add = _inputs(tmp_path)
    base = _key(net, add, tmp_path / "rdv-sumo-run-abc")
    assert _key(net, add, tmp_path / "rdv-sumo-run-xyz") == base  # outputs normalised
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    net2, add2 = moved / "net.xml", moved / "drivers.add.xml"
    net2.write_bytes(net.read_bytes())
    add2.write_bytes(add.read_bytes())
    assert _key(net2, add2, tmp_path / "w") == base  # inputs by their bytes


def test_normalised_arguments_name_no_paths(tmp_path: pathlib.Path) -> None:
    net, add = _inputs(tmp_path)
    norm = dc.normalise_args(
        _args(net, add, tmp_path / "w"), [net, add], [tmp_path / "w" / "bg_0.rou.xml"]
    )
    assert not any(str(tmp_path) in a for a in norm)
    assert "<out:bg_0.rou.xml>" in norm
    assert norm[4] == f"<in:{dc.file_digest(add)}>,<in:{dc.file_digest(net)}>"


# --- run_cached --------------------------------------------------------------------------------


def _tool(out: pathlib.Path, calls: list[int], data: bytes = b"<routes>1</routes>\n"):
    def run() -> None:
        calls.append(1)
        out.write_bytes(data)

    return run


def test_hit_copies_the_files_and_absent_outputs_stay_absent(tmp_path, cache_env) -> None:
    net, add = _inputs(tmp_path)
    calls: list[int] = []
    for k, work in enumerate([tmp_path / "w1", tmp_path / "w2"]):
        work.mkdir()
        out, never = work / "bg_0.rou.xml", work / "never.xml"
        hit = dc.run_cached(
            _args(net, add, work),
            _tool(out, calls),
            inputs=[net, add],
            outputs=[out, never],
            version="v",
        )
        assert hit == (k == 1)
        assert out.read_bytes() == b"<routes>1</routes>\n" and not never.exists()
    assert len(calls) == 1
    [entry] = list(cache_env.iterdir())
    manifest = json.loads((entry / dc.MANIFEST).read_text())
    assert manifest["absent"] == ["never.xml"] and list(manifest["files"]) == ["bg_0.rou.xml"]


def test_no_cache_env_var_runs_every_time(tmp_path, cache_env) -> None:
    net, add = _inputs(tmp_path)
    calls: list[int] = []
    out = tmp_path / "bg_0.rou.xml"
    with dc.disabled():
        assert os.environ[dc.NO_CACHE_ENV_VAR] == "1" and not dc.enabled()
        for _ in range(2):
            assert not dc.run_cached(
                _args(net, add, tmp_path),
                _tool(out, calls),
                inputs=[net, add],
                outputs=[out],
                version="v",
            )
    assert dc.NO_CACHE_ENV_VAR not in os.environ and dc.enabled()
    assert len(calls) == 2 and not cache_env.exists()


def test_a_failing_tool_is_not_cached(tmp_path, cache_env) -> None:
    net, add = _inputs(tmp_path)

    def fail() -> None:
        raise RuntimeError("tool failed")

    for _ in range(2):
        with pytest.raises(RuntimeError):
            dc.run_cached(
                _args(net, add, tmp_path),
                fail,
                inputs=[net, add],
                outputs=[tmp_path / "bg_0.rou.xml"],
                version="v",
            )
    assert not cache_env.exists() or not any(cache_env.iterdir())


def test_an_unwritable_cache_only_costs_time(tmp_path, monkeypatch) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    monkeypatch.setenv(dc.CACHE_ENV_VAR, str(blocker))
    net, add = _inputs(tmp_path)
    calls: list[int] = []
    out = tmp_path / "bg_0.rou.xml"
    for _ in range(2):
        assert not dc.run_cached(
            _args(net, add, tmp_path),
            _tool(out, calls),
            inputs=[net, add],
            outputs=[out],
            version="v",
        )
    assert len(calls) == 2 and out.is_file()


@pytest.mark.parametrize(
    "damage",
    [
        "truncate",
        "same_size",
        "delete_file",
        "no_manifest",
        "bad_json",
        "wrong_key",
        "extra_absent",
    ],
)
def test_a_corrupt_or_partial_entry_is_ignored_and_regenerated(tmp_path, cache_env, damage) -> None:
    net, add = _inputs(tmp_path)
    good = b"<routes>" + b"r" * 100 + b"</routes>\n"
    calls: list[int] = []
    out = tmp_path / "w" / "bg_0.rou.xml"
    out.parent.mkdir()
    args = _args(net, add, out.parent)
    assert not dc.run_cached(
        args, _tool(out, calls, good), inputs=[net, add], outputs=[out], version="v"
    )
    [entry] = list(cache_env.iterdir())
    stored, manifest_file = entry / "bg_0.rou.xml", entry / dc.MANIFEST
    manifest = json.loads(manifest_file.read_text())
    if damage == "truncate":
        stored.write_bytes(good[:20])
    elif damage == "same_size":
        stored.write_bytes(good.replace(b"r", b"s", 1))
    elif damage == "delete_file":
        stored.unlink()
    elif damage == "no_manifest":
        manifest_file.unlink()
    elif damage == "bad_json":
        manifest_file.write_text(manifest_file.read_text()[:30])
    elif damage == "wrong_key":
        manifest["key"] = "0" * 64
        manifest_file.write_text(json.dumps(manifest))
    elif damage == "extra_absent":
        manifest["absent"].append("other.xml")
        manifest_file.write_text(json.dumps(manifest))
    out.unlink()
    assert not dc.run_cached(
        args, _tool(out, calls, good), inputs=[net, add], outputs=[out], version="v"
    )
    assert len(calls) == 2 and out.read_bytes() == good  # regenerated, never the bad bytes
    # The entry was replaced by a valid one: the next call is a hit.
    out.unlink()
    assert dc.run_cached(
        args, _tool(out, calls, good), inputs=[net, add], outputs=[out], version="v"
    )
    assert len(calls) == 2 and out.read_bytes() == good
    assert [p.name for p in cache_env.iterdir()] == [entry.name]  # no trash or staging left


_WRITER = textwrap.dedent("""
    import pathlib, sys, time
    from rdv_sumo.worlds.sumo import demand_cache as dc
    net, add, work, go = map(pathlib.Path, sys.argv[1:5])
    work.mkdir()
    out = work / "bg_0.rou.xml"
    args = ["tool", "--net-file", str(net), "--additional-files", f"{add},{net}",
            "--route-file", str(out), "--seed", "7"]
    while not go.exists():
        time.sleep(0.005)
    def run():
        time.sleep(0.3)  # both writers are past the lookup before either publishes
        with open(out, "wb") as fh:
            for i in range(2000):
                fh.write(b"<vehicle id='%d'/>\\n" % i)
    hit = dc.run_cached(args, run, inputs=[net, add], outputs=[out], version="v")
    print("hit" if hit else "miss")
""")


def test_two_processes_racing_on_one_key_give_one_valid_entry(tmp_path, cache_env) -> None:
    net, add = _inputs(tmp_path)
    go = tmp_path / "go"
    script = tmp_path / "writer.py"
    script.write_text(_WRITER)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(net), str(add), str(tmp_path / f"w{k}"), str(go)],
            env=env,
            stdout=subprocess.PIPE,
            text=True,
        )
        for k in range(2)
    ]
    time.sleep(1.0)  # both started and waiting
    go.touch()
    results = [p.communicate(timeout=60)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert results == ["miss", "miss"]  # both ran the tool: a real race
    expected = b"".join(b"<vehicle id='%d'/>\n" % i for i in range(2000))
    for k in range(2):
        assert (tmp_path / f"w{k}" / "bg_0.rou.xml").read_bytes() == expected
    entries = list(cache_env.iterdir())
    assert len(entries) == 1 and not entries[0].name.startswith(".")  # no staging left over
    out = tmp_path / "w2" / "bg_0.rou.xml"
    out.parent.mkdir()
    calls: list[int] = []
    assert dc.run_cached(
        _args(net, add, out.parent),
        _tool(out, calls),
        inputs=[net, add],
        outputs=[out],
        version="v",
    )
    assert not calls and out.read_bytes() == expected


# --- with SUMO ---------------------------------------------------------------------------------


@pytest.mark.sumo
def test_two_workers_generating_the_same_berlin_demand_at_once(tmp_path, cache_env) -> None:
    """Real randomTrips in two processes on one key: one entry, both route files identical."""
    script = tmp_path / "gen.py"
    script.write_text(
        textwrap.dedent("""
        import pathlib, sys, time
        from rdv_sumo.worlds.sumo.networks import resolve_network
        from rdv_sumo.worlds.sumo.config import DemandConfig, DriverConfig, TargetConfig
        from rdv_sumo.worlds.sumo.demand import (draw_drivers, draw_target_driver,
                                                 generate_background, write_driver_files)
        import numpy as np
        work, go = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
        work.mkdir()
        cfg = DriverConfig()
        rng = np.random.default_rng([5, 1])
        drivers = draw_drivers(cfg, rng)
        pop, _ = write_driver_files(work, cfg, drivers, draw_target_driver(drivers, TargetConfig(), rng))
        while not go.exists():
            time.sleep(0.005)
        routes = generate_background(resolve_network("berlin_adlershof"),
                                     DemandConfig(periods=((0.0, 600.0, 600.0),)), pop, work, 5)
        print(len(routes))
    """)
    )
    go = tmp_path / "go"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(tmp_path / f"w{k}"), str(go)],
            env=env,
            stdout=subprocess.PIPE,
            text=True,
        )
        for k in range(2)
    ]
    time.sleep(3.0)
    go.touch()
    outs = [p.communicate(timeout=300)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0] and outs == ["1", "1"]
    a, b = (tmp_path / f"w{k}" / "background_0.rou.xml" for k in range(2))
    assert a.read_bytes().count(b"<vehicle") > 10
    assert _without_header(a) == _without_header(b)
    assert len([p for p in cache_env.iterdir() if not p.name.startswith(".")]) == 1


def _without_header(path: pathlib.Path) -> bytes:
    """The route file without XML comments (randomTrips writes its options, with the work
    directory's paths, into a comment)."""
    return re.sub(rb"<!--.*?-->", b"", path.read_bytes(), flags=re.S)


@pytest.mark.sumo
def test_berlin_summary_is_identical_cold_warm_and_without_cache(
    tmp_path, cache_env, monkeypatch
) -> None:
    from rdv_sumo.cli.main import main
    from rdv_sumo.worlds.sumo import demand as sumo_demand
    from rdv_sumo.worlds.sumo import route as sumo_route

    tool_runs: list[str] = []
    for module in (sumo_demand, sumo_route):
        real = module.run_sumo_tool

        def counting(args, what, *a, _real=real, **kw):
            tool_runs.append(what)
            return _real(args, what, *a, **kw)

        monkeypatch.setattr(module, "run_sumo_tool", counting)

    summaries = {}
    for label, flags in [("cold", []), ("warm", []), ("off", ["--no-cache"])]:
        tool_runs.clear()
        out = tmp_path / label
        assert (
            main(["run", str(BERLIN), "--seed", "4", "--no-figures", "--out", str(out), *flags])
            == 0
        )
        summaries[label] = (out / "summary.json").read_bytes()
        if label == "warm":
            assert tool_runs == []  # neither randomTrips nor duarouter ran
        else:
            assert any(w.startswith("randomTrips") for w in tool_runs) and "duarouter" in tool_runs
        if label == "cold":
            entries = sorted(p.name for p in cache_env.iterdir())
            assert len(entries) == 2  # the background demand and the target's route
    assert dc.NO_CACHE_ENV_VAR not in os.environ  # --no-cache does not outlive the command
    assert summaries["cold"] == summaries["warm"] == summaries["off"]
    assert json.loads(summaries["cold"])["outcome"] in ("rendezvous", "abort", "failure")
    # --no-cache neither read nor wrote the cache.
    assert sorted(p.name for p in cache_env.iterdir()) == entries


@pytest.mark.sumo
def test_batch_no_cache_reaches_the_pool_workers(tmp_path, cache_env) -> None:
    """`rdv-sumo batch --no-cache` turns the cache off in the (spawned) worker processes too;
    without it the workers fill the cache; the rows are the same."""
    import pandas as pd

    from rdv_sumo.batch.rows import TIMING_COLUMNS, read_rows
    from rdv_sumo.cli.main import main

    sweep = tmp_path / "one.toml"
    sweep.write_text(f'name = "one"\nbase = "{BERLIN}"\n[grid]\nseed = [2]\n')
    rows = {}
    for label, flags in [("off", ["--no-cache"]), ("on", [])]:
        out = tmp_path / label
        assert (
            main(
                ["batch", str(sweep), "--workers", "1", "--no-progress", "--out", str(out), *flags]
            )
            == 0
        )
        rows[label] = read_rows(out).drop(columns=list(TIMING_COLUMNS))
        entries = [p for p in cache_env.iterdir()] if cache_env.exists() else []
        assert len(entries) == (0 if label == "off" else 2)
    pd.testing.assert_frame_equal(rows["off"], rows["on"])
    assert rows["on"]["outcome"].iloc[0] != "error"


# --- the setting travels with each batch task (remote workers) ---------------------------------

PAPER = REPO / "scenarios" / "paper_high_risk.toml"


def _cache_state_runner(task) -> dict:
    """A mission runner for the tests: reports whether the demand cache is on in the worker."""
    return {"outcome": "rendezvous", "reason": "test", "cache_on": dc.enabled()}


def _remote_like_task(task) -> dict:
    """The batch task function as a remote worker runs it: an environment of its own, without
    the RDV_SUMO_NO_CACHE of the process that runs the batch."""
    from rdv_sumo.batch.engines import run_task

    os.environ.pop(dc.NO_CACHE_ENV_VAR, None)
    return run_task(task, runner=_cache_state_runner)


def _cache_on_column(out: pathlib.Path) -> list[bool]:
    from rdv_sumo.batch.rows import read_rows

    rows = read_rows(out).sort_values("task_id")
    assert rows["error"].isna().all(), rows["error"].tolist()
    return [json.loads(x)["cache_on"] for x in rows["extra_json"]]


def test_run_task_turns_the_cache_off_for_a_no_cache_task() -> None:
    import dataclasses

    from rdv_sumo.batch.engines import run_task
    from rdv_sumo.batch.sweep import parse_sweep

    sweep = parse_sweep({"name": "t", "base": str(PAPER), "grid": {"seed": [0]}}, REPO, where="t")
    [task] = sweep.tasks
    assert task.no_cache is False
    on = run_task(task, runner=_cache_state_runner)
    off = run_task(dataclasses.replace(task, no_cache=True), runner=_cache_state_runner)
    assert json.loads(on["extra_json"])["cache_on"] is True
    assert json.loads(off["extra_json"])["cache_on"] is False
    assert dc.NO_CACHE_ENV_VAR not in os.environ  # restored after the mission
    # The flag is how a task runs, not what it is: same id, same row otherwise.
    assert dataclasses.replace(task, no_cache=True).task_id == task.task_id
    del on["extra_json"], off["extra_json"], on["wall_time_s"], off["wall_time_s"]
    assert on == off


def test_no_cache_reaches_workers_that_do_not_inherit_the_environment(tmp_path) -> None:
    """run_batch stamps every task when the cache is off in the batch's process (what
    `--no-cache` sets), so a worker with an environment of its own (a Dask worker on another
    host; here a local pool whose task function drops the variable) runs with the cache off."""
    from rdv_sumo.batch.engines import LocalEngine
    from rdv_sumo.batch.run import run_batch
    from rdv_sumo.batch.sweep import parse_sweep

    sweep = parse_sweep(
        {"name": "t", "base": str(PAPER), "grid": {"seed": [0, 1]}}, REPO, where="t"
    )
    runs = {
        "on": {},
        "explicit": {"no_cache": True},  # run_batch(no_cache=True), the environment untouched
    }
    for label, kwargs in runs.items():
        engine = LocalEngine(1, _remote_like_task)
        run_batch(sweep, tmp_path / label, engine=engine, progress=False, **kwargs)
        assert dc.NO_CACHE_ENV_VAR not in os.environ
    with dc.disabled():  # what `rdv-sumo batch --no-cache` does around run_batch
        run_batch(sweep, tmp_path / "env", engine=LocalEngine(1, _remote_like_task), progress=False)
    assert _cache_on_column(tmp_path / "on") == [True, True]
    assert _cache_on_column(tmp_path / "explicit") == [False, False]
    assert _cache_on_column(tmp_path / "env") == [False, False]


@pytest.mark.sumo
def test_batch_no_cache_reaches_dask_workers_started_before_it(tmp_path, cache_env) -> None:
    """`rdv-sumo batch --scheduler ADDRESS --no-cache`: the cluster's workers were started
    without RDV_SUMO_NO_CACHE, yet they neither read nor write the cache; without the flag they
    fill it; the rows are the same."""
    distributed = pytest.importorskip("distributed")
    import pandas as pd

    from rdv_sumo.batch.rows import TIMING_COLUMNS, read_rows
    from rdv_sumo.cli.main import main

    sweep = tmp_path / "one.toml"
    sweep.write_text(f'name = "one"\nbase = "{BERLIN}"\n[grid]\nseed = [2]\n')
    rows = {}
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        for label, flags in [("off", ["--no-cache"]), ("on", [])]:
            out = tmp_path / label
            argv = [
                "batch",
                str(sweep),
                "--scheduler",
                cluster.scheduler_address,
                "--no-progress",
                "--out",
                str(out),
                *flags,
            ]
            assert main(argv) == 0
            rows[label] = read_rows(out).drop(columns=list(TIMING_COLUMNS))
            entries = list(cache_env.iterdir()) if cache_env.exists() else []
            assert len(entries) == (0 if label == "off" else 2), label
    pd.testing.assert_frame_equal(rows["off"], rows["on"])
    assert rows["on"]["outcome"].iloc[0] != "error"
