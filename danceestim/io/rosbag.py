"""ROS bags in and out: ROS 2 rosbag2 (MCAP or SQLite3 storage) and ROS 1 ``.bag``, one dance a bag.

:func:`read_rosbag` reads bags recorded by any tool, :func:`write_rosbag` writes each dance of
a :class:`~danceestim.data.Dataset` as one bag, the layout :func:`read_rosbag` reads. The
topics:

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
rest of the info object (:func:`_bag_parts`); a rosbag2 folder's metadata.yaml records the
same digest in its custom_data (:data:`MARK_KEY`). A bag whose content does not match it is a
:class:`FormatError`, and so is danceestim's info message on another topic; a bag without
the digest (recorded by other tools) reads without the check.

Imports: numpy, the standard library, ``danceestim.data``, ``errors``, ``knowledge``,
``validation`` and the package-private modules. The optional ``rosbags`` package is imported
on first use (:func:`_rosbags`), never at import time; without it, reading or writing a bag is
an ImportError that says what to install (``pip install "danceestim[rosbag]"``).
"""

from __future__ import annotations

import json
import math
import pathlib
from collections.abc import Sequence

import numpy as np

from danceestim.data import CHANNELS, Dataset
from danceestim.errors import FormatError, MissingFileError
from danceestim.io._common import (
    INFO_VERSION,
    Dance,
    check_dataset,
    closed_from_json,
    closed_rows,
    count_steps,
    dances_to_dataset,
    parse_steps,
    path_arg,
)
from danceestim.io._digests import DIGEST_KEY, check_digest, digest_parts, stored_digest, without_digest
from danceestim.io._folders import write_folder
from danceestim.knowledge import Step
from danceestim.validation import check_int, check_real

__all__ = ["END", "INFO_TOPIC", "MARK_KEY", "STEP_TOPIC", "WRENCH_TOPIC", "is_bag", "read_rosbag", "write_rosbag"]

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
_BAG_SUFFIXES = (".bag", ".mcap", ".db3")
MARK_KEY = "danceestim.sha256"  # the digest (DIGEST_KEY) in a rosbag2 folder's metadata.yaml custom_data


def _rosbags():
    """The rosbags readers, writers and typestores, imported on first use (an ImportError says what to install)."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise ImportError(
            f'reading and writing ROS bags needs the rosbags package ({exc}): pip install "danceestim[rosbag]"'
        ) from exc
    return AnyReader, Writer1, Writer2, StoragePlugin, Stores, get_typestore


def is_bag(p: pathlib.Path) -> bool:
    """Whether ``p`` is a ROS bag: a ``.bag``/``.mcap``/``.db3`` file or a rosbag2 folder (with metadata.yaml)."""
    return (p.is_file() and p.suffix in _BAG_SUFFIXES) or (p.is_dir() and (p / "metadata.yaml").is_file())


def _bag_paths(path) -> list:
    """One bag, a list of bags (kept in order) or a folder of bags (sorted by name)."""
    if isinstance(path, (list, tuple)):
        if not path:
            raise ValueError("path: an empty list of bags")
        bags = []
        for i, p in enumerate(path):
            p = path_arg(f"path[{i}]", p)
            if not p.exists():
                raise MissingFileError(f"{p}: no such ROS bag", p)
            if not is_bag(p):
                raise FormatError(f"{p}: not a ROS bag (a .bag/.mcap/.db3 file or a rosbag2 folder with metadata.yaml)")
            bags.append(p)
        dup = sorted({str(b) for b in bags if bags.count(b) > 1})
        if dup:
            raise ValueError(f"path: bags listed twice: {', '.join(dup)}")
        return bags
    p = path_arg("path", path, "a bag or folder path (a str or os.PathLike) or a list of bag paths")
    if not p.exists():
        raise MissingFileError(f"{p}: no such ROS bag or folder", p)
    if is_bag(p):
        return [p]
    if p.is_dir():
        bags = [c for c in sorted(p.iterdir(), key=lambda c: c.name) if not c.name.startswith(".") and is_bag(c)]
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
    except Exception as exc:  # any failure to decode foreign bytes is a format error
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
    steps = parse_steps(names, where)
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
            ("info", without_digest(info))]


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
        info["closed_loop"] = closed_from_json(info["closed_loop"], n_steps, where)
    return info


def _read_one_bag(bag, *, wrench_topic: str, step_topic: str, rate_hz: float):
    """One dance from one bag: the streams are read whole, checked against the digest in
    ``/dance/info`` (where it has one), then decoded and checked."""
    any_reader, _, _, _, stores, get_typestore = _rosbags()
    store = stores.ROS1_NOETIC if bag.suffix == ".bag" else stores.ROS2_HUMBLE
    try:
        reader = any_reader([bag], default_typestore=get_typestore(store))
        reader.open()
    except Exception as exc:  # any failure to open a foreign file is a format error
        raise FormatError(f"{bag}: not a readable ROS bag ({type(exc).__name__}: {exc})") from exc
    try:
        mark = _bag_mark(reader)
        stamps, values = _wrench_stream(reader, bag, wrench_topic)
        stream = _step_stream(reader, bag, step_topic)
        info = _info_message(reader, bag, (wrench_topic, step_topic))
    finally:
        reader.close()
    where = f"{bag}: topic {INFO_TOPIC!r}"
    stored = None if info is None else stored_digest(info, where)
    if mark is not None:
        mark = stored_digest({DIGEST_KEY: mark}, f"{bag}: metadata.yaml custom_data {MARK_KEY!r}")
        if mark != stored:
            found = f"no {INFO_TOPIC!r} message" if info is None else f"another digest (or none) in {INFO_TOPIC!r}"
            raise FormatError(
                f"{bag}: its metadata.yaml records the digest of a bag written by danceestim.io (custom_data "
                f"{MARK_KEY!r}), but the bag holds {found}: it was changed or corrupted after it was written"
            )
    if stored is not None:
        check_digest(stored, _bag_parts(stamps, values, *stream, info), bag, f"in {INFO_TOPIC!r}")
    forces, t0 = _wrench_forces(bag, wrench_topic, stamps, values, rate_hz)
    steps, bounds = _step_bounds(bag, step_topic, wrench_topic, stream, t0, len(forces), rate_hz)
    if info is not None:
        info = _check_info(info, len(steps), where)
    closed = None if info is None else info.get("closed_loop")
    if closed is not None and "rate_hz" in info and float(info["rate_hz"]) != rate_hz:
        d = closed["detected"]  # sample indices at the written rate
        d = np.where(d >= 0, np.floor(d * (rate_hz / float(info["rate_hz"])) + 0.5), d)
        closed["detected"] = d.astype(np.int32)
    return Dance(forces, steps, bounds, None if info is None else info.get("subject"),
                 None if info is None else info.get("trial"), closed), info


def _subject_per_bag(subject, n: int) -> list:
    if subject is None:
        return [None] * n
    if isinstance(subject, str):
        subject = [subject] * n
    elif not isinstance(subject, (list, tuple)):
        raise TypeError(
            f"subject must be a string, a list of strings (one per bag) or None, got {type(subject).__name__}"
        )
    if len(subject) != n:
        raise ValueError(f"subject: {len(subject)} name(s) for {n} bag(s); give one per bag (or one string for all)")
    for s in subject:
        if not isinstance(s, str):
            raise TypeError(f"subject names must be strings, got {s!r} ({type(s).__name__})")
        if not s:
            raise ValueError("subject names must be non-empty strings")
    return list(subject)


def _agreed(values: list, default):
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
        full = _agreed([None if i is None else i.get("subject_names") for i in infos], None)
    seed = _agreed([None if i is None else i.get("seed") for i in infos], -1)
    meta = _agreed([None if i is None else i.get("meta") for i in infos], None)
    if meta is None:
        meta = {"bags": [str(b) for b in bags]}
    where = str(path) if not isinstance(path, (list, tuple)) else f"{len(bags)} bags"
    return dances_to_dataset(dances, names, rate_hz=rate_hz, seed=seed, meta=meta, subject_names=full, where=where)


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
    n = count_steps(dataset, i)
    info = {"format": "danceestim", "version": INFO_VERSION, "dance": i,
            "subject": dataset.subject_names[int(dataset.subject[i])], "subject_names": list(dataset.subject_names),
            "trial": int(dataset.trial[i]), "seed": int(dataset.seed), "rate_hz": float(dataset.rate_hz),
            "meta": dataset.meta}
    if dataset.closed_loop:
        rows = closed_rows(dataset, i, n)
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
    k = count_steps(dataset, i)
    raw = np.repeat(np.asarray(dataset.forces[i, :n], np.float64), factor, axis=0)
    stamps = START_NS + np.rint(np.arange(len(raw)) * (1e9 / (rate * factor))).astype(np.int64)
    names = [Step(int(s)).name for s in dataset.steps[i, :k]] + [END]
    events = START_NS + np.rint(np.asarray(dataset.boundaries[i, : k + 1], np.float64) * (1e9 / rate)).astype(np.int64)
    info = _info(dataset, i)
    info[DIGEST_KEY] = digest_parts(_bag_parts(stamps, raw, events, names, info))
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
    stem = p.name.removesuffix(".bag")
    return stem.startswith("dance_") and stem[6:].isdigit() and is_bag(p)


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
    dataset = check_dataset(dataset)
    folder = path_arg("folder", folder)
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
                f"sensor_rate_hz={sensor_rate_hz:g} must be an integer multiple of the dataset's rate "
                f"({dataset.rate_hz:g} Hz)"
            )
    _rosbags()
    r = dataset.n_rollouts

    def build(tmp):
        for i in range(r):
            _write_bag(dataset, i, tmp / _bag_name(i, r, version), version=version, storage=storage, factor=factor)

    return write_folder(folder, build, _is_written_bag, "ROS bags of dances (dance_*)")
