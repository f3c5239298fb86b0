"""The documentation that is generated: docs/scenario.md is what the config classes say."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from rdv_sumo.cli.reference import (
    COMMAND,
    MissingDocError,
    field_docs,
    render,
    scenario_tables,
)

ROOT = Path(__file__).resolve().parents[1]


def test_scenario_reference_is_up_to_date():
    """docs/scenario.md is exactly what the generator prints from the config classes."""
    text = (ROOT / "docs" / "scenario.md").read_text(encoding="utf-8")
    assert text == render(), f"docs/scenario.md is stale: run `{COMMAND}`"


def test_every_scenario_key_is_documented():
    """Each table's class documents each of its fields, and the reference has a row for each
    key of every table, the [uas] lon/lat forms included."""
    tables = {t.header: t for t in scenario_tables()}
    for name in ("(top level)", "[uas]", "[planner]", "[risk]", "[mission]", "[measurement]"):
        assert name in tables
    for name in ("[regression]", "[history]", "[synthetic]", "[sumo]", "[sumo.demand]"):
        assert name in tables
    for name in ("[sumo.drivers]", "[sumo.target]", "[fleet]", "[[fleet.depots]]"):
        assert name in tables
    assert "[[fleet.orders]]" in tables
    text = render()
    for table in tables.values():
        docs = field_docs(table.cls)
        assert list(docs) == [f.name for f in dataclasses.fields(table.cls)]
        assert all(len(doc) > 10 for doc in docs.values()), table.header
        for name in docs:
            assert f"| `{name}` |" in text
    for alias in ("start_lonlat", "landing_lonlat", "abort_lonlat"):
        assert f"| `{alias}` |" in text
    # defaults and allowed values come from the fields themselves
    assert "| `horizon_s` | a number | required |" in text
    assert "| `commit_course` | 'replan' \\| 'hold' | optional, \"replan\" |" in text
    assert "| `car_following_model` | 'Krauss' \\| 'IDM' \\| 'EIDM' | \"Krauss\" |" in text
    assert "| `cars` | an integer | required |" in text


def test_a_field_without_a_doc_is_an_error():
    @dataclasses.dataclass(frozen=True)
    class Knobs:
        """Some knobs.

        Attributes:
            speed_mps: How fast, over two
                lines.
            gone_s: A field that no longer exists.
        """

        speed_mps: float = 1.0
        height_m: float = 2.0

    with pytest.raises(MissingDocError, match="no `Attributes:` entry for height_m"):
        field_docs(Knobs)
    with pytest.raises(MissingDocError, match="entries for no field: gone_s"):
        field_docs(Knobs)

    @dataclasses.dataclass(frozen=True)
    class Documented:
        """Knobs.

        Attributes:
            speed_mps: How fast, over two
                lines.
        """

        speed_mps: float = 1.0

    assert field_docs(Documented) == {"speed_mps": "How fast, over two lines."}


def test_readme_opens_with_the_two_commands_and_stays_short():
    """A newcomer's two commands come first, CI runs the very test command the README gives,
    and the guide stays a guide (the details live in docs/)."""
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert lines[:6] == [
        "# rdv-sumo",
        "",
        "```bash",
        'python3 -m venv .venv && .venv/bin/pip install -e ".[test]" && .venv/bin/rdv-sumo run',
        ".venv/bin/python -m pytest -q",
        "```",
    ]
    assert lines[4] in (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 250
