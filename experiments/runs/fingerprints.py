"""Fingerprints: what every cached or resumable artefact of a run depends on, as a short hash.

Every cached or resumable artefact (simulated dances, result rows) carries :func:`digest` of
what determines it (:class:`Artefact` ``parts``: the parts of the resolved config it depends
on, the seed, :data:`RUN_FORMAT` and ``danceestim.__version__``). Work is reused only when
its fingerprint matches the current run's. A result row carries :func:`row_fingerprint` (its
artefact's plus its grid coordinates) and :func:`row_digest` of its own values, so an edited
row is told from a written one.

Imports the standard library, ``danceestim`` (its version and :mod:`danceestim.files`) and
:mod:`experiments.runs.folders` only.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Iterable, Mapping
from typing import Any

import danceestim
from danceestim.experiments.runs.folders import matching
from danceestim.files import json_digest

RUN_FORMAT = 2  # of run.json, the fingerprints and the result files' layout (rows with a value digest)


def package_version() -> str:
    return danceestim.__version__


def digest(obj: Any) -> str:
    """A short stable hash of a JSON-serialisable object: the first 16 hex digits of
    ``files.json_digest`` (canonical JSON, keys sorted)."""
    return json_digest(obj)[:16]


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
