"""Crash-safe file writes: every result file is written whole or not at all.

One helper for the whole project (library, simulator, experiments). A write goes to a temp
file with a name unique to the writer (``<name>.<pid>.<random>.tmp`` in the target's folder, so
two writers never share one), is flushed and fsynced, then renamed over the target (atomic on
POSIX); the folder is fsynced so the rename survives a power cut. If anything fails before the
rename, the temp file is removed and the target is untouched.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import pathlib
import secrets
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import IO, Any

__all__ = ["atomic_open", "write_text", "write_bytes", "write_json", "write_csv", "write_parquet", "typed_columns",
           "fsync_dir"]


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


@contextlib.contextmanager
def atomic_open(path: os.PathLike | str, mode: str = "w", **kw) -> Iterator[IO]:
    """Open a writer whose content replaces ``path`` only when the ``with`` block succeeds.

    Args:
        path: the target file; its folder is created if missing.
        mode: ``"w"`` (text) or ``"wb"`` (binary).
        **kw: passed to :func:`open` (``newline=""`` for CSV, ``encoding`` ...).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    if mode == "w":
        kw.setdefault("encoding", "utf-8")
    fh = open(tmp, mode.replace("w", "x"), **kw)  # "x": never reuse an existing file
    try:
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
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
            return [None if v is None or v == "" else parse(kind, v) for v in values] if present else [None] * len(values)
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
