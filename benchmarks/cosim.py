"""Co-simulation cost: bare SUMO stepping vs a full mission step, Berlin-Adlershof with traffic.

One run of missions; inside it, every `simulationStep` of SUMO is timed (bare SUMO) and so is
every whole mission step (SUMO + adapter + regression + planner + risk check + UAS), on the same
traffic states.  Medians are over the steps in which the planner runs (before the parcel is
dropped); the planner's solves are counted per step (each planning step must make exactly one).
`overhead_ms` is the median mission step minus the median bare step.  Beside it, what the one
solve a planning step must make costs on its own (`solve_ms`: the whole `planner.solve` call,
building the parameters and the plan included; `solver_ms`: the solver's attempts inside it, as
the plan records them), the floor under any overhead.  Each step is timed twice:
wall clock (the headline figures) and the thread's CPU time (`*_cpu`: what the step computes,
without the time the process waits for a core on a shared machine).  The last line printed is
one JSON object with the figures.

    python benchmarks/cosim.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from rdv_sumo.mission.build import build_mission, load_profile, make_world
from rdv_sumo.mission.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


class _TimedSim:
    """Delegates to libsumo, timing simulationStep."""

    def __init__(self, sim, sink: list[float]) -> None:
        self._sim, self._sink = sim, sink

    def simulationStep(self, *args):
        w0, c0 = time.perf_counter(), time.thread_time()
        out = self._sim.simulationStep(*args)
        self._sink.append((time.perf_counter() - w0, time.thread_time() - c0))
        return out

    def __getattr__(self, name):
        return getattr(self._sim, name)


Times = tuple[float, float]  # (wall clock, thread CPU), s


def timed_mission(
    scenario, seed: int
) -> tuple[list[Times], list[Times], list[int], list[tuple[float, float]]]:
    """(bare SUMO step times, whole mission step times, planner solves, (solve call, solver)
    times in s) of each of one mission's steps after the warm-up."""
    world = make_world(scenario, seed)
    mission = build_mission(scenario, world, load_profile(scenario, world))
    solves: list[int] = []
    solve_s: list[tuple[float, float]] = []
    solve = mission.planner.solve

    def counted(*args, **kwargs):
        solves[-1] += 1
        w0 = time.perf_counter()
        plan = solve(*args, **kwargs)
        call, solver = solve_s[-1]
        solve_s[-1] = (call + time.perf_counter() - w0, solver + plan.solve_time_s)
        return plan

    mission.planner.solve = counted  # type: ignore[method-assign]
    bare: list[Times] = []
    marks: list[Times] = []
    reset, step = world.reset, world.step

    def timed_reset():
        obs = reset()
        world._sim = _TimedSim(world._sim, bare)
        return obs

    def timed_step():
        marks.append((time.perf_counter(), time.thread_time()))
        return step()

    solves.append(0)  # the solves of the step before the first world.step()
    solve_s.append((0.0, 0.0))
    _mark = timed_step

    def timed_step_counting():
        out = _mark()
        solves.append(0)
        solve_s.append((0.0, 0.0))
        return out

    world.reset, world.step = timed_reset, timed_step_counting
    try:
        result = mission.run()
    finally:
        world.close()
    warm = scenario.mission.warmup_steps
    bare_mission = bare[warm:]  # the warm-up steps are SUMO only
    # whole[i]: from the world step after log row i to the one after row i + 1, i.e. SUMO's
    # step bare_mission[i] and all of row i + 1's work, whose solves are solves[warm + i + 1]
    # (solves[j] counts those made between world steps j and j + 1).
    whole = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(marks[warm:], marks[warm + 1 :])]
    n = min(len(whole), len(bare_mission), len(result.log) - 1)
    steps = slice(warm + 1, warm + 1 + n)
    return bare_mission[:n], whole[:n], solves[steps], solve_s[steps]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    scenario = load_scenario(ROOT / "scenarios" / "berlin_adlershof.toml")
    bare: list[Times] = []
    whole: list[Times] = []
    solve: list[tuple[float, float]] = []
    counts = {0: 0, 1: 0, 2: 0}
    for seed in range(args.seeds):
        b, w, n, s = timed_mission(scenario, seed)
        for bi, wi, ni, si in zip(b, w, n, s, strict=True):
            counts[min(ni, 2)] += 1
            if ni == 1:  # a planning step: exactly one solve
                bare.append(bi)
                whole.append(wi)
                solve.append(si)
    bare_ms = statistics.median(b[0] for b in bare) * 1e3
    whole_ms = statistics.median(w[0] for w in whole) * 1e3
    bare_cpu = statistics.median(b[1] for b in bare) * 1e3
    whole_cpu = statistics.median(w[1] for w in whole) * 1e3
    solve_ms = statistics.median(s[0] for s in solve) * 1e3
    solver_ms = statistics.median(s[1] for s in solve) * 1e3
    figures = {
        "steps": len(whole),
        "bare_step_ms": round(bare_ms, 4),
        "mission_step_ms": round(whole_ms, 4),
        "ratio": round(whole_ms / bare_ms, 3),
        "overhead_ms": round(whole_ms - bare_ms, 4),
        "bare_step_ms_cpu": round(bare_cpu, 4),
        "mission_step_ms_cpu": round(whole_cpu, 4),
        "ratio_cpu": round(whole_cpu / bare_cpu, 3),
        "overhead_ms_cpu": round(whole_cpu - bare_cpu, 4),
        "solve_ms": round(solve_ms, 4),
        "solver_ms": round(solver_ms, 4),
        "steps_with_two_solves": counts[2],  # the decision step re-plans in commit mode
    }
    print(f"Berlin-Adlershof, {args.seeds} missions, {len(whole)} planning steps")
    print(f"bare SUMO step     median {bare_ms:.3f} ms")
    print(
        f"full mission step  median {whole_ms:.3f} ms  ({figures['ratio']:.2f}x bare SUMO, "
        f"{figures['overhead_ms']:.3f} ms more)"
    )
    print(
        f"CPU time: bare {bare_cpu:.3f} ms, mission {whole_cpu:.3f} ms "
        f"({figures['ratio_cpu']:.2f}x, {figures['overhead_ms_cpu']:.3f} ms more)"
    )
    print(
        f"of it the one solve: {solve_ms:.3f} ms a planner.solve call, {solver_ms:.3f} ms "
        "in the solver"
    )
    print(
        f"medians over the {len(whole)} steps with exactly one solve; {counts[2]} step(s) with "
        f"two (the decision, then the first commit-mode plan), {counts[0]} without a solve left out"
    )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
