"""Where the data shipped with the package lives: the scenarios, the example sweeps and the
network registry.

In a wheel they are `rdv_sumo/_shipped/{scenarios,sweeps,networks}` (copied there by
setup.py); in a source checkout or an editable install, the repository's top-level
`scenarios/`, `sweeps/` and `networks/`.  Nothing is ever written here: files made on the spot go to `cache_dir()`.
"""

from __future__ import annotations

import os
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
SHIPPED = ("scenarios", "sweeps", "networks")  # setup.py copies these into the wheel


def shipped_dir(name: str) -> Path:
    """The shipped folder `name` (one of `SHIPPED`)."""
    for candidate in (_PACKAGE / "_shipped" / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        f"the shipped folder {name!r} is missing from the rdv-sumo "
        f"installation ({_PACKAGE}); reinstall the package"
    )


def find_file(text: str, shipped: dict[str, Path], kind: str) -> tuple[Path | None, str]:
    """A file named on a command line: an existing path, or the name of one of the `shipped`
    files of `kind` ("scenario", "sweep"): (its path, ""), or (None, what is wrong and what
    to give instead)."""
    path = Path(text).expanduser()
    if path.is_file():
        return path, ""
    stem = text[:-5] if text.endswith(".toml") else text
    if stem in shipped and "/" not in text and "\\" not in text:
        return shipped[stem], ""
    what = (
        f"{kind} file {text} does not exist"
        if text.endswith(".toml") or "/" in text
        else f"{text!r} is neither a {kind} file nor a shipped {kind}"
    )
    return None, (
        f"{what}; give the path to a .toml {kind} or the name of a shipped {kind}: "
        f"{', '.join(shipped)} (`rdv-sumo {kind}s` lists them)"
    )


def is_shipped(path: str | os.PathLike) -> bool:
    """True when `path` lies inside one of the shipped folders."""
    p = Path(path).resolve()
    for name in SHIPPED:
        try:
            p.relative_to(shipped_dir(name))
            return True
        except (ValueError, FileNotFoundError):
            continue
    return False


def cache_dir(kind: str = "") -> Path:
    """The user cache, `$RDV_SUMO_CACHE`, else `$XDG_CACHE_HOME/rdv-sumo`, else
    `~/.cache/rdv-sumo` (with `/kind` when given)."""
    xdg = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    root = Path(os.environ.get("RDV_SUMO_CACHE") or Path(xdg) / "rdv-sumo")
    return root.expanduser() / kind if kind else root.expanduser()


def shipped_scenarios() -> dict[str, Path]:
    """Name (file stem) → path of every shipped scenario, sorted by name."""
    return {p.stem: p for p in sorted(shipped_dir("scenarios").glob("*.toml"))}


def shipped_sweeps() -> dict[str, Path]:
    """Name (file stem) → path of every shipped example sweep, sorted by name."""
    return {p.stem: p for p in sorted(shipped_dir("sweeps").glob("*.toml"))}
