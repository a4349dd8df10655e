"""Output folders of the experiments: one run at a time, no stale results mixed with new ones.

The names of every module below are importable from here (``from danceestim.experiments import
runs``; ``runs.RunLock``, ``runs.cached_dances``, ...). Modules, each importing only those
above it:

* ``folders``: :class:`RunError`, :class:`FolderBusy`, :func:`check_writable` (before any work
  starts), :func:`same_path`, :func:`inside` (no command takes an input as an output),
  :func:`matching`.
* ``lock``: :class:`RunLock` (``run.lock``: one run at a time, a dead owner's lock taken over),
  :func:`check_idle` (a folder no live run is writing), :func:`clean_temp_files`,
  :func:`proc_stat`.
* ``fingerprints``: :class:`Artefact`, :func:`digest`, :func:`fingerprint`,
  :func:`row_fingerprint`, :func:`row_digest`, :data:`RUN_FORMAT`, :func:`flatten`: work is
  reused only when its fingerprint matches the current run's.
* ``records``: ``run.json`` (:func:`write_record`, :func:`read_record`), the claim of a folder
  (:func:`check_folder`, :func:`claim_folder`, :func:`record_run`) and :func:`run_in_folder`,
  the frame of every run.
* ``stages``: :class:`Stages`, a command's progress bar and stage timings.
* ``parquet``: :func:`write_parquet_copies` and its companions, the typed copies of result CSVs.
* ``datasets``: cached simulated dances (:func:`cached_dances`, :func:`dance_artefacts`,
  :func:`dataset_fingerprint`).
* ``compiles``: :class:`CompileCount`, the XLA programs a process built.

``folders``, ``lock``, ``fingerprints`` and ``records`` import the standard library and
``danceestim.files`` only and load with the package: the CLI imports it to check a folder
before JAX starts. ``stages``, ``parquet``, ``datasets`` and ``compiles`` (tqdm, numpy, JAX,
the simulator) load on first use of one of their names. Nothing here imports another
experiment module.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from danceestim.experiments.runs.fingerprints import (
    DIGEST_FIELD,
    RUN_FORMAT,
    Artefact,
    digest,
    fingerprint,
    flatten,
    package_version,
    row_digest,
    row_fingerprint,
)
from danceestim.experiments.runs.folders import FolderBusy, RunError, check_writable, inside, matching, same_path
from danceestim.experiments.runs.lock import LOCK_NAME, RunLock, check_idle, clean_temp_files, proc_stat
from danceestim.experiments.runs.records import (
    RECORD_NAME,
    check_folder,
    check_kind,
    claim_folder,
    describe_difference,
    read_record,
    record_run,
    remove_outputs,
    run_in_folder,
    stale_error,
    write_record,
)

if TYPE_CHECKING:
    from danceestim.experiments.runs.compiles import BACKEND_COMPILE, CompileCount
    from danceestim.experiments.runs.datasets import (
        DANCE_KEYS,
        cached_dances,
        cached_dataset,
        carries_fingerprint,
        dance_artefacts,
        dataset_fingerprint,
    )
    from danceestim.experiments.runs.parquet import (
        PARQUET_NOTE,
        drop_parquet_copies,
        parquet_names,
        write_parquet_copies,
    )
    from danceestim.experiments.runs.stages import Stages

__all__ = [
    "BACKEND_COMPILE",
    "DANCE_KEYS",
    "DIGEST_FIELD",
    "LOCK_NAME",
    "PARQUET_NOTE",
    "RECORD_NAME",
    "RUN_FORMAT",
    "Artefact",
    "CompileCount",
    "FolderBusy",
    "RunError",
    "RunLock",
    "Stages",
    "cached_dances",
    "cached_dataset",
    "carries_fingerprint",
    "check_folder",
    "check_idle",
    "check_kind",
    "check_writable",
    "claim_folder",
    "clean_temp_files",
    "dance_artefacts",
    "dataset_fingerprint",
    "describe_difference",
    "digest",
    "drop_parquet_copies",
    "fingerprint",
    "flatten",
    "inside",
    "matching",
    "package_version",
    "parquet_names",
    "proc_stat",
    "read_record",
    "record_run",
    "remove_outputs",
    "row_digest",
    "row_fingerprint",
    "run_in_folder",
    "same_path",
    "stale_error",
    "write_parquet_copies",
    "write_record",
]

_ON_USE = {
    "stages": ("Stages",),
    "parquet": ("PARQUET_NOTE", "parquet_names", "drop_parquet_copies", "write_parquet_copies"),
    "datasets": ("DANCE_KEYS", "dataset_fingerprint", "cached_dataset", "dance_artefacts", "carries_fingerprint",
                 "cached_dances"),
    "compiles": ("BACKEND_COMPILE", "CompileCount"),
}
_HOME = {name: f"danceestim.experiments.runs.{module}" for module, names in _ON_USE.items() for name in names}


def __getattr__(name: str):
    if name in _HOME:
        value = getattr(importlib.import_module(_HOME[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
