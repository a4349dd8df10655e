"""Crash-safe file writes: every result file is written whole or not at all.

One helper for the whole project (library, simulator, experiments). A write goes to a hidden
temp file with a name unique to the writer (``.<name>.<pid>.<random>.tmp`` in the target's
folder, so two writers never share one), is flushed and fsynced, then renamed over the target
(atomic on POSIX); the folder is fsynced so the rename survives a power cut. If anything fails
before the rename, the temp file is removed and the target is untouched. A writer killed
outright (SIGKILL, power cut) cannot clean up: the next write of the same target removes what
it left (:func:`remove_stale_temps`). Errors name the target, never the temp file.

The digests written into files (model sidecars, decider headers, bag and Parquet content,
run fingerprints) hash JSON in one canonical form: :func:`canonical_json`, :func:`json_digest`.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import hashlib
import io
import json
import os
import pathlib
import re
import secrets
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import IO, Any

__all__ = ["atomic_open", "remove_stale_temps", "temp_owner", "writer_gone", "write_text", "write_bytes",
           "write_json", "write_csv", "write_parquet", "typed_columns", "fsync_dir", "canonical_json",
           "json_digest"]


def fsync_dir(folder: os.PathLike | str) -> None:
    """fsync a directory so a rename inside it is durable (a no-op where unsupported)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_STARTED = time.time()  # this process's start (as far as this module knows): older temp files are not its own


_TEMP_NAME = re.compile(r"\.(?P<name>.+)\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp")


def temp_owner(filename: str) -> tuple[str, int] | None:
    """``(target name, writer pid)`` of a temp file named as :func:`atomic_open` names them,
    else None."""
    m = _TEMP_NAME.fullmatch(filename)
    return None if m is None else (m["name"], int(m["pid"]))


def writer_gone(pid: int) -> bool:
    """No process ``pid`` runs on this machine (a process we may not signal counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, OSError):
        return False  # someone else's live process, or not ours to judge: keep its file
    return False


def remove_stale_temps(path: os.PathLike | str) -> list[pathlib.Path]:
    """Remove the temp files that writers of ``path`` killed mid-write left behind: those of
    :func:`atomic_open`'s naming, older than this process and of a writer that is no longer
    running. Returns what was removed; a file that cannot be removed is left alone."""
    path = pathlib.Path(path)
    removed = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    for e in entries:
        owner = temp_owner(e.name)
        if owner is None or owner[0] != path.name or owner[1] == os.getpid():
            continue
        try:
            if e.stat(follow_symlinks=False).st_mtime >= _STARTED or not e.is_file(follow_symlinks=False):
                continue
            if not writer_gone(owner[1]):
                continue
            os.unlink(e.path)
            removed.append(pathlib.Path(e.path))
        except OSError:
            continue
    return removed


def _named(exc: OSError, tmp: pathlib.Path, path: pathlib.Path) -> OSError:
    """``exc`` naming the target ``path`` where it named the temp file."""
    if exc.filename is not None and str(exc.filename) == str(tmp):
        return type(exc)(exc.errno, f"cannot write {path}: {exc.strerror}", str(path))
    return exc


@contextlib.contextmanager
def atomic_open(path: os.PathLike | str, mode: str = "w", **kw) -> Iterator[IO]:
    """Open a writer whose content replaces ``path`` only when the ``with`` block succeeds.

    Temp files of ``path`` left by a writer that was killed are removed first
    (:func:`remove_stale_temps`). An ``OSError`` names ``path``, never the temp file.

    Args:
        path: the target file; its folder is created if missing.
        mode: ``"w"`` (text) or ``"wb"`` (binary).
        **kw: passed to :func:`open` (``newline=""`` for CSV, ``encoding`` ...).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = pathlib.Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, f"cannot write {path}: it is a directory", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    if mode == "w":
        kw.setdefault("encoding", "utf-8")
    try:
        fh = open(tmp, mode.replace("w", "x"), **kw)  # "x": never reuse an existing file
    except OSError as exc:
        raise _named(exc, tmp, path) from None
    try:
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise _named(exc, tmp, path) from None
        raise
    fsync_dir(path.parent)


def write_bytes(path, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def write_text(path, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def write_json(path, obj: Any, *, indent: int | None = 2) -> None:
    """Serialise first (a non-JSON value fails before any file is touched), then write."""
    text = json.dumps(obj, indent=indent, allow_nan=True)
    write_text(path, text + "\n")


def canonical_json(obj: Any, *, compact: bool = True, default=None) -> bytes:
    """``obj`` as the JSON text a digest hashes: keys sorted, ASCII only (``\\u`` escapes), NaN
    and infinities as ``NaN``/``Infinity``; no spaces (``compact=False``: ``json.dumps``' default
    ``", "`` and ``": "``, the form of the decider files' headers). ``default`` as in
    ``json.dumps`` (``None``: a value JSON has no form for raises ``TypeError``)."""
    separators = (",", ":") if compact else (", ", ": ")
    return json.dumps(obj, sort_keys=True, separators=separators, default=default).encode()


def json_digest(obj: Any, *blobs: bytes, compact: bool = True) -> str:
    """The SHA-256 (64 lowercase hex digits) of :func:`canonical_json` of ``obj``, followed by
    each of ``blobs`` after a NUL byte."""
    h = hashlib.sha256(canonical_json(obj, compact=compact))
    for blob in blobs:
        h.update(b"\0")
        h.update(blob)
    return h.hexdigest()


def write_csv(path, rows: Iterable[Mapping[str, Any]], fieldnames: Sequence[str] | None = None) -> None:
    """A whole CSV file (header plus rows); ``fieldnames`` default to the first row's keys."""
    rows = list(rows)
    if fieldnames is None:
        if not rows:
            raise ValueError(f"{path}: no rows and no fieldnames to write")
        fieldnames = list(rows[0])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(fieldnames))
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


def _typed(values: list) -> list:
    """One column's values as one Python type: bool, int, float (None where empty) or str.

    Values may be native (the rows of a computation) or strings (rows read back from a CSV):
    ``"True"/"False"`` is bool, integer text is int, other number text (``nan`` and ``inf``
    too) is float, and a column with any other text stays str. Empty or None entries are
    missing (None) in bool, int and float columns."""
    present = [v for v in values if v is not None and v != ""]

    def parse(kind, v):
        if isinstance(v, str):
            if kind is bool:
                return {"True": True, "False": False}[v]
            return kind(v)
        if kind is bool and not isinstance(v, (bool,)):
            raise TypeError(v)
        if kind is int and (isinstance(v, bool) or not float(v).is_integer() or isinstance(v, float)):
            raise TypeError(v)
        return kind(v)

    for kind in (bool, int, float):
        try:
            return ([None if v is None or v == "" else parse(kind, v) for v in values] if present
                    else [None] * len(values))
        except (KeyError, ValueError, TypeError, OverflowError):
            continue
    return [None if v is None else str(v) for v in values]


def typed_columns(rows: Iterable[Mapping[str, Any]], fieldnames: Sequence[str] | None = None) -> dict[str, list]:
    """Rows (dicts) as columns, each of one type (:func:`write_parquet`'s input); ``fieldnames``
    default to the first row's keys."""
    rows = list(rows)
    if fieldnames is None:
        if not rows:
            raise ValueError("no rows and no fieldnames")
        fieldnames = list(rows[0])
    return {f: _typed([r.get(f) for r in rows]) for f in fieldnames}


def write_parquet(path, rows: Iterable[Mapping[str, Any]], fieldnames: Sequence[str] | None = None) -> None:
    """A whole Parquet file (one row a record, typed columns: :func:`typed_columns`), written
    crash-safe like every other file. Needs pyarrow (``pip install "danceestim[parquet]"``)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise ImportError('writing Parquet needs pyarrow: pip install "danceestim[parquet]"') from exc
    table = pa.table(typed_columns(rows, fieldnames))
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf)
    write_bytes(path, buf.getvalue().to_pybytes())
