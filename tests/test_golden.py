"""Golden summaries: whole missions rerun and compared with committed ones.

Every decision, outcome, reason, count and step is compared exactly; every real number to 1e-9
relative (1e-6 absolute near zero).  Byte for byte would hold only on the CPU the goldens were
made on: numpy's and OpenBLAS's kernels are chosen per CPU at run time (AVX2 or AVX-512), and
their last bits differ (seen: 30 of the 42 summaries differ between two x86 machines, by at
most 2e-12 relative, no decision or outcome).  A change of behaviour moves numbers far more
than that.  On one machine the summaries are byte-identical in and across processes
(`test_a_summary_is_byte_identical_across_processes`).

A change that alters results on purpose regenerates them in the same commit
(`python tests/test_golden.py`) and says in its message what moved and why.  The numbers hold
only with the solver and simulator they were made with (`tests/golden/versions.json`, pinned for
CI in `.ci/constraints.txt`); with other versions the test names the mismatch instead of
showing a diff.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import re
import subprocess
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


_REL, _ABS = 1e-9, 1e-6  # the per-CPU kernels' last bits, grown by a mission; far below a change
_NUMBER = re.compile(r"[-+]?\d+\.?\d*(?:e[-+]?\d+)?")
_PRINTED = 0.02  # a number printed in a reason with three digits may round the other way


def _differences(have: object, want: object, where: str = "") -> list[str]:
    """Where a summary differs from its golden one: exactly, but real numbers to `_REL`
    (`_ABS` near zero) and the numbers printed in a reason to their digits."""
    if isinstance(want, dict) and isinstance(have, dict):
        if have.keys() != want.keys():
            return [f"{where or 'summary'}: keys {sorted(have)} against {sorted(want)}"]
        return [d for k in want for d in _differences(have[k], want[k], f"{where}.{k}")]
    if isinstance(want, list) and isinstance(have, list):
        if len(have) != len(want):
            return [f"{where}: {len(have)} items against {len(want)}"]
        return [
            d
            for i, (h, w) in enumerate(zip(have, want))
            for d in _differences(h, w, f"{where}[{i}]")
        ]
    if isinstance(want, float) and isinstance(have, float | int) and not isinstance(have, bool):
        if math.isclose(have, want, rel_tol=_REL, abs_tol=_ABS) or (
            math.isnan(have) and math.isnan(want)
        ):
            return []
        return [f"{where}: {have!r} against {want!r}"]
    if isinstance(want, str) and isinstance(have, str) and have != want:
        # a reason: its words exactly, the numbers printed in it to their printed digits
        h, w = _NUMBER.findall(have), _NUMBER.findall(want)
        if _NUMBER.sub("#", have) == _NUMBER.sub("#", want) and all(
            math.isclose(float(a), float(b), rel_tol=_PRINTED) for a, b in zip(h, w)
        ):
            return []
    return (
        [] if type(have) is type(want) and have == want else [f"{where}: {have!r} against {want!r}"]
    )


def test_the_comparison_takes_the_last_bits_and_nothing_more():
    want = {"outcome": "success", "energy_J": 2920.628162531577, "x": [1.6e-13, 500.0], "k": 3}
    same = {
        "outcome": "success",
        "energy_J": 2920.6281625315955,
        "x": [-2.2e-13, 500.0000000000003],
        "k": 3,
    }
    assert _differences(same, want) == []
    assert _differences({**same, "energy_J": 2920.6282}, want) == [
        ".energy_J: 2920.6282 against 2920.628162531577"
    ]
    assert _differences({**same, "outcome": "abort"}, want) == [
        ".outcome: 'abort' against 'success'"
    ]
    assert _differences({**same, "k": 4}, want) == [".k: 4 against 3"]
    why = "infeasible: rows violated by 7.84e+03 at least, from 2 starts"
    assert _differences({"r": why.replace("7.84", "7.83")}, {"r": why}) == []
    assert _differences({"r": why.replace("2 starts", "3 starts")}, {"r": why}) != []
    assert _differences({"r": why.replace("7.84e+03", "9.1e+02")}, {"r": why}) != []
    assert _differences({**same, "x": [0.0]}, want) == [".x: 1 items against 2"]


def test_a_summary_is_byte_identical_across_processes():
    """Same scenario and seed, two processes: the same bytes (the paper road: no SUMO)."""
    case = "paper_high_risk-risk_aware-seed1.json"
    code = f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_golden as g; print(g._run({case!r}))"
    outs = [
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout
        for _ in range(2)
    ]
    assert outs[0] == outs[1] == _run(case) + "\n"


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
def test_summary_matches_the_golden_one(case, mode, monkeypatch):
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
    have, want = json.loads(_run(case)), json.loads((GOLDEN / case).read_text())
    assert _differences(have, want) == []


if __name__ == "__main__":  # regenerate: python tests/test_golden.py
    for case in CASES:
        (GOLDEN / case).write_text(_run(case))
        print(case, file=sys.stderr)
