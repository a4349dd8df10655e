"""Hyperparameter sweeps: kappa x L x M x N (= T) x T_effective, per subject; and skill.

:func:`run_sweep` runs (or resumes) a sweep into a folder: the grid of cells (``cells.csv``),
the NN baseline's trade-off (``nn_tradeoff.csv``), optionally a population over skill
(``population.csv``) and kappa x L in closed loop (``closed_loop.csv``), with figures and
``summary.json``; a Parquet copy stands beside each result CSV when a run completes (where
pyarrow is installed). Simulated data are cached in the output folder; a rerun reuses only
work whose fingerprint matches, and a folder holding another run is refused before anything
runs. ``run_sweep(..., shard=Shard(i, n))`` runs shard i of n (cluster job arrays);
:func:`merge_shards` joins the finished shards into what one unsharded run writes.

Modules, each importing only those above it (and :mod:`experiments.configs`,
:mod:`experiments.runs`, :mod:`experiments.figures`, :mod:`experiments.paper` and the
``danceestim`` library; nothing imports :mod:`experiments.cli`):

* ``store``: the result tables (columns, row keys, rows read back and appended, digests);
* ``shards``: the shard spec and each shard's share of the work;
* ``grid``: the grid's cells and their computation (training, scoring, decisions);
* ``folder``: what the output folder holds, what each file depends on, its claim by a run;
* ``plots``: heat maps and the STOP/mistake trade-off;
* ``population``, ``nn``, ``closed_loop``: the population over skill, the NN trade-off, the
  closed loop;
* ``run``: :func:`run_sweep`, one run or shard;
* ``merge``: :func:`merge_shards`, the shards joined.

Every public name of these modules is importable from here.
"""

from __future__ import annotations

from danceestim.experiments.sweep.closed_loop import run_closed_loop
from danceestim.experiments.sweep.folder import FIGURES, KIND, OUTPUTS, artefacts, prepare, verifiers
from danceestim.experiments.sweep.grid import (
    cell_order,
    cell_rows,
    grid_keys,
    grid_of,
    group_decisions,
    run_grid,
    score_group,
    train_group,
)
from danceestim.experiments.sweep.merge import ShardFolder, config_from_dict, find_shards, load_shards, merge_shards
from danceestim.experiments.sweep.nn import nn_tradeoff
from danceestim.experiments.sweep.plots import Reference, heat_kappa_l, heat_m_n, make_sweep_figures, reference_cell
from danceestim.experiments.sweep.population import run_population, skill_figure
from danceestim.experiments.sweep.run import run_sweep, saved_note
from danceestim.experiments.sweep.shards import SHARD_FOLDERS, Shard, Share, share_json, share_of, work_units
from danceestim.experiments.sweep.store import (
    CELL_FIELDS,
    CLOSED_FIELDS,
    FIELDS,
    KEY_FIELDS,
    NN_FIELDS,
    POPULATION_FIELDS,
    RESULT_CSVS,
    CellWriter,
    cell_key,
    closed_key,
    nn_key,
    pop_key,
    read_done,
    read_rows,
    row_intact,
    rows_verify,
    sealed,
)

_row_intact = row_intact  # the name tests/test_bad_inputs_data.py uses

__all__ = [
    "CELL_FIELDS",
    "CLOSED_FIELDS",
    "FIELDS",
    "FIGURES",
    "KEY_FIELDS",
    "KIND",
    "NN_FIELDS",
    "OUTPUTS",
    "POPULATION_FIELDS",
    "RESULT_CSVS",
    "SHARD_FOLDERS",
    "CellWriter",
    "Reference",
    "Shard",
    "ShardFolder",
    "Share",
    "artefacts",
    "cell_key",
    "cell_order",
    "cell_rows",
    "closed_key",
    "config_from_dict",
    "find_shards",
    "grid_keys",
    "grid_of",
    "group_decisions",
    "heat_kappa_l",
    "heat_m_n",
    "load_shards",
    "make_sweep_figures",
    "merge_shards",
    "nn_key",
    "nn_tradeoff",
    "pop_key",
    "prepare",
    "read_done",
    "read_rows",
    "reference_cell",
    "row_intact",
    "rows_verify",
    "run_closed_loop",
    "run_grid",
    "run_population",
    "run_sweep",
    "saved_note",
    "score_group",
    "sealed",
    "share_json",
    "share_of",
    "skill_figure",
    "train_group",
    "verifiers",
    "work_units",
]
