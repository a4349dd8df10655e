"""Tables in and out: two CSV or Parquet files, one row a sample and one row a step.

:func:`read_table` reads a pair written by any tool, :func:`write_table` writes a
:class:`~danceestim.data.Dataset` as ``samples.<ext>`` and ``steps.<ext>``.

=========== ============================================================================
samples     ``dance`` (int or string id), ``t`` (s from the dance start, uniform),
            ``fx fy fz`` (N), ``tx ty tz`` (N m)
steps       ``dance``, ``step`` (CCL, CCR, NT, RT, ST), ``start``, ``end`` (sample
            indices into the dance's samples, 0 = its first row; ``end`` of a step =
            ``start`` of the next), ``subject`` (name), ``trial`` (int); optional, all
            four or none (closed loop): ``executed`` (the step the robot danced, -1 stood),
            ``decision`` (into this step: a Step value, -1 STOP, -2 not reached),
            ``peak_force`` (N, empty = NaN) and ``detected`` (sample or -1); the last three
            are empty on a dance's first step
=========== ============================================================================

Dances come in the order of their first row in the samples table. Parquet files also carry
the seed, meta and full subject_names (schema metadata ``danceestim``); CSV files do not
(seed -1, meta ``{}``, subject_names in order of first appearance).

Written Parquet files are checked on read: their pages carry CRC checksums (pyarrow 15 and
later, verified on read) and their ``danceestim`` metadata a ``sha256`` of every column
(name, type, nulls, values) and of the rest of the metadata (:func:`_table_parts`). Content
that does not match, or one Parquet table of a pair with the metadata and the other
without, is a :class:`FormatError`; tables without it (written by other tools) read without
the check. CSV files carry no checksum on purpose: CSV is the format meant for editing by hand
and by spreadsheet tools, so an edited value there is the user's data, not damage.

Imports: numpy, the standard library, ``danceestim.data``, ``errors``, ``files``,
``knowledge``, ``validation`` and the package-private modules. The optional ``pyarrow``
package is imported on first use of a Parquet file (:func:`_pyarrow`), never at import time
and never for CSV; without it, a Parquet read or write is an ImportError that says what to
install (``pip install "danceestim[parquet]"``).
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import pathlib
from collections.abc import Sequence

import numpy as np

from danceestim.data import Dataset
from danceestim.errors import FormatError, MissingFileError
from danceestim.files import atomic_open
from danceestim.io._common import (
    INFO_VERSION,
    Dance,
    check_dataset,
    closed_rows,
    count_steps,
    dances_to_dataset,
    parse_steps,
    path_arg,
)
from danceestim.io._digests import DIGEST_KEY, check_digest, digest_parts, stored_digest, without_digest
from danceestim.io._folders import write_folder
from danceestim.knowledge import Step
from danceestim.validation import check_real

__all__ = ["CLOSED_LOOP_COLUMNS", "SAMPLE_COLUMNS", "STEP_COLUMNS", "TABLE_FORMATS", "read_table", "write_table"]

SAMPLE_COLUMNS = ("dance", "t", "fx", "fy", "fz", "tx", "ty", "tz")
STEP_COLUMNS = ("dance", "step", "start", "end", "subject", "trial")
CLOSED_LOOP_COLUMNS = ("executed", "decision", "peak_force", "detected")
TABLE_FORMATS = ("parquet", "csv")
_TABLE_SUFFIXES = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
_META_KEY = b"danceestim"
_ARROW_KEYS = (b"ARROW:schema", b"pandas")  # schema metadata that pyarrow / pandas write


def _pyarrow():
    """pyarrow and pyarrow.parquet, imported on first use (an ImportError says what to install)."""
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError as exc:
        raise ImportError(
            f'reading and writing Parquet tables needs the pyarrow package ({exc}): pip install "danceestim[parquet]"'
        ) from exc
    return pyarrow, pyarrow.parquet


class _Table:
    """Columns of one CSV or Parquet file, converted on demand with errors naming file/column/row."""

    def __init__(self, path, name: str):
        self.path = path_arg(name, path)
        if not self.path.exists():
            raise MissingFileError(f"{self.path}: no such table file", self.path)
        if not self.path.is_file():
            raise FormatError(f"{self.path}: is not a file")
        self.kind = _TABLE_SUFFIXES.get(self.path.suffix.lower())
        if self.kind is None:
            raise FormatError(f"{self.path}: unknown table format {self.path.suffix!r} (expected .csv or .parquet)")
        self.meta = None
        if self.kind == "csv":
            self._read_csv()
        else:
            self._read_parquet()

    def _read_csv(self):
        try:
            with open(self.path, newline="", encoding="utf-8") as fh:
                rows = list(csv.reader(fh))
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise FormatError(f"{self.path}: cannot read the CSV file ({type(exc).__name__}: {exc})") from exc
        if not rows:
            raise FormatError(f"{self.path}: the CSV file is empty (no header row)")
        header = [h.strip() for h in rows[0]]
        dup = sorted({h for h in header if header.count(h) > 1})
        if dup:
            raise FormatError(f"{self.path}: duplicate columns {dup}")
        body = rows[1:]
        for i, row in enumerate(body):
            if len(row) != len(header):
                raise FormatError(f"{self.path}: line {i + 2} has {len(row)} fields, the header {len(header)}")
        self.n = len(body)
        self.columns = {h: [row[j] for row in body] for j, h in enumerate(header)}

    def _read_parquet(self):
        pa, pq = _pyarrow()
        try:
            table = pq.read_table(self.path, **_page_checksums(pa, "page_checksum_verification"))
            names = table.column_names
            dup = sorted({h for h in names if names.count(h) > 1})
            if dup:
                raise FormatError(f"{self.path}: duplicate columns {dup}")
            self.n = table.num_rows
            self.columns = _arrow_columns(pa, table)
        except FormatError:
            raise
        except Exception as exc:  # ArrowInvalid, OSError (a page checksum), ... on a foreign file
            raise FormatError(f"{self.path}: cannot read the Parquet file ({type(exc).__name__}: {exc})") from exc
        stored = table.schema.metadata or {}
        raw = stored.get(_META_KEY)
        if raw is None:
            for key, value in stored.items():
                if key not in _ARROW_KEYS and _json_object(value, (DIGEST_KEY, "rate_hz", "subject_names")):
                    raise FormatError(
                        f"{self.path}: the schema metadata {key!r} holds danceestim's metadata, which belongs under "
                        f"{_META_KEY!r}: the file was changed or corrupted after it was written"
                    )
            return
        try:
            meta = json.loads(raw)
        except (ValueError, RecursionError) as exc:
            raise FormatError(f"{self.path}: the danceestim metadata is not valid JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise FormatError(f"{self.path}: the danceestim metadata must be a JSON object")
        digest = stored_digest(meta, f"{self.path}: the danceestim metadata")
        if digest is not None:
            check_digest(digest, _table_parts(pa, self.columns, meta), self.path, "in its danceestim metadata")
        self.meta = meta

    def row(self, i: int) -> str:
        return f"line {i + 2}" if self.kind == "csv" else f"row {i}"

    def require(self, names: Sequence[str], what: str) -> None:
        missing = [c for c in names if c not in self.columns]
        if missing:
            raise FormatError(
                f"{self.path}: the {what} table has no column(s) {', '.join(missing)} "
                f"(found: {', '.join(self.columns) or 'none'}; needed: {', '.join(names)})"
            )

    def _missing(self, name: str, i: int):
        raise FormatError(f"{self.path}: column {name!r}, {self.row(i)}: missing value")

    def floats(self, name: str, *, nan_ok: bool = False) -> np.ndarray:
        col = self.columns[name]
        if self.kind == "csv":
            try:  # the fast path; any bad cell is found (and named) by the loop below
                out = np.asarray(col, dtype=np.float64) if self.n else np.empty(0, np.float64)
                col = ()
            except ValueError:
                out = np.empty(self.n, np.float64)
            for i, s in enumerate(col):
                s = s.strip()
                if not s:
                    if nan_ok:
                        out[i] = np.nan
                        continue
                    self._missing(name, i)
                try:
                    out[i] = float(s)
                except ValueError:
                    raise FormatError(f"{self.path}: column {name!r}, {self.row(i)}: {s!r} is not a number") from None
        else:
            pa, _ = _pyarrow()
            if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
                raise FormatError(f"{self.path}: column {name!r} must hold numbers, got {col.type}")
            if col.null_count and not nan_ok:
                self._missing(name, int(np.argmax(np.asarray(col.is_null()))))
            out = np.asarray(col.cast(pa.float64()).fill_null(np.nan), np.float64)
        bad = ~np.isfinite(out) if not nan_ok else np.isinf(out)
        if bad.any():
            i = int(np.argmax(bad))
            raise FormatError(f"{self.path}: column {name!r}, {self.row(i)}: {out[i]} (values must be finite)")
        return out

    def ints(self, name: str, *, nullable: bool = False) -> list:
        col = self.columns[name]
        if self.kind == "csv":
            out = []
            for i, s in enumerate(col):
                s = s.strip()
                if not s:
                    if not nullable:
                        self._missing(name, i)
                    out.append(None)
                    continue
                try:
                    out.append(int(s))
                except ValueError:
                    raise FormatError(f"{self.path}: column {name!r}, {self.row(i)}: {s!r} is not an integer") from None
            return out
        pa, _ = _pyarrow()
        if not pa.types.is_integer(col.type):
            raise FormatError(f"{self.path}: column {name!r} must hold integers, got {col.type}")
        out = col.to_pylist()
        if not nullable and None in out:
            self._missing(name, out.index(None))
        return out

    def strings(self, name: str) -> list:
        col = self.columns[name]
        if self.kind == "csv":
            out = [s.strip() for s in col]
        else:
            pa, _ = _pyarrow()
            if not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
                raise FormatError(f"{self.path}: column {name!r} must hold strings, got {col.type}")
            out = col.to_pylist()
        for i, s in enumerate(out):
            if s is None or s == "":
                self._missing(name, i)
        return out

    def ids(self, name: str) -> list:
        """Dance ids: integers (Parquet integer column; CSV where every value is one) or strings."""
        col = self.columns[name]
        if self.kind == "csv":
            out = self.strings(name)
            try:
                return [int(s) for s in out]
            except ValueError:
                return out
        pa, _ = _pyarrow()
        if pa.types.is_integer(col.type):
            return self.ints(name)
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            return self.strings(name)
        raise FormatError(f"{self.path}: column {name!r} must hold integer or string dance ids, got {col.type}")


def _same_marks(a: _Table, b: _Table) -> None:
    """Two Parquet tables of one export both carry the danceestim metadata (a damaged footer
    can lose a file's whole schema metadata, which would read it as a foreign table)."""
    if a.kind != "parquet" or b.kind != "parquet" or (a.meta is None) == (b.meta is None):
        return
    has, lacks = (a, b) if b.meta is None else (b, a)
    if DIGEST_KEY in has.meta:
        raise FormatError(
            f"{lacks.path}: has no danceestim metadata, though {has.path} (written by danceestim.io) has: it was "
            "changed or corrupted after it was written, or the two tables come from different exports"
        )


def _groups(ids: list) -> dict:
    """id -> row indices, ids in order of first appearance."""
    out: dict = {}
    for i, d in enumerate(ids):
        out.setdefault(d, []).append(i)
    return out


def _nice_rate(rate: float) -> float:
    """A rate estimated from float seconds, rounded to 9 significant digits (100.00000000000003 -> 100.0)."""
    return float(f"{rate:.9g}")


def read_table(samples, steps, *, rate_hz: float | None = None) -> Dataset:
    """Read dances from a samples table and a steps table (CSV or Parquet, by file suffix).

    Args:
        samples: the samples table (columns ``dance, t, fx, fy, fz, tx, ty, tz``).
        steps: the steps table (columns ``dance, step, start, end``, optional ``subject,
            trial`` and the closed-loop columns; see the module docstring).
        rate_hz: the sample rate; ``None`` infers it from ``t`` (the rate a Parquet file
            records, where it agrees). Either way ``t`` is checked to advance uniformly by
            ``1 / rate_hz`` (within 1 % of a period) inside every dance.

    Raises:
        FormatError: naming the file, column and row, for missing columns, values of the wrong
            type, missing values, NaN/inf, non-uniform ``t``, unknown step names, steps that do
            not tile their dance, dances in one table but not the other, a written Parquet
            file whose content does not match its checksums.
        TypeError, ValueError: naming the argument, for ``samples`` / ``steps`` that are not
            paths, a bad ``rate_hz``.
    """
    if rate_hz is not None:
        rate_hz = check_real("rate_hz", rate_hz, lo=0.0, lo_open=True)
    st = _Table(steps, "steps")
    sa = _Table(samples, "samples")
    _same_marks(sa, st)
    sa.require(SAMPLE_COLUMNS, "samples")
    st.require(STEP_COLUMNS[:4], "steps")
    closed_cols = [c for c in CLOSED_LOOP_COLUMNS if c in st.columns]
    if closed_cols and len(closed_cols) != len(CLOSED_LOOP_COLUMNS):
        missing = [c for c in CLOSED_LOOP_COLUMNS if c not in st.columns]
        raise FormatError(f"{st.path}: the closed-loop columns come together; missing {', '.join(missing)}")
    meta = st.meta or {}

    # samples: dances in order of first appearance, t uniform inside each
    dance_ids = sa.ids("dance")
    t = sa.floats("t")
    x = np.stack([sa.floats(c) for c in SAMPLE_COLUMNS[2:]], axis=1)
    rows = _groups(dance_ids)
    if not rows:
        raise FormatError(f"{sa.path}: the samples table has no rows")
    if rate_hz is None:
        dt = np.concatenate([np.diff(t[r]) for r in rows.values()])
        dt = dt[dt > 0]
        if not len(dt):
            raise FormatError(f"{sa.path}: cannot infer the sample rate: no dance has two samples at increasing t")
        rate_hz = _nice_rate(1.0 / float(np.median(dt)))
        stored = meta.get("rate_hz")
        known = isinstance(stored, (int, float)) and not isinstance(stored, bool)
        if known and abs(stored - rate_hz) <= 1e-6 * rate_hz:
            rate_hz = float(stored)
    period = 1.0 / rate_hz
    for d, r in rows.items():
        ts = t[r]
        off = ts - ts[0] - np.arange(len(r)) * period
        bad = np.abs(off) > 0.01 * period
        if bad.any():
            j = int(np.argmax(bad))
            raise FormatError(
                f"{sa.path}: t of dance {d!r} is not uniform at {rate_hz:g} Hz: {sa.row(r[j])} has "
                f"t = {float(ts[j])!r} s, "
                f"expected {float(ts[0] + j * period)!r} s (sample {j} of the dance)"
            )

    # steps
    step_dance = st.ids("dance")
    step_names = st.strings("step")
    start, end = st.ints("start"), st.ints("end")
    subj = st.strings("subject") if "subject" in st.columns else None
    trial = st.ints("trial") if "trial" in st.columns else None
    cl = None
    if closed_cols:
        cl = {"executed": st.ints("executed"), "decisions": st.ints("decision", nullable=True),
              "peak_force": st.floats("peak_force", nan_ok=True), "detected": st.ints("detected", nullable=True)}
    step_rows = _groups(step_dance)
    only_samples = [d for d in rows if d not in step_rows]
    only_steps = [d for d in step_rows if d not in rows]
    if only_steps:
        raise FormatError(f"{st.path}: dance(s) {only_steps[:5]} have steps but no samples in {sa.path}")
    if only_samples:
        raise FormatError(f"{sa.path}: dance(s) {only_samples[:5]} have samples but no steps in {st.path}")

    dances, names = [], []
    for d, r in rows.items():
        sr = sorted(step_rows[d], key=lambda i: start[i])
        where = f"{st.path}: dance {d!r}"
        seq = []
        for i in sr:
            if step_names[i].strip().upper() not in Step.__members__:
                raise FormatError(
                    f"{st.path}: column 'step', {st.row(i)}: unknown step {step_names[i]!r}; known steps: "
                    f"{', '.join(s.name for s in Step)}"
                )
            seq.append(step_names[i])
        values = parse_steps(seq, where)
        n = len(r)
        bounds = [start[i] for i in sr] + [end[sr[-1]]]
        for a, b in itertools.pairwise(sr):
            if end[a] != start[b]:
                raise FormatError(
                    f"{where}: the steps must follow each other: the step at {st.row(a)} ends at sample {end[a]}, "
                    f"the next ({st.row(b)}) starts at {start[b]}"
                )
        for i in sr:
            if not 0 <= start[i] < end[i] <= n:
                raise FormatError(
                    f"{where}, {st.row(i)}: step {step_names[i]} from sample {start[i]} to {end[i]} is not a "
                    f"non-empty span inside the dance's {n} samples"
                )
        for col, vals in (("subject", subj), ("trial", trial)):
            if vals is not None and len({vals[i] for i in sr}) > 1:
                got = sorted({vals[i] for i in sr})
                raise FormatError(f"{where}: column {col!r} must be the same on all its steps, got {got}")
        closed = None
        if cl is not None:
            first = sr[0]
            for f in ("decisions", "detected"):
                if cl[f][first] is not None:
                    raise FormatError(f"{where}: {st.row(first)} (its first step) must leave the closed-loop "
                                      f"transition columns empty (no transition into it)")
                if any(cl[f][i] is None for i in sr[1:]):
                    i = next(i for i in sr[1:] if cl[f][i] is None)
                    col = "decision" if f == "decisions" else f
                    raise FormatError(f"{st.path}: column {col!r}, {st.row(i)}: missing value")
            if not np.isnan(cl["peak_force"][first]):
                raise FormatError(f"{where}: {st.row(first)} (its first step) must leave peak_force empty")
            closed = {"executed": np.array([cl["executed"][i] for i in sr], np.int32),
                      "decisions": np.array([cl["decisions"][i] for i in sr[1:]], np.int32),
                      "peak_force": np.array([cl["peak_force"][i] for i in sr[1:]], np.float32),
                      "detected": np.array([cl["detected"][i] for i in sr[1:]], np.int32)}
        dances.append(Dance(x[r].astype(np.float32), values, bounds, None,
                            None if trial is None else trial[sr[0]], closed))
        names.append("subject" if subj is None else subj[sr[0]])

    full = meta.get("subject_names")
    if not (isinstance(full, list) and all(isinstance(s, str) for s in full)):
        full = None
    seed = meta.get("seed", -1)
    if isinstance(seed, bool) or not isinstance(seed, int):
        seed = -1
    dmeta = meta.get("meta", {})
    if not isinstance(dmeta, dict):
        dmeta = {}
    return dances_to_dataset(dances, names, rate_hz=rate_hz, seed=seed, meta=dmeta, subject_names=full,
                             where=f"{sa.path} + {st.path}")


def _table_columns(dataset: Dataset) -> tuple[dict, dict]:
    """(samples columns, steps columns) as numpy arrays / lists (None = missing value)."""
    rate = float(dataset.rate_hz)
    n = np.asarray(dataset.n_samples, np.int64)
    dance = np.repeat(np.arange(dataset.n_rollouts), n)
    t = np.concatenate([np.arange(k) / rate for k in n])
    f = np.concatenate([dataset.forces[i, : n[i]] for i in range(dataset.n_rollouts)])
    samples = {"dance": dance, "t": t}
    samples.update({c: f[:, j] for j, c in enumerate(SAMPLE_COLUMNS[2:])})
    steps = {c: [] for c in STEP_COLUMNS + (CLOSED_LOOP_COLUMNS if dataset.closed_loop else ())}
    for i in range(dataset.n_rollouts):
        k = count_steps(dataset, i)
        rows = closed_rows(dataset, i, k) if dataset.closed_loop else None
        for j in range(k):
            steps["dance"].append(i)
            steps["step"].append(Step(int(dataset.steps[i, j])).name)
            steps["start"].append(int(dataset.boundaries[i, j]))
            steps["end"].append(int(dataset.boundaries[i, j + 1]))
            steps["subject"].append(dataset.subject_names[int(dataset.subject[i])])
            steps["trial"].append(int(dataset.trial[i]))
            if rows is not None:
                steps["executed"].append(int(rows["executed"][j]))
                first = j == 0
                steps["decision"].append(None if first else int(rows["decisions"][j - 1]))
                pf = None if first else float(rows["peak_force"][j - 1])
                steps["peak_force"].append(None if pf is None or math.isnan(pf) else pf)
                steps["detected"].append(None if first else int(rows["detected"][j - 1]))
    return samples, steps


def _write_csv_file(path: pathlib.Path, columns: dict) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(columns))
    cells = []
    for v in columns.values():
        v = v.tolist() if isinstance(v, np.ndarray) else v
        cells.append(["" if x is None else (repr(x) if isinstance(x, float) else str(x)) for x in v])
    w.writerows(zip(*cells))
    with atomic_open(path, "w", newline="") as fh:
        fh.write(buf.getvalue())


def _page_checksums(pa, option: str) -> dict:
    """``{option: True}`` where pyarrow has Parquet page checksums (15 and later), else ``{}``."""
    major = pa.__version__.split(".", 1)[0]
    return {option: True} if major.isdigit() and int(major) >= 15 else {}


def _arrow_columns(pa, table) -> dict:
    """name -> the column as one array, dictionary-encoded columns decoded."""
    out = {}
    for h in table.column_names:
        col = table.column(h).combine_chunks()
        if pa.types.is_dictionary(col.type):
            col = col.dictionary_decode()
        out[h] = col
    return out


def _table_parts(pa, columns: dict, meta: dict) -> list:
    """What a written Parquet file's digest (in its danceestim metadata) covers: every column
    in order (name, type, null mask, values: numbers as their bytes, anything else as a JSON
    list) and the rest of the danceestim metadata."""
    parts = []
    for name, col in columns.items():
        head = f"column {name!r} {col.type}"
        parts.append((f"{head} nulls", np.asarray(col.is_null(), bool)))
        if pa.types.is_integer(col.type) or pa.types.is_floating(col.type):
            parts.append((f"{head} values", np.asarray(col.fill_null(0).to_numpy(zero_copy_only=False))))
        else:
            parts.append((f"{head} values", col.to_pylist()))
    parts.append(("danceestim metadata", without_digest(meta)))
    return parts


def _json_object(raw: bytes, keys: Sequence[str]) -> bool:
    """Whether ``raw`` is a JSON object holding all of ``keys``."""
    try:
        obj = json.loads(raw)
    except (ValueError, RecursionError):
        return False
    return isinstance(obj, dict) and all(k in obj for k in keys)


def _write_parquet_file(path: pathlib.Path, columns: dict, types: dict, meta: dict) -> None:
    pa, pq = _pyarrow()
    table = pa.table({c: pa.array(v, type=types[c]) for c, v in columns.items()})
    meta = json.loads(json.dumps(meta))
    meta[DIGEST_KEY] = digest_parts(_table_parts(pa, _arrow_columns(pa, table), meta))
    table = table.replace_schema_metadata({_META_KEY: json.dumps(meta).encode()})
    with atomic_open(path, "wb") as fh:
        pq.write_table(table, fh, **_page_checksums(pa, "write_page_checksum"))


def write_table(dataset: Dataset, folder, *, format: str = "parquet") -> pathlib.Path:  # format: the spec's name
    """Write ``samples.<ext>`` and ``steps.<ext>`` (the schema in the module docstring) into
    ``folder``, written whole or not at all; an existing folder is replaced if it holds only
    tables of an earlier export (anything else is refused).

    Args:
        dataset: the dances (open or closed loop).
        folder: the output folder.
        format: ``"parquet"`` (forces keep their dtype; seed, meta and subject_names in the
            schema metadata) or ``"csv"`` (every float written exactly: ``repr`` of its value).

    Returns:
        The folder (absolute).
    """
    dataset = check_dataset(dataset)
    folder = path_arg("folder", folder)
    if not isinstance(format, str) or format not in TABLE_FORMATS:
        raise ValueError(f"format must be one of {', '.join(TABLE_FORMATS)}, got {format!r}")
    if format == "parquet":
        pa, _ = _pyarrow()
    samples, steps = _table_columns(dataset)
    ext = format

    def build(tmp):
        if format == "csv":
            _write_csv_file(tmp / f"samples.{ext}", samples)
            _write_csv_file(tmp / f"steps.{ext}", steps)
            return
        meta = {"version": INFO_VERSION, "rate_hz": float(dataset.rate_hz), "seed": int(dataset.seed),
                "subject_names": list(dataset.subject_names), "meta": dataset.meta}
        fdt = pa.float32() if dataset.forces.dtype == np.float32 else pa.float64()
        stypes = {"dance": pa.int64(), "t": pa.float64(), **{c: fdt for c in SAMPLE_COLUMNS[2:]}}
        ktypes = {"dance": pa.int64(), "step": pa.string(), "start": pa.int64(), "end": pa.int64(),
                  "subject": pa.string(), "trial": pa.int64(), "executed": pa.int64(), "decision": pa.int64(),
                  "peak_force": pa.float64(), "detected": pa.int64()}
        _write_parquet_file(tmp / f"samples.{ext}", samples, stypes, meta)
        _write_parquet_file(tmp / f"steps.{ext}", steps, ktypes, meta)

    owned = {f"{a}.{e}" for a in ("samples", "steps") for e in TABLE_FORMATS}
    return write_folder(folder, build, lambda p: p.name in owned and p.is_file(), "dance tables (samples/steps)")
