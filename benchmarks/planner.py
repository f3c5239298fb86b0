"""Planner solve time: built once and warm-started vs rebuilt for every solve (as the paper's
code does), over the same sequence of problems recorded from paper-scenario missions.

Both are timed side by side in one run, problem by problem, so machine noise hits both alike.
The last line printed is one JSON object with the figures.

    python benchmarks/planner.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from rdv_sumo.core.planner import (
    PlanInputs,
    RendezvousPlanner,
    constraints_hold,
    make_solver,
    plan_from_solution,
)
from rdv_sumo.mission.build import build_mission, load_profile, make_world
from rdv_sumo.mission.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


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


def rebuilt_solve(planner: RendezvousPlanner, inputs: PlanInputs):
    """The paper's way: write the model and create the solver anew, solve cold with Ipopt."""
    problem = planner.build()
    solver = make_solver(problem, "ipopt", planner.config.max_iterations)
    p = planner.parameters(inputs)
    lbx, ubx, lbg, ubg = planner.bounds(False)
    bounds = dict(p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    sol = solver(x0=planner.initial_guess(inputs), **bounds)
    z, g = np.array(sol["x"]).ravel(), np.array(sol["g"]).ravel()
    ok = bool(solver.stats()["success"]) and constraints_hold(z, g, bounds, 1e-6)
    return plan_from_solution(problem, z, p, ok, "rebuild", 0.0, 0, False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=3, help="missions per paper scenario")
    args = ap.parse_args()

    warm_ms: list[float] = []
    rebuild_ms: list[float] = []
    fast_path = 0
    same_decision = 0
    objective_gap = []
    total = 0
    for name in ("paper_low_risk", "paper_high_risk"):
        for seed in range(args.seeds):
            problems, mission = record_problems(ROOT / "scenarios" / f"{name}.toml", seed)
            planner = mission.planner
            planner.reset()
            eps = planner.config.decision_time_s
            for inputs in problems:
                t0 = time.perf_counter()
                warm = planner.solve(inputs)
                warm_ms.append((time.perf_counter() - t0) * 1e3)
                t0 = time.perf_counter()
                cold = rebuilt_solve(planner, inputs)
                rebuild_ms.append((time.perf_counter() - t0) * 1e3)
                total += 1
                fast_path += warm.status.startswith("sqp:")
                if warm.ok and cold.ok:
                    objective_gap.append(
                        abs(warm.objective - cold.objective) / max(1.0, abs(cold.objective))
                    )
                same_decision += (warm.ok == cold.ok) and (
                    not warm.ok or (warm.decision_time_s <= eps) == (cold.decision_time_s <= eps)
                )
    warm_med = statistics.median(warm_ms)
    rebuild_med = statistics.median(rebuild_ms)
    figures = {
        "problems": total,
        "warm_median_ms": round(warm_med, 4),
        "warm_p90_ms": round(float(np.percentile(warm_ms, 90)), 4),
        "rebuild_median_ms": round(rebuild_med, 4),
        "ratio": round(rebuild_med / warm_med, 2),
        "warm_fast_path_share": round(fast_path / total, 3),
        "identical_decisions": same_decision == total,
        "max_relative_objective_gap": float(f"{max(objective_gap):.3g}") if objective_gap else None,
    }
    print(f"{total} OCP solves from {2 * args.seeds} paper missions")
    print(
        f"warm (built once):   median {warm_med:.3f} ms, p90 {figures['warm_p90_ms']:.3f} ms, "
        f"fast path on {100 * fast_path / total:.0f} %"
    )
    print(f"rebuilt every solve: median {rebuild_med:.3f} ms")
    print(f"ratio {figures['ratio']:.1f}x; decisions identical on {same_decision}/{total} problems")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
