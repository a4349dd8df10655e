"""Output folders: the errors of a run that cannot start, writability, path identity, the files of a run.

* :class:`RunError` (and :class:`FolderBusy`, a folder in use): a run cannot start here; one
  line, the CLI exits with status 2.
* :func:`check_writable`: the folder exists (or is created) and takes a file, checked before
  any work starts; otherwise a one-line :class:`RunError` naming the path and the reason.
* :func:`same_path`, :func:`inside`: path identity (links followed), so that no command takes
  one of its inputs as an output.
* :func:`matching`: the files of a run in a folder, by glob pattern.

Imports the standard library only (the bottom of :mod:`experiments.runs`).
"""

from __future__ import annotations

import fnmatch
import os
import pathlib
import secrets
from collections.abc import Iterable


class RunError(ValueError):
    """A run cannot start here (one-line message; the CLI exits with status 2)."""


class FolderBusy(RunError):
    """The output folder is in use by another run."""


def matching(folder: pathlib.Path, patterns: Iterable[str]) -> list[pathlib.Path]:
    """The regular files in ``folder`` whose names match one of the glob ``patterns``."""
    try:
        names = sorted(os.listdir(folder))
    except FileNotFoundError:
        return []
    return [folder / n for n in names if any(fnmatch.fnmatchcase(n, p) for p in patterns)
            and not n.startswith(".") and (folder / n).is_file()]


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
