"""The sweep's output folder: what it holds, what each file depends on, and its claim by a run.

Nothing stale is ever reused (see :mod:`experiments.runs`): the simulated dances carry the
fingerprint of what made them (seed, ``sim`` settings, package and format version), every
result row the fingerprint of its artefact plus its grid coordinates and a digest of its own
values, and ``run.json`` records what each artefact depends on (:func:`artefacts`). A rerun
reuses only matching work; a folder holding a run with other settings is refused before
anything runs (``--fresh`` starts over). A changed grid (only ``kappa``, ``n_last``,
``n_mix``, ``n_segments``, ``n_states``, ``t_effective``) keeps the cells both grids share
and computes the rest; cells of the old grid only are dropped (:func:`prepare`), so
``config.json`` always describes exactly the results beside it. A shard's result rows and
``run.json`` carry its ``shard``: a folder holding another shard's work, or an unsharded
run's, is refused like any other stale run.

Imports :mod:`experiments.configs`, :mod:`experiments.runs` and, of :mod:`experiments.sweep`,
``store``, ``shards`` and ``grid`` only.
"""

from __future__ import annotations

import pathlib

from danceestim import files
from danceestim.experiments import runs
from danceestim.experiments.configs import SweepConfig, to_dict
from danceestim.experiments.sweep.grid import grid_keys, grid_of
from danceestim.experiments.sweep.shards import Shard, share_of
from danceestim.experiments.sweep.store import (
    CELL_FIELDS,
    CLOSED_FIELDS,
    NN_FIELDS,
    POPULATION_FIELDS,
    RESULT_CSVS,
    cell_key,
    closed_key,
    nn_key,
    pop_key,
    read_rows,
    rows_verify,
)

KIND = "sweep"
FIGURES = ("heat_kappa_L_*.png", "heat_M_N_*.png", "tradeoff_stop_mistake.png")
OUTPUTS = ("train.npz", "test.npz", "cells.csv", "nn_tradeoff.csv", "population.csv", "skill.png", "closed_loop.csv",
           "closed_loop.png", "summary.json",
           "config.json") + FIGURES + runs.parquet_names(RESULT_CSVS)
"""Every file a sweep writes (``--fresh`` deletes these and nothing else)."""


def artefacts(cfg: SweepConfig, shard: Shard | None = None) -> dict[str, runs.Artefact]:
    """What determines each cached or resumable output of this sweep (grid coordinates are per
    row); a shard's result files carry its ``shard`` too (the dances are the same for all)."""
    flat = runs.flatten(to_dict(cfg))
    extra = {} if shard is None else {"shard": shard.spec}
    pick = lambda *keys: {**{k: flat[k] for k in keys}, **extra}  # noqa: E731
    sim_keys = runs.DANCE_KEYS + ("sim.train_trials", "sim.test_trials")
    hmm_keys = tuple(k for k in flat if k.startswith("hmm."))
    nn_keys = tuple(k for k in flat if k.startswith("nn."))
    share = share_of(cfg, shard)
    arts = runs.dance_artefacts(flat) + [
        runs.Artefact("cells.csv", ("cells.csv",),
                      pick(*sim_keys, "hmm.cov_floor", "hmm.n_iter", "hmm.offset", "hmm.seed")),
        runs.Artefact("nn_tradeoff.csv", ("nn_tradeoff.csv",), pick(*sim_keys, *nn_keys),
                      produced=bool(share.nn_subjects)),
        runs.Artefact("population.csv", ("population.csv", "skill.png"),
                      pick("seed", "sim.decimate", "sim.chunk_size", "population", "population_trials", *hmm_keys),
                      produced=share.population),
        runs.Artefact("closed_loop.csv", ("closed_loop.csv", "closed_loop.png"), pick(*sim_keys, *hmm_keys),
                      produced=bool(cfg.closed_loop and shard is None)),
    ]
    for a in arts:
        a.kind = KIND
    return {a.name: a for a in arts}


def verifiers(cfg: SweepConfig):
    return {
        "train.npz": runs.carries_fingerprint,
        "test.npz": runs.carries_fingerprint,
        "cells.csv": lambda paths, a: rows_verify(paths[0], CELL_FIELDS, a.fingerprint, cell_key),
        "nn_tradeoff.csv": lambda paths, a: rows_verify(paths[0], NN_FIELDS, a.fingerprint, nn_key),
        "population.csv": lambda paths, a: all(p.name != "population.csv" or rows_verify(
            p, POPULATION_FIELDS, a.fingerprint, pop_key) for p in paths),
        "closed_loop.csv": lambda paths, a: all(p.name != "closed_loop.csv" or rows_verify(
            p, CLOSED_FIELDS, a.fingerprint, closed_key) for p in paths),
    }


def prepare(cfg: SweepConfig, folder: pathlib.Path, display: str, fresh: bool, *, shard: Shard | None = None) -> dict:
    """Under the lock, before any work: refuse a folder holding another run (or another
    shard's), drop what the current grid (the shard's share of it) does not have, record the
    run (``run.json`` with the shard, ``config.json``)."""
    arts = artefacts(cfg, shard)
    rec = runs.claim_folder(folder, KIND, OUTPUTS, arts.values(), display=display, fresh=fresh, verify=verifiers(cfg))
    runs.drop_parquet_copies(folder, RESULT_CSVS)
    keys = set(grid_keys(cfg, groups=share_of(cfg, shard).groups))
    cells_path = folder / "cells.csv"
    if cells_path.exists():
        _, rows, torn = read_rows(cells_path)
        kept, seen = [], set()
        for r in rows:
            k = cell_key(r)
            if k in keys and k not in seen:
                kept.append(r)
                seen.add(k)
        if torn or len(kept) != len(rows):
            files.write_csv(cells_path, kept, CELL_FIELDS)
    grid = grid_of(cfg)
    if rec is not None and rec.get("grid") != grid:  # summary and figures of the old grid
        for p in runs.matching(folder, FIGURES + ("summary.json",)):
            p.unlink()
    extra = {} if shard is None else {"shard": shard.spec}
    runs.record_run(folder, KIND, arts.values(), to_dict(cfg), grid=grid, **extra)
    return arts
