"""Run records: ``run.json``, and the claim of a folder by a run (stale results refused).

``run.json`` records every artefact's parts and fingerprint (:func:`write_record`), so a
folder holding another run's outputs is refused before any work, with what differs between
its record and the current run (:func:`check_folder`). :func:`claim_folder` and
:func:`record_run` are the two halves of a run's ``prepare`` step; :func:`run_in_folder` is
the frame of every run (config checked, folder writable, its lock held, claimed, worked in).

Imports the standard library, ``danceestim.files`` and the other light modules of
:mod:`experiments.runs` (``folders``, ``lock``, ``fingerprints``) only.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Iterable, Mapping
from typing import Any

from danceestim import files
from danceestim.experiments.runs.fingerprints import RUN_FORMAT, Artefact, package_version
from danceestim.experiments.runs.folders import RunError, check_writable, matching
from danceestim.experiments.runs.lock import RunLock, clean_temp_files

RECORD_NAME = "run.json"
_FRESH_HINT = "use --fresh to start over in that folder, or choose another --out"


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


def remove_outputs(folder: pathlib.Path, patterns: Iterable[str]) -> None:
    """``--fresh``: delete this kind of run's outputs (never any other file in the folder)."""
    for p in matching(folder, tuple(patterns) + (RECORD_NAME,)):
        p.unlink()
    files.fsync_dir(folder)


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
