"""One mission on the paper's high-risk road: fly it, read its log, draw its figures.

    python examples/one_mission.py [--out DIR]      (default: out/one_mission)

Writes DIR/run/ (the run folder `rdv-sumo run` writes: summary.json, log.parquet,
scenario.json, route.parquet and the PNG figures) and DIR/energy_by_phase.png, a figure drawn
here from the log.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import rdv_sumo as rs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/one_mission", help="output folder")
    out = Path(parser.parse_args().out)

    # The shipped scenario, with one key changed as `--set` would: a 600 J risk threshold.
    scenario = rs.load_scenario("paper_high_risk", **{"risk.max_risk_J": 600.0})
    result = rs.run(scenario, seed=1)  # in memory: nothing is written yet
    print(result)  # the lines `rdv-sumo run` prints

    # The log is a DataFrame, one row per time step.
    log = result.log
    by_phase = log.groupby("phase", sort=False)["time_s"].agg(["min", "max", "count"])
    print(f"\n{len(log)} steps of {scenario.mission.time_step_s:g} s; by phase:\n{by_phase}")
    deciding = log[log["phase"] == "deciding"]
    print(
        f"while deciding: ρ from {deciding['rho_J'].iloc[0]:.0f} J to "
        f"{deciding['rho_J'].iloc[-1]:.0f} J (threshold {scenario.risk.max_risk_J:g} J); "
        f"median OCP solve {log['solve_time_ms'].median():.0f} ms"
    )

    # A figure of our own, from the log (the run's own figures are below).
    import matplotlib

    matplotlib.use("Agg")  # no window: this script runs in CI
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for phase, rows in log.groupby("phase", sort=False):
        ax.plot(rows["time_s"], rows["energy_J"], ".", ms=3, label=phase)
    ax.set(xlabel="time (s)", ylabel="battery energy (J)", title="energy by phase")
    ax.legend()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "energy_by_phase.png", dpi=120, bbox_inches="tight")

    # The map as a matplotlib Figure (a notebook shows it), and the whole run folder.
    result.plot_map().savefig(out / "map.png", dpi=120)
    written = result.save(out / "run")
    print(f"\nwritten    {out / 'run'}/: {', '.join(written)}")
    print(f"written    {out / 'energy_by_phase.png'}, {out / 'map.png'}")


if __name__ == "__main__":
    main()
