"""Output folders of the experiments: one run at a time, no stale results mixed with new ones.

* :func:`check_writable`: the folder exists (or is created) and takes a file, checked before
  any work starts; otherwise a one-line :class:`RunError` naming the path and the reason.
* :class:`RunLock`: ``run.lock`` in the folder, created with ``O_CREAT | O_EXCL`` (two starting
  runs can never both get it) holding the owner's pid, host, process start time and a token. A
  second run into a folder in use is refused (:class:`FolderBusy`); a lock whose process is
  gone (``os.kill(pid, 0)`` fails, or the pid now belongs to a younger process) is taken over.
  Checking and taking over happen under an ``flock`` of the folder, so two runs that both find
  a stale lock cannot both take it. Released on exit, exceptions and Ctrl-C included.
* Fingerprints: every cached or resumable artefact (simulated dances, result rows) carries
  ``digest`` of what determines it (:class:`Artefact` ``parts``: the parts of the resolved
  config it depends on, the seed, :data:`RUN_FORMAT` and ``danceestim.__version__``). Work is
  reused only when its fingerprint matches the current run's. ``run.json`` records every
  artefact's parts, so a mismatch can say what differs (:func:`check_folder`). A result row
  also carries :func:`row_digest` of its own values, so an edited row is told from a written one.
* :func:`check_idle`: a folder no live run is writing (its ``run.lock``), for commands that
  read another run's folder (``sweep --merge``) without taking its lock.
* :func:`same_path`, :func:`inside`: path identity (links followed), so that no command takes
  one of its inputs as an output.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import fnmatch
import hashlib
import json
import os
import pathlib
import re
import secrets
import socket
import time
from collections.abc import Iterable, Mapping
from typing import Any

from danceestim import files

__all__ = ["RUN_FORMAT", "LOCK_NAME", "RECORD_NAME", "RunError", "FolderBusy", "Artefact", "RunLock", "check_writable",
           "check_kind", "check_folder", "read_record", "write_record", "digest", "fingerprint", "row_fingerprint",
           "row_digest", "DIGEST_FIELD", "check_idle", "same_path", "inside",
           "flatten", "matching", "remove_outputs", "clean_temp_files", "dataset_fingerprint", "cached_dataset",
           "dance_artefacts", "carries_fingerprint", "cached_dances", "claim_folder", "record_run", "run_in_folder",
           "CompileCount"]

RUN_FORMAT = 2  # of run.json, the fingerprints and the result files' layout (rows with a value digest)
LOCK_NAME = "run.lock"
RECORD_NAME = "run.json"
_FRESH_HINT = "use --fresh to start over in that folder, or choose another --out"


class RunError(ValueError):
    """A run cannot start here (one-line message; the CLI exits with status 2)."""


class FolderBusy(RunError):
    """The output folder is in use by another run."""


def package_version() -> str:
    import danceestim

    return danceestim.__version__


def digest(obj: Any) -> str:
    """A short stable hash of a JSON-serialisable object (keys sorted)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def flatten(d: Mapping, *, prefix: str = "") -> dict[str, Any]:
    """``{"sim": {"seed": 1}}`` -> ``{"sim.seed": 1}`` (tuples become lists, as in JSON)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, prefix=f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.loads(json.dumps(v))
    return out


@dataclasses.dataclass
class Artefact:
    """One cached or resumable output of a run (or a group of files written together).

    ``parts``: everything that determines it, flat ``{"seed": 0, "sim.train_trials": 15, ...}``;
    ``files``: its names (glob patterns allowed) in the output folder; ``produced``: whether the
    current run makes it (a folder holding one that the run would not make holds another run).
    """

    name: str
    files: tuple[str, ...]
    parts: dict[str, Any]
    produced: bool = True
    kind: str = ""

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.kind, self.name, self.parts)

    def present(self, folder: pathlib.Path) -> list[pathlib.Path]:
        return matching(folder, self.files)


def fingerprint(kind: str, name: str, parts: Mapping[str, Any]) -> str:
    return digest({"format": RUN_FORMAT, "danceestim": package_version(), "kind": kind, "artefact": name,
                   "parts": dict(parts)})


def row_fingerprint(artefact_fp: str, coords: Iterable) -> str:
    """The fingerprint of one result row: its artefact's plus the row's grid coordinates."""
    return digest([artefact_fp, list(coords)])


DIGEST_FIELD = "digest"
"""The column of a result row holding :func:`row_digest` of the row's other values."""


def row_digest(row: Mapping[str, Any], fields: Iterable[str]) -> str:
    """A short hash of a result row's values as its CSV holds them (every field of ``fields``
    but :data:`DIGEST_FIELD`, each as ``csv`` writes it: ``str(value)``, None as empty), so the
    digest computed when a row is written equals the one of the row read back, and an edited
    value no longer matches."""
    text = lambda v: "" if v is None else str(v)  # noqa: E731
    return digest([[f, text(row.get(f))] for f in fields if f != DIGEST_FIELD])


def matching(folder: pathlib.Path, patterns: Iterable[str]) -> list[pathlib.Path]:
    """The regular files in ``folder`` whose names match one of the glob ``patterns``."""
    try:
        names = sorted(os.listdir(folder))
    except FileNotFoundError:
        return []
    return [folder / n for n in names if any(fnmatch.fnmatchcase(n, p) for p in patterns)
            and not n.startswith(".") and (folder / n).is_file()]


# ---------------------------------------------------------------------------- writability
def check_writable(out) -> pathlib.Path:
    """Create ``out`` if needed and write (then remove) a probe file in it; else a RunError."""
    path = pathlib.Path(out)
    if path.exists() and not path.is_dir():
        raise RunError(f"cannot write results to {out}: it exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot create the output folder {out}: {exc.strerror or exc}") from None
    probe = path / f".probe.{os.getpid()}.{secrets.token_hex(4)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            os.write(fd, b"probe\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            probe.unlink()
    except OSError as exc:
        raise RunError(f"cannot write results to {out}: {exc.strerror or exc}") from None
    return path


def same_path(a, b) -> bool:
    """Whether ``a`` and ``b`` name the same file or folder: ``os.path.samefile`` where both
    exist (symbolic and hard links, other spellings), else their resolved paths are equal."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return pathlib.Path(a).resolve() == pathlib.Path(b).resolve()


def inside(path, folder) -> bool:
    """Whether ``path`` is ``folder`` or lies anywhere below it (links followed)."""
    p = pathlib.Path(path).resolve()
    return any(same_path(a, folder) for a in (p, *p.parents) if a.exists())


# ---------------------------------------------------------------------------- the lock
def _proc_stat(pid: int) -> tuple[str, int] | None:
    """(state, start time in clock ticks) of a process from /proc; None where unavailable."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return fields[0], int(fields[19])
    except (OSError, IndexError, ValueError):
        return None


def _alive(info: Mapping) -> bool | None:
    """Whether the lock's owner still runs: True, False, or None (another host: unknown)."""
    if info.get("host") != socket.gethostname():
        return None
    pid = info.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by another user
    stat = _proc_stat(pid)
    if stat is not None:
        state, start = stat
        if state in ("Z", "X"):  # exited, not yet reaped
            return False
        if info.get("start") is not None and start != info["start"]:
            return False  # the pid was reused by a younger process
    return True


@contextlib.contextmanager
def _folder_guard(folder: pathlib.Path):
    """An exclusive ``flock`` of the folder while the lock is checked or taken over (best effort:
    where ``flock`` is unsupported, the ``O_EXCL`` create alone still admits one run)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        yield
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            pass
        yield
    finally:
        os.close(fd)  # closing releases the flock


class RunLock:
    """``with RunLock(folder): ...``: this process is the only run writing into ``folder``."""

    SETUP_GRACE_S = 10.0  # an empty lock younger than this is another run between create and write

    def __init__(self, folder, *, display: str | None = None):
        self.folder = pathlib.Path(folder)
        self.path = self.folder / LOCK_NAME
        self.display = str(folder) if display is None else display
        self.token: str | None = None

    def _read(self) -> dict | None:
        try:
            info = json.loads(self.path.read_text())
            return info if isinstance(info, dict) else None
        except (OSError, ValueError):
            return None

    def _busy(self, info: Mapping | None, why: str = "") -> FolderBusy:
        if info is None:
            return FolderBusy(f"{self.display} is in use by another run (its lock {self.path} is being written): "
                              "wait for it to finish or choose another --out")
        who = f"pid {info.get('pid')} on {info.get('host')}, since {info.get('since', '?')}"
        extra = f"; if that run is gone, delete {self.path}" if why == "remote" else ""
        return FolderBusy(f"{self.display} is in use by another run ({who}): wait for it to finish or choose "
                          f"another --out{extra}")

    def acquire(self) -> "RunLock":
        if self.token is not None:
            raise RuntimeError("RunLock is not re-entrant")
        token = secrets.token_hex(8)
        stat = _proc_stat(os.getpid())
        info = {"pid": os.getpid(), "host": socket.gethostname(), "start": None if stat is None else stat[1],
                "token": token, "since": datetime.datetime.now().isoformat(timespec="seconds")}
        with _folder_guard(self.folder):
            for _ in range(5):
                try:
                    fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                except FileExistsError:
                    held = self._read()
                    if held is None:
                        try:
                            age = time.time() - self.path.stat().st_mtime
                        except FileNotFoundError:
                            continue
                        if age < self.SETUP_GRACE_S:
                            raise self._busy(None) from None
                    else:
                        alive = _alive(held)
                        if alive is None:
                            raise self._busy(held, "remote") from None
                        if alive:
                            raise self._busy(held) from None
                    # stale: its process is gone; take it over (unless it changed meanwhile)
                    if self._read() == held:
                        with contextlib.suppress(FileNotFoundError):
                            self.path.unlink()
                    continue
                try:
                    os.write(fd, (json.dumps(info) + "\n").encode())
                    os.fsync(fd)
                finally:
                    os.close(fd)
                files.fsync_dir(self.folder)
                self.token = token
                return self
        raise self._busy(self._read())

    def release(self) -> None:
        if self.token is None:
            return
        held = self._read()
        if held is not None and held.get("token") == self.token:
            with contextlib.suppress(OSError):
                self.path.unlink()
                files.fsync_dir(self.folder)
        self.token = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def check_idle(folder, *, display: str | None = None, what: str = "read it") -> None:
    """Refuse (:class:`FolderBusy`) a folder that a run is still writing: its ``run.lock`` names
    a live process of this host, a process of another host (its liveness unknown: the message
    says how to clear a lock whose run is gone), or is being written (unreadable and younger
    than :attr:`RunLock.SETUP_GRACE_S`). A stale lock is left alone; nothing is written."""
    lock = RunLock(folder, display=display)
    try:
        age = time.time() - lock.path.stat().st_mtime
    except FileNotFoundError:
        return
    except OSError as exc:
        raise RunError(f"cannot read {lock.path}: {exc.strerror or exc}") from None
    held = lock._read()
    wait = f"wait for it to finish before you {what}"
    if held is None:
        if age < RunLock.SETUP_GRACE_S:
            raise FolderBusy(f"{lock.display} is in use by a run (its lock {lock.path} is being written): {wait}")
        return
    alive = _alive(held)
    if alive is False:
        return
    who = f"pid {held.get('pid')} on {held.get('host')}, since {held.get('since', '?')}"
    extra = f"; if that run is gone, delete {lock.path}" if alive is None else ""
    raise FolderBusy(f"{lock.display} is in use by a run ({who}): {wait}{extra}")


# ---------------------------------------------------------------------------- cleanup
_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[0-9a-f]+\.tmp$")
_PROBE = re.compile(r"^\.(?P<name>probe)\.(?P<pid>\d+)\.[0-9a-f]+$")


def clean_temp_files(folder: pathlib.Path, patterns: Iterable[str]) -> None:
    """Remove temp files (``danceestim.files`` naming) of our outputs, and write probes, whose
    writer is gone (killed mid-write)."""
    patterns = tuple(patterns) + ("probe",)
    host = socket.gethostname()
    for n in os.listdir(folder):
        m = _TEMP.match(n) or _PROBE.match(n)
        if m and any(fnmatch.fnmatchcase(m["name"], p) for p in patterns):
            pid = int(m["pid"])
            if pid != os.getpid() and _alive({"pid": pid, "host": host}) is False:
                with contextlib.suppress(OSError):
                    (folder / n).unlink()


def remove_outputs(folder: pathlib.Path, patterns: Iterable[str]) -> None:
    """``--fresh``: delete this kind of run's outputs (never any other file in the folder)."""
    for p in matching(folder, tuple(patterns) + (RECORD_NAME,)):
        p.unlink()
    files.fsync_dir(folder)


# ---------------------------------------------------------------------------- run records
def read_record(folder: pathlib.Path) -> dict | None:
    try:
        rec = json.loads((folder / RECORD_NAME).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def write_record(folder: pathlib.Path, kind: str, artefacts: Iterable[Artefact], **extra) -> None:
    rec = {"format": RUN_FORMAT, "kind": kind, "danceestim": package_version(),
           "artefacts": {a.name: {"parts": a.parts, "fingerprint": a.fingerprint} for a in artefacts}, **extra}
    files.write_json(folder / RECORD_NAME, rec)


def _fmt(v) -> str:
    if isinstance(v, list):
        return ",".join(_fmt(x) for x in v) or "()"
    return "none" if v is None else str(v)


def describe_difference(old: Mapping[str, Any], new: Mapping[str, Any]) -> tuple[str, str]:
    keys = [k for k in dict.fromkeys([*old, *new]) if old.get(k, "<unset>") != new.get(k, "<unset>")]
    show = lambda d: ", ".join(f"{k}={_fmt(d[k]) if k in d else '<unset>'}" for k in keys)  # noqa: E731
    return show(old), show(new)


def stale_error(display: str, old: Mapping[str, Any], new: Mapping[str, Any]) -> RunError:
    before, now = describe_difference(old, new)
    return RunError(f"{display} holds a run with {before}; this run has {now}: {_FRESH_HINT}")


def check_kind(folder: pathlib.Path, kind: str, *, display: str) -> dict | None:
    """Refuse a folder whose ``run.json`` is of another command (``--fresh`` would only clear
    this command's outputs there, leaving the other's beside them); returns the record."""
    rec = read_record(folder)
    if rec is not None and rec.get("kind") != kind:
        raise RunError(f"{display} holds a danceestim {rec.get('kind')} run; this is a {kind} run: "
                       "choose another --out")
    return rec


def check_folder(folder: pathlib.Path, kind: str, artefacts: Iterable[Artefact], *, display: str,
                 verify: Mapping[str, Any] | None = None) -> dict | None:
    """Refuse (RunError) if the folder holds outputs of another run; returns the old record.

    An artefact on disk is reused when the current run makes it, the file carries the current
    fingerprint (``verify[name](paths, artefact) -> bool``, where the artefact has one) and
    ``run.json`` records the same fingerprint for it (or has no entry for it: data copied in
    from another folder, recognised by the fingerprint it carries). Anything else conflicts:
    the message lists what differs between ``run.json``'s record and the current run.
    """
    verify = dict(verify or {})
    rec = check_kind(folder, kind, display=display)
    stamp = lambda r: {"format": r.get("format"), "danceestim": r.get("danceestim")}  # noqa: E731
    old_parts: dict[str, Any] = {}
    new_parts: dict[str, Any] = {}
    unexplained = []
    for a in artefacts:
        paths = a.present(folder)
        if not paths:
            continue
        stored = (rec.get("artefacts") or {}).get(a.name) if rec else None
        carries = verify.get(a.name)
        file_ok = carries is None or carries(paths, a)
        if a.produced and file_ok:
            if stored is None and carries is not None:
                continue
            if stored is not None and stored.get("fingerprint") == a.fingerprint:
                continue
        if stored is not None and (stored.get("fingerprint") != a.fingerprint or not a.produced):
            old_parts.update({**stored.get("parts", {}), **stamp(rec)})
            new_parts.update({**a.parts, "format": RUN_FORMAT, "danceestim": package_version()})
        else:
            unexplained.append(paths[0].name)
    if old_parts and describe_difference(old_parts, new_parts)[0]:
        raise stale_error(display, old_parts, new_parts)
    if unexplained or old_parts:
        names = ", ".join(unexplained) or "its files"
        raise RunError(f"{display} holds results of another run or an older version ({names}: fingerprint or "
                       f"run record {RECORD_NAME} missing or different): {_FRESH_HINT}")
    return rec


def claim_folder(folder: pathlib.Path, kind: str, outputs: Iterable[str], artefacts: Iterable[Artefact], *,
                 display: str, fresh: bool, verify: Mapping[str, Any]) -> dict | None:
    """Under the lock, before any work: remove dead writers' temp files, with ``fresh`` delete
    this kind's ``outputs``, then refuse a folder holding another run (:func:`check_folder`).
    Returns the folder's old run record (None if it has none)."""
    outputs = tuple(outputs)
    clean_temp_files(folder, outputs + (RECORD_NAME,))
    if fresh:
        check_kind(folder, kind, display=display)
        remove_outputs(folder, outputs)
    return check_folder(folder, kind, artefacts, display=display, verify=verify)


def record_run(folder: pathlib.Path, kind: str, artefacts: Iterable[Artefact], config: Mapping[str, Any],
               **extra) -> None:
    """Record the run about to work in ``folder``: ``run.json`` and the resolved ``config.json``."""
    write_record(folder, kind, artefacts, **extra)
    files.write_json(folder / "config.json", dict(config))


def run_in_folder(cfg, out, prepare, work, *, progress: bool, fresh: bool):
    """The frame of every run: validate ``cfg`` (before anything else), check that ``out`` can
    be written, hold its lock, ``arts = prepare(cfg, folder, display, fresh)`` (claim and record
    the folder), then return ``work(cfg, folder, arts, progress)``.

    Raises:
        ValueError: a bad config, or :class:`RunError`: ``out`` cannot be written, is in use
            by another run (:class:`FolderBusy`), or holds another run's results.
    """
    cfg.validate()
    folder = check_writable(out)
    with RunLock(folder, display=str(out)):
        arts = prepare(cfg, folder, str(out), fresh)
        return work(cfg, folder, arts, progress)


# ---------------------------------------------------------------------------- stages
class Stages:
    """A command's stages: a progress bar over them (``progress=False``: none) and each stage's
    wall time in :attr:`timings` (seconds, rounded to ``digits`` where given)."""

    def __init__(self, desc: str, total: int, *, progress: bool, leave: bool = True, digits: int | None = None):
        from tqdm.auto import tqdm

        self.timings: dict[str, float] = {}
        self.digits = digits
        self.bar = tqdm(total=total, desc=desc, unit="stage", disable=not progress, leave=leave)

    @contextlib.contextmanager
    def stage(self, name: str):
        self.bar.set_postfix_str(name)
        t0 = time.perf_counter()
        yield
        dt = time.perf_counter() - t0
        self.timings[name] = dt if self.digits is None else round(dt, self.digits)
        self.bar.update()

    def close(self) -> None:
        self.bar.close()


# ---------------------------------------------------------------------------- Parquet copies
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
    import csv
    import importlib.util

    paths = [p for p in matching(folder, csv_names) if p.suffix == ".csv"]
    if not paths:
        return []
    if importlib.util.find_spec("pyarrow") is None:
        from tqdm.auto import tqdm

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


# ---------------------------------------------------------------------------- cached datasets
DANCE_KEYS = ("seed", "sim.subjects", "sim.decimate", "sim.chunk_size")
"""What determines simulated dances besides their trial count (``chunk_size`` too: batching
changes the float32 rounding)."""


def dance_artefacts(flat: Mapping[str, Any]) -> list[Artefact]:
    """The cached training and test dances (``train.npz``, ``test.npz``) of a run whose flat
    config is ``flat``: each depends on :data:`DANCE_KEYS`, its own trial count, what the
    simulator computes (``sim.SIM_VERSION``) and the subjects' parameters (``sim.SUBJECTS``:
    a recalibrated leader never reuses dances of the old one)."""
    import dataclasses as _dc

    from danceestim.sim import SIM_VERSION
    from danceestim.sim.human import SUBJECTS

    leaders = {n: _dc.asdict(SUBJECTS[n]) for n in flat["sim.subjects"] if n in SUBJECTS}
    made_by = {"sim_version": SIM_VERSION, "leaders": digest(leaders)}
    return [Artefact(f"{split}.npz", (f"{split}.npz",),
                     {**{k: flat[k] for k in DANCE_KEYS + (f"sim.{split}_trials",)}, **made_by})
            for split in ("train", "test")]


def carries_fingerprint(paths: list[pathlib.Path], art: Artefact) -> bool:
    """A cached dataset's verifier for :func:`check_folder`: it carries ``art``'s fingerprint."""
    return dataset_fingerprint(paths[0]) == art.fingerprint


def dataset_fingerprint(path: pathlib.Path) -> str | None:
    """The fingerprint a cached dataset carries (``meta["fingerprint"]``); None if it has none."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["header"])).get("meta", {})
    except Exception:  # unreadable or not ours: never reused
        return None
    return meta.get("fingerprint") if isinstance(meta, dict) else None


def cached_dataset(out: pathlib.Path, art: Artefact, make):
    """The dataset in ``out/<art.name>`` if it carries ``art``'s fingerprint, else ``make()``
    saved there with it (atomically: a kill leaves the whole file or none)."""
    from danceestim.data import Dataset

    path = out / art.name
    if path.exists():
        ds = Dataset.load(path)
        if ds.meta.get("fingerprint") == art.fingerprint:  # checked before the run started; again here
            return ds
        raise RunError(f"{path} was made by another run (its fingerprint differs): {_FRESH_HINT}")
    ds = make()
    ds = dataclasses.replace(ds, meta={**ds.meta, "fingerprint": art.fingerprint})
    ds.save(path)
    return ds


def cached_dances(out: pathlib.Path, art: Artefact, sim_cfg, n_trials: int, *, key, progress: bool):
    """Dances of ``sim_cfg``'s subjects, each paper sequence ``n_trials`` times, simulated with
    ``key`` (the one way both commands simulate), cached as ``out/<art.name>``."""
    from danceestim import sim
    from danceestim.knowledge import PAPER_SEQUENCES

    return cached_dataset(out, art, lambda: sim.simulate(
        list(sim_cfg.subjects), PAPER_SEQUENCES, n_trials, key=key, decimate=sim_cfg.decimate,
        chunk_size=sim_cfg.chunk_size, progress=progress))


# ---------------------------------------------------------------------------- compiles
BACKEND_COMPILE = "backend_compile"
"""``jax.monitoring`` reports every XLA program a process builds under an event whose name
contains this (``/jax/core/compile/backend_compile_duration``), loads from the persistent
compilation cache included; ``/jax/compilation_cache/cache_hits`` counts the loads."""
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_TOTALS = {"programs": 0, "cache_hits": 0, "seconds": 0.0}
_LISTENING = False


def _on_duration(event: str, duration: float, **_) -> None:
    if BACKEND_COMPILE in event:
        _TOTALS["programs"] += 1
        _TOTALS["seconds"] += float(duration)


def _on_event(event: str, **_) -> None:
    if event == _CACHE_HIT:
        _TOTALS["cache_hits"] += 1


class CompileCount:
    """The XLA programs this process built since the count started, from ``jax.monitoring``
    (listeners registered once per process: JAX has no public way to remove them)."""

    def __init__(self):
        global _LISTENING
        if not _LISTENING:
            import jax

            jax.monitoring.register_event_duration_secs_listener(_on_duration)
            jax.monitoring.register_event_listener(_on_event)
            _LISTENING = True
        self._start = dict(_TOTALS)

    def so_far(self) -> dict[str, Any]:
        """``{"compiled", "loaded_from_cache", "compile_s"}``: programs XLA compiled, programs
        read from the persistent cache, and the seconds both took."""
        programs = _TOTALS["programs"] - self._start["programs"]
        hits = _TOTALS["cache_hits"] - self._start["cache_hits"]
        return {"compiled": programs - hits, "loaded_from_cache": hits,
                "compile_s": round(_TOTALS["seconds"] - self._start["seconds"], 3)}
