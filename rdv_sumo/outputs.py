"""Writing results: summary.json, log.parquet, the run folder's other files and figures, each
atomically.

Every file is written to a temporary name in the same directory and renamed into place, so an
interrupted run leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd


@contextmanager
def atomic_path(target: Path) -> Iterator[Path]:
    """Yield a temporary path beside `target`; on success it replaces `target`."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are for everyone to read
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def jsonable(value: Any) -> Any:
    """`value` with NaN and inf as None, tuples as lists, numpy scalars as Python ones."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "item"):  # numpy scalars
        return jsonable(value.item())
    return value


def canonical_json(value: Any) -> str:
    """Compact JSON with sorted keys: equal values give equal text (task ids, group keys)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)


def summary_json(summary: dict[str, Any]) -> str:
    """Canonical text: sorted keys, NaN as null, so equal summaries are equal bytes."""
    clean = {k: jsonable(v) for k, v in summary.items()}
    return json.dumps(clean, indent=2, sort_keys=True, allow_nan=False) + "\n"


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(summary_json(summary))


def write_table(path: Path, rows: list[dict[str, Any]] | pd.DataFrame) -> None:
    frame = rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(rows)
    with atomic_path(path) as tmp:
        frame.to_parquet(tmp, index=False)


def write_figure(path: Path, figure: Any) -> None:
    """Save at the figure's own resolution (the shared style's, `rdv_sumo.viz.style`)."""
    with atomic_path(path) as tmp:
        figure.savefig(
            tmp, format=path.suffix.lstrip(".") or "png", dpi="figure", bbox_inches="tight"
        )


RUN_FIGURES = ("energy.png", "distance.png", "fit.png", "map.png")
RUN_FILES = ("scenario.json", "route.parquet")  # see rdv_sumo.mission.run_files


def write_run(
    out_dir: Path,
    summary: dict[str, Any],
    log: list[dict[str, Any]],
    figures: dict[str, Any] | None = None,
    files: dict[str, Any] | None = None,
) -> list[str]:
    """The outputs of one mission: the log first and the summary last, so a summary on disk
    always has its log beside it.  `files` maps further file names to their content (a dict
    for .json, a table for .parquet), written with the log.  Files of an earlier run that this
    one does not write are removed, so none can pass for this run's.  Returns the names
    written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = figures or {}
    written = []
    if log:
        write_table(out_dir / "log.parquet", log)
        written.append("log.parquet")
        for name, content in (files or {}).items():
            if name.endswith(".json"):
                write_summary(out_dir / name, content)
            else:
                write_table(out_dir / name, content)
            written.append(name)
    for name in ("log.parquet", *RUN_FILES, *RUN_FIGURES):
        if name not in written and name not in figures:
            (out_dir / name).unlink(missing_ok=True)
    for name, fig in figures.items():
        write_figure(out_dir / name, fig)
        written.append(name)
    write_summary(out_dir / "summary.json", summary)
    return ["summary.json", *written]


def write_parquet_with_header(
    path: Path, frame: pd.DataFrame, schema: Any, header: dict, key: bytes
) -> None:
    """`frame` as one Parquet file (zstd) of `schema`, `header` as JSON in the schema's
    metadata under `key`; written atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(frame, schema=schema, preserve_index=False)
    meta = json.dumps(header, sort_keys=True, allow_nan=False)
    table = table.replace_schema_metadata({key: meta.encode("utf-8")})
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_parquet_with_header(path: Path, key: bytes) -> tuple[Any, dict | None]:
    """A file of `write_parquet_with_header`: (the Arrow table, its header, None when it has
    none); OSError or pyarrow's ArrowException when it is no Parquet file."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    raw = (table.schema.metadata or {}).get(key)
    return table, None if raw is None else json.loads(raw)
