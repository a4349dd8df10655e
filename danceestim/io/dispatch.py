"""One entry point for every format: :func:`read_dataset` by what a path is,
:func:`write_dataset` by a format name (:data:`FORMATS`).

``npz`` is :meth:`Dataset.save` / :meth:`Dataset.load` (one file); ``rosbag`` is
:mod:`danceestim.io.rosbag`, ``parquet`` and ``csv`` are :mod:`danceestim.io.tables` (a
folder each). Options are passed through to the format's reader or writer; one it does not
take is a TypeError naming it.

Imports: the standard library, ``danceestim.data``, ``errors`` and this package's modules
(never ``rosbags`` or ``pyarrow``: the format modules import those when used).
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

from danceestim.data import Dataset
from danceestim.errors import FormatError, MissingFileError
from danceestim.io._common import path_arg
from danceestim.io.rosbag import is_bag, read_rosbag, write_rosbag
from danceestim.io.tables import TABLE_FORMATS, read_table, write_table

__all__ = ["FORMATS", "read_dataset", "write_dataset"]

FORMATS = ("npz", "rosbag", "parquet", "csv")
"""What :func:`write_dataset` writes (and :func:`read_dataset` reads)."""

_BAG_OPTIONS = ("wrench_topic", "step_topic", "rate_hz", "subject")  # read_rosbag's


def _no_options(kw: dict, what: str) -> None:
    if kw:
        raise TypeError(f"{', '.join(sorted(kw))}: not an option for {what}")


def _only_options(kw: dict, allowed: Sequence[str], what: str) -> None:
    _no_options({k: v for k, v in kw.items() if k not in allowed}, what)


def read_dataset(path, **kw) -> Dataset:
    """Read a dataset from whatever ``path`` is.

    * a ``.npz`` file: :meth:`Dataset.load`;
    * a ROS bag (``.bag``, ``.mcap``, ``.db3``, a rosbag2 folder), a list of bags or a folder
      of bags: :func:`read_rosbag` (``kw``: its options);
    * a folder holding ``samples.csv`` + ``steps.csv`` or ``samples.parquet`` +
      ``steps.parquet``: :func:`read_table` (``kw``: ``rate_hz``).

    Options given as ``None`` are dropped (the reader's default applies), so a caller can pass
    its optional settings through unchanged; an option the reader does not take is a TypeError
    naming it.
    """
    kw = {k: v for k, v in kw.items() if v is not None}
    if isinstance(path, (list, tuple)):
        _only_options(kw, _BAG_OPTIONS, "ROS bags")
        return read_rosbag(path, **kw)
    p = path_arg("path", path, "a dataset file or folder path (a str or os.PathLike) or a list of ROS bag paths")
    if not p.exists():
        raise MissingFileError(f"{p}: no such dataset file or folder", p)
    if p.is_file():
        if p.suffix == ".npz":
            _no_options(kw, "a .npz dataset file")
            return Dataset.load(p)
        if is_bag(p):
            _only_options(kw, _BAG_OPTIONS, "ROS bags")
            return read_rosbag(p, **kw)
        raise FormatError(f"{p}: not a dataset file (a .npz file or a ROS bag: .bag, .mcap, .db3)")
    tables = {e: (p / f"samples.{e}", p / f"steps.{e}") for e in TABLE_FORMATS}
    found = [e for e, pair in tables.items() if any(q.is_file() for q in pair)]
    if len(found) > 1:
        raise FormatError(f"{p}: holds both CSV and Parquet tables; read one pair with read_table")
    if found:
        a, b = tables[found[0]]
        missing = [q.name for q in (a, b) if not q.is_file()]
        if missing:
            raise FormatError(f"{p}: has {(b if missing[0] == a.name else a).name} but no {missing[0]}")
        _only_options(kw, ("rate_hz",), f"{found[0]} tables")
        return read_table(a, b, **kw)
    if is_bag(p) or any(is_bag(c) for c in p.iterdir() if not c.name.startswith(".")):
        _only_options(kw, _BAG_OPTIONS, "ROS bags")
        return read_rosbag(p, **kw)
    raise FormatError(
        f"{p}: no dataset here: expected a ROS bag or a folder of them (.bag/.mcap/.db3, rosbag2 folders), "
        "or samples + steps tables (.csv or .parquet)"
    )


def write_dataset(dataset: Dataset, out, format: str, **kw) -> pathlib.Path:  # format: the CLI's name
    """Write ``dataset`` as ``format`` (one of :data:`FORMATS`): ``"npz"`` -> the file ``out``
    (:meth:`Dataset.save`); ``"rosbag"`` -> the folder ``out`` (:func:`write_rosbag`, ``kw``:
    its options); ``"parquet"``/``"csv"`` -> the folder ``out`` (:func:`write_table`). Options
    given as ``None`` are dropped. Returns ``out``."""
    if not isinstance(format, str) or format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    kw = {k: v for k, v in kw.items() if v is not None}
    out = path_arg("out", out)
    if format == "npz":
        if not isinstance(dataset, Dataset):
            raise TypeError(f"dataset must be a danceestim.data.Dataset, got {type(dataset).__name__}")
        _no_options(kw, "npz files")
        dataset.save(out)
        return out
    if format == "rosbag":
        _only_options(kw, ("version", "storage", "sensor_rate_hz"), "ROS bags")
        return write_rosbag(dataset, out, **kw)
    _no_options(kw, f"{format} tables")
    return write_table(dataset, out, format=format)
