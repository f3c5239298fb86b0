"""The compiled planner: C code from CasADi, cached by its source, the same numbers as the
interpreted planner; and the route's and ψ's tables as parameters, so that the code depends on
their sizes only."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from rdv_sumo.compiled import CachedCompiler, find_compiler
from rdv_sumo.core.ocp import build_problem
from rdv_sumo.core.path import LinePath, PolylinePath
from rdv_sumo.core.planner import Compiler, PlanInputs, PlannerConfig, RendezvousPlanner
from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.core.regression import PolynomialBasis, make_psi
from rdv_sumo.core.uas import UASConfig

from conftest import BASIS, PROFILE, paper_regression

needs_compiler = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")


PSI = make_psi(BASIS, PROFILE, horizon_s=1000.0)


def _planner(config: PlannerConfig | None = None, compiler: Compiler | None = None):
    """The paper-road planner of `conftest.paper_planner`, handed `compiler`."""
    return RendezvousPlanner(
        config or PlannerConfig(), UASConfig(), LinePath(), PSI, BASIS.dim, compiler=compiler
    )


def _problems(n: int = 12) -> list[PlanInputs]:
    """A paper-road sequence: the UAS waiting, the car advancing, the posterior learning."""
    blr, rng = paper_regression(0)
    out = []
    for k in range(n):
        inputs = PlanInputs((500.0, 0.0), 7900.0 - 20.0 * k, 10.0 * k, float(k), blr.posterior)
        out.append(inputs)
        blr.update(10.0 * (1 - k / 200.0), 11.0 + rng.normal(0.0, 3.0))
    return out


def _fields(plan) -> tuple:
    return (
        plan.ok,
        plan.status,
        plan.decision_z.tobytes(),
        plan.waypoints_m.tobytes(),
        plan.energies_J.tobytes(),
        plan.rendezvous_theta_m,
        plan.rendezvous_var_m2,
        plan.objective,
        plan.iterations,
    )


@needs_compiler
# How many of the twelve the SQP takes depends on the CPU's last bits (at least 8 where the
# test was written, 6 on an AMD EPYC); half of them shows the fast path at work.
@pytest.mark.parametrize(("kind", "fast_at_least"), [("risk_aware", 6), ("robust", 0)])
def test_the_compiled_planner_gives_the_interpreted_numbers(tmp_path, kind, fast_at_least):
    """(The robust rows defeat the SQP on this road: its Ipopt fallbacks must agree too.)"""
    config = PlannerConfig(kind=kind)
    compiled = _planner(config, CachedCompiler(tmp_path))
    interpreted = _planner(config)
    assert compiled.compiled and not interpreted.compiled
    fast = 0
    for inputs in _problems():
        a, b = compiled.solve(inputs), interpreted.solve(inputs)
        assert _fields(a) == _fields(b)
        fast += a.status.startswith("sqp:")
    assert fast >= fast_at_least  # the compiled fast path did the work


@needs_compiler
def test_a_compiled_problem_is_taken_from_the_cache_the_second_time(tmp_path):
    compiler = CachedCompiler(tmp_path)
    _planner(compiler=compiler)
    assert compiler.compiled == 2 and compiler.loaded == 0 and compiler.compile_s > 0
    spent = compiler.compile_s
    _planner(compiler=compiler)
    assert compiler.compiled == 2 and compiler.loaded == 2 and compiler.compile_s == spent
    assert len(list(tmp_path.glob("*.so"))) == 2


def test_without_a_compiler_the_planner_runs_interpreted(tmp_path, monkeypatch):
    planner = _planner(compiler=CachedCompiler(tmp_path, compiler=None))
    assert not planner.compiled
    assert planner.solve(_problems(1)[0]).ok
    monkeypatch.setenv("RDV_SUMO_NO_COMPILE", "1")
    assert not CachedCompiler(tmp_path).available


def test_a_broken_compiler_means_interpreted_not_an_error(tmp_path):
    planner = _planner(compiler=CachedCompiler(tmp_path, compiler="/bin/false"))
    assert not planner.compiled and planner.solve(_problems(1)[0]).ok


def test_the_parametric_psi_spline_has_the_constant_one_s_numbers():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 300.0)
    psi = make_psi(PolynomialBasis(1), TabulatedProfile(t, rng.uniform(2, 15, t.size)), 250.0)
    x, table = ca.SX.sym("t"), ca.SX.sym("table", psi.table.size)
    const, param = psi.cumulative_ca(x), psi.cumulative_ca(x, table)
    f1 = ca.Function("f1", [x], [const, ca.jacobian(const, x), ca.hessian(ca.sumsqr(const), x)[0]])
    f2 = ca.Function(
        "f2", [x, table], [param, ca.jacobian(param, x), ca.hessian(ca.sumsqr(param), x)[0]]
    )
    for tv in np.concatenate([rng.uniform(-20.0, 320.0, 300), psi.t_grid_s[::7]]):
        for a, b in zip(f1(tv), f2(tv, psi.table), strict=True):
            assert np.array_equal(np.array(a), np.array(b)), tv


def test_the_problem_depends_on_the_table_sizes_not_on_the_route_or_the_speeds():
    """Two cars on routes of different lengths (within one table size) with different speed
    profiles on grids of different lengths: the same CasADi problem, so the same compiled
    code serves both."""
    sources = []
    for scale, corner, horizon in ((0.75, 400.0, 300.0), (0.9, 700.0, 420.0)):
        t = np.arange(0.0, horizon + 100.0)
        road = PolylinePath(np.array([[0.0, 0.0], [500.0, 0.0], [500.0, corner]]))
        psi = make_psi(BASIS, TabulatedProfile(t, scale * (8.0 + np.sin(t / 30.0))), horizon)
        problem = build_problem(200.0, 1e-3, False, UASConfig(), road, psi, BASIS.dim)
        gen = ca.CodeGenerator("evaluate.c", {"with_header": False})
        gen.add(problem.evaluate)
        sources.append(gen.dump())
        assert road.table.size == 9 + 3 + 8 * 256  # (900 or 1200 m) / 5 m: 256 intervals
    assert sources[0] == sources[1]


def _city(corner: tuple[float, float], scale: float):
    t = np.arange(0.0, 500.0)
    road = PolylinePath(np.array([[0.0, 0.0], [600.0, 0.0], list(corner)]))
    profile = TabulatedProfile(t, scale * (8.0 + 2.0 * np.sin(t / 25.0)))
    return road, make_psi(BASIS, profile, 400.0)


def _city_problems(n: int = 8) -> list[PlanInputs]:
    blr, _ = paper_regression(1)
    return [
        PlanInputs((500.0, 300.0), 7000.0 - 30.0 * k, 8.0 * k, float(k), blr.posterior)
        for k in range(n)
    ]


@pytest.mark.parametrize("compiled", [True, False])
def test_a_planner_forked_onto_another_route_plans_as_one_built_for_it(tmp_path, compiled):
    """A fleet builds one problem per table size: forked onto another car's route and
    profile, a planner gives exactly the plans of a planner built for that route (compiled:
    on the same library; interpreted: on the route's own numbers)."""
    if compiled and find_compiler() is None:
        pytest.skip("no C compiler")
    compiler = CachedCompiler(tmp_path) if compiled else None
    (road_a, psi_a), (road_b, psi_b) = _city((600.0, 700.0), 1.0), _city((900.0, 700.0), 1.1)
    uas, config = UASConfig(), PlannerConfig(kind="risk_aware")

    def build(road, psi):
        return RendezvousPlanner(config, uas, road, psi, BASIS.dim, compiler=compiler)

    base, fresh = build(road_a, psi_a), build(road_b, psi_b)
    fork = base.fork(uas, road_b, psi_b)
    assert fork.compiled is compiled and fork.path is road_b and fork.psi is psi_b
    if compiled:
        assert compiler.compiled == 2  # the second planner's library came from the cache
    fast = 0
    for inputs in _city_problems():
        a, b = fork.solve(inputs), fresh.solve(inputs)
        assert a.ok and _fields(a) == _fields(b)
        fast += a.status.startswith("sqp:")
        assert base.solve(inputs).rendezvous_theta_m != a.rendezvous_theta_m  # not route A's
    assert fast >= 6
    short = PolylinePath(np.array([[0.0, 0.0], [100.0, 0.0]]))
    with pytest.raises(ValueError, match="table of another size"):
        base.fork(uas, short)


@needs_compiler
def test_the_compiled_solver_keeps_the_configured_iteration_limit(tmp_path):
    """max_iterations reaches the compiled SQP (its limit is written into the code)."""
    counts = []
    for limit in (100, 2):
        planner = _planner(PlannerConfig(max_iterations=limit), CachedCompiler(tmp_path))
        inputs = _problems(1)[0]
        start = {"x0": planner.initial_guess(inputs)}
        stats = planner._solve_sqp(planner.parameters(inputs), False, start)[4]
        counts.append(stats["iter_count"])
    assert counts[0] > 2 and counts[1] == 2, counts
