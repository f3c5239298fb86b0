"""The scenario reference, `docs/scenario.md`, written from the config classes themselves.

Every key of a scenario file is a field of a frozen config dataclass, and its meaning is that
field's entry in the class docstring's `Attributes:` list.  This module walks the tables the
loaders map onto those classes (`mission.scenario`: the top of the file, the core tables, the
world's table; `fleet.config`: `[fleet]`), so a new field appears here by itself, and a field
with no entry is an error rather than a gap.

    python -m rdv_sumo.cli.reference > docs/scenario.md

`tests/test_docs.py` fails when the file in the repository differs from what this prints.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import sys
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from rdv_sumo.fleet.config import FleetConfig
from rdv_sumo.mission.scenario import LONLAT_KEYS, SECTIONS, ScenarioHead, type_name
from rdv_sumo.worlds.registry import WORLDS

COMMAND = "python -m rdv_sumo.cli.reference > docs/scenario.md"


class MissingDocError(ValueError):
    """A config field has no entry in its class's `Attributes:` list (or an entry names no
    field)."""


def field_docs(cls: type) -> dict[str, str]:
    """Field name → its entry in the class docstring's `Attributes:` list, one line of text.

    An entry is `name: text` indented once under `Attributes:`; lines indented deeper
    continue it.  Raises MissingDocError when a field has no entry or an entry no field.
    """
    doc = inspect.cleandoc(cls.__doc__ or "")
    lines = doc.splitlines()
    docs: dict[str, str] = {}
    if "Attributes:" in lines:
        current = None
        for line in lines[lines.index("Attributes:") + 1 :]:
            entry = re.match(r"^    (\w+): (.*)$", line)
            if entry:
                current = entry.group(1)
                docs[current] = entry.group(2).strip()
            elif line.startswith("        ") and current:
                docs[current] += " " + line.strip()
            elif line.strip():
                break  # the list ended: text after it is not an entry
    fields = [f.name for f in dataclasses.fields(cls) if f.init and not f.name.startswith("_")]
    missing = [name for name in fields if name not in docs]
    stale = [name for name in docs if name not in fields]
    if missing or stale:
        raise MissingDocError(
            f"{cls.__module__}.{cls.__qualname__}: "
            + (f"no `Attributes:` entry for {', '.join(missing)}" if missing else "")
            + ("; " if missing and stale else "")
            + (f"entries for no field: {', '.join(stale)}" if stale else "")
            + " (the class docstring documents every scenario key)"
        )
    return {name: " ".join(docs[name].split()) for name in fields}


@dataclass(frozen=True)
class Table:
    """One table of a scenario file: its TOML header, the class it maps onto, and whether
    every key must be spelled out (`strict`, as `mission.scenario.from_table` has it)."""

    header: str
    cls: type
    strict: bool
    note: str = ""


def _nested(table: Table) -> Iterator[Table]:
    """`table` and the tables inside it: a field of dataclass type is `[a.b]`, a field of
    a tuple of dataclasses an array of tables `[[a.b]]` (read leniently, as the loader does)."""
    yield table
    name = table.header.strip("[]")
    for f in dataclasses.fields(table.cls):
        tp = typing.get_type_hints(table.cls)[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _nested(Table(f"[{name}.{f.name}]", tp, strict=False))
        elif typing.get_origin(tp) is tuple and dataclasses.is_dataclass(typing.get_args(tp)[0]):
            yield from _nested(Table(f"[[{name}.{f.name}]]", typing.get_args(tp)[0], False))


def scenario_tables() -> list[Table]:
    """Every table of a scenario file, in the order the reference lists them."""
    tables = [Table("(top level)", ScenarioHead, strict=True)]
    tables += [Table(f"[{name}]", cls, strict=True) for name, cls in SECTIONS.items()]
    for world, entry in WORLDS.items():
        note = f'With `world = "{world}"` only.'
        top = Table(f"[{world}]", entry.config_class(), entry.strict, note)
        tables += list(_nested(top))
    tables += list(_nested(Table("[fleet]", FleetConfig, strict=False, note=_FLEET_NOTE)))
    return tables


_FLEET_NOTE = (
    'Fleet scenarios only (`rdv-sumo fleet`): a `world = "sumo"` scenario with this table. '
    "The fleet's drones are the scenario's `[uas]`; each depot is their start, landing and "
    "abort point."
)


def _toml(value: Any) -> str:
    """A default as it would be written in TOML."""
    if value is None:
        return "(unset)"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float):  # numpy's floats too, whose repr names their type
        return repr(float(value))
    return repr(value)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _kind(tp: Any) -> str:
    """The type as the loader's messages name it; a nested table points below."""
    if dataclasses.is_dataclass(tp):
        return "a table (below)"
    if typing.get_origin(tp) is tuple and dataclasses.is_dataclass(typing.get_args(tp)[0]):
        return "an array of tables (below)"
    return type_name(tp)


def _rows(table: Table) -> Iterator[tuple[str, str, str, str]]:
    hints = typing.get_type_hints(table.cls)
    docs = field_docs(table.cls)
    optional = set(getattr(table.cls, "__optional__", ()))
    for f in dataclasses.fields(table.cls):
        if not f.init or f.name.startswith("_"):
            continue
        tp = hints[f.name]
        if f.default is not dataclasses.MISSING:
            default = _toml(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = "(table)" if dataclasses.is_dataclass(tp) else _toml(f.default_factory())
        else:
            default = None
        if default is None or (table.strict and f.name not in optional):
            default = "required"
        elif table.strict:
            default = f"optional, {default}"
        yield f"`{f.name}`", _kind(tp), default, docs[f.name]
        if table.cls is SECTIONS["uas"] and f.name in LONLAT_KEYS.values():
            alias = next(k for k, v in LONLAT_KEYS.items() if v == f.name)
            yield (
                f"`{alias}`",
                "a list of 2 (a number, a number)",
                f"instead of `{f.name}`",
                f"`{f.name}` as [longitude, latitude] in degrees, on a geo-referenced "
                f"(SUMO) network; give one of the two.",
            )


_INTRO = """\
A scenario is a TOML file: a few keys at the top and one table per part of the system. Each
table maps onto one frozen config class, and every key is checked when the file is read: an
unknown key, a missing one, a wrong type or a value out of range is a one-line error naming the
file, the key and what is allowed.

- In the core tables (`[uas]`, `[planner]`, `[risk]`, `[mission]`, `[measurement]`,
  `[regression]`, `[history]`) and `[synthetic]` every key marked *required* must be given: a
  scenario states its parameters. Keys marked *optional* may be left out.
- `[sumo]`, its sub-tables and `[fleet]` have defaults for every key but those marked
  *required*.
- `base = "NAME"` starts the file from another scenario (below): a key the base gives counts as
  given.

Units are in the key names (`_m`, `_s`, `_mps`, `_J`, `_W_per_kg`). Types: *a number* accepts
integers; *a list of …* is a TOML array. `rdv-sumo scenarios` lists the shipped scenarios.

## Starting from another scenario: `base`

```toml
base = "paper_low_risk"          # a shipped scenario, or a path: base = "../mine/city.toml"
name = "paper_high_risk"

[synthetic]
driver_speed_factor = 1.3

[measurement]
speed_noise_std_mps = 6.0
```

The file is read over its base: tables merge key by key and the file's own values win;
numbers, strings and arrays (arrays of tables too, such as `[[fleet.depots]]`) are replaced
whole. A base may have a base of its own. A value that ends in `.toml` or holds a `/` is a path,
relative to the folder of the file that names it; anything else is the name of a shipped
scenario. A chain that comes back to a file it has read is refused, and the error lists the
chain. Paths inside a scenario
(`[history] file`) are read relative to the file that is loaded, not the base that wrote them.
"""


def render() -> str:
    """The whole of docs/scenario.md."""
    out = [
        f"<!-- Generated by `{COMMAND}` from the config classes' docstrings. Do not edit. -->",
        "",
        "# Scenario reference",
        "",
        _INTRO,
    ]
    for table in scenario_tables():
        summary = inspect.cleandoc(table.cls.__doc__ or "").split("\n\n")[0]
        out += [
            f"## `{table.header}`" if table.header.startswith("[") else "## Top level",
            "",
            " ".join(summary.split()),
            "",
            f"Class `{table.cls.__module__}.{table.cls.__qualname__}`."
            + (f" {table.note}" if table.note else ""),
            "",
            "| key | type | default | meaning |",
            "|---|---|---|---|",
        ]
        out += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in _rows(table)]
        out.append("")
    return "\n".join(out)


def main() -> int:
    sys.stdout.write(render())
    return 0


if __name__ == "__main__":
    sys.exit(main())
