"""What the readers and writers of every format share (package-private).

One dance as a reader finds it (:class:`Dance`) and the padding of dances into a
:class:`~danceestim.data.Dataset` (:func:`dances_to_dataset`), step names checked against the
waltz rules (:func:`parse_steps`), a dataset's closed-loop rows of one dance
(:func:`closed_rows`) and those rows read back from JSON (:func:`closed_from_json`), and the
checks of a writer's dataset and of a path argument.

Imports: numpy, the standard library and ``danceestim.data``, ``errors``, ``knowledge``; no
other module of this package.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from danceestim.data import CHANNELS, Dataset
from danceestim.errors import FormatError
from danceestim.knowledge import Step, check_sequence

__all__ = ["INFO_VERSION", "Dance", "check_dataset", "closed_from_json", "closed_rows", "count_steps",
           "dances_to_dataset", "parse_steps", "path_arg"]

INFO_VERSION = 1  # the version of a written bag's /dance/info and of a Parquet file's danceestim metadata


def check_dataset(dataset) -> Dataset:
    if not isinstance(dataset, Dataset):
        raise TypeError(f"dataset must be a danceestim.data.Dataset, got {type(dataset).__name__}")
    if dataset.n_rollouts == 0:
        raise ValueError("the dataset has no dances to write")
    return dataset


class Dance(NamedTuple):
    """One dance as read from a file, before padding."""

    forces: np.ndarray  # [n, 6] float32
    steps: list  # Step values
    bounds: list  # len(steps) + 1 sample indices
    subject: str | None
    trial: int | None
    closed: dict | None  # executed [n], decisions / peak_force / detected [n - 1] (unpadded)


def dances_to_dataset(dances: list, names: Sequence[str], *, rate_hz: float, seed: int, meta: dict,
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
        closed = {"decisions": np.full((r, k1), -2, np.int32), "executed": np.full((r, k), -1, np.int32),
                  "peak_force": np.full((r, k1), np.nan, np.float32), "detected": np.full((r, k1), -1, np.int32)}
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


def parse_steps(names: Sequence[str], where: str) -> list:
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


def closed_from_json(obj, n_steps: int, where: str) -> dict:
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


def closed_rows(dataset: Dataset, i: int, n: int) -> dict:
    """Dance ``i``'s closed-loop rows, unpadded (``n`` steps)."""
    return {"executed": dataset.executed[i, :n], "decisions": dataset.decisions[i, : n - 1],
            "peak_force": dataset.peak_force[i, : n - 1], "detected": dataset.detected[i, : n - 1]}


def count_steps(dataset: Dataset, i: int) -> int:
    return int(np.sum(np.asarray(dataset.steps[i]) >= 0))


def path_arg(name: str, value, what: str = "a path (a str or os.PathLike)") -> pathlib.Path:
    """``value`` (a ``str`` or ``os.PathLike``) as a path; anything else is a TypeError or
    ValueError naming the argument ``name`` (``what``: what the TypeError says it must be)."""
    if isinstance(value, os.PathLike):
        value = os.fspath(value)
    if not isinstance(value, str):
        raise TypeError(f"{name} must be {what}, got {type(value).__name__}: {value!r:.80}")
    if not value:
        raise ValueError(f"{name} must be a path, got an empty string")
    if "\0" in value:
        raise ValueError(f"{name} must be a path, got {value!r:.80}, which holds a NUL character")
    return pathlib.Path(value)
