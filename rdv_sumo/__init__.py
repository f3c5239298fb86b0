"""rdv-sumo: risk-sensitive air–ground rendezvous planning, co-simulated with Eclipse SUMO.

The Python API (`rdv_sumo.api`; the command line `rdv-sumo` calls the same functions)::

    import rdv_sumo as rs

    scenario = rs.load_scenario("paper_high_risk", **{"risk.max_risk_J": 600.0})
    result = rs.run(scenario, seed=1)        # in memory; result.save("out/run") writes it
    result.summary["outcome"], result.log.tail()
    result.plot_map()

    rs.batch("example", workers=2).report().text    # a sweep and its report
    small = {"fleet.cars": 40, "fleet.duration_s": 60.0, "fleet.order_rate_per_h": 300.0}
    rs.run_fleet("berlin_fleet", **small).summary        # a short fleet run

Finding things: `rs.scenarios()` and `rs.sweeps()` (the shipped ones, by name).  The config
classes (`Scenario`, `PlannerConfig`, `UASConfig`, ...) are the validated tables of a scenario
file.  `help(rs.run)` and the others give their arguments, results and an example.

The config classes are imported on first use, so `import rdv_sumo` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

# `rs.batch` and `rs.history` are functions that share their names with the subpackages
# rdv_sumo.batch and rdv_sumo.history.  Importing a subpackage for the first time binds it
# as an attribute of this package, so both are imported here, before the functions take the
# names; later imports find them in sys.modules and leave the attributes alone.  (Import their
# modules by `from rdv_sumo.batch.run import ...`: `import rdv_sumo.batch.run as m` walks
# the attributes and finds the function.)
import rdv_sumo.batch
import rdv_sumo.history  # noqa: F401
from rdv_sumo.api import (  # cheap: the API imports its heavy modules when a function runs
    BatchResult,
    CalibrationResult,
    FleetRunResult,
    MissionRun,
    batch,
    calibrate,
    fit,
    history,
    load_scenario,
    load_sweep,
    parse_assignment,
    report,
    run,
    run_fleet,
    scenarios,
    sweeps,
)
from rdv_sumo.errors import UserError

__version__ = "0.1.0"

# name → the module that defines it, imported by __getattr__ on first use: the config
# classes (the validated tables of a scenario file) pull in numpy and CasADi
_LAZY = {
    "Scenario": "rdv_sumo.mission.scenario",
    "ScenarioError": "rdv_sumo.mission.scenario",
    "HistoryConfig": "rdv_sumo.mission.scenario",
    "FleetScenario": "rdv_sumo.fleet.config",
    "FleetConfig": "rdv_sumo.fleet.config",
    "DepotConfig": "rdv_sumo.fleet.config",
    "UASConfig": "rdv_sumo.core.uas",
    "PlannerConfig": "rdv_sumo.core.planner",
    "RiskConfig": "rdv_sumo.core.risk",
    "MissionConfig": "rdv_sumo.mission.loop",
    "MeasurementModel": "rdv_sumo.core.measurement",
    "RegressionConfig": "rdv_sumo.core.regression",
    "Sweep": "rdv_sumo.batch.sweep",
    "FitResult": "rdv_sumo.batch.fit",
    "Calibration": "rdv_sumo.mission.calibration",
}

__all__ = [
    "BatchResult",
    "CalibrationResult",
    "FleetRunResult",
    "MissionRun",
    "UserError",
    "__version__",
    "batch",
    "calibrate",
    "fit",
    "history",
    "load_scenario",
    "load_sweep",
    "parse_assignment",
    "report",
    "run",
    "run_fleet",
    "scenarios",
    "sweeps",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'rdv_sumo' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next access skips __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
