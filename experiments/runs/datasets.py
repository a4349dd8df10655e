"""Cached datasets: simulated dances saved in a run's folder with the fingerprint of what made them.

A cached dataset is reused only when it carries its artefact's fingerprint
(:func:`dataset_fingerprint`, :func:`carries_fingerprint`); :func:`dance_artefacts` says what
the training and test dances depend on, :func:`cached_dances` simulates them once.

Imports numpy, the dataset type, the simulator (``danceestim.sim``, whose names load on first
use) and the light modules of :mod:`experiments.runs`; :mod:`experiments.runs` loads it on
first use, so a command that only checks its folder imports none of them.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from danceestim import sim
from danceestim.data import Dataset
from danceestim.experiments.runs.fingerprints import Artefact, digest
from danceestim.experiments.runs.folders import RunError
from danceestim.experiments.runs.records import _FRESH_HINT
from danceestim.knowledge import PAPER_SEQUENCES

DANCE_KEYS = ("seed", "sim.subjects", "sim.decimate", "sim.chunk_size")
"""What determines simulated dances besides their trial count (``chunk_size`` too: batching
changes the float32 rounding)."""


def dance_artefacts(flat: Mapping[str, Any]) -> list[Artefact]:
    """The cached training and test dances (``train.npz``, ``test.npz``) of a run whose flat
    config is ``flat``: each depends on :data:`DANCE_KEYS`, its own trial count, what the
    simulator computes (``sim.SIM_VERSION``) and the subjects' parameters (``sim.SUBJECTS``:
    a recalibrated leader never reuses dances of the old one)."""
    leaders = {n: dataclasses.asdict(sim.SUBJECTS[n]) for n in flat["sim.subjects"] if n in sim.SUBJECTS}
    made_by = {"sim_version": sim.SIM_VERSION, "leaders": digest(leaders)}
    return [Artefact(f"{split}.npz", (f"{split}.npz",),
                     {**{k: flat[k] for k in DANCE_KEYS + (f"sim.{split}_trials",)}, **made_by})
            for split in ("train", "test")]


def carries_fingerprint(paths: list[pathlib.Path], art: Artefact) -> bool:
    """A cached dataset's verifier for :func:`check_folder`: it carries ``art``'s fingerprint."""
    return dataset_fingerprint(paths[0]) == art.fingerprint


def dataset_fingerprint(path: pathlib.Path) -> str | None:
    """The fingerprint a cached dataset carries (``meta["fingerprint"]``); None if it has none."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["header"])).get("meta", {})
    except Exception:  # noqa: BLE001 -- unreadable or not ours: never reused
        return None
    return meta.get("fingerprint") if isinstance(meta, dict) else None


def cached_dataset(out: pathlib.Path, art: Artefact, make):
    """The dataset in ``out/<art.name>`` if it carries ``art``'s fingerprint, else ``make()``
    saved there with it (atomically: a kill leaves the whole file or none)."""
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
    return cached_dataset(out, art, lambda: sim.simulate(
        list(sim_cfg.subjects), PAPER_SEQUENCES, n_trials, key=key, decimate=sim_cfg.decimate,
        chunk_size=sim_cfg.chunk_size, progress=progress))
