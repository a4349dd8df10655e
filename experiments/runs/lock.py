"""The lock of an output folder: one run at a time, and the leftovers of runs that died.

* :class:`RunLock`: ``run.lock`` in the folder, created with ``O_CREAT | O_EXCL`` (two starting
  runs can never both get it) holding the owner's pid, host, process start time and a token. A
  second run into a folder in use is refused (:class:`FolderBusy`); a lock whose process is
  gone (``os.kill(pid, 0)`` fails, or the pid now belongs to a younger process) is taken over.
  Checking and taking over happen under an ``flock`` of the folder, so two runs that both find
  a stale lock cannot both take it. Released on exit, exceptions and Ctrl-C included.
* :func:`check_idle`: a folder no live run is writing (its ``run.lock``), for commands that
  read another run's folder (``sweep --merge``) without taking its lock.
* :func:`clean_temp_files`: temp files and write probes whose writer is gone.
* :func:`proc_stat`: a process's state and start time, what tells a live owner from a reused pid.

Imports the standard library, ``danceestim.files`` and :mod:`experiments.runs.folders` only.
"""

from __future__ import annotations

import contextlib
import datetime
import fnmatch
import json
import os
import pathlib
import re
import secrets
import socket
import time
from collections.abc import Iterable, Mapping

from danceestim import files
from danceestim.experiments.runs.folders import FolderBusy, RunError

LOCK_NAME = "run.lock"


def proc_stat(pid: int) -> tuple[str, int] | None:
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
    stat = proc_stat(pid)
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

    def acquire(self) -> RunLock:
        if self.token is not None:
            raise RuntimeError("RunLock is not re-entrant")
        token = secrets.token_hex(8)
        stat = proc_stat(os.getpid())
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

    def __enter__(self) -> RunLock:  # noqa: PYI034 (typing.Self needs Python 3.11)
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


# ---------------------------------------------------------------------------- leftovers of dead writers
_PROBE = re.compile(r"^\.(?P<name>probe)\.(?P<pid>\d+)\.[0-9a-f]+$")


def clean_temp_files(folder: pathlib.Path, patterns: Iterable[str]) -> None:
    """Remove temp files (``danceestim.files`` naming) of our outputs, and write probes, whose
    writer is gone (killed mid-write)."""
    patterns = tuple(patterns) + ("probe",)
    for n in os.listdir(folder):
        m = _PROBE.match(n)
        owner = files.temp_owner(n) or (None if m is None else (m["name"], int(m["pid"])))
        if owner and any(fnmatch.fnmatchcase(owner[0], p) for p in patterns):
            pid = owner[1]
            if pid != os.getpid() and files.writer_gone(pid):
                with contextlib.suppress(OSError):
                    (folder / n).unlink()
