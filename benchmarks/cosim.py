"""Co-simulation cost: bare SUMO stepping vs a full mission step, Berlin-Adlershof with traffic.

One run of missions; inside it, every `simulationStep` of SUMO is timed (bare SUMO) and so is
every whole mission step (SUMO + adapter + regression + planner + UAS), on the same traffic
states.  Medians are over the steps in which the planner runs (before the parcel is dropped).
The last line printed is one JSON object with the figures.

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
        t0 = time.perf_counter()
        out = self._sim.simulationStep(*args)
        self._sink.append(time.perf_counter() - t0)
        return out

    def __getattr__(self, name):
        return getattr(self._sim, name)


def timed_mission(scenario, seed: int) -> tuple[list[float], list[float]]:
    """(bare SUMO step times, whole mission step times) of one mission's planning steps, s."""
    world = make_world(scenario, seed)
    mission = build_mission(scenario, world, load_profile(scenario, world))
    bare: list[float] = []
    marks: list[float] = []
    phases: list[str] = []
    reset, step = world.reset, world.step

    def timed_reset():
        obs = reset()
        world._sim = _TimedSim(world._sim, bare)
        return obs

    def timed_step():
        marks.append(time.perf_counter())
        return step()

    world.reset, world.step = timed_reset, timed_step
    try:
        result = mission.run()
    finally:
        world.close()
    warm = scenario.mission.warmup_steps
    bare_mission = bare[warm:]  # the warm-up steps are SUMO only
    whole = [b - a for a, b in zip(marks[warm:], marks[warm + 1 :])]
    phases = [row.phase for row in result.log]
    planning = [i for i, p in enumerate(phases[: len(whole)]) if p in ("deciding", "committed")]
    return [bare_mission[i + 1] for i in planning if i + 1 < len(bare_mission)], [
        whole[i] for i in planning
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    scenario = load_scenario(ROOT / "scenarios" / "berlin_adlershof.toml")
    bare: list[float] = []
    whole: list[float] = []
    for seed in range(args.seeds):
        b, w = timed_mission(scenario, seed)
        bare += b
        whole += w
    bare_ms = statistics.median(bare) * 1e3
    whole_ms = statistics.median(whole) * 1e3
    figures = {
        "steps": len(whole),
        "bare_step_ms": round(bare_ms, 4),
        "mission_step_ms": round(whole_ms, 4),
        "ratio": round(whole_ms / bare_ms, 3),
    }
    print(f"Berlin-Adlershof, {args.seeds} missions, {len(whole)} planning steps")
    print(f"bare SUMO step     median {bare_ms:.3f} ms")
    print(f"full mission step  median {whole_ms:.3f} ms  ({figures['ratio']:.2f}x bare SUMO)")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
