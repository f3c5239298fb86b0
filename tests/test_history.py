"""Historical profiles from SUMO probe traces: what the profile measures, determinism, the files,
and how a mission uses (or refuses) them.

The SUMO tests drive the `corridor` network (a straight 1.2 km main road with side streets, one
speed limit, priority junctions, no traffic lights) with few, short runs.  Its drivers have
sigma = 0: Krauss dawdling would lower every cruise speed by about sigma · accel · Δt / 2 (4 %
at the defaults), which is SUMO's driver model, not the profile's doing.
"""

from __future__ import annotations

import json
import math
import pathlib
import re
import tomllib

import numpy as np
import pandas as pd
import pytest

from rdv_sumo.cli import main as cli
from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.core.regression import PolynomialBasis
from rdv_sumo.history.fit import (
    TimeBin,
    bin_for,
    build_profile,
    fit_prior,
    prior_from_fits,
    probe_fits,
    tabulated,
    time_bins,
)
from rdv_sumo.history.probes import plan_runs, run_seeds
from rdv_sumo.history.store import (
    History,
    HistoryFileError,
    read_history,
    write_history,
)
from rdv_sumo.mission import profiles
from rdv_sumo.mission.build import make_world, run_scenario
from rdv_sumo.mission.profiles import prior_for_mission, profile_for_mission
from rdv_sumo.mission.scenario import ScenarioError, apply_overrides, load_scenario

REPO = pathlib.Path(__file__).resolve().parent.parent
LIMIT_MPS = 13.89  # the corridor's one speed limit
CORRIDOR = {
    "name": "corridor",
    "sumo.network": "corridor",
    "sumo.warmup_s": 200.0,
    "sumo.target.origin_edge": "A0B0",
    "sumo.target.destination_edge": "D0E0",
    "sumo.drivers.sigma_min": 0.0,
    "sumo.drivers.sigma_max": 0.0,
    "sumo.demand.periods": [],
    "uas.start_m": [600.0, 150.0],
    "uas.landing_m": [600.0, 150.0],
    "uas.abort_m": [600.0, 150.0],
    "history": {"kind": "file", "file": "corridor.parquet"},
    # the corridor has no fitted network spread: the paper's model, whose variance needs none
    "regression.model": "paper",
    "planner.variance_weight": 1.0,
}
BUSY_PERIODS = [[0.0, 1800.0, 1800.0]]  # veh/h: cars stop behind left-turners
SMALL = ["--probes", "3", "--probe-spacing", "90", "--no-progress"]


@pytest.fixture(scope="module", autouse=True)
def network_cache(tmp_path_factory: pytest.TempPathFactory):
    """Generated networks go to a temporary cache, not the user's home (the worker processes
    inherit the variable)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RDV_SUMO_CACHE", str(tmp_path_factory.mktemp("net-cache")))
        yield


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float, str)):
        return json.dumps(value)
    return "[" + ", ".join(_toml_value(v) for v in value) + "]"


def _toml(table: dict, prefix: str = "") -> list[str]:
    lines = [f"{k} = {_toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    for key, value in table.items():
        if isinstance(value, dict):
            lines += ["", f"[{prefix}{key}]", *_toml(value, f"{prefix}{key}.")]
    return lines


def write_scenario(path: pathlib.Path, **changes) -> pathlib.Path:
    """scenarios/grid.toml moved to the corridor (CORRIDOR), with dotted-key `changes`."""
    with open(REPO / "scenarios" / "grid.toml", "rb") as fh:
        data = tomllib.load(fh)
    overrides = {**CORRIDOR, **{k.replace("__", "."): v for k, v in changes.items()}}
    path.write_text("\n".join(_toml(apply_overrides(data, overrides))) + "\n")
    return path


def make(scenario: pathlib.Path, out: pathlib.Path, runs: int, *extra: str) -> History:
    assert (
        cli.main(["history", str(scenario), "--runs", str(runs), "--out", str(out), *SMALL, *extra])
        == 0
    )
    return read_history(out)


@pytest.fixture(scope="module")
def free(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """No background traffic: 8 runs × 3 probes in this process."""
    d = tmp_path_factory.mktemp("free")
    scenario = write_scenario(d / "free.toml")
    out = d / "free.parquet"
    return {"scenario": scenario, "out": out, "history": make(scenario, out, 8, "--workers", "1")}


@pytest.fixture(scope="module")
def busy(tmp_path_factory: pytest.TempPathFactory) -> History:
    """The same drivers among 1800 veh/h of background traffic, on two worker processes."""
    d = tmp_path_factory.mktemp("busy")
    return make(
        write_scenario(d / "busy.toml", sumo__demand__periods=BUSY_PERIODS),
        d / "busy.parquet",
        6,
        "--workers",
        "2",
    )


def cruise(h: History, t_from: float = 15.0, t_to: float | None = None) -> pd.DataFrame:
    """Time rows after the acceleration while every probe is still on the road."""
    rows = h.profile[(h.profile["kind"] == "time") & (h.profile["bin"] == 0)]
    n = h.traces.groupby(["run", "probe"]).ngroups
    end = rows[rows["count"] == n]["t_s"].max() if t_to is None else t_to
    return rows[(rows["t_s"] >= t_from) & (rows["t_s"] <= end)]


def probe_factors(h: History) -> np.ndarray:
    return h.traces.groupby(["run", "probe"])["speed_factor"].first().to_numpy()


# --- what the profile measures (SUMO) --------------------------------------------------------


@pytest.mark.sumo
def test_free_flow_speed_is_limit_times_speed_factor(free: dict) -> None:
    h = free["history"]
    factors = probe_factors(h)
    assert len(factors) == 24 and set(h.traces["event"]) == {"arrived"}
    window = cruise(h)
    assert len(window) >= 40  # 15 s … ≈ 75 s after departure
    expected = LIMIT_MPS * factors.mean()
    assert np.all(np.abs(window["mean_mps"] / expected - 1.0) < 0.02)
    # The spread is the drivers' speed factors: limit × their standard deviation ...
    assert np.all(np.abs(window["std_mps"] / (LIMIT_MPS * factors.std(ddof=1)) - 1.0) < 0.02)
    # ... which is the vType distribution's (speed_factor_std = 0.1, 24 draws).
    assert window["std_mps"].mean() == pytest.approx(LIMIT_MPS * 0.1, rel=0.35)
    # The acceleration from rest is in the profile too: 0 at the first step, 2.6 m/s² after.
    first = h.tabulated(0)
    assert first.mean(1.0) == pytest.approx(0.0, abs=1e-9)
    assert first.mean(3.0) - first.mean(2.0) == pytest.approx(2.6, rel=0.05)
    # In space: the same cruise speed along the road.
    space = h.profile[(h.profile["kind"] == "theta") & (h.profile["theta_m"].between(200, 1100))]
    assert np.all(np.abs(space["mean_mps"] / expected - 1.0) < 0.02)


@pytest.mark.sumo
def test_traffic_lowers_the_mean_and_widens_the_spread(free: dict, busy: History) -> None:
    quiet = free["history"]
    end = min(cruise(quiet)["t_s"].max(), cruise(busy)["t_s"].max())
    a, b = cruise(quiet, t_to=end), cruise(busy, t_to=end)
    # Same drivers' distribution; the ratio to the probes' own factors removes their draw.
    mean_a = a["mean_mps"].mean() / probe_factors(quiet).mean()
    mean_b = b["mean_mps"].mean() / probe_factors(busy).mean()
    assert mean_b < 0.97 * mean_a
    assert b["std_mps"].mean() > 1.3 * a["std_mps"].mean()
    travel = {
        name: h.traces.groupby(["run", "probe"])["t_s"].last().mean()
        for name, h in (("quiet", quiet), ("busy", busy))
    }
    assert travel["busy"] > travel["quiet"]


# --- determinism -----------------------------------------------------------------------------


@pytest.mark.sumo
def test_same_seed_same_file_whatever_the_workers(free: dict, tmp_path: pathlib.Path) -> None:
    again = tmp_path / "again.parquet"
    make(free["scenario"], again, 8, "--workers", "2", "--no-plot")
    assert again.read_bytes() == free["out"].read_bytes()
    assert not again.with_suffix(".png").exists() and free["out"].with_suffix(".png").is_file()
    other = make(free["scenario"], tmp_path / "other.parquet", 8, "--seed", "1", "--workers", "1")
    assert other.meta["run_seeds"] == run_seeds(1, 8) != free["history"].meta["run_seeds"]
    assert not other.traces.equals(free["history"].traces)


def test_run_seeds_and_departures_follow_the_seed() -> None:
    bins = (TimeBin(0.0, math.inf, 0.0),)
    sampled, runs = plan_runs(bins, 300.0, 4, 7, 3, 60.0, 0.5)
    assert sampled == bins and [r.index for r in runs] == [0, 1, 2, 3]
    assert [r.seed for r in runs] == run_seeds(7, 4) and len(set(run_seeds(7, 4))) == 4
    for r in runs:
        assert 300.0 <= r.depart_s[0] <= 360.5 and r.depart_s[0] * 2 == int(r.depart_s[0] * 2)
        assert np.allclose(np.diff(r.depart_s), 60.0)
    assert plan_runs(bins, 300.0, 4, 7, 3, 60.0, 0.5)[1] == runs
    assert plan_runs(bins, 300.0, 4, 8, 3, 60.0, 0.5)[1] != runs


# --- the mission's side ----------------------------------------------------------------------


@pytest.mark.sumo
def test_missing_profile_says_how_to_make_it(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = write_scenario(tmp_path / "corridor.toml")
    run_args = ["run", str(scenario), "--out", str(tmp_path / "run"), "--no-figures"]
    assert cli.main(run_args) == 2
    out = capsys.readouterr().out
    assert "outcome    error" in out and f"{tmp_path / 'corridor.parquet'} does not exist" in out
    assert f"make it with `rdv-sumo history {scenario}`" in out and "make_if_missing" in out
    # Doing what it says (with fewer runs) makes the file the mission then flies with.
    assert cli.main(["history", str(scenario), "--runs", "2", *SMALL]) == 0
    assert (tmp_path / "corridor.parquet").is_file() and (tmp_path / "corridor.png").is_file()
    assert cli.main(run_args) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["outcome"] != "error" and summary["network"] == "corridor"


@pytest.mark.sumo
def test_make_if_missing_makes_the_profile(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(profiles, "DEFAULT_RUNS", 2)
    scenario = load_scenario(
        write_scenario(
            tmp_path / "auto.toml",
            history={"kind": "file", "file": "profiles/auto.parquet", "make_if_missing": True},
        )
    )
    world = make_world(scenario, seed=0)
    profile = profile_for_mission(scenario, world)
    made = read_history(tmp_path / "profiles" / "auto.parquet")
    assert isinstance(profile, TabulatedProfile) and made.meta["runs"] == 2
    assert np.array_equal(profile.mean_mps, made.tabulated(0).mean_mps)
    err = capsys.readouterr().err
    assert "is missing; making it from 2 SUMO runs" in err and "history runs" in err


@pytest.mark.sumo
def test_profile_for_another_route_or_network_is_refused(
    free: dict, tmp_path: pathlib.Path
) -> None:
    file = str(free["out"])
    shorter = load_scenario(
        write_scenario(
            tmp_path / "short.toml",
            history={"kind": "file", "file": file},
            sumo__target__destination_edge="C0D0",
        )
    )
    result = run_scenario(shorter, seed=0)
    assert result.summary["outcome"] == "error"
    assert re.search(
        r"made for another route \(4 edges, A0B0 → D0E0\) than this scenario's "
        r"\(3 edges, A0B0 → C0D0\); make one for this scenario with `rdv-sumo "
        r"history .*short\.toml`$",
        result.summary["reason"],
    )
    grid = load_scenario(
        write_scenario(
            tmp_path / "grid.toml",
            history={"kind": "file", "file": file},
            sumo__network="grid",
            sumo__target__origin_edge="A1B1",
            sumo__target__destination_edge="C2C3",
        )
    )
    with pytest.raises(
        ScenarioError,
        match=r"made on network 'corridor' \(corridor-.*\.net\.xml"
        r"\), but this scenario drives on 'grid'",
    ):
        profile_for_mission(grid, make_world(grid, seed=0))


@pytest.mark.sumo
def test_mission_prior_from_the_history(free: dict, tmp_path: pathlib.Path) -> None:
    scenario = load_scenario(
        write_scenario(
            tmp_path / "prior.toml",
            history={"kind": "file", "file": str(free["out"])},
            regression__prior_source="history",
        )
    )
    world = make_world(scenario, seed=0)
    h = free["history"]
    stored = prior_for_mission(scenario, world, PolynomialBasis(1))
    assert np.array_equal(stored.mean, h.meta["bins"][0]["prior_mean"])
    # Free flow: at the cruise speed h of the mean profile the prior's speed wᵀφ(h) is h on
    # average, and spreads as the drivers' speed factors do.
    factors = probe_factors(h)
    h_cruise = cruise(h)["mean_mps"].mean()
    phi = PolynomialBasis(1).phi(h_cruise)[0]
    assert phi @ stored.mean == pytest.approx(h_cruise, rel=0.01)
    assert math.sqrt(phi @ stored.cov @ phi) == pytest.approx(
        LIMIT_MPS * factors.std(ddof=1), rel=0.1
    )
    # Another basis: fitted again from the stored traces.
    quadratic = prior_for_mission(scenario, world, PolynomialBasis(2))
    assert quadratic.mean.shape == (3,) and quadratic.cov.shape == (3, 3)
    assert np.all(np.linalg.eigvalsh(quadratic.cov) > 0)
    # And the whole mission flies with it.
    assert run_scenario(scenario, seed=0).summary["outcome"] != "error"


@pytest.mark.sumo
def test_time_of_day_bins_and_the_missions_bin(tmp_path: pathlib.Path) -> None:
    periods = [[0.0, 300.0, 200.0], [300.0, 1500.0, 1800.0]]
    path = write_scenario(tmp_path / "day.toml", sumo__demand__periods=periods)
    h = make(path, tmp_path / "corridor.parquet", 2, "--probes", "2", "--workers", "1")
    assert [(b.begin_s, b.end_s, b.vehicles_per_hour) for b in h.bins] == [
        (0.0, 300.0, 200.0),
        (300.0, 1500.0, 1800.0),
    ]
    assert h.meta["run_bins"] == [0, 1] and [b["probes"] for b in h.meta["bins"]] == [2, 2]
    assert 200.0 <= h.meta["run_depart_s"][0][0] <= 300.0
    assert 300.0 <= h.meta["run_depart_s"][1][0] <= 1500.0
    for warmup, expected in ((200.0, 0), (400.0, 1)):
        scenario = load_scenario(path, overrides={"sumo.warmup_s": warmup})
        profile = profile_for_mission(scenario, make_world(scenario, seed=0))
        assert np.array_equal(profile.mean_mps, h.tabulated(expected).mean_mps)


# --- profile building by hand (no SUMO) ------------------------------------------------------


def synthetic_traces(
    speeds: dict[tuple[int, int], np.ndarray], bin_of_run=lambda r: 0, dt: float = 1.0
) -> pd.DataFrame:
    """Traces with θ̇ as given (one array per (run, probe)), θ integrated from 0."""
    frames = []
    for (run, probe), v in speeds.items():
        t = dt * np.arange(1, len(v) + 1)
        frames.append(
            pd.DataFrame(
                {
                    "run": run,
                    "probe": probe,
                    "bin": bin_of_run(run),
                    "depart_s": 100.0 * run,
                    "speed_factor": 1.0,
                    "event": "arrived",
                    "t_s": t,
                    "theta_m": np.concatenate([[0.0], np.cumsum(v[1:] * dt)]),
                    "theta_dot_mps": v,
                }
            )
        )
    return pd.concat(frames, ignore_index=True).astype(
        {"run": "int32", "probe": "int32", "bin": "int32"}
    )


def test_profile_in_time_and_space_by_hand() -> None:
    speeds = {
        (0, 0): np.full(10, 10.0),
        (0, 1): np.full(8, 12.0),
        (1, 0): np.full(4, 14.0),
        (1, 1): np.full(9, 11.0),
    }
    profile = build_profile(synthetic_traces(speeds), min_fraction=0.5, theta_step_m=5.0)
    time_rows = profile[profile["kind"] == "time"]
    # t = 1…4: all four probes; 5…8: three; 9: two (= half, kept); 10: one (dropped).
    assert time_rows["t_s"].tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
    assert time_rows["count"].tolist() == [4] * 4 + [3] * 4 + [2]
    assert time_rows["mean_mps"].iloc[0] == pytest.approx(np.mean([10, 12, 14, 11]))
    assert time_rows["std_mps"].iloc[0] == pytest.approx(np.std([10, 12, 14, 11], ddof=1))
    assert time_rows["mean_mps"].iloc[5] == pytest.approx(11.0)
    assert time_rows["theta_m"].iloc[1] == pytest.approx(np.mean([10, 12, 14, 11]))
    tab = tabulated(profile, 0)
    assert tab.mean(2.5) == pytest.approx(11.75) and tab.std(9.0) == pytest.approx(
        np.std([10, 11], ddof=1)
    )
    space = profile[profile["kind"] == "theta"]
    # Constant speeds: the speed across every cell is the probe's; it reaches θ at θ / v + 1.
    at_35 = space[space["theta_m"] == 35.0].iloc[0]  # the cell 35…40 m: all four cross it
    assert at_35["count"] == 4 and at_35["mean_mps"] == pytest.approx(11.75)
    assert at_35["t_s"] == pytest.approx(np.mean([35 / v + 1 for v in (10, 12, 14, 11)]))
    assert space[space["theta_m"] == 40.0].iloc[0]["count"] == 3
    # The probes reach 90, 84, 42 and 88 m: two cross the cell 80…85 m, one 85…90 m.
    assert space["theta_m"].max() == 80.0


def test_space_profile_counts_the_time_a_car_stood() -> None:
    v = np.array([0.0, 5.0, 10.0, 0.0, 0.0, 0.0, 10.0, 10.0])
    profile = build_profile(synthetic_traces({(0, 0): v, (0, 1): v}), theta_step_m=5.0)
    space = profile[profile["kind"] == "theta"].set_index("theta_m")
    # θ at t = 1…8 s: 0, 5, 15, 15, 15, 15, 25, 35.  It reaches 15 m at 3 s, stands there until
    # 6 s and reaches 20 m at 6.5 s: 5 m in 3.5 s.
    assert space.index.tolist() == [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0]
    assert space["t_s"].tolist() == pytest.approx([1.0, 2.0, 2.5, 3.0, 6.5, 7.0, 7.5])
    assert space["mean_mps"].tolist() == pytest.approx(
        [5.0, 10.0, 10.0, 5.0 / 3.5, 10.0, 10.0, 10.0]
    )
    assert np.all(space["std_mps"] == 0.0) and np.all(space["count"] == 2)


def test_prior_is_mean_and_covariance_of_per_probe_fits() -> None:
    # θ̇_p(t) = c_p g(t) + d_p: the mean profile is h = c̄ g + d̄, so each probe is exactly
    # θ̇_p = (d_p − c_p d̄ / c̄) + (c_p / c̄) h and its least-squares fit is that w.
    g = 8.0 + 4.0 * np.sin(np.arange(60) / 7.0)
    c = np.array([0.9, 1.0, 1.15, 1.05, 0.85])
    d = np.array([0.5, -0.2, 0.1, 0.0, 0.3])
    speeds = {(i // 2, i % 2): c[i] * g + d[i] for i in range(5)}
    traces = synthetic_traces(speeds)
    profile = build_profile(traces, min_fraction=1.0)
    basis = PolynomialBasis(1)
    w = np.column_stack([d - c * d.mean() / c.mean(), c / c.mean()])
    assert np.allclose(probe_fits(traces, {0: tabulated(profile, 0)}, basis), w, atol=1e-9)
    prior = fit_prior(traces, profile, basis, 0)
    centred = w - w.mean(axis=0)
    assert np.allclose(prior.mean, w.mean(axis=0), atol=1e-9)
    assert np.allclose(prior.cov, centred.T @ centred / (len(w) - 1), rtol=1e-6, atol=1e-12)
    # With noise, against the normal equations by hand, and a quadratic basis.
    rng = np.random.default_rng(0)
    noisy = traces.assign(theta_dot_mps=traces["theta_dot_mps"] + rng.normal(0, 1, len(traces)))
    profile = build_profile(noisy, min_fraction=1.0)
    h = tabulated(profile, 0).mean(np.arange(1.0, 61.0))
    x = np.column_stack([np.ones_like(h), h, h**2])
    fits = np.array(
        [
            np.linalg.solve(
                x.T @ x,
                x.T
                @ noisy.loc[
                    noisy["probe"].eq(i % 2) & noisy["run"].eq(i // 2), "theta_dot_mps"
                ].to_numpy(),
            )
            for i in range(5)
        ]
    )
    prior = fit_prior(noisy, profile, PolynomialBasis(2), 0)
    assert np.allclose(prior.mean, fits.mean(axis=0), rtol=1e-6)
    assert np.allclose(prior.cov, np.cov(fits, rowvar=False), rtol=1e-5)
    with pytest.raises(ValueError, match="at least two probes"):
        prior_from_fits(fits[:1])


def test_time_of_day_bins() -> None:
    assert time_bins(()) == (TimeBin(0.0, math.inf, 0.0),)
    assert time_bins(((600.0, 1200.0, 500.0), (0.0, 600.0, 500.0))) == (
        TimeBin(0.0, 1200.0, 500.0),
    )  # the same rate all day: one bin
    bins = time_bins(((600.0, 1200.0, 900.0), (0.0, 600.0, 300.0)), scale=2.0)
    assert bins == (TimeBin(0.0, 600.0, 600.0), TimeBin(600.0, 1200.0, 1800.0))
    assert [bin_for(bins, t) for t in (0.0, 599.0, 600.0, 1500.0)] == [0, 0, 1, 1]
    # Runs take the bins in turn; the first bin is sampled from the warm-up on, each run's
    # probes depart inside its bin.
    sampled, runs = plan_runs(bins, 300.0, 4, 0, 3, 60.0, 1.0)
    assert sampled == bins and [r.bin for r in runs] == [0, 1, 0, 1]
    for r in runs:
        lo = max(bins[r.bin].begin_s, 300.0)
        assert lo <= r.depart_s[0] and r.depart_s[-1] <= bins[r.bin].end_s
    # A bin that is over before the warm-up ends is not sampled.
    three = (TimeBin(0, 100, 0), TimeBin(100, 700, 600), TimeBin(700, 900, 1200))
    assert plan_runs(three, 300.0, 2, 0, 1, 0.0, 1.0)[0] == three[1:]


def test_history_file_round_trip(tmp_path: pathlib.Path) -> None:
    traces = synthetic_traces(
        {
            (0, 0): np.linspace(0, 10, 20),
            (0, 1): np.linspace(0, 12, 20),
            (1, 0): np.linspace(0, 9, 15),
        },
        bin_of_run=lambda r: r % 2,
    )
    traces.loc[traces["run"] == 1, "event"] = "teleported"
    profile = build_profile(traces, min_fraction=1.0)
    meta = {
        "format": "rdv_sumo.history/1",
        "scenario": "x",
        "network": "n",
        "route_length_m": 100.0,
        "runs": 2,
        "sumo_version": "1.28.0",
        "bins": [
            TimeBin(0.0, 60.0, 1.0).to_json()
            | {"prior_mean": [0.0, 1.0], "prior_cov": [[1, 0], [0, 1]]},
            TimeBin(60.0, math.inf, 2.0).to_json()
            | {"prior_mean": [0.0, 1.0], "prior_cov": [[1, 0], [0, 1]]},
        ],
    }
    path = tmp_path / "h.parquet"
    write_history(path, History(profile, traces, meta))
    back = read_history(path)
    assert back.meta == meta and back.bins[1].end_s == math.inf
    pd.testing.assert_frame_equal(back.traces, traces, check_dtype=False)
    pd.testing.assert_frame_equal(back.profile, profile, check_dtype=False)
    assert back.bin_for(90.0) == 1 and np.array_equal(back.prior(1).mean, [0.0, 1.0])
    pd.DataFrame({"a": [1]}).to_parquet(tmp_path / "plain.parquet")
    with pytest.raises(HistoryFileError, match="not a history profile"):
        read_history(tmp_path / "plain.parquet")


def test_history_help_names_the_default_output(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["history", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for option in ("--runs", "--seed", "--out", "--workers", "profiles/NAME.parquet"):
        assert option in text


@pytest.mark.sumo
def test_the_profile_file_carries_a_spread_fitted_on_held_out_runs(busy: History) -> None:
    """Traffic makes the car's future spread beyond the regression's own variance: the file
    made among 1800 veh/h holds the fitted σ²_proc, per horizon bin and as (q, τ)."""
    spread = busy.meta["spread"]
    assert spread["scope"] == "route" and spread["held_out"] == "2-fold by run"
    assert spread["speed_var_m2ps2"] > 0.0 and spread["correlation_time_s"] > 0.0
    assert len(spread["bin_horizon_s"]) == len(spread["bin_extra_var_m2"]) >= 3


@pytest.mark.sumo
def test_network_spread_over_random_routes(tmp_path: pathlib.Path, capsys) -> None:
    scenario = write_scenario(tmp_path / "net.toml", sumo__demand__periods=BUSY_PERIODS)
    out = tmp_path / "spread.json"
    assert (
        cli.main(
            [
                "history",
                str(scenario),
                "--network-spread",
                "--routes",
                "2",
                "--runs",
                "1",
                "--out",
                str(out),
                *SMALL,
            ]
        )
        == 0
    )
    stored = json.loads(out.read_text())
    assert stored["scope"] == "network" and stored["routes"] == 2 and stored["probes"] >= 2
    assert stored["speed_var_m2ps2"] >= 0.0 and stored["correlation_time_s"] > 0.0
    assert "registry   spread = {" in capsys.readouterr().out
