"""The sweep's result tables on disk: their columns, the key of each row, rows read back and appended.

Results are tidy CSVs, one row per cell (``cells.csv``: subject, kappa, L, M, N, T,
T_effective), per subject and kappa (``nn_tradeoff.csv``), per population subject
(``population.csv``) and per closed-loop cell (``closed_loop.csv``). Every row carries the
fingerprint of its artefact plus its coordinates (``fingerprint``) and a digest of its own
values (``digest``, the last column: an edited row no longer verifies, :func:`row_intact`).
``cells.csv`` is appended group by group with flush + fsync (:class:`CellWriter`); on
restart the finished cells are read back (:func:`read_done`) and a torn last line is dropped,
so no cell is lost or written twice.

Imports the standard library, ``danceestim.files`` and :mod:`experiments.runs` only (the
bottom of :mod:`experiments.sweep`).
"""

from __future__ import annotations

import csv
import os
import pathlib

from danceestim import files
from danceestim.experiments import runs

FIELDS = ["subject", "kappa", "n_last", "n_mix", "n_states", "n_segments", "t_effective", "success", "stop",
          "mistake", "transitions", "sequences", "successful_sequences", "rate_method1", "rate_method2"]
KEY_FIELDS = ("subject", "kappa", "n_last", "n_mix", "n_states", "n_segments", "t_effective")
CELL_FIELDS = FIELDS + ["fingerprint", runs.DIGEST_FIELD]  # fingerprint: the run's results + the coordinates;
# digest: of the row's values (runs.row_digest)
NN_FIELDS = ["subject", "method", "kappa", "success", "stop", "mistake", "transitions", "sequences",
             "successful_sequences", "rate_method1", "rate_method2", "fingerprint", runs.DIGEST_FIELD]
POPULATION_FIELDS = ["subject", "skill", "success", "stop", "mistake", "transitions", "sequences",
                     "successful_sequences", "rate_method1", "rate_method2", "fingerprint", runs.DIGEST_FIELD]
CLOSED_FIELDS = ["subject", "kappa", "n_last", "mode", "closed_success", "closed_stop", "closed_mistake",
                 "closed_not_reached", "closed_completed", "closed_rate_method1", "closed_rate_method2",
                 "offline_success", "offline_stop", "offline_mistake", "offline_successful_sequences",
                 "offline_rate_method1", "offline_rate_method2", "transitions", "sequences", "fingerprint",
                 runs.DIGEST_FIELD]
RESULT_CSVS = ("cells.csv", "nn_tradeoff.csv", "population.csv", "closed_loop.csv")  # each with a Parquet copy


def cell_key(row) -> tuple:
    return (str(row["subject"]), float(row["kappa"]), int(row["n_last"]), int(row["n_mix"]), int(row["n_states"]),
            int(row["n_segments"]), round(float(row["t_effective"]), 6))


def nn_key(row) -> tuple:
    return (str(row["subject"]), float(row["kappa"]))


def pop_key(row) -> tuple:
    return (str(row["subject"]), round(float(row["skill"]), 9))


def closed_key(row) -> tuple:
    return (row["subject"], float(row["kappa"]), int(row["n_last"]), row["mode"])


def read_rows(path: pathlib.Path) -> tuple[list[str], list[dict], bool]:
    """``(header, rows, torn)`` of a CSV; a torn last line (interrupted append) is left out."""
    text = path.read_text()
    torn = bool(text) and not text.endswith("\n")
    if torn:
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(text.splitlines())
    rows = list(reader)
    return list(reader.fieldnames or []), rows, torn


def sealed(rows, fields: list[str]) -> list[dict]:
    """The rows, each with its :func:`experiments.runs.row_digest` (the last column of every
    result CSV): written with it, a row read back is known to hold the values it was written with."""
    return [{**r, runs.DIGEST_FIELD: runs.row_digest(r, fields)} for r in rows]


def row_intact(row: dict, fields: list[str]) -> bool:
    return row.get(runs.DIGEST_FIELD) == runs.row_digest(row, fields)


def rows_verify(path: pathlib.Path, fields: list[str], fp: str, key) -> bool:
    """Whether the result CSV at ``path`` has this version's columns and every row carries the
    fingerprint ``fp`` (with its coordinates) and the digest of its values."""
    try:
        header, rows, _ = read_rows(path)
    except (OSError, UnicodeDecodeError, csv.Error):
        return False
    if header != fields:
        return False
    try:
        return all(r.get("fingerprint") == runs.row_fingerprint(fp, key(r)) and row_intact(r, fields) for r in rows)
    except (KeyError, TypeError, ValueError):
        return False


def read_done(path: pathlib.Path) -> set:
    """Keys of finished cells; a torn last line (interrupted write) is dropped from the file."""
    if not path.exists():
        return set()
    header, rows, torn = read_rows(path)
    if torn:
        files.write_csv(path, rows, header)
    return {cell_key(r) for r in rows}


class CellWriter:
    """Appends rows to ``cells.csv``, each batch flushed and fsynced (a kill tears at most the
    last line, which :func:`read_done` drops)."""

    def __init__(self, path: pathlib.Path):
        self.path = path
        new = not path.exists() or path.stat().st_size == 0
        self.fh = open(path, "a", newline="")  # noqa: SIM115 -- held open across writes, closed by close()
        self.w = csv.DictWriter(self.fh, fieldnames=CELL_FIELDS)
        if new:
            self.w.writeheader()
            self._sync()

    def write(self, rows):
        self.w.writerows(sealed(rows, CELL_FIELDS))
        self._sync()

    def _sync(self):
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self):
        self.fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
