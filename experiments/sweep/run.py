"""A sweep run, or one shard of it, into its folder: dances, grid, population, NN trade-off, closed loop, figures.

Imports JAX, :mod:`experiments.configs`, :mod:`experiments.runs` and the modules of
:mod:`experiments.sweep` below it (all but ``merge``).
"""

from __future__ import annotations

import csv
import functools
import pathlib
import time

import jax

from danceestim import files
from danceestim.experiments import runs
from danceestim.experiments.configs import SweepConfig
from danceestim.experiments.sweep.closed_loop import run_closed_loop
from danceestim.experiments.sweep.folder import prepare
from danceestim.experiments.sweep.grid import grid_keys, run_grid
from danceestim.experiments.sweep.nn import nn_tradeoff
from danceestim.experiments.sweep.plots import make_sweep_figures
from danceestim.experiments.sweep.population import run_population
from danceestim.experiments.sweep.shards import Shard, share_json, share_of
from danceestim.experiments.sweep.store import RESULT_CSVS, cell_key, read_rows


def run_sweep(cfg: SweepConfig, out, *, progress: bool = True, fresh: bool = False, shard: Shard | None = None) -> dict:
    """Run (or resume) the sweep, or only its ``shard``, into ``out`` (see :mod:`experiments.sweep`);
    returns the contents of ``summary.json``. Errors before any work: see
    :func:`experiments.runs.run_in_folder`; more shards than units of work is a ValueError."""
    cfg.validate()
    share_of(cfg, shard)  # before the folder is touched
    return runs.run_in_folder(cfg, out, functools.partial(prepare, shard=shard), functools.partial(_run, shard=shard),
                              progress=progress, fresh=fresh)


def _run(cfg: SweepConfig, out: pathlib.Path, arts: dict, progress: bool, *, shard: Shard | None = None) -> dict:
    t_start = time.perf_counter()
    compiles = runs.CompileCount()
    share = share_of(cfg, shard)
    k_train, k_test, k_pop = jax.random.split(jax.random.key(cfg.seed), 3)
    train = test = None
    if share.groups or share.nn_subjects:  # a shard with only the population needs no dances
        train = runs.cached_dances(out, arts["train.npz"], cfg.sim, cfg.sim.train_trials, key=k_train,
                                   progress=progress)
        test = runs.cached_dances(out, arts["test.npz"], cfg.sim, cfg.sim.test_trials, key=k_test, progress=progress)
    t_sim = time.perf_counter() - t_start
    summary = {} if shard is None else {"shard": shard.spec, "share": share_json(share)}
    summary.update(run_grid(cfg, train, test, out / "cells.csv", arts["cells.csv"].fingerprint, progress=progress,
                            groups=share.groups))
    summary.update(simulate_s=t_sim, grid_total_s=time.perf_counter() - t_start)  # simulation + every grid cell
    if share.population:
        summary["population"] = run_population(cfg, out, key=k_pop, progress=progress, art=arts["population.csv"])
    if share.nn_subjects:
        nn_tradeoff(cfg, train, test, out, art=arts["nn_tradeoff.csv"], subjects=share.nn_subjects)
    if cfg.closed_loop and shard is None:
        summary["closed_loop"] = run_closed_loop(cfg, train, test, out, key=k_test, art=arts["closed_loop.csv"],
                                                 progress=progress)
    if shard is None:  # a shard's figures would show its part only: the merge draws them
        make_sweep_figures(cfg, out)
    summary["parquet"] = runs.write_parquet_copies(out, RESULT_CSVS)
    summary["compiles"] = compiles.so_far()
    summary["total_s"] = time.perf_counter() - t_start
    files.write_json(out / "summary.json", summary)
    return summary


def saved_note(cfg: SweepConfig, out, shard: Shard | None = None) -> str:
    """What an interrupted sweep (or shard) left in ``out`` (for the one-line interrupt message)."""
    folder = pathlib.Path(out)
    groups = share_of(cfg, shard).groups
    keys = grid_keys(cfg, groups=groups)
    try:
        done = {cell_key(r) for r in read_rows(folder / "cells.csv")[1]} & set(keys)
    except (OSError, ValueError, KeyError, TypeError, csv.Error):
        done = set()
    if done:
        full = sum(all(k in done for k in keys if (k[5], k[4]) == g) for g in groups)
        return f"{full} of {len(groups)} groups ({len(done)} of {len(keys)} cells) saved in {out}"
    sims = [n for n in ("train.npz", "test.npz") if (folder / n).exists()]
    if sims:
        return f"simulated dances ({', '.join(sims)}) saved in {out}, no cells yet"
    return f"nothing saved yet in {out}"
