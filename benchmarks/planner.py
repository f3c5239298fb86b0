"""Planner solve time: built once, compiled and warm-started vs rebuilt for every solve (as the
paper's code does), over the same sequences of problems recorded from missions on the paper's
road and on Berlin-Adlershof (SUMO).

Both are timed side by side in one run, mission by mission: the warm planner solves the
mission's sequence of problems, as it does in flight, then the rebuilt baseline solves the same
sequence, so machine noise hits both alike.  Timed problem by problem instead (a rebuild
between two warm solves: `ratio_interleaved`), every warm solve starts with its code and data
evicted from the caches by a 20–90 ms rebuild, a cost of the benchmark, not of the planner:
about 0.4 ms on Berlin, three times the solve itself.  Both are reported.
The rebuilt baseline writes the model and creates an Ipopt solver anew (the same options,
interpreted, never compiled) and solves from the heuristic guess; where Ipopt fails from there
it retries from its own previous solution, as any receding-horizon loop would.  The compile
time of each problem shape (from an empty cache) is reported beside the solve times.  The last
line printed is one JSON object with the figures.

    python benchmarks/planner.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from rdv_sumo.compiled import CachedCompiler
from rdv_sumo.core.planner import (
    Plan,
    PlanInputs,
    RendezvousPlanner,
    constraints_hold,
    make_solver,
    plan_from_solution,
)
from rdv_sumo.mission.build import build_mission, load_profile, make_world
from rdv_sumo.mission.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
GROUPS = {"paper": ("paper_low_risk", "paper_high_risk"), "berlin": ("berlin_adlershof",)}


def record_problems(scenario_file: Path, seed: int) -> tuple[list[PlanInputs], object]:
    """Fly one mission and keep the inputs of every deciding-phase solve."""
    scenario = load_scenario(scenario_file)
    world = make_world(scenario, seed)
    mission = build_mission(scenario, world, load_profile(scenario, world))
    recorded: list[PlanInputs] = []
    solve = mission.planner.solve

    def spy(inputs: PlanInputs, committed: bool = False, warm: bool = True):
        if not committed:
            recorded.append(inputs)
        return solve(inputs, committed, warm)

    mission.planner.solve = spy  # type: ignore[method-assign]
    try:
        mission.run()
    finally:
        del mission.planner.solve  # back to the class's method
        world.close()
    return recorded, mission


def rebuilt_solve(
    planner: RendezvousPlanner, inputs: PlanInputs, previous: tuple[np.ndarray, float] | None
) -> Plan:
    """The paper's way: write the model (its numbers as constants) and create the solver anew,
    solve with Ipopt from the heuristic guess; if that fails, from `previous` (z, car clock)
    shifted to now."""
    problem = planner.build(tables_as_parameters=False)
    solver = make_solver(problem, "ipopt", planner.config.max_iterations)
    p = planner.parameters(inputs)[: problem.params.size]  # without the tables
    lbx, ubx, lbg, ubg = planner.bounds(False)
    bounds = dict(p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    starts = [planner.initial_guess(inputs)]
    if previous is not None:
        z = previous[0].copy()
        k = problem.decision.index("t", 0)
        z[k] = max(z[k] - (inputs.car_time_s - previous[1]), planner.config.dwell_time_s)
        starts.append(z)
    for x0 in starts:
        sol = solver(x0=x0, **bounds)
        z, g = np.array(sol["x"]).ravel(), np.array(sol["g"]).ravel()
        ok = bool(solver.stats()["success"]) and constraints_hold(z, g, bounds, 1e-6)
        if ok:
            break
    return plan_from_solution(problem, z, p, ok, "rebuild", 0.0, 0, False)


def compile_time_s(planner: RendezvousPlanner) -> float:
    """Seconds to compile this planner's problem from an empty cache (0 without a compiler)."""
    with tempfile.TemporaryDirectory() as tmp:
        compiler = CachedCompiler(Path(tmp))
        RendezvousPlanner(
            planner.config,
            planner.uas,
            planner.path,
            planner.psi,
            planner.dim,
            planner.confidence_z,
            planner.spread,
            planner.worst_case,
            planner.shape,
            compiler=compiler,
        )
        return compiler.compile_s


def _solve_all(planner: RendezvousPlanner, problems: list[PlanInputs], interleave: bool):
    """Warm and rebuilt solves of `problems`, timed (ms): both sequences in turn, or (with
    `interleave`) a rebuilt solve after each warm one."""
    planner.reset()
    warm: list[tuple[Plan, float]] = []
    cold: list[tuple[Plan, float]] = []
    previous: tuple[np.ndarray, float] | None = None

    def one_warm(inputs: PlanInputs) -> None:
        t0 = time.perf_counter()
        plan = planner.solve(inputs)
        warm.append((plan, (time.perf_counter() - t0) * 1e3))

    def one_cold(inputs: PlanInputs) -> None:
        nonlocal previous
        t0 = time.perf_counter()
        plan = rebuilt_solve(planner, inputs, previous)
        cold.append((plan, (time.perf_counter() - t0) * 1e3))
        if plan.ok:
            previous = (plan.decision_z, inputs.car_time_s)

    if interleave:
        for inputs in problems:
            one_warm(inputs)
            one_cold(inputs)
    else:
        for inputs in problems:
            one_warm(inputs)
        for inputs in problems:
            one_cold(inputs)
    return warm, cold


def run_group(scenarios: tuple[str, ...], seeds: int) -> dict:
    """Warm and rebuilt solves over the problems of `seeds` missions of each scenario."""
    warm_ms: list[float] = []
    rebuild_ms: list[float] = []
    interleaved_warm_ms: list[float] = []
    interleaved_rebuild_ms: list[float] = []
    fast_path = same_decision = total = 0
    objective_gap: list[float] = []
    compiled, compile_s = True, []
    for name in scenarios:
        for seed in range(seeds):
            problems, mission = record_problems(ROOT / "scenarios" / f"{name}.toml", seed)
            planner = mission.planner
            compiled &= planner.compiled
            if seed == 0:
                compile_s.append(compile_time_s(planner))
            eps = planner.config.decision_time_s
            warm, cold = _solve_all(planner, problems, interleave=False)
            warm_ms += [ms for _, ms in warm]
            rebuild_ms += [ms for _, ms in cold]
            for (w, _), (c, _) in zip(warm, cold, strict=True):
                total += 1
                fast_path += w.status.startswith("sqp:")
                if w.ok and c.ok:
                    objective_gap.append(
                        abs(w.objective - c.objective) / max(1.0, abs(c.objective))
                    )
                same_decision += (w.ok == c.ok) and (
                    not w.ok or (w.decision_time_s <= eps) == (c.decision_time_s <= eps)
                )
            warm, cold = _solve_all(planner, problems, interleave=True)
            interleaved_warm_ms += [ms for _, ms in warm]
            interleaved_rebuild_ms += [ms for _, ms in cold]
    warm_med, rebuild_med = statistics.median(warm_ms), statistics.median(rebuild_ms)
    return {
        "problems": total,
        "missions": len(scenarios) * seeds,
        "compiled": compiled,
        "compile_s": round(max(compile_s), 2),
        "warm_median_ms": round(warm_med, 4),
        "warm_p90_ms": round(float(np.percentile(warm_ms, 90)), 4),
        "rebuild_median_ms": round(rebuild_med, 4),
        "ratio": round(rebuild_med / warm_med, 2),
        "warm_median_ms_interleaved": round(statistics.median(interleaved_warm_ms), 4),
        "ratio_interleaved": round(
            statistics.median(interleaved_rebuild_ms) / statistics.median(interleaved_warm_ms), 2
        ),
        "warm_fast_path_share": round(fast_path / total, 3),
        "identical_decisions": same_decision,
        "max_relative_objective_gap": float(f"{max(objective_gap):.3g}") if objective_gap else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=3, help="missions per scenario")
    args = ap.parse_args()
    groups = {g: run_group(names, args.seeds) for g, names in GROUPS.items()}
    for g, r in groups.items():
        print(
            f"{g}: {r['problems']} solves from {r['missions']} missions; "
            f"warm (built once{', compiled' if r['compiled'] else ''}): median "
            f"{r['warm_median_ms']:.3f} ms, p90 {r['warm_p90_ms']:.3f} ms, fast path on "
            f"{100 * r['warm_fast_path_share']:.0f} %; rebuilt every solve: median "
            f"{r['rebuild_median_ms']:.3f} ms; ratio {r['ratio']:.1f}x; decisions identical on "
            f"{r['identical_decisions']}/{r['problems']}; compile {r['compile_s']:.2f} s; "
            f"interleaved (a rebuild between two warm solves): warm median "
            f"{r['warm_median_ms_interleaved']:.3f} ms, ratio {r['ratio_interleaved']:.1f}x"
        )
    problems = sum(r["problems"] for r in groups.values())
    figures = {
        "problems": problems,
        "ratio": min(r["ratio"] for r in groups.values()),
        "ratio_paper": groups["paper"]["ratio"],
        "ratio_berlin": groups["berlin"]["ratio"],
        "ratio_interleaved_paper": groups["paper"]["ratio_interleaved"],
        "ratio_interleaved_berlin": groups["berlin"]["ratio_interleaved"],
        "warm_median_ms": max(r["warm_median_ms"] for r in groups.values()),
        "warm_median_ms_paper": groups["paper"]["warm_median_ms"],
        "warm_median_ms_berlin": groups["berlin"]["warm_median_ms"],
        "rebuild_median_ms_paper": groups["paper"]["rebuild_median_ms"],
        "rebuild_median_ms_berlin": groups["berlin"]["rebuild_median_ms"],
        "warm_fast_path_share": round(
            sum(r["warm_fast_path_share"] * r["problems"] for r in groups.values()) / problems, 3
        ),
        "identical_decisions": all(
            r["identical_decisions"] == r["problems"] for r in groups.values()
        ),
        "identical_decisions_count": sum(r["identical_decisions"] for r in groups.values()),
        "compiled": all(r["compiled"] for r in groups.values()),
        "compile_s_paper": groups["paper"]["compile_s"],
        "compile_s_berlin": groups["berlin"]["compile_s"],
        "max_relative_objective_gap": max(
            (r["max_relative_objective_gap"] or 0.0) for r in groups.values()
        ),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
