"""Golden summaries: whole missions rerun and compared byte for byte with committed ones.

A change that alters results on purpose regenerates them in the same commit
(`python tests/test_golden.py`) and says in its message what moved and why.  The numbers hold
only with the solver and simulator they were made with (`tests/golden/versions.json`, pinned for
CI in `.ci/constraints.txt`); with other versions the test names the mismatch instead of
showing a byte diff.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import sys
from pathlib import Path

import pytest

GOLDEN = Path(__file__).resolve().parent / "golden"
ROOT = GOLDEN.parents[1]
_NAME = re.compile(
    r"(?P<scenario>\w+?)-(?P<kind>risk_aware|risk_neutral|robust|prior_only|pursuit)"
    r"-seed(?P<seed>\d+)\.json"
)
CASES = sorted(p.name for p in GOLDEN.glob("*-seed*.json"))


def _version_mismatch() -> str | None:
    wanted = json.loads((GOLDEN / "versions.json").read_text())
    have = {name: importlib.metadata.version(name) for name in wanted}
    off = [f"{n} {have[n]} (golden: {v})" for n, v in wanted.items() if have[n] != v]
    return ", ".join(off) or None


def _run(case: str) -> str:
    from rdv_sumo.mission.build import run_scenario
    from rdv_sumo.mission.scenario import load_scenario
    from rdv_sumo.outputs import summary_json

    m = _NAME.fullmatch(case)
    assert m, f"golden file {case} is not named SCENARIO-KIND-seedN.json"
    sc = load_scenario(ROOT / "scenarios" / f"{m['scenario']}.toml", {"planner.kind": m["kind"]})
    return summary_json(run_scenario(sc, int(m["seed"])).summary)


def test_the_golden_set_is_complete():
    assert len(CASES) == 21  # paper 2×5, Berlin 3, and 4 more planners × 2 scenarios at seed 0
    assert {_NAME.fullmatch(c)["kind"] for c in CASES} == {
        "risk_aware",
        "risk_neutral",
        "robust",
        "prior_only",
        "pursuit",
    }


@pytest.mark.sumo
@pytest.mark.parametrize("mode", ["compiled", "interpreted"])
@pytest.mark.parametrize("case", CASES)
def test_summary_is_byte_identical_to_the_golden_one(case, mode, monkeypatch):
    """Both with the planner compiled to C (where a compiler exists) and interpreted."""
    mismatch = _version_mismatch()
    if mismatch:
        msg = f"golden summaries were made with other versions: {mismatch}"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    from rdv_sumo.compiled import find_compiler

    if mode == "compiled" and find_compiler() is None:
        pytest.skip("no C compiler: the planner runs interpreted")
    monkeypatch.setenv("RDV_SUMO_NO_COMPILE", "1" if mode == "interpreted" else "0")
    assert _run(case) == (GOLDEN / case).read_text()


if __name__ == "__main__":  # regenerate: python tests/test_golden.py
    for case in CASES:
        (GOLDEN / case).write_text(_run(case))
        print(case, file=sys.stderr)
