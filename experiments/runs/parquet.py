"""Parquet copies of a run's result CSVs: typed tables beside the CSVs of a finished run.

Imports the standard library, ``tqdm``, ``danceestim.files`` and :mod:`experiments.runs.folders`
only; :mod:`experiments.runs` loads it on first use. pyarrow (an optional dependency) is
imported by ``danceestim.files`` only when it is installed and a copy is written.
"""

from __future__ import annotations

import csv
import importlib.util
import pathlib
from collections.abc import Iterable

from tqdm.auto import tqdm

from danceestim import files
from danceestim.experiments.runs.folders import matching

PARQUET_NOTE = 'Parquet copies of the CSV results skipped (pyarrow not installed: pip install "danceestim[parquet]")'


def parquet_names(csv_names: Iterable[str]) -> tuple[str, ...]:
    """The Parquet copy of each result CSV (``cells.csv`` -> ``cells.parquet``; patterns too)."""
    return tuple(n[: -len(".csv")] + ".parquet" for n in csv_names)


def drop_parquet_copies(folder: pathlib.Path, csv_names: Iterable[str]) -> None:
    """Before a run works in ``folder``: remove the Parquet copies a finished run left, so a
    Parquet file only ever stands beside the finished CSV it copies (the run writes them
    again when it completes: :func:`write_parquet_copies`)."""
    for p in matching(folder, parquet_names(csv_names)):
        p.unlink()


def write_parquet_copies(folder: pathlib.Path, csv_names: Iterable[str]) -> list[str]:
    """Beside every result CSV in ``folder`` matching ``csv_names``, the same table as Parquet
    (tidy: one row a row of the CSV, typed columns -- ints, floats, bools, strings -- for
    pandas, polars, DuckDB or Arrow). Returns the names written; prints :data:`PARQUET_NOTE`
    and writes none without pyarrow (an optional dependency)."""
    paths = [p for p in matching(folder, csv_names) if p.suffix == ".csv"]
    if not paths:
        return []
    if importlib.util.find_spec("pyarrow") is None:
        tqdm.write(PARQUET_NOTE)  # on its own line, above any progress bar of the run
        return []
    written = []
    for p in paths:
        with open(p, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            fields = list(reader.fieldnames or [])
        if fields:
            files.write_parquet(p.with_suffix(".parquet"), rows, fields)
            written.append(p.with_suffix(".parquet").name)
    return written
