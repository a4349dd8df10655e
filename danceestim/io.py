"""Recorded dances in and out: ROS bags and tables (CSV / Parquet), next to the ``.npz`` files.

Every reader returns a :class:`~danceestim.data.Dataset` (forces float32, padded with zeros to
the longest dance); every writer writes into a temp folder and renames it into place, so an
interrupted write never leaves a half-written export (see :func:`_write_folder`). The optional
packages are imported only when used: ROS bags need ``rosbags`` (``pip install
"danceestim[rosbag]"``), Parquet needs ``pyarrow`` (``pip install "danceestim[parquet]"``).

**ROS bags** (:func:`read_rosbag`, :func:`write_rosbag`; ROS 2 rosbag2 with MCAP or SQLite3
storage, ROS 1 ``.bag``), one dance per bag:

* ``/ft_sensor/wrench`` (``geometry_msgs/msg/WrenchStamped``): the F/T sensor at its own rate
  (1 kHz on MS DanceR), timed by the header stamps; block-averaged to ``rate_hz`` (the sensor
  rate, estimated from the stamps, must be an integer multiple of it). Sample ``j`` of the
  dance is the mean of sensor samples ``j m .. j m + m - 1`` (``m`` = sensor rate / rate_hz);
  a partial last block is dropped. ``Fx, Fy, Fz`` = ``wrench.force``, ``Mx, My, Mz`` =
  ``wrench.torque``.
* ``/dance/step`` (``std_msgs/msg/String``): the step name (CCL, CCR, NT, RT, ST) at each step's
  start and ``END`` when the last step ends, timed by the bag's receive time; boundary =
  ``round((t - t0) * rate_hz)`` (half up), ``t0`` = the first wrench sample's stamp.
* ``/dance/info`` (``std_msgs/msg/String``, optional, written by :func:`write_rosbag`): one
  JSON message with the dance's subject, subject_names, trial, seed, rate_hz, meta and (closed
  loop) its decisions, so a written dataset reads back whole. A ROS 1 bag has no custom
  metadata, so both versions carry it as a topic.

A written bag's ``/dance/info`` also holds ``sha256``: the SHA-256 of the wrench stream (header
stamps and the six values, as stored), the step messages (receive times and texts) and the
rest of the info object (:func:`_bag_parts`). A bag whose content does not match it is a
:class:`FormatError`, and so is danceestim's info message on another topic; a bag without
the digest (recorded by other tools) reads without the check.

**Tables** (:func:`read_table`, :func:`write_table`): two tables, one row a sample and one
row a step.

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

:func:`read_dataset` / :func:`write_dataset` dispatch on a path / a format name
(:data:`FORMATS`). What is not stored anywhere: padding beyond a dance's ``n_samples`` and
steps (a dataset reads back padded to its longest dance).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import pathlib
import secrets
import shutil
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from danceestim.data import CHANNELS, Dataset
from danceestim.errors import FormatError, MissingFileError
from danceestim.files import atomic_open, fsync_dir
from danceestim.knowledge import Step, check_sequence
from danceestim.validation import check_int, check_real

__all__ = [
    "FORMATS", "WRENCH_TOPIC", "STEP_TOPIC", "INFO_TOPIC", "END", "SAMPLE_COLUMNS", "STEP_COLUMNS",
    "CLOSED_LOOP_COLUMNS", "read_rosbag", "write_rosbag", "read_table", "write_table", "read_dataset",
    "write_dataset",
]

FORMATS = ("npz", "rosbag", "parquet", "csv")
"""What :func:`write_dataset` writes (and :func:`read_dataset` reads)."""

WRENCH_TOPIC = "/ft_sensor/wrench"
STEP_TOPIC = "/dance/step"
INFO_TOPIC = "/dance/info"
END = "END"
WRENCH_TYPE = "geometry_msgs/msg/WrenchStamped"
STRING_TYPE = "std_msgs/msg/String"
FRAME_ID = "ft_sensor"
GAP_PERIODS = 1.5  # a wrench interval longer than this many sample periods is a gap
SHORT_PERIODS = 0.5  # ... shorter than this many is a duplicated / foreign sample
RATE_RTOL = 0.01  # sensor rate / rate_hz within 1 % of an integer
START_NS = 1_000_000_000 * 10**9  # stamp of every written dance's first sample (2001-09-09), fixed: reproducible bags
ROSBAG2_VERSION = 8  # the older of the two rosbag2 versions rosbags writes
INFO_VERSION = 1

SAMPLE_COLUMNS = ("dance", "t", "fx", "fy", "fz", "tx", "ty", "tz")
STEP_COLUMNS = ("dance", "step", "start", "end", "subject", "trial")
CLOSED_LOOP_COLUMNS = ("executed", "decision", "peak_force", "detected")
TABLE_FORMATS = ("parquet", "csv")
_TABLE_SUFFIXES = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
_META_KEY = b"danceestim"
_BAG_SUFFIXES = (".bag", ".mcap", ".db3")
DIGEST_KEY = "sha256"  # the digest's key in a bag's /dance/info and in a Parquet file's danceestim metadata
MARK_KEY = "danceestim.sha256"  # ... and in a rosbag2 folder's metadata.yaml custom_data (the same digest)
_ARROW_KEYS = (b"ARROW:schema", b"pandas")  # schema metadata that pyarrow / pandas write


# ----------------------------------------------------------------------------- optional packages
def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise ImportError(
            f'reading and writing ROS bags needs the rosbags package ({exc}): pip install "danceestim[rosbag]"'
        ) from exc
    return AnyReader, Writer1, Writer2, StoragePlugin, Stores, get_typestore


def _pyarrow():
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError as exc:
        raise ImportError(
            f'reading and writing Parquet tables needs the pyarrow package ({exc}): pip install "danceestim[parquet]"'
        ) from exc
    return pyarrow, pyarrow.parquet


# ----------------------------------------------------------------------------- crash-safe folders
def _write_folder(folder, build: Callable[[pathlib.Path], None], owned: Callable[[pathlib.Path], bool],
                  what: str) -> pathlib.Path:
    """Build a whole export folder in a temp sibling, then rename it into place.

    An existing ``folder`` is replaced only if it is empty or holds nothing but ``what``
    (``owned`` entries from an earlier export); anything else in it is refused, never deleted.
    A replaced folder is first renamed aside and removed after the new one is in place, so at
    every moment the path holds a complete old or new export (or, for the instant between the
    two renames, nothing, with the old one beside it).
    """
    folder = pathlib.Path(folder).absolute()
    if folder.exists():
        if not folder.is_dir():
            raise FileExistsError(f"{folder}: exists and is not a folder; {what} are written into a folder")
        foreign = sorted(c.name for c in folder.iterdir() if not owned(c))
        if foreign:
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            raise FileExistsError(
                f"{folder}: holds files that are not {what} ({shown}); the export replaces the whole folder, "
                "so write into a new or empty folder"
            )
    folder.parent.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid()}.{secrets.token_hex(4)}"
    tmp = folder.with_name(f".{folder.name}.{tag}.tmp")
    tmp.mkdir()
    try:
        build(tmp)
        _fsync_tree(tmp)
        if folder.exists():
            old = folder.with_name(f".{folder.name}.{tag}.old")
            os.replace(folder, old)
            try:
                os.replace(tmp, folder)
            except BaseException:
                os.replace(old, folder)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(folder.parent)
    return folder


def _fsync_tree(folder: pathlib.Path) -> None:
    """fsync every file and folder under ``folder`` (the bag writers do not), so the rename
    that publishes it never outlives its content after a power cut."""
    for root, _, files in os.walk(folder):
        for name in files:
            fd = os.open(os.path.join(root, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(root)


def _check_dataset(dataset) -> Dataset:
    if not isinstance(dataset, Dataset):
        raise TypeError(f"dataset must be a danceestim.data.Dataset, got {type(dataset).__name__}")
    if dataset.n_rollouts == 0:
        raise ValueError("the dataset has no dances to write")
    return dataset


class _Dance(NamedTuple):
    """One dance as read from a file, before padding."""

    forces: np.ndarray  # [n, 6] float32
    steps: list  # Step values
    bounds: list  # len(steps) + 1 sample indices
    subject: str | None
    trial: int | None
    closed: dict | None  # executed [n], decisions / peak_force / detected [n - 1] (unpadded)


def _dances_to_dataset(dances: list, names: Sequence[str], *, rate_hz: float, seed: int, meta: dict,
                       subject_names: Sequence[str] | None, where: str) -> Dataset:
    """Pad dances into a Dataset; ``names`` is each dance's subject name, ``subject_names`` the
    full list to index them by (``None``: the names in order of first appearance)."""
    order = list(dict.fromkeys(names))
    if subject_names is None or not set(order) <= set(subject_names):
        subject_names = order
    index = {n: i for i, n in enumerate(subject_names)}
    trials, counter = [], {}
    for d, n in zip(dances, names):
        trials.append(counter.get(n, 0) if d.trial is None else d.trial)
        counter[n] = counter.get(n, 0) + 1
    r = len(dances)
    s = max(len(d.forces) for d in dances)
    k = max(len(d.steps) for d in dances)
    forces = np.zeros((r, s, len(CHANNELS)), np.float32)
    steps = np.full((r, k), -1, np.int32)
    bounds = np.full((r, k + 1), -1, np.int32)
    for i, d in enumerate(dances):
        forces[i, : len(d.forces)] = d.forces
        steps[i, : len(d.steps)] = d.steps
        bounds[i, : len(d.bounds)] = d.bounds
    closed = {}
    has = [d.closed is not None for d in dances]
    if any(has) and not all(has):
        raise FormatError(f"{where}: some dances hold closed-loop decisions and others do not; read them separately")
    if all(has):
        k1 = max(k - 1, 0)
        closed = dict(decisions=np.full((r, k1), -2, np.int32), executed=np.full((r, k), -1, np.int32),
                      peak_force=np.full((r, k1), np.nan, np.float32), detected=np.full((r, k1), -1, np.int32))
        for i, d in enumerate(dances):
            for f, a in closed.items():
                a[i, : len(d.closed[f])] = d.closed[f]
    try:
        return Dataset(
            forces=forces, n_samples=np.array([len(d.forces) for d in dances], np.int32), steps=steps,
            boundaries=bounds, subject=np.array([index[n] for n in names], np.int32),
            trial=np.array(trials, np.int32), rate_hz=rate_hz, subject_names=tuple(subject_names), seed=seed,
            meta=meta, **closed,
        )
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{where}: not a valid dataset: {exc}") from exc


def _parse_steps(names: Sequence[str], where: str) -> list:
    """Step names -> Step values, checked against the waltz rules (a FormatError naming ``where``)."""
    try:
        return [int(s) for s in check_sequence([_step_value(n, where) for n in names])]
    except ValueError as exc:
        if isinstance(exc, FormatError):
            raise
        raise FormatError(f"{where}: {exc}") from None


def _step_value(name, where: str) -> Step:
    try:
        return Step.parse(name)
    except ValueError:
        raise FormatError(
            f"{where}: unknown step {name!r}; known steps: {', '.join(s.name for s in Step)}"
        ) from None


def _closed_from_json(obj, n_steps: int, where: str) -> dict:
    """The closed-loop rows of one dance from JSON lists (null = NaN in peak_force)."""
    if not isinstance(obj, dict):
        raise FormatError(f"{where}: closed_loop must be a JSON object")
    out = {}
    for f, length in (("executed", n_steps), ("decisions", n_steps - 1), ("peak_force", n_steps - 1),
                      ("detected", n_steps - 1)):
        v = obj.get(f)
        if not isinstance(v, list) or len(v) != length:
            raise FormatError(f"{where}: closed_loop.{f} must be a list of {length} values, got {v!r}")
        if f == "peak_force":
            if any(x is not None and (isinstance(x, bool) or not isinstance(x, (int, float))) for x in v):
                raise FormatError(f"{where}: closed_loop.peak_force must hold numbers or null, got {v!r}")
            out[f] = np.array([np.nan if x is None else x for x in v], np.float32)
        else:
            if any(isinstance(x, bool) or not isinstance(x, int) for x in v):
                raise FormatError(f"{where}: closed_loop.{f} must hold integers, got {v!r}")
            out[f] = np.array(v, np.int32)
    return out


def _closed_rows(dataset: Dataset, i: int, n: int) -> dict:
    """Dance ``i``'s closed-loop rows, unpadded (``n`` steps)."""
    return dict(executed=dataset.executed[i, :n], decisions=dataset.decisions[i, : n - 1],
                peak_force=dataset.peak_force[i, : n - 1], detected=dataset.detected[i, : n - 1])


def _n_steps(dataset: Dataset, i: int) -> int:
    return int(np.sum(np.asarray(dataset.steps[i]) >= 0))


# ----------------------------------------------------------------------------- arguments and digests
def _path_arg(name: str, value) -> pathlib.Path:
    """``value`` (a ``str`` or ``os.PathLike``) as a path; anything else is a TypeError or
    ValueError naming the argument ``name``."""
    if isinstance(value, os.PathLike):
        value = os.fspath(value)
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a path (a str or os.PathLike), got {type(value).__name__}: {value!r:.80}")
    if not value:
        raise ValueError(f"{name} must be a path, got an empty string")
    if "\0" in value:
        raise ValueError(f"{name} must be a path, got {value!r:.80}, which holds a NUL character")
    return pathlib.Path(value)


def _digest(parts: Sequence[tuple[str, object]]) -> str:
    """The SHA-256 (hex) of named parts, in order: a numpy array by its dtype, shape and
    little-endian bytes, anything else by its canonical JSON (sorted keys, no spaces; ``repr``
    of what JSON has no form for). Every name and body is length-prefixed, so two different
    lists of parts never hash alike."""
    h = hashlib.sha256()
    for name, value in parts:
        if isinstance(value, np.ndarray):
            a = np.ascontiguousarray(value)
            if a.dtype.byteorder == ">":
                a = a.astype(a.dtype.newbyteorder("<"))
            head, body = f"{name}|{a.dtype.str}|{a.shape}", a.tobytes()
        else:
            head, body = f"{name}|json", json.dumps(value, sort_keys=True, separators=(",", ":"), default=repr).encode()
        for b in (head.encode(), body):
            h.update(len(b).to_bytes(8, "little"))
            h.update(b)
    return h.hexdigest()


def _stored_digest(container: dict, where: str) -> str | None:
    """The digest a file carries (``None``: it has none), checked for form."""
    if DIGEST_KEY not in container:
        return None
    v = container[DIGEST_KEY]
    if not (isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)):
        raise FormatError(f"{where}: bad {DIGEST_KEY!r}: {v!r:.80} (a SHA-256 digest is 64 lowercase hex digits)")
    return v


def _check_digest(stored: str, parts: Sequence[tuple[str, object]], path, what: str) -> None:
    if _digest(parts) != stored:
        raise FormatError(
            f"{path}: its content does not match the SHA-256 digest written with it ({what}): it was changed or "
            "corrupted after it was written"
        )


def _without_digest(info: dict) -> dict:
    return {k: v for k, v in info.items() if k != DIGEST_KEY}


# ----------------------------------------------------------------------------- ROS bags
def _is_bag(p: pathlib.Path) -> bool:
    return (p.is_file() and p.suffix in _BAG_SUFFIXES) or (p.is_dir() and (p / "metadata.yaml").is_file())


def _bag_paths(path) -> list:
    """One bag, a list of bags (kept in order) or a folder of bags (sorted by name)."""
    if isinstance(path, (list, tuple)):
        if not path:
            raise ValueError("path: an empty list of bags")
        bags = []
        for i, p in enumerate(path):
            p = _path_arg(f"path[{i}]", p)
            if not p.exists():
                raise MissingFileError(f"{p}: no such ROS bag", p)
            if not _is_bag(p):
                raise FormatError(f"{p}: not a ROS bag (a .bag/.mcap/.db3 file or a rosbag2 folder with metadata.yaml)")
            bags.append(p)
        dup = sorted({str(b) for b in bags if bags.count(b) > 1})
        if dup:
            raise ValueError(f"path: bags listed twice: {', '.join(dup)}")
        return bags
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a bag or folder path (a str or os.PathLike) or a list of bag paths, "
                        f"got {type(path).__name__}: {path!r:.80}")
    p = _path_arg("path", path)
    if not p.exists():
        raise MissingFileError(f"{p}: no such ROS bag or folder", p)
    if _is_bag(p):
        return [p]
    if p.is_dir():
        bags = [c for c in sorted(p.iterdir(), key=lambda c: c.name) if not c.name.startswith(".") and _is_bag(c)]
        if bags:
            return bags
        raise FormatError(
            f"{p}: no ROS bags in this folder (expected .bag, .mcap or .db3 files, or rosbag2 folders "
            "with a metadata.yaml)"
        )
    raise FormatError(f"{p}: not a ROS bag (a .bag/.mcap/.db3 file or a rosbag2 folder with metadata.yaml)")


def _connections(reader, bag, topic: str, msgtype: str, *, required: bool = True) -> list:
    found = [c for c in reader.connections if c.topic == topic]
    if not found:
        if not required:
            return []
        topics = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
        raise FormatError(f"{bag}: no topic {topic!r} (topics in the bag: {topics})")
    bad = sorted({c.msgtype for c in found if c.msgtype != msgtype})
    if bad:
        raise FormatError(f"{bag}: topic {topic!r} carries {', '.join(bad)}, expected {msgtype}")
    return found


def _messages(reader, bag, topic: str, conns: list):
    """(receive time ns, message) of a topic, in receive order; bad bytes are a FormatError."""
    try:
        for con, t, raw in reader.messages(connections=conns):
            yield t, reader.deserialize(raw, con.msgtype)
    except Exception as exc:  # noqa: BLE001 -- any failure to decode foreign bytes is a format error
        raise FormatError(f"{bag}: topic {topic!r}: cannot read a message ({type(exc).__name__}: {exc})") from exc


def _wrench_stream(reader, bag, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """``(header stamps [N] int64 ns, values [N, 6] float64)`` of the wrench topic, as stored."""
    conns = _connections(reader, bag, topic, WRENCH_TYPE)
    stamps, values = [], []
    for _, m in _messages(reader, bag, topic, conns):
        s, f, q = m.header.stamp, m.wrench.force, m.wrench.torque
        stamps.append(int(s.sec) * 1_000_000_000 + int(s.nanosec))
        values.append((f.x, f.y, f.z, q.x, q.y, q.z))
    return np.asarray(stamps, np.int64), np.asarray(values, np.float64).reshape(-1, len(CHANNELS))


def _wrench_forces(bag, topic: str, stamps: np.ndarray, x: np.ndarray, rate_hz: float) -> tuple[np.ndarray, int]:
    """``(forces [n, 6] float32 at rate_hz, t0 ns)`` from the wrench stream, checked."""
    where = f"{bag}: topic {topic!r}"
    if len(stamps) < 2:
        raise FormatError(f"{where}: {len(stamps)} message(s); need at least 2 to know the sensor rate")
    t0 = int(stamps[0])
    bad = ~np.isfinite(x)
    if bad.any():
        i, c = (int(v[0]) for v in np.nonzero(bad))
        raise FormatError(
            f"{where}: message {i} (t = {(stamps[i] - t0) / 1e9:.6f} s) has a non-finite {CHANNELS[c]} "
            f"({x[i, c]}); {int(bad.any(1).sum())} message(s) hold NaN/inf forces"
        )
    dt = np.diff(stamps)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        raise FormatError(
            f"{where}: the header stamps are not increasing: message {i + 1} is stamped "
            f"{(stamps[i + 1] - t0) / 1e9:.6f} s, message {i} {(stamps[i] - t0) / 1e9:.6f} s after the first"
        )
    period = float(np.median(dt))
    gap = dt > GAP_PERIODS * period
    if gap.any():
        i = int(np.argmax(gap))
        raise FormatError(
            f"{where}: a gap in the wrench stream of {dt[i] / 1e9:.6f} s ({dt[i] / period:.1f} sample periods) "
            f"after t = {(stamps[i] - t0) / 1e9:.6f} s (message {i}); the stream must be continuous"
        )
    short = dt < SHORT_PERIODS * period
    if short.any():
        i = int(np.argmax(short))
        raise FormatError(
            f"{where}: irregular header stamps: message {i + 1} follows message {i} after {dt[i] / 1e9:.6f} s, "
            f"{dt[i] / period:.2f} sample periods (a duplicated sample, or a second sensor on the topic?)"
        )
    sensor_hz = (len(stamps) - 1) * 1e9 / float(stamps[-1] - stamps[0])
    ratio = sensor_hz / rate_hz
    m = round(ratio)
    if m < 1 or abs(ratio - m) > RATE_RTOL * m:
        raise FormatError(
            f"{where}: the sensor rate ({sensor_hz:.6g} Hz, from the header stamps) is not an integer multiple "
            f"of rate_hz={rate_hz:g}, so it cannot be block-averaged to it"
        )
    n = len(stamps) // m
    drift = n * abs(m * rate_hz / sensor_hz - 1.0)  # samples the nominal clock is off by at the end
    if drift > 0.5:
        raise FormatError(
            f"{where}: the sensor rate ({sensor_hz:.6g} Hz, from the header stamps) is not {m} x rate_hz={rate_hz:g}: "
            f"over the dance's {n} samples its clock drifts {drift:.2f} samples from the nominal one"
        )
    forces = x[: n * m].reshape(n, m, len(CHANNELS)).mean(axis=1).astype(np.float32)
    return forces, t0


def _step_stream(reader, bag, topic: str) -> tuple[np.ndarray, list]:
    """``(receive times [K] int64 ns, texts)`` of the step topic, as stored."""
    conns = _connections(reader, bag, topic, STRING_TYPE)
    times, texts = [], []
    for t, m in _messages(reader, bag, topic, conns):
        times.append(int(t))
        texts.append(str(m.data))
    return np.asarray(times, np.int64), texts


def _step_bounds(bag, topic: str, wrench_topic: str, stream: tuple, t0: int, n: int, rate_hz: float):
    """(steps, boundaries) from the step topic's stream (receive times), checked."""
    where = f"{bag}: topic {topic!r}"
    names, times, end = [], [], None
    for i, (t, data) in enumerate(zip(stream[0].tolist(), stream[1])):
        word = data.strip()
        if end is not None:
            raise FormatError(f"{where}: message {i} ({word!r}, t = {(t - t0) / 1e9:.6f} s) comes after {END}")
        if word.upper() == END:
            end = t
            continue
        if word.upper() not in Step.__members__:
            raise FormatError(
                f"{where}: message {i} (t = {(t - t0) / 1e9:.6f} s): unknown step {data!r}; known steps: "
                f"{', '.join(s.name for s in Step)}, then {END} when the last step ends"
            )
        names.append(word)
        times.append(t)
    if end is None:
        raise FormatError(f"{where}: no {END} message (sent when the last step ends), so the last step has no end")
    steps = _parse_steps(names, where)
    times.append(end)
    bounds = [math.floor((t - t0) * rate_hz / 1e9 + 0.5) for t in times]
    for k, (t, b) in enumerate(zip(times, bounds)):
        if not 0 <= b <= n:
            what = f"step {k} ({names[k]})" if k < len(names) else END
            raise FormatError(
                f"{where}: {what} at t = {(t - t0) / 1e9:.6f} s lies outside the recorded span of {wrench_topic!r} "
                f"(0 .. {n / rate_hz:.6f} s, {n} samples at {rate_hz:g} Hz)"
            )
    for k in range(len(bounds) - 1):
        if bounds[k + 1] <= bounds[k]:
            nxt = names[k + 1] if k + 1 < len(names) else END
            raise FormatError(
                f"{where}: {nxt} (message {k + 1}) starts at sample {bounds[k + 1]}, not after {names[k]} "
                f"(sample {bounds[k]}); steps must be at least one sample ({1 / rate_hz:g} s) long"
            )
    return steps, bounds


def _info_message(reader, bag, skip: Sequence[str]) -> dict | None:
    """The bag's ``/dance/info`` JSON object (``None``: the bag has none), not yet checked.

    A bag without one is also checked for danceestim's info message on another String topic
    (not in ``skip``), which only a changed topic name puts there: that is a FormatError, not
    a foreign bag."""
    conns = _connections(reader, bag, INFO_TOPIC, STRING_TYPE, required=False)
    if not conns:
        for con in reader.connections:
            if con.msgtype != STRING_TYPE or con.topic in skip:
                continue
            first = _messages(reader, bag, con.topic, [con])
            try:
                msg = next(first, None)
            except FormatError:  # an unreadable topic the dance does not need
                continue
            finally:
                first.close()
            try:
                obj = None if msg is None else json.loads(msg[1].data)
            except (ValueError, RecursionError):
                continue
            if isinstance(obj, dict) and obj.get("format") == "danceestim":
                raise FormatError(
                    f"{bag}: topic {con.topic!r} holds a danceestim dance info message, which belongs on "
                    f"{INFO_TOPIC!r}: the bag was changed or corrupted after it was written"
                )
        return None
    where = f"{bag}: topic {INFO_TOPIC!r}"
    msgs = [m for _, m in _messages(reader, bag, INFO_TOPIC, conns)]
    if len(msgs) != 1:
        raise FormatError(f"{where}: expected one message, got {len(msgs)}")
    try:
        info = json.loads(msgs[0].data)
    except (ValueError, RecursionError) as exc:
        raise FormatError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(info, dict):
        raise FormatError(f"{where}: must be a JSON object, got {type(info).__name__}")
    return info


def _bag_mark(reader) -> object:
    """The digest a rosbag2 folder's metadata.yaml records in its custom_data (``None``: none,
    or a ROS 1 bag / bare storage file, which have no custom_data)."""
    for r in getattr(reader, "readers", ()):
        for part in (r, getattr(r, "storage", None)):  # rosbags: Reader.storage.metadata.custom
            custom = getattr(getattr(part, "metadata", None), "custom", None)
            if isinstance(custom, dict) and MARK_KEY in custom:
                return custom[MARK_KEY]
    return None


def _bag_parts(stamps: np.ndarray, values: np.ndarray, times: np.ndarray, texts: Sequence[str], info: dict) -> list:
    """What a written bag's digest (in ``/dance/info``) covers: the wrench stream (header
    stamps int64 ns, values float64), the step messages (receive times int64 ns, texts) and
    the rest of the info object."""
    return [("wrench stamps", stamps), ("wrench values", values), ("step times", times), ("step texts", list(texts)),
            ("info", _without_digest(info))]


def _check_info(info: dict, n_steps: int, where: str) -> dict:
    checks = {"subject": lambda v: isinstance(v, str) and v != "",
              "subject_names": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
              "trial": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "seed": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "rate_hz": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0,
              "meta": lambda v: isinstance(v, dict)}
    for key, ok in checks.items():
        if key in info and not ok(info[key]):
            raise FormatError(f"{where}: bad {key!r}: {info[key]!r}")
    if "closed_loop" in info:
        info["closed_loop"] = _closed_from_json(info["closed_loop"], n_steps, where)
    return info


def _read_one_bag(bag, *, wrench_topic: str, step_topic: str, rate_hz: float):
    """One dance from one bag: the streams are read whole, checked against the digest in
    ``/dance/info`` (where it has one), then decoded and checked."""
    any_reader, _, _, _, stores, get_typestore = _rosbags()
    store = stores.ROS1_NOETIC if bag.suffix == ".bag" else stores.ROS2_HUMBLE
    try:
        reader = any_reader([bag], default_typestore=get_typestore(store))
        reader.open()
    except Exception as exc:  # noqa: BLE001 -- any failure to open a foreign file is a format error
        raise FormatError(f"{bag}: not a readable ROS bag ({type(exc).__name__}: {exc})") from exc
    try:
        mark = _bag_mark(reader)
        stamps, values = _wrench_stream(reader, bag, wrench_topic)
        stream = _step_stream(reader, bag, step_topic)
        info = _info_message(reader, bag, (wrench_topic, step_topic))
    finally:
        reader.close()
    where = f"{bag}: topic {INFO_TOPIC!r}"
    stored = None if info is None else _stored_digest(info, where)
    if mark is not None:
        mark = _stored_digest({DIGEST_KEY: mark}, f"{bag}: metadata.yaml custom_data {MARK_KEY!r}")
        if mark != stored:
            found = f"no {INFO_TOPIC!r} message" if info is None else f"another digest (or none) in {INFO_TOPIC!r}"
            raise FormatError(
                f"{bag}: its metadata.yaml records the digest of a bag written by danceestim.io (custom_data "
                f"{MARK_KEY!r}), but the bag holds {found}: it was changed or corrupted after it was written"
            )
    if stored is not None:
        _check_digest(stored, _bag_parts(stamps, values, *stream, info), bag, f"in {INFO_TOPIC!r}")
    forces, t0 = _wrench_forces(bag, wrench_topic, stamps, values, rate_hz)
    steps, bounds = _step_bounds(bag, step_topic, wrench_topic, stream, t0, len(forces), rate_hz)
    if info is not None:
        info = _check_info(info, len(steps), where)
    closed = None if info is None else info.get("closed_loop")
    if closed is not None and "rate_hz" in info and float(info["rate_hz"]) != rate_hz:  # sample indices at the written rate
        d = closed["detected"]
        closed["detected"] = np.where(d >= 0, np.floor(d * (rate_hz / float(info["rate_hz"])) + 0.5), d).astype(np.int32)
    return _Dance(forces, steps, bounds, None if info is None else info.get("subject"),
                  None if info is None else info.get("trial"), closed), info


def _subject_per_bag(subject, n: int) -> list:
    if subject is None:
        return [None] * n
    if isinstance(subject, str):
        subject = [subject] * n
    elif not isinstance(subject, (list, tuple)):
        raise TypeError(f"subject must be a string, a list of strings (one per bag) or None, got {type(subject).__name__}")
    if len(subject) != n:
        raise ValueError(f"subject: {len(subject)} name(s) for {n} bag(s); give one per bag (or one string for all)")
    for s in subject:
        if not isinstance(s, str):
            raise TypeError(f"subject names must be strings, got {s!r} ({type(s).__name__})")
        if not s:
            raise ValueError("subject names must be non-empty strings")
    return list(subject)


def _common(values: list, default):
    """The value every bag agrees on, else ``default`` (also when a bag has none)."""
    if values and all(v is not None for v in values) and all(v == values[0] for v in values):
        return values[0]
    return default


def read_rosbag(path, *, wrench_topic: str = WRENCH_TOPIC, step_topic: str = STEP_TOPIC, rate_hz: float = 100.0,
                subject: str | Sequence[str] | None = None) -> Dataset:
    """Read recorded dances from ROS bags, one dance per bag.

    Args:
        path: one bag (a ROS 1 ``.bag`` file, a rosbag2 folder, or a bare ``.mcap``/``.db3``
            file), a list of bags (dances in that order) or a folder of bags (sorted by name;
            hidden entries skipped).
        wrench_topic: the F/T topic (``geometry_msgs/msg/WrenchStamped``, any integer multiple
            of ``rate_hz``, timed by its header stamps).
        step_topic: the step topic (``std_msgs/msg/String``: step names, then ``END``).
        rate_hz: the dataset's sample rate (the wrench stream is block-averaged to it).
        subject: the subject's name for every bag, a list of names (one per bag), or ``None``:
            the name in the bag's ``/dance/info`` (written by :func:`write_rosbag`), else
            ``"subject"``.

    Returns:
        A :class:`Dataset` (forces float32). Trials come from ``/dance/info`` (else 0, 1, ... per
        subject in bag order); seed and meta too where every bag agrees (else -1 and
        ``{"bags": [...]}``).

    Raises:
        FormatError: naming the bag and topic, for a missing topic, a wrong message type, an
            unknown step name, stamps that do not increase, a gap in the wrench stream (over
            1.5 sample periods), a sensor rate that is no integer multiple of ``rate_hz``, a
            step outside the recorded span, no ``END``, NaN/inf forces, a sequence that breaks
            the waltz rules, content that does not match the digest in ``/dance/info``.
            MissingFileError for a path that does not exist.
        TypeError, ValueError: naming the argument, for a ``path`` that is not a path (a
            ``str`` or ``os.PathLike``) or a list of them, and other bad arguments.
    """
    rate_hz = check_real("rate_hz", rate_hz, lo=0.0, lo_open=True)
    for name, topic in (("wrench_topic", wrench_topic), ("step_topic", step_topic)):
        if not isinstance(topic, str) or not topic:
            raise TypeError(f"{name} must be a non-empty string, got {topic!r}")
    if wrench_topic == step_topic:
        raise ValueError(f"wrench_topic and step_topic must differ, both are {wrench_topic!r}")
    bags = _bag_paths(path)
    given = _subject_per_bag(subject, len(bags))
    _rosbags()  # a missing package fails before any bag is opened
    dances, infos = [], []
    for bag in bags:
        d, info = _read_one_bag(bag, wrench_topic=wrench_topic, step_topic=step_topic, rate_hz=rate_hz)
        dances.append(d)
        infos.append(info)
    names = [g if g is not None else (d.subject or "subject") for g, d in zip(given, dances)]
    full = None
    if subject is None:
        full = _common([None if i is None else i.get("subject_names") for i in infos], None)
    seed = _common([None if i is None else i.get("seed") for i in infos], -1)
    meta = _common([None if i is None else i.get("meta") for i in infos], None)
    if meta is None:
        meta = {"bags": [str(b) for b in bags]}
    where = str(path) if not isinstance(path, (list, tuple)) else f"{len(bags)} bags"
    return _dances_to_dataset(dances, names, rate_hz=rate_hz, seed=seed, meta=meta, subject_names=full, where=where)


def _ros_types(ts, ros1: bool):
    """Message constructors of a typestore (ROS 1 headers carry a seq)."""
    t = ts.types
    time, header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
    vec, wrench = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Wrench"]
    stamped, string = t[WRENCH_TYPE], t[STRING_TYPE]

    def wrench_msg(seq, ns, row):
        stamp = time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        head = header(seq=seq, stamp=stamp, frame_id=FRAME_ID) if ros1 else header(stamp=stamp, frame_id=FRAME_ID)
        return stamped(header=head, wrench=wrench(force=vec(x=row[0], y=row[1], z=row[2]),
                                                   torque=vec(x=row[3], y=row[4], z=row[5])))

    return wrench_msg, lambda text: string(data=text)


def _info(dataset: Dataset, i: int) -> dict:
    """Dance ``i``'s ``/dance/info`` object, as JSON reads it back (without its digest)."""
    n = _n_steps(dataset, i)
    info = {"format": "danceestim", "version": INFO_VERSION, "dance": i,
            "subject": dataset.subject_names[int(dataset.subject[i])], "subject_names": list(dataset.subject_names),
            "trial": int(dataset.trial[i]), "seed": int(dataset.seed), "rate_hz": float(dataset.rate_hz),
            "meta": dataset.meta}
    if dataset.closed_loop:
        rows = _closed_rows(dataset, i, n)
        info["closed_loop"] = {f: [None if (f == "peak_force" and np.isnan(x)) else x for x in a.tolist()]
                               for f, a in rows.items()}
    return json.loads(json.dumps(info))


def _write_bag(dataset: Dataset, i: int, path: pathlib.Path, *, version: int, storage: str, factor: int) -> None:
    _, writer1, writer2, plugin, stores, get_typestore = _rosbags()
    ros1 = version == 1
    ts = get_typestore(stores.ROS1_NOETIC if ros1 else stores.ROS2_HUMBLE)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    wrench_msg, string_msg = _ros_types(ts, ros1)
    rate = float(dataset.rate_hz)
    n = int(dataset.n_samples[i])
    k = _n_steps(dataset, i)
    raw = np.repeat(np.asarray(dataset.forces[i, :n], np.float64), factor, axis=0)
    stamps = START_NS + np.rint(np.arange(len(raw)) * (1e9 / (rate * factor))).astype(np.int64)
    names = [Step(int(s)).name for s in dataset.steps[i, :k]] + [END]
    events = START_NS + np.rint(np.asarray(dataset.boundaries[i, : k + 1], np.float64) * (1e9 / rate)).astype(np.int64)
    info = _info(dataset, i)
    info[DIGEST_KEY] = _digest(_bag_parts(stamps, raw, events, names, info))
    writer = writer1(path) if ros1 else writer2(
        path, version=ROSBAG2_VERSION, storage_plugin=plugin.MCAP if storage == "mcap" else plugin.SQLITE3)
    if not ros1:
        writer.set_custom_data(MARK_KEY, info[DIGEST_KEY])
    with writer:
        c_info = writer.add_connection(INFO_TOPIC, STRING_TYPE, typestore=ts)
        c_wrench = writer.add_connection(WRENCH_TOPIC, WRENCH_TYPE, typestore=ts)
        c_step = writer.add_connection(STEP_TOPIC, STRING_TYPE, typestore=ts)
        writer.write(c_info, START_NS, serialize(string_msg(json.dumps(info)), STRING_TYPE))
        e = 0
        for j, (ns, row) in enumerate(zip(stamps.tolist(), raw.tolist())):
            while e < len(events) and events[e] <= ns:
                writer.write(c_step, int(events[e]), serialize(string_msg(names[e]), STRING_TYPE))
                e += 1
            writer.write(c_wrench, ns, serialize(wrench_msg(j, ns, row), WRENCH_TYPE))
        for t, name in zip(events[e:].tolist(), names[e:]):
            writer.write(c_step, t, serialize(string_msg(name), STRING_TYPE))


def _bag_name(i: int, r: int, version: int) -> str:
    return f"dance_{i:0{max(3, len(str(r - 1)))}d}" + (".bag" if version == 1 else "")


def _is_written_bag(p: pathlib.Path) -> bool:
    stem = p.name[: -len(".bag")] if p.name.endswith(".bag") else p.name
    return stem.startswith("dance_") and stem[6:].isdigit() and _is_bag(p)


def write_rosbag(dataset: Dataset, folder, *, version: int = 2, storage: str = "mcap",
                 sensor_rate_hz: float | None = None) -> pathlib.Path:
    """Write each dance as one ROS bag in ``folder`` (``dance_000``, ``dance_001``, ...), the
    layout :func:`read_rosbag` reads, so simulated dances replay in ROS tools.

    Args:
        dataset: the dances (open or closed loop).
        folder: the output folder, written whole or not at all; an existing one is replaced
            if it holds only bags of an earlier export (anything else is refused).
        version: 2 (rosbag2 folders, metadata version 8) or 1 (ROS 1 ``.bag`` files).
        storage: rosbag2 storage, ``"mcap"`` or ``"sqlite3"`` (ignored for version 1).
        sensor_rate_hz: the wrench topic's rate: ``None`` = the dataset's rate; an integer
            multiple of it repeats every sample (block-averaging it back gives the same numbers).

    Returns:
        The folder (absolute).
    """
    dataset = _check_dataset(dataset)
    folder = _path_arg("folder", folder)
    version = check_int("version", version)
    if version not in (1, 2):
        raise ValueError(f"version must be 1 (ROS 1) or 2 (rosbag2), got {version}")
    if not isinstance(storage, str) or storage not in ("mcap", "sqlite3"):
        raise ValueError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
    factor = 1
    if sensor_rate_hz is not None:
        sensor_rate_hz = check_real("sensor_rate_hz", sensor_rate_hz, lo=0.0, lo_open=True)
        factor = round(sensor_rate_hz / dataset.rate_hz)
        if factor < 1 or abs(sensor_rate_hz - factor * dataset.rate_hz) > 1e-9 * sensor_rate_hz:
            raise ValueError(
                f"sensor_rate_hz={sensor_rate_hz:g} must be an integer multiple of the dataset's rate ({dataset.rate_hz:g} Hz)"
            )
    _rosbags()
    r = dataset.n_rollouts

    def build(tmp):
        for i in range(r):
            _write_bag(dataset, i, tmp / _bag_name(i, r, version), version=version, storage=storage, factor=factor)

    return _write_folder(folder, build, _is_written_bag, "ROS bags of dances (dance_*)")


# ----------------------------------------------------------------------------- tables
class _Table:
    """Columns of one CSV or Parquet file, converted on demand with errors naming file/column/row."""

    def __init__(self, path, name: str):
        self.path = _path_arg(name, path)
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
        except Exception as exc:  # noqa: BLE001 -- ArrowInvalid, OSError (a page checksum), ... on a foreign file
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
        digest = _stored_digest(meta, f"{self.path}: the danceestim metadata")
        if digest is not None:
            _check_digest(digest, _table_parts(pa, self.columns, meta), self.path, "in its danceestim metadata")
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
        if isinstance(stored, (int, float)) and not isinstance(stored, bool) and abs(stored - rate_hz) <= 1e-6 * rate_hz:
            rate_hz = float(stored)
    period = 1.0 / rate_hz
    for d, r in rows.items():
        ts = t[r]
        off = ts - ts[0] - np.arange(len(r)) * period
        bad = np.abs(off) > 0.01 * period
        if bad.any():
            j = int(np.argmax(bad))
            raise FormatError(
                f"{sa.path}: t of dance {d!r} is not uniform at {rate_hz:g} Hz: {sa.row(r[j])} has t = {float(ts[j])!r} s, "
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
        cl = dict(executed=st.ints("executed"), decisions=st.ints("decision", nullable=True),
                  peak_force=st.floats("peak_force", nan_ok=True), detected=st.ints("detected", nullable=True))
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
        values = _parse_steps(seq, where)
        n = len(r)
        bounds = [start[i] for i in sr] + [end[sr[-1]]]
        for a, b in zip(sr[:-1], sr[1:]):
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
                raise FormatError(f"{where}: column {col!r} must be the same on all its steps, got {sorted({vals[i] for i in sr})}")
        closed = None
        if cl is not None:
            first = sr[0]
            for f in ("decisions", "detected"):
                if cl[f][first] is not None:
                    raise FormatError(f"{where}: {st.row(first)} (its first step) must leave the closed-loop "
                                      f"transition columns empty (no transition into it)")
                if any(cl[f][i] is None for i in sr[1:]):
                    i = next(i for i in sr[1:] if cl[f][i] is None)
                    raise FormatError(f"{st.path}: column {'decision' if f == 'decisions' else f!r}, {st.row(i)}: missing value")
            if not np.isnan(cl["peak_force"][first]):
                raise FormatError(f"{where}: {st.row(first)} (its first step) must leave peak_force empty")
            closed = dict(executed=np.array([cl["executed"][i] for i in sr], np.int32),
                          decisions=np.array([cl["decisions"][i] for i in sr[1:]], np.int32),
                          peak_force=np.array([cl["peak_force"][i] for i in sr[1:]], np.float32),
                          detected=np.array([cl["detected"][i] for i in sr[1:]], np.int32))
        dances.append(_Dance(x[r].astype(np.float32), values, bounds, None,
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
    return _dances_to_dataset(dances, names, rate_hz=rate_hz, seed=seed, meta=dmeta, subject_names=full,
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
        k = _n_steps(dataset, i)
        rows = _closed_rows(dataset, i, k) if dataset.closed_loop else None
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
    parts.append(("danceestim metadata", _without_digest(meta)))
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
    meta[DIGEST_KEY] = _digest(_table_parts(pa, _arrow_columns(pa, table), meta))
    table = table.replace_schema_metadata({_META_KEY: json.dumps(meta).encode()})
    with atomic_open(path, "wb") as fh:
        pq.write_table(table, fh, **_page_checksums(pa, "write_page_checksum"))


def write_table(dataset: Dataset, folder, *, format: str = "parquet") -> pathlib.Path:  # noqa: A002 -- the spec's name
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
    dataset = _check_dataset(dataset)
    folder = _path_arg("folder", folder)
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
    return _write_folder(folder, build, lambda p: p.name in owned and p.is_file(), "dance tables (samples/steps)")


# ----------------------------------------------------------------------------- dispatch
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
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a dataset file or folder path (a str or os.PathLike) or a list of ROS bag "
                        f"paths, got {type(path).__name__}: {path!r:.80}")
    p = _path_arg("path", path)
    if not p.exists():
        raise MissingFileError(f"{p}: no such dataset file or folder", p)
    if p.is_file():
        if p.suffix == ".npz":
            _no_options(kw, "a .npz dataset file")
            return Dataset.load(p)
        if _is_bag(p):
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
    if _is_bag(p) or any(_is_bag(c) for c in p.iterdir() if not c.name.startswith(".")):
        _only_options(kw, _BAG_OPTIONS, "ROS bags")
        return read_rosbag(p, **kw)
    raise FormatError(
        f"{p}: no dataset here: expected a ROS bag or a folder of them (.bag/.mcap/.db3, rosbag2 folders), "
        "or samples + steps tables (.csv or .parquet)"
    )


def write_dataset(dataset: Dataset, out, format: str, **kw) -> pathlib.Path:  # noqa: A002 -- the CLI's name
    """Write ``dataset`` as ``format`` (one of :data:`FORMATS`): ``"npz"`` -> the file ``out``
    (:meth:`Dataset.save`); ``"rosbag"`` -> the folder ``out`` (:func:`write_rosbag`, ``kw``:
    its options); ``"parquet"``/``"csv"`` -> the folder ``out`` (:func:`write_table`). Options
    given as ``None`` are dropped. Returns ``out``."""
    if not isinstance(format, str) or format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    kw = {k: v for k, v in kw.items() if v is not None}
    out = _path_arg("out", out)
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
