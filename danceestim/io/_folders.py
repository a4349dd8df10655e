"""Crash-safe export folders (package-private): a folder of files written whole or not at all.

:func:`write_folder` builds a whole export in a temp sibling, fsyncs it, then renames it into
place, so an interrupted write never leaves a half-written export; it replaces an existing
folder only if that holds nothing but an earlier export.

Imports: the standard library and ``danceestim.files``.
"""

from __future__ import annotations

import os
import pathlib
import secrets
import shutil
from collections.abc import Callable

from danceestim.files import fsync_dir

__all__ = ["write_folder"]


def write_folder(folder, build: Callable[[pathlib.Path], None], owned: Callable[[pathlib.Path], bool],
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
