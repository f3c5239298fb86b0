"""An on-disk cache of the files SUMO's demand tools write (randomTrips.py, duarouter).

Every mission used to regenerate its background traffic, although a sweep flies several
planners on the same seeds and so asks for the same trips again and again.  `run_cached` runs
a tool once per distinct invocation and afterwards copies its output files from the cache.

Key.  SHA-256 of: the exact argument list, with every input file's path replaced by the
SHA-256 of its bytes and every output path by its file name (outputs live in a private work
directory whose name differs per run), extra tokens replaced by stable names (the Python
interpreter's path by its version), the digests of all inputs, a format number and the tool
version the caller passes (the SUMO version).  Same key ⇒ the tool would write the same bytes.

Entries.  ``$RDV_SUMO_CACHE/demand/<key>/`` (default ``~/.cache/rdv-sumo/demand``): the output
files and ``manifest.json`` (size and SHA-256 of each file, the outputs the tool did not
write, the normalised arguments).  An entry is built in a temporary directory beside it and
published with one ``os.rename`` — a reader sees no entry or a whole one; when two workers race
on one key the first rename wins, the other's is refused (the target is not empty) and dropped,
and both end with the same files.  A reader checks every file against the manifest; an entry
that does not match (truncated, edited, half deleted) is moved away and regenerated.

``RDV_SUMO_NO_CACHE=1`` (what ``--no-cache`` sets) turns the cache off: the tool always runs.
Any failure to read or write the cache only costs the time of running the tool.

Pure file logic: no SUMO imports (the caller passes the SUMO version).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pathlib
import shutil
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping

from rdv_sumo.shipped import cache_dir

CACHE_ENV_VAR = "RDV_SUMO_CACHE"  # the user cache root (rdv_sumo.shipped.cache_dir)
NO_CACHE_ENV_VAR = "RDV_SUMO_NO_CACHE"
FORMAT = 1
MANIFEST = "manifest.json"
_STALE_TMP_S = 3600.0  # staging dirs older than this were left by a killed worker


def cache_root() -> pathlib.Path:
    """$RDV_SUMO_CACHE/demand, or ~/.cache/rdv-sumo/demand (the user cache, `rdv_sumo.shipped`)."""
    return cache_dir("demand")


def enabled() -> bool:
    """False when RDV_SUMO_NO_CACHE is set to anything but '', '0', 'false', 'no'."""
    return os.environ.get(NO_CACHE_ENV_VAR, "").strip().lower() in ("", "0", "false", "no")


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Turn the cache off in this process and in the processes it starts, then restore."""
    previous = os.environ.get(NO_CACHE_ENV_VAR)
    os.environ[NO_CACHE_ENV_VAR] = "1"
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(NO_CACHE_ENV_VAR, None)
        else:
            os.environ[NO_CACHE_ENV_VAR] = previous


# --- the key ---------------------------------------------------------------------------------

_digests: dict[tuple, str] = {}  # (path, size, mtime, inode) → sha256: big networks hash once
_MEMO_MIN_BYTES = 1 << 20  # small files (drivers, trips) are hashed afresh each time


def file_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file's bytes (for files of 1 MiB or more remembered per path, size,
    mtime and inode, so a network is hashed once per process)."""
    p = pathlib.Path(path)
    st = p.stat()
    memo = (str(p.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
    if memo in _digests:
        return _digests[memo]
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    if st.st_size >= _MEMO_MIN_BYTES:
        _digests[memo] = h.hexdigest()
    return h.hexdigest()


def normalise_args(
    args: Iterable[str],
    inputs: Iterable[str | os.PathLike[str]],
    outputs: Iterable[str | os.PathLike[str]],
    tokens: Mapping[str, str] | None = None,
) -> list[str]:
    """The argument list with inputs → ``<in:SHA>``, outputs → ``<out:NAME>``, tokens → their
    names; comma-separated lists (``--additional-files a,b``) are replaced element-wise."""
    table: dict[str, str] = dict(tokens or {})
    for p in inputs:
        table[str(p)] = f"<in:{file_digest(p)}>"
    for p in outputs:
        table[str(p)] = f"<out:{pathlib.Path(p).name}>"
    return [",".join(table.get(part, part) for part in str(a).split(",")) for a in args]


def cache_key(
    args: Iterable[str],
    inputs: Iterable[str | os.PathLike[str]],
    outputs: Iterable[str | os.PathLike[str]],
    version: str,
    tokens: Mapping[str, str] | None = None,
) -> str:
    """Hex SHA-256 naming the entry of one tool invocation (see the module docstring)."""
    inputs, outputs = list(inputs), list(outputs)
    names = [pathlib.Path(p).name for p in outputs]
    if len(set(names)) != len(names):
        raise ValueError(f"output files must have distinct names, got {names}")
    text = json.dumps(
        {
            "format": FORMAT,
            "version": version,
            "args": normalise_args(args, inputs, outputs, tokens),
            "inputs": [file_digest(p) for p in inputs],
            "outputs": names,
        }
    )
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# --- running through the cache ---------------------------------------------------------------


def run_cached(
    args: list[str],
    run: Callable[[], object],
    *,
    inputs: Iterable[str | os.PathLike[str]],
    outputs: Iterable[str | os.PathLike[str]],
    version: str,
    tokens: Mapping[str, str] | None = None,
    root: pathlib.Path | None = None,
) -> bool:
    """Make `outputs` as `run()` (which runs the tool `args` describe) would; True on a hit.

    On a miss `run()` is called and the outputs it wrote are stored.  An exception from `run()`
    propagates and nothing is stored.  The outputs that `run()` did not write are recorded as
    absent and are absent after a hit too."""
    if not enabled():
        run()
        return False
    inputs, outputs = list(inputs), [pathlib.Path(p) for p in outputs]
    try:
        key = cache_key(args, inputs, outputs, version, tokens)
    except OSError:  # an input vanished: let the tool report it
        run()
        return False
    entry = (root or cache_root()) / key
    if restore(entry, key, outputs):
        return True
    run()
    store(entry, key, outputs, normalise_args(args, inputs, outputs, tokens), version)
    return False


def restore(entry: pathlib.Path, key: str, outputs: list[pathlib.Path]) -> bool:
    """Copy a valid entry's files to `outputs`; False (and a bad entry removed) otherwise."""
    try:
        manifest = json.loads((entry / MANIFEST).read_text(encoding="utf-8"))
    except FileNotFoundError:
        if entry.exists():  # a directory without a manifest (not made by store)
            _discard(entry)
        return False
    except (OSError, ValueError):
        _discard(entry)
        return False
    contents = _checked_contents(entry, key, manifest, outputs)
    if contents is None:
        _discard(entry)
        return False
    for out in outputs:
        data = contents.get(out.name)
        if data is None:
            out.unlink(missing_ok=True)
        else:
            out.write_bytes(data)
    return True


def _checked_contents(
    entry: pathlib.Path, key: str, manifest: object, outputs: list[pathlib.Path]
) -> dict[str, bytes] | None:
    """name → bytes of every stored file, when the manifest and the files agree."""
    if not (
        isinstance(manifest, dict)
        and manifest.get("format") == FORMAT
        and manifest.get("key") == key
        and isinstance(manifest.get("files"), dict)
        and isinstance(manifest.get("absent"), list)
    ):
        return None
    files, absent = manifest["files"], manifest["absent"]
    if sorted([*files, *absent]) != sorted(p.name for p in outputs):
        return None
    contents = {}
    for name, meta in files.items():
        try:
            data = (entry / name).read_bytes()
        except OSError:
            return None
        if (
            not isinstance(meta, dict)
            or len(data) != meta.get("size")
            or hashlib.sha256(data).hexdigest() != meta.get("sha256")
        ):
            return None
        contents[name] = data
    return contents


def store(
    entry: pathlib.Path, key: str, outputs: list[pathlib.Path], args: list[str], version: str
) -> bool:
    """Publish the outputs that exist as the entry; True when this call published it."""
    root = entry.parent
    staging: pathlib.Path | None = None
    try:
        root.mkdir(parents=True, exist_ok=True)
        _sweep_stale(root)
        staging = pathlib.Path(tempfile.mkdtemp(prefix=f".tmp-{key[:16]}-", dir=root))
        files, absent = {}, []
        for out in outputs:
            if not out.is_file():
                absent.append(out.name)
                continue
            data = out.read_bytes()
            (staging / out.name).write_bytes(data)
            files[out.name] = {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        manifest = {
            "format": FORMAT,
            "key": key,
            "version": version,
            "args": args,
            "files": files,
            "absent": absent,
            "created": time.time(),
        }
        # The manifest last: a staging dir without one is never a valid entry.
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        staging.chmod(0o755)  # mkdtemp makes it private; the cache is shared like any file
        os.rename(staging, entry)  # atomic; refused when another worker published first
        staging = None
        return True
    except OSError:  # lost the race (entry exists), or the cache is not writable
        return False
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)


def _discard(entry: pathlib.Path) -> None:
    """Move a bad entry out of the way (atomically) and delete it."""
    trash = entry.with_name(f".trash-{entry.name[:16]}-{uuid.uuid4().hex}")
    try:
        os.rename(entry, trash)
    except OSError:  # gone already, or another worker moved it
        return
    shutil.rmtree(trash, ignore_errors=True)


def _sweep_stale(root: pathlib.Path) -> None:
    """Delete staging and trash dirs left by killed workers."""
    now = time.time()
    for p in root.glob(".*-*"):
        try:
            if now - p.stat().st_mtime > _STALE_TMP_S:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass
