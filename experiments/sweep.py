"""Hyperparameter sweeps: kappa x L x M x N (= T) x T_effective, per subject; and skill.

How the grid is computed (few compiled programs, one scoring pass per trained group):

* kappa and L need no retraining: one forward pass gives the final-state posterior over all N
  states, hence every L (reverse cumulative logsumexp), and the Evaluator is vectorised over
  kappa. Every (M, L, kappa) cell of a trained model set comes from one scoring pass and one
  compiled decision program.
* M is padded: a model with M < M_max components gets M_max - M extra components of weight
  exactly zero, which Baum-Welch keeps at zero (no responsibility ever reaches them), so it is
  the same model. All M values and all T_effective values of one T train together, all
  subjects too: ``[n_teff x n_M, S, 12]`` models in one ``baum_welch`` call.
* N = T changes the window shape, so each T is one group: ``len(n_segments)`` training
  programs and as many scoring and decision programs in all. With ``n_states`` given, T stays at
  ``hmm.n_segments`` and each N is a group, initialised by ``init_left_to_right``.

Results are one tidy CSV (``cells.csv``, and a typed Parquet copy ``cells.parquet`` beside it when
a run completes, where pyarrow is installed), one row per (subject, kappa, L, M, N, T_effective),
appended group by group with flush + fsync as groups finish. On restart the finished cells
are read back and skipped; a group is only recomputed for its missing cells, which are then
the only rows written: no cell is lost or written twice. Simulated data are cached in the
output folder.

Nothing stale is ever reused (see :mod:`experiments.runs`): the simulated dances carry the
fingerprint of what made them (seed, ``sim`` settings, package and format version), every
result row the fingerprint of its artefact plus its grid coordinates and a digest of its own
values (``digest``, the last column: an edited row no longer verifies), and ``run.json``
records what each artefact depends on. A rerun reuses only matching work; a folder holding a
run with other settings is refused before anything runs (``--fresh`` starts over). A changed
grid (only ``kappa``, ``n_last``, ``n_mix``, ``n_segments``, ``n_states``, ``t_effective``)
keeps the cells both grids share and computes the rest; cells of the old grid only are
dropped, so ``config.json`` always describes exactly the results beside it.

Sharding (cluster job arrays): ``run_sweep(..., shard=Shard(i, n))`` runs only shard i of n.
The work units are, in this order, the groups (T, N) sorted, the NN trade-off of each subject
(``sim.subjects`` order) and the population (if any); unit k (from 0) belongs to shard
``k mod n + 1`` (:func:`work_units`, :func:`share_of`), so the shards are disjoint, balanced
and together cover the grid. A shard's result rows and ``run.json`` carry its ``shard`` (a
folder holding another shard's work, or an unsharded run's, is refused like any other stale
run); it draws no heat maps or trade-off figure. :func:`merge_shards` checks that the shards
agree (same config, same version, one folder per shard, all of them, each complete, none still
being written, every row as its shard wrote it) and
writes what one unsharded run writes: the same ``cells.csv`` (rows, columns, row order,
fingerprints), ``nn_tradeoff.csv``, ``population.csv``, figures, ``summary.json``,
``run.json``, ``config.json`` and the simulated dances, so the merged folder resumes as one.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import itertools
import json
import os
import pathlib
import re
import shutil
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from danceestim import sim
from danceestim import files, hmm
from danceestim.calculator import tails_for_windows
from danceestim.data import Dataset
from danceestim.estimator import StepEstimator, decide_grid, subject_positions, training_set
from danceestim.features import windows_for
from danceestim.knowledge import PAPER_SEQUENCES
from danceestim.metrics import summarize
from danceestim.experiments import figures, runs
from danceestim.experiments.configs import GRID_KEYS, SweepConfig, default_sweep_config, to_dict
from danceestim.experiments.paper import fit_subject_nn

KIND = "sweep"
FIELDS = ["subject", "kappa", "n_last", "n_mix", "n_states", "n_segments", "t_effective", "success", "stop",
          "mistake", "transitions", "sequences", "successful_sequences", "rate_method1", "rate_method2"]
KEY_FIELDS = ("subject", "kappa", "n_last", "n_mix", "n_states", "n_segments", "t_effective")
CELL_FIELDS = FIELDS + ["fingerprint", runs.DIGEST_FIELD]  # fingerprint: the run's results + the coordinates;
# digest: of the row's values (runs.row_digest)
FIGURES = ("heat_kappa_L_*.png", "heat_M_N_*.png", "tradeoff_stop_mistake.png")
RESULT_CSVS = ("cells.csv", "nn_tradeoff.csv", "population.csv", "closed_loop.csv")  # each with a Parquet copy
OUTPUTS = ("train.npz", "test.npz", "cells.csv", "nn_tradeoff.csv", "population.csv", "skill.png", "closed_loop.csv",
           "closed_loop.png", "summary.json",
           "config.json") + FIGURES + runs.parquet_names(RESULT_CSVS)
"""Every file a sweep writes (``--fresh`` deletes these and nothing else)."""


def _cell_key(row) -> tuple:
    return (str(row["subject"]), float(row["kappa"]), int(row["n_last"]), int(row["n_mix"]), int(row["n_states"]),
            int(row["n_segments"]), round(float(row["t_effective"]), 6))


def _nn_key(row) -> tuple:
    return (str(row["subject"]), float(row["kappa"]))


def grid_keys(cfg: SweepConfig, *, groups=None) -> list[tuple]:
    """Every cell of the grid (or of its ``groups`` (T, N) only), in grid order (L values above
    a group's N are skipped)."""
    groups = cfg.groups() if groups is None else [tuple(g) for g in groups]
    return [
        _cell_key({"subject": n, "kappa": k, "n_last": l_, "n_mix": m, "n_states": ns, "n_segments": t, "t_effective": te})
        for n, k, l_, m, (t, ns), te in itertools.product(cfg.sim.subjects, cfg.kappa, cfg.n_last, cfg.n_mix, groups, cfg.t_effective)
        if l_ <= ns
    ]


def cell_order(cfg: SweepConfig) -> dict[tuple, int]:
    """Each cell's row position in the ``cells.csv`` of one uninterrupted unsharded run: group by
    group (``cfg.groups()`` order), then T_effective, M, L, kappa, subject (as
    :func:`score_group` and :func:`cell_rows` write them)."""
    order: dict[tuple, int] = {}
    for t, ns in cfg.groups():
        for te, m, l_, k, subj in itertools.product(cfg.t_effective, cfg.n_mix, [l_ for l_ in cfg.n_last if l_ <= ns],
                                                    cfg.kappa, cfg.sim.subjects):
            key = _cell_key({"subject": subj, "kappa": k, "n_last": l_, "n_mix": m, "n_states": ns, "n_segments": t,
                             "t_effective": te})
            order.setdefault(key, len(order))
    return order


# ---------------------------------------------------------------------------- shards
class Shard(NamedTuple):
    """Shard ``index`` of ``count`` (1 <= index <= count): ``--shard 2/4``."""

    index: int
    count: int

    @classmethod
    def parse(cls, text) -> "Shard":
        """``"2/4"`` -> ``Shard(2, 4)``; anything else is a one-line ValueError."""
        m = re.fullmatch(r"\s*([0-9]+)\s*/\s*([0-9]+)\s*", str(text))
        if not m:
            raise ValueError(f"bad --shard {str(text)!r}: expected I/N, shard I of N with whole numbers 1 <= I <= N "
                             "(e.g. 2/4)")
        i, n = int(m[1]), int(m[2])
        if n < 1:
            raise ValueError(f"bad --shard {str(text)!r}: the number of shards N must be at least 1")
        if not 1 <= i <= n:
            raise ValueError(f"bad --shard {str(text)!r}: shard I must be 1 to {n} (I/N with 1 <= I <= N)")
        return cls(i, n)

    @property
    def spec(self) -> str:
        return f"{self.index}/{self.count}"

    @property
    def folder_name(self) -> str:
        """The default folder of the shard (under the sweep's ``--out``): ``shard-2-of-4``."""
        return f"shard-{self.index}-of-{self.count}"


SHARD_FOLDERS = "shard-*-of-*"
"""Where ``--merge`` without folders looks for the shards (under ``--out``)."""


def work_units(cfg: SweepConfig) -> list[tuple[str, object]]:
    """The sweep's work in shard order: ``("group", (T, N))`` for the sorted groups, then
    ``("nn", subject)`` for each subject's NN trade-off, then ``("population", None)``."""
    units: list[tuple[str, object]] = [("group", tuple(g)) for g in sorted(cfg.groups())]
    units += [("nn", s) for s in cfg.sim.subjects]
    if cfg.population > 0:
        units.append(("population", None))
    return units


class Share(NamedTuple):
    """What one shard (or the whole run) computes."""

    groups: list  # (T, N), in cfg.groups() order
    nn_subjects: list  # in sim.subjects order
    population: bool


def share_of(cfg: SweepConfig, shard: Shard | None) -> Share:
    """The work of ``shard`` (None: everything): unit k of :func:`work_units` goes to shard
    ``k mod n + 1`` (a ValueError if there are fewer units than shards)."""
    units = work_units(cfg)
    if shard is not None and cfg.closed_loop:
        raise ValueError("closed_loop=true runs in one process (its kappa x L closed-loop dances are one unit "
                         "that no shard merge joins yet): drop --shard, or run the closed loop separately")
    if shard is not None:
        if shard.count > len(units):
            what = f"{len(cfg.groups())} groups (T, N), {len(cfg.sim.subjects)} NN trade-offs" + (
                ", the population" if cfg.population > 0 else "")
            raise ValueError(f"--shard {shard.spec}: this sweep has only {len(units)} units of work to share ({what}), "
                             f"fewer than {shard.count} shards: use at most {len(units)}")
        units = units[shard.index - 1::shard.count]
    return Share([g for g in cfg.groups() if ("group", tuple(g)) in units],
                 [s for s in cfg.sim.subjects if ("nn", s) in units], ("population", None) in units)


def grid_of(cfg: SweepConfig) -> dict:
    """The grid part of the config (``run.json``): what may change between reruns in one folder."""
    g = {k: list(getattr(cfg, k)) for k in GRID_KEYS}
    if cfg.n_states:
        g["hmm.n_segments"] = cfg.hmm.n_segments  # the fixed T of every group
    return g


# ---------------------------------------------------------------------------- fingerprints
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
        runs.Artefact("cells.csv", ("cells.csv",), pick(*sim_keys, "hmm.cov_floor", "hmm.n_iter", "hmm.offset", "hmm.seed")),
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


def read_rows(path: pathlib.Path) -> tuple[list[str], list[dict], bool]:
    """``(header, rows, torn)`` of a CSV; a torn last line (interrupted append) is left out."""
    text = path.read_text()
    torn = bool(text) and not text.endswith("\n")
    if torn:
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(text.splitlines())
    rows = list(reader)
    return list(reader.fieldnames or []), rows, torn


def sealed(rows, fields: list[str]) -> list[dict]:
    """The rows, each with its :func:`experiments.runs.row_digest` (the last column of every
    result CSV): written with it, a row read back is known to hold the values it was written with."""
    return [{**r, runs.DIGEST_FIELD: runs.row_digest(r, fields)} for r in rows]


def _row_intact(row: dict, fields: list[str]) -> bool:
    return row.get(runs.DIGEST_FIELD) == runs.row_digest(row, fields)


def _rows_verify(path: pathlib.Path, fields: list[str], fp: str, key) -> bool:
    """Whether the result CSV at ``path`` has this version's columns and every row carries the
    fingerprint ``fp`` (with its coordinates) and the digest of its values."""
    try:
        header, rows, _ = read_rows(path)
    except (OSError, UnicodeDecodeError, csv.Error):
        return False
    if header != fields:
        return False
    try:
        return all(r.get("fingerprint") == runs.row_fingerprint(fp, key(r)) and _row_intact(r, fields) for r in rows)
    except (KeyError, TypeError, ValueError):
        return False


def _verifiers(cfg: SweepConfig):
    return {
        "train.npz": runs.carries_fingerprint,
        "test.npz": runs.carries_fingerprint,
        "cells.csv": lambda paths, a: _rows_verify(paths[0], CELL_FIELDS, a.fingerprint, _cell_key),
        "nn_tradeoff.csv": lambda paths, a: _rows_verify(paths[0], NN_FIELDS, a.fingerprint, _nn_key),
        "population.csv": lambda paths, a: all(p.name != "population.csv" or _rows_verify(
            p, POPULATION_FIELDS, a.fingerprint, _pop_key) for p in paths),
        "closed_loop.csv": lambda paths, a: all(p.name != "closed_loop.csv" or _rows_verify(
            p, CLOSED_FIELDS, a.fingerprint, _closed_key) for p in paths),
    }


# ---------------------------------------------------------------------------- cells.csv
def read_done(path: pathlib.Path) -> set:
    """Keys of finished cells; a torn last line (interrupted write) is dropped from the file."""
    if not path.exists():
        return set()
    header, rows, torn = read_rows(path)
    if torn:
        files.write_csv(path, rows, header)
    return {_cell_key(r) for r in rows}


class CellWriter:
    """Appends rows to ``cells.csv``, each batch flushed and fsynced (a kill tears at most the
    last line, which :func:`read_done` drops)."""

    def __init__(self, path: pathlib.Path):
        self.path = path
        new = not path.exists() or path.stat().st_size == 0
        self.fh = open(path, "a", newline="")
        self.w = csv.DictWriter(self.fh, fieldnames=CELL_FIELDS)
        if new:
            self.w.writeheader()
            self._sync()

    def write(self, rows):
        self.w.writerows(sealed(rows, CELL_FIELDS))
        self._sync()

    def _sync(self):
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self):
        self.fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def train_group(cfg: SweepConfig, train: Dataset, n_segments: int, *, n_states: int | None = None):
    """Train every (T_effective, M) for one (T, N), all subjects, in one baum_welch call.

    Returns ``params`` with batch ``[n_teff, n_M, S, 12]`` and the subject ids.
    """
    table = train.transitions()
    per_teff = []
    for te in cfg.t_effective:
        c = dataclasses.replace(cfg.hmm, n_segments=n_segments, n_states=None, t_effective=te)
        x, subs = training_set(c, train, table, by_subject=True)  # [S, 12, V, T, D]
        per_teff.append(x)
    v = min(x.shape[2] for x in per_teff)
    data = np.stack([x[:, :, :v] for x in per_teff])  # [n_teff, S, 12, V, T, D]
    m_max = max(cfg.n_mix)
    inits = []
    n_states = n_segments if n_states is None else n_states
    for m in cfg.n_mix:
        if n_states == n_segments:
            p = hmm.init_paper(data, m, cov_floor=cfg.hmm.cov_floor)
        else:
            p = hmm.init_left_to_right(data, None, n_states, m, key=jax.random.fold_in(jax.random.key(cfg.hmm.seed), m),
                                       cov_floor=cfg.hmm.cov_floor)
        inits.append(hmm.pad_mixtures(p, m_max))
    p0 = _stack_mixtures(inits)  # [n_teff, n_M, S, 12]
    obs = np.broadcast_to(data[:, None], (data.shape[0], len(cfg.n_mix)) + data.shape[1:])
    params, _ = hmm.baum_welch(p0, obs, n_iter=cfg.hmm.n_iter, cov_floor=cfg.hmm.cov_floor)
    return params, subs


@jax.jit
def _stack_mixtures(inits):
    """The models of every M (padded to the largest) on a new axis 1, in one program."""
    return jax.tree.map(lambda *x: jnp.stack(x, axis=1), *inits)


@jax.jit
def _decide_cells(tails, prev, n_last, log_kappa):
    """``estimator.decide_grid`` for every M of one scoring pass: ``tails [B, n_M, 12, N]`` ->
    decisions ``[n_M, nL, nk, B]``."""
    return jax.vmap(lambda t_m: decide_grid(t_m, prev, n_last, log_kappa)[0])(jnp.moveaxis(tails, 1, 0))


def score_group(cfg: SweepConfig, test: Dataset, params, subs, n_segments: int, subject_names, todo: set, *,
                n_states: int | None = None) -> list[dict]:
    """The ``todo`` cells of one trained group (``params [n_teff, n_M, S, 12]``): per
    T_effective one scoring pass (:func:`group_decisions`), then each cell's counts per
    subject (:func:`cell_rows`)."""
    n_states = n_segments if n_states is None else n_states
    table = test.transitions()
    pos = np.asarray(subject_positions(np.asarray(subs), table.subject))  # each window against its own subject
    ls = [l_ for l_ in cfg.n_last if l_ <= n_states]
    rows = []
    for i, te in enumerate(cfg.t_effective):
        w = windows_for(test, table, t_effective=te, n_segments=n_segments, offset=cfg.hmm.offset)  # as trained
        dec = group_decisions(cfg, params[i], w, pos, table.prev, ls)
        coords = {"n_states": n_states, "n_segments": n_segments, "t_effective": float(te)}
        rows += cell_rows(cfg, dec, table, subs, subject_names, ls, coords, todo)
    return rows


def group_decisions(cfg: SweepConfig, params, windows, subject_pos, prev, n_last: list[int]) -> np.ndarray:
    """Decisions ``[n_M, nL, n_kappa, B]`` of every (M, L, kappa) for the windows of one
    T_effective, from one scoring pass (``params [n_M, S, 12]``)."""
    tails = tails_for_windows(params, windows, subject_pos)  # [B, n_M, 12, N]
    log_k = jnp.asarray(np.log(np.asarray(cfg.kappa, np.float64)), jnp.float32)
    return np.asarray(_decide_cells(tails, jnp.asarray(prev), jnp.asarray(n_last), log_k))


def cell_rows(cfg: SweepConfig, dec: np.ndarray, table, subs, subject_names, n_last: list[int], coords: dict,
              todo: set) -> list[dict]:
    """One row per ``todo`` cell: its coordinates and the Table I/II counts of its subject's
    transitions under decisions ``dec [n_M, nL, n_kappa, B]`` (rows in grid order)."""
    rows = []
    grid = itertools.product(enumerate(cfg.n_mix), enumerate(n_last), enumerate(cfg.kappa), subs)
    for (j, m), (li, l_), (ki, kap), s in grid:
        row = {"subject": subject_names[s], "kappa": float(kap), "n_last": l_, "n_mix": m, **coords}
        if _cell_key(row) in todo:
            sel = table.subject == s
            row.update(summarize(dec[j, li, ki][sel], table.select(sel)))
            rows.append(row)
    return rows


def _prepare(cfg: SweepConfig, folder: pathlib.Path, display: str, fresh: bool, *, shard: Shard | None = None) -> dict:
    """Under the lock, before any work: refuse a folder holding another run (or another
    shard's), drop what the current grid (the shard's share of it) does not have, record the
    run (``run.json`` with the shard, ``config.json``)."""
    arts = artefacts(cfg, shard)
    rec = runs.claim_folder(folder, KIND, OUTPUTS, arts.values(), display=display, fresh=fresh, verify=_verifiers(cfg))
    runs.drop_parquet_copies(folder, RESULT_CSVS)
    keys = set(grid_keys(cfg, groups=share_of(cfg, shard).groups))
    cells_path = folder / "cells.csv"
    if cells_path.exists():
        header, rows, torn = read_rows(cells_path)
        kept, seen = [], set()
        for r in rows:
            k = _cell_key(r)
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


def run_sweep(cfg: SweepConfig, out, *, progress: bool = True, fresh: bool = False, shard: Shard | None = None) -> dict:
    """Run (or resume) the sweep, or only its ``shard``, into ``out`` (see the module
    docstring); returns the contents of ``summary.json``. Errors before any work: see
    :func:`experiments.runs.run_in_folder`; more shards than units of work is a ValueError."""
    cfg.validate()
    share_of(cfg, shard)  # before the folder is touched
    return runs.run_in_folder(cfg, out, functools.partial(_prepare, shard=shard), functools.partial(_run, shard=shard),
                              progress=progress, fresh=fresh)


def _run(cfg: SweepConfig, out: pathlib.Path, arts: dict, progress: bool, *, shard: Shard | None = None) -> dict:
    t_start = time.perf_counter()
    compiles = runs.CompileCount()
    share = share_of(cfg, shard)
    k_train, k_test, k_pop = jax.random.split(jax.random.key(cfg.seed), 3)
    train = test = None
    if share.groups or share.nn_subjects:  # a shard with only the population needs no dances
        train = runs.cached_dances(out, arts["train.npz"], cfg.sim, cfg.sim.train_trials, key=k_train, progress=progress)
        test = runs.cached_dances(out, arts["test.npz"], cfg.sim, cfg.sim.test_trials, key=k_test, progress=progress)
    t_sim = time.perf_counter() - t_start
    summary = {} if shard is None else {"shard": shard.spec, "share": _share_json(share)}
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


def _share_json(share: Share) -> dict:
    return {"groups": [list(g) for g in share.groups], "nn_subjects": list(share.nn_subjects),
            "population": share.population}


def run_grid(cfg: SweepConfig, train: Dataset, test: Dataset, cells_path: pathlib.Path, cells_fp: str, *,
             progress: bool, groups=None) -> dict:
    """Train and score every group (of ``groups`` (T, N), default all) that still misses cells
    in ``cells.csv`` (its rows appended and fsynced group by group); returns the counts of
    ``summary.json``: cells of the grid (or of those groups), done, reused from the file,
    computed now, and the groups trained now as ``[T, N]``."""
    groups = cfg.groups() if groups is None else [tuple(g) for g in groups]
    all_keys = set(grid_keys(cfg, groups=groups))
    done = read_done(cells_path) & all_keys
    reused, computed, trained = len(done), 0, []
    with CellWriter(cells_path) as writer:
        for t, ns in tqdm(groups, desc="sweep groups (T, N)", disable=not progress):
            todo = {k for k in all_keys - done if k[4] == ns and k[5] == t}
            if not todo:
                continue
            params, subs = train_group(cfg, train, t, n_states=ns)
            rows = score_group(cfg, test, params, subs, t, train.subject_names, todo, n_states=ns)
            for r in rows:
                r["fingerprint"] = runs.row_fingerprint(cells_fp, _cell_key(r))
            writer.write(rows)
            done |= {_cell_key(r) for r in rows}
            computed += len(rows)
            trained.append([t, ns])
    return {"cells": len(all_keys), "cells_done": len(done & all_keys), "cells_reused": reused,
            "cells_computed": computed, "groups": len(groups), "groups_trained": trained}


def saved_note(cfg: SweepConfig, out, shard: Shard | None = None) -> str:
    """What an interrupted sweep (or shard) left in ``out`` (for the one-line interrupt message)."""
    folder = pathlib.Path(out)
    groups = share_of(cfg, shard).groups
    keys = grid_keys(cfg, groups=groups)
    try:
        done = {_cell_key(r) for r in read_rows(folder / "cells.csv")[1]} & set(keys)
    except (OSError, ValueError, KeyError, TypeError, csv.Error):
        done = set()
    if done:
        full = sum(all(k in done for k in keys if (k[5], k[4]) == g) for g in groups)
        return f"{full} of {len(groups)} groups ({len(done)} of {len(keys)} cells) saved in {out}"
    sims = [n for n in ("train.npz", "test.npz") if (folder / n).exists()]
    if sims:
        return f"simulated dances ({', '.join(sims)}) saved in {out}, no cells yet"
    return f"nothing saved yet in {out}"


POPULATION_FIELDS = ["subject", "skill", "success", "stop", "mistake", "transitions", "sequences",
                     "successful_sequences", "rate_method1", "rate_method2", "fingerprint", runs.DIGEST_FIELD]


def _pop_key(row) -> tuple:
    return (str(row["subject"]), round(float(row["skill"]), 9))


def run_population(cfg: SweepConfig, out: pathlib.Path, *, key, progress: bool, art: runs.Artefact | None = None) -> dict:
    """Success rate against skill for a sampled population, at the config's hyperparameters
    (``population.csv``, reused when it carries this run's fingerprint)."""
    art = artefacts(cfg)["population.csv"] if art is None else art
    path = out / "population.csv"
    rows = read_rows(path)[1] if path.exists() else []
    if len(rows) != cfg.population or not _rows_verify(path, POPULATION_FIELDS, art.fingerprint, _pop_key):
        k_sub, k_train, k_test = jax.random.split(key, 3)
        skills = np.linspace(0.0, 1.0, cfg.population)
        pop = sim.sample_subjects(k_sub, cfg.population, skill=skills)
        n = cfg.population_trials
        kw = dict(decimate=cfg.sim.decimate, chunk_size=cfg.sim.chunk_size, progress=progress)
        train = sim.simulate(pop, PAPER_SEQUENCES, n, key=k_train, **kw)
        test = sim.simulate(pop, PAPER_SEQUENCES, n, key=k_test, **kw)
        est = StepEstimator(cfg.hmm).fit(train, by_subject=True)
        table = test.transitions()
        dec = est.predict(test, table)
        rows = []
        for i, subj in enumerate(pop):
            sel = table.subject == i
            r = {"subject": subj.name, "skill": float(skills[i]), **summarize(dec[sel], table.select(sel))}
            r["fingerprint"] = runs.row_fingerprint(art.fingerprint, _pop_key(r))
            rows.append(r)
        rows = sealed(rows, POPULATION_FIELDS)
        files.write_csv(path, rows, POPULATION_FIELDS)
    return _skill_figure(out, rows)


def _skill_figure(out: pathlib.Path, rows: list[dict]) -> dict:
    """``skill.png`` from the population's rows; returns the population part of ``summary.json``."""
    skills = np.array([float(r["skill"]) for r in rows])
    rates = np.array([float(r["rate_method1"]) for r in rows])
    figures.skill_curve(out / "skill.png", skills, {"hmm": rates})
    return {"subjects": len(rows), "mean_rate_method1": float(np.mean(rates))}


CLOSED_FIELDS = ["subject", "kappa", "n_last", "mode", "closed_success", "closed_stop", "closed_mistake",
                 "closed_not_reached", "closed_completed", "closed_rate_method1", "closed_rate_method2",
                 "offline_success", "offline_stop", "offline_mistake", "offline_successful_sequences",
                 "offline_rate_method1", "offline_rate_method2", "transitions", "sequences", "fingerprint",
                 runs.DIGEST_FIELD]


def _closed_key(row) -> tuple:
    return (row["subject"], float(row["kappa"]), int(row["n_last"]), row["mode"])


def run_closed_loop(cfg: SweepConfig, train: Dataset, test: Dataset, out: pathlib.Path, *, key,
                    art: runs.Artefact, progress: bool) -> dict:
    """kappa x L in closed loop (``closed_loop.csv``, ``closed_loop.png``): the HMM estimator
    at ``cfg.hmm`` (per subject) drives the simulated robot through the test dances (the same
    key as the open-loop test, the paper's halt protocol) once per (kappa, L); kappa and L are
    data of the online core, so every cell runs the one compiled closed-loop program. Each row
    sits beside the offline decisions of the same cell on the open-loop test dances. Rows are
    written after every cell (resumable, fingerprinted)."""
    from danceestim.metrics import summarize_closed_loop

    path = out / "closed_loop.csv"
    rows = {}
    if path.exists() and _rows_verify(path, CLOSED_FIELDS, art.fingerprint, _closed_key):
        rows = {_closed_key(r): r for r in read_rows(path)[1]}
    ls = [int(l_) for l_ in cfg.n_last if l_ <= cfg.hmm.states]
    cells = [(k, l_) for l_ in ls for k in cfg.kappa]
    order = {(s, float(k), l_, "halt"): i for i, (s, (k, l_)) in enumerate(itertools.product(cfg.sim.subjects, cells))}
    todo = [(k, l_) for k, l_ in cells if any((s, float(k), l_, "halt") not in rows for s in cfg.sim.subjects)]
    t0 = time.perf_counter()
    if todo:  # a rerun with every row done trains nothing
        est = StepEstimator(cfg.hmm).fit(train, by_subject=True)
        table = test.transitions()
        offline = est.estimate(table.prev, est.windows(test, table), kappa=np.asarray(cfg.kappa, np.float64),
                               n_last=np.asarray(ls), subject=table.subject)  # [nL, nk, B]
    for kappa, l_ in tqdm(todo, desc="closed loop (kappa x L)", disable=not progress, leave=False):
        core = est.online_core(test.rate_hz, kappa=float(kappa), n_last=l_)
        ds = sim.simulate(list(cfg.sim.subjects), PAPER_SEQUENCES, cfg.sim.test_trials, key=key,
                          decimate=cfg.sim.decimate, chunk_size=cfg.sim.chunk_size, progress=False,
                          estimator=core, on_error="halt")
        dtab = ds.transitions()
        off = offline[ls.index(l_), list(cfg.kappa).index(kappa)]
        for s, name in enumerate(test.subject_names):
            c = summarize_closed_loop(ds.decisions, dtab.select(dtab.subject == s))
            o = summarize(off[table.subject == s], table.select(table.subject == s))
            r = {"subject": name, "kappa": float(kappa), "n_last": l_, "mode": "halt",
                 **{f"closed_{k}": c[k] for k in ("success", "stop", "mistake", "not_reached")},
                 "closed_completed": c["completed_sequences"], "closed_rate_method1": c["rate_method1"],
                 "closed_rate_method2": c["rate_method2"],
                 **{f"offline_{k}": o[k] for k in ("success", "stop", "mistake", "successful_sequences", "rate_method1",
                                                   "rate_method2")},
                 "transitions": c["transitions"], "sequences": c["sequences"]}
            r["fingerprint"] = runs.row_fingerprint(art.fingerprint, _closed_key(r))
            rows[_closed_key(r)] = r
        files.write_csv(path, sealed(_in_order(rows, order), CLOSED_FIELDS), CLOSED_FIELDS)
    _closed_figure(cfg, out, _in_order(rows, order))
    return {"cells": len(cells), "computed": len(todo), "seconds": time.perf_counter() - t0}


def _in_order(rows: dict, order: dict) -> list[dict]:
    """The rows of the current grid (keys in ``order``), in grid order."""
    return sorted((r for k, r in rows.items() if k in order), key=lambda r: order[_closed_key(r)])


def _closed_figure(cfg: SweepConfig, out: pathlib.Path, rows: list[dict]) -> None:
    """``closed_loop.png``: per subject, STOP, mistakes and completed dances against kappa at
    the estimator's L, closed loop (solid) against offline (dashed)."""
    l_ref = cfg.hmm.n_last if cfg.hmm.n_last in cfg.n_last else int(cfg.n_last[0])
    curves = {}
    for subj in cfg.sim.subjects:
        sr = sorted((r for r in rows if r["subject"] == subj and int(r["n_last"]) == l_ref), key=lambda r: float(r["kappa"]))
        if sr:
            curves[subj] = {k: np.array([float(r[k]) for r in sr]) for k in CLOSED_FIELDS[4:17]} | {
                "kappa": np.array([float(r["kappa"]) for r in sr])}
    if curves:
        figures.closed_loop_curves(out / "closed_loop.png", curves, l_ref)


NN_FIELDS = ["subject", "method", "kappa", "success", "stop", "mistake", "transitions", "sequences",
             "successful_sequences", "rate_method1", "rate_method2", "fingerprint", runs.DIGEST_FIELD]


def nn_tradeoff(cfg: SweepConfig, train: Dataset, test: Dataset, out: pathlib.Path, *,
                art: runs.Artefact | None = None, subjects=None) -> None:
    """The NN baseline's STOP/mistake trade-off over the same kappa values (``nn_tradeoff.csv``),
    for every subject (or the names in ``subjects``, a shard's share).

    One NN per subject; the file is rewritten (atomically) after each subject, so an interrupt
    loses at most the subject in progress. Rows of the current kappa grid are reused. The NN
    is the paper's (:func:`experiments.paper.fit_subject_nn`) with the sweep's ``nn`` config."""
    art = artefacts(cfg)["nn_tradeoff.csv"] if art is None else art
    path = out / "nn_tradeoff.csv"
    kappas = [float(k) for k in cfg.kappa]
    old = {}
    if path.exists() and _rows_verify(path, NN_FIELDS, art.fingerprint, _nn_key):
        old = {_nn_key(r): r for r in read_rows(path)[1]}
    names = [n for n in train.subject_names if subjects is None or n in subjects]
    by_subject = {name: [old.get((name, k)) for k in kappas] for name in names}
    changed = path.exists() and len(old) != sum(r is not None for rs in by_subject.values() for r in rs)
    table = test.transitions()
    for s, name in enumerate(train.subject_names):
        if name not in by_subject or all(r is not None for r in by_subject[name]):
            continue
        nn = fit_subject_nn(cfg.nn, train, s)
        sel = table.subject == s
        sub = table.select(sel)
        rows = []
        for k in kappas:
            r = {"subject": name, "method": "nn", "kappa": k, **summarize(nn.predict(test, sub, kappa=k), sub)}
            r["fingerprint"] = runs.row_fingerprint(art.fingerprint, _nn_key(r))
            rows.append(r)
        by_subject[name] = rows
        _write_nn(path, by_subject)
        changed = False
    if changed or not path.exists():
        _write_nn(path, by_subject)


def _write_nn(path: pathlib.Path, by_subject: dict) -> None:
    files.write_csv(path, sealed([r for rs in by_subject.values() for r in rs if r is not None], NN_FIELDS), NN_FIELDS)


class Reference(NamedTuple):
    """The cell the sweep's figures are drawn around: the config's ``hmm`` value of each
    coordinate where the grid has it, else the grid's first (for (T, N): its last group)."""

    n_segments: int
    n_states: int
    t_effective: float
    n_mix: int
    n_last: int
    kappa: float


def reference_cell(cfg: SweepConfig) -> Reference:
    groups = cfg.groups()
    ref = (cfg.hmm.n_segments, cfg.hmm.states)
    t, n = ref if ref in groups else groups[-1]
    pick = lambda value, grid: value if value in grid else grid[0]  # noqa: E731
    return Reference(t, n, pick(cfg.hmm.t_effective, cfg.t_effective), pick(cfg.hmm.n_mix, cfg.n_mix),
                     pick(cfg.hmm.n_last, cfg.n_last), pick(cfg.hmm.kappa, cfg.kappa))


def _at(row, **coords) -> bool:
    """Whether a CSV row has every given coordinate (numbers compared to 1e-9)."""
    return all(abs(float(row[k]) - v) < 1e-9 for k, v in coords.items())


def _stop_mistake(rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """STOP and mistake rates [%] of rows and their kappa (the trade-off plot labels its points),
    in increasing kappa."""
    rows = sorted(rows, key=lambda r: float(r["kappa"]))
    n = np.array([float(r["transitions"]) for r in rows])
    return (100 * np.array([float(r["stop"]) for r in rows]) / n, 100 * np.array([float(r["mistake"]) for r in rows]) / n,
            np.array([float(r["kappa"]) for r in rows]))


def make_sweep_figures(cfg: SweepConfig, out: pathlib.Path) -> None:
    """Heat maps (kappa x L, M x N per subject) and the STOP/mistake trade-off, from the cells
    of the current grid only, around :func:`reference_cell`."""
    out = pathlib.Path(out)
    keys = set(grid_keys(cfg))
    rows = [r for r in read_rows(out / "cells.csv")[1] if _cell_key(r) in keys] if (out / "cells.csv").exists() else []
    if not rows:
        return
    ref = reference_cell(cfg)
    subjects = [s for s in cfg.sim.subjects if any(r["subject"] == s for r in rows)]
    for subj in subjects:
        sr = [r for r in rows if r["subject"] == subj]
        heat_kappa_l(cfg, out, subj, sr, ref)
        heat_m_n(cfg, out, subj, sr, ref)
    curves = {}
    for subj in subjects:
        at_ref = dict(n_segments=ref.n_segments, n_states=ref.n_states, n_mix=ref.n_mix, t_effective=ref.t_effective,
                      n_last=ref.n_last)
        curves[f"{subj} (hmm)"] = _stop_mistake([r for r in rows if r["subject"] == subj and _at(r, **at_ref)])
    if (out / "nn_tradeoff.csv").exists():
        kappas = {float(k) for k in cfg.kappa}
        nn_rows = [r for r in read_rows(out / "nn_tradeoff.csv")[1] if float(r["kappa"]) in kappas]
        for subj in subjects:
            curves[f"{subj} (nn)"] = _stop_mistake([r for r in nn_rows if r["subject"] == subj])
    figures.tradeoff(out / "tradeoff_stop_mistake.png", curves, "STOP vs mistakes as kappa grows (per subject and method)")


def heat_kappa_l(cfg: SweepConfig, out: pathlib.Path, subj: str, rows: list[dict], ref: Reference) -> None:
    """Success over kappa x L at the reference M, (T, N) and T_effective (``heat_kappa_L_<s>.png``)."""
    l_idx = {int(l_): i for i, l_ in enumerate(cfg.n_last)}
    k_idx = {float(k): i for i, k in enumerate(cfg.kappa)}
    mat = np.full((len(cfg.n_last), len(cfg.kappa)), np.nan)
    for r in rows:
        if _at(r, n_segments=ref.n_segments, n_states=ref.n_states, n_mix=ref.n_mix, t_effective=ref.t_effective):
            mat[l_idx[int(r["n_last"])], k_idx[float(r["kappa"])]] = float(r["rate_method1"])
    figures.heatmap(out / f"heat_kappa_L_{subj}.png", mat, [f"{k:g}" for k in cfg.kappa], [str(l_) for l_ in cfg.n_last],
                    "kappa", "L", f"subject {subj}: M={ref.n_mix}, T={ref.n_segments}, N={ref.n_states}, "
                    f"T_eff={ref.t_effective}s")


def heat_m_n(cfg: SweepConfig, out: pathlib.Path, subj: str, rows: list[dict], ref: Reference) -> None:
    """Success over M x N at the reference kappa, L and T_effective (``heat_M_N_<s>.png``)."""
    n_axis = [ns for _, ns in cfg.groups()]
    m_idx = {int(m): i for i, m in enumerate(cfg.n_mix)}
    n_idx = {int(n): i for i, n in enumerate(n_axis)}
    mat = np.full((len(n_axis), len(cfg.n_mix)), np.nan)
    for r in rows:
        if _at(r, n_last=ref.n_last, kappa=ref.kappa, t_effective=ref.t_effective) and int(r["n_states"]) in n_idx:
            mat[n_idx[int(r["n_states"])], m_idx[int(r["n_mix"])]] = float(r["rate_method1"])
    figures.heatmap(out / f"heat_M_N_{subj}.png", mat, [str(m) for m in cfg.n_mix], [str(n) for n in n_axis],
                    "M", "N" + (" = T" if not cfg.n_states else f" (T={cfg.hmm.n_segments})"),
                    f"subject {subj}: kappa={ref.kappa:g}, L={ref.n_last}, T_eff={ref.t_effective}s")


# ---------------------------------------------------------------------------- merging shards
def config_from_dict(d) -> SweepConfig:
    """The :class:`SweepConfig` that ``config.json`` holds (``to_dict`` inverted, checked by a
    round trip and ``validate()``); a RunError if it is not one of this version's."""
    def build(default, value, prefix):
        if not isinstance(value, dict):
            raise runs.RunError(f"{prefix or 'the config'} is not a section")
        names = [f.name for f in dataclasses.fields(default)]
        odd = sorted(set(value) ^ set(names))
        if odd:
            raise runs.RunError(f"unknown or missing config keys {', '.join(prefix + k for k in odd)}")
        kw = {}
        for name in names:
            cur, v = getattr(default, name), value[name]
            if dataclasses.is_dataclass(cur):
                kw[name] = build(cur, v, f"{prefix}{name}.")
            else:
                kw[name] = tuple(v) if isinstance(v, list) else v
        return dataclasses.replace(default, **kw)

    cfg = build(default_sweep_config(), d, "")
    if to_dict(cfg) != d:
        raise runs.RunError("the config does not round-trip")
    try:
        return cfg.validate()
    except (TypeError, ValueError) as exc:
        raise runs.RunError(f"invalid config: {exc}") from None


class ShardFolder(NamedTuple):
    folder: pathlib.Path
    shard: Shard
    display: str

    @property
    def name(self) -> str:
        return f"{self.display} (shard {self.shard.spec})"


def find_shards(out) -> list[pathlib.Path]:
    """The shard folders (``shard-I-of-N``) directly under ``out``, for ``--merge`` without folders."""
    return [p for p in sorted(pathlib.Path(out).glob(SHARD_FOLDERS)) if p.is_dir()]


def load_shards(folders) -> tuple[SweepConfig, list[ShardFolder]]:
    """Read and check the shards' ``run.json`` and ``config.json``: sweep shards of this
    version, one folder per shard, the same number of shards and config everywhere, none of
    the shards missing. Returns the config and the shards in shard order; else a RunError."""
    if not folders:
        raise runs.RunError("no shard folders to merge")
    found = []  # (ShardFolder, config dict)
    for f in folders:
        folder, display = pathlib.Path(f), str(f)
        if not folder.is_dir():
            raise runs.RunError(f"{display} is not a folder: no shard to merge there")
        runs.check_idle(folder, display=display, what="merge it")  # a shard still running is not read
        rec = runs.read_record(folder)
        if rec is None:
            raise runs.RunError(f"{display} holds no sweep shard (no readable {runs.RECORD_NAME})")
        if rec.get("kind") != KIND:
            raise runs.RunError(f"{display} holds a danceestim {rec.get('kind')} run, not a sweep shard")
        if rec.get("shard") is None:
            raise runs.RunError(f"{display} holds an unsharded sweep, not a shard (it was run without --shard)")
        try:
            shard = Shard.parse(rec["shard"])
        except ValueError:
            raise runs.RunError(f"{display}: its {runs.RECORD_NAME} names no valid shard ({rec['shard']!r})") from None
        made = (rec.get("danceestim"), rec.get("format"))
        if made != (runs.package_version(), runs.RUN_FORMAT):
            raise runs.RunError(f"{display} (shard {shard.spec}) was made by danceestim {made[0]} (run format "
                                f"{made[1]}); this is {runs.package_version()} (format {runs.RUN_FORMAT}): rerun that shard")
        try:
            config = json.loads((folder / "config.json").read_text())
        except (OSError, ValueError):
            raise runs.RunError(f"{display} (shard {shard.spec}) has no readable config.json") from None
        found.append((ShardFolder(folder, shard, display), config))
    counts = {sf.shard.count for sf, _ in found}
    if len(counts) > 1:
        raise runs.RunError("the shards disagree on the number of shards: " + ", ".join(sf.name for sf, _ in found))
    first, first_config = found[0]
    flat = runs.flatten(first_config)
    for sf, config in found[1:]:
        other = runs.flatten(config)
        if other != flat:
            a, b = runs.describe_difference(flat, other)
            raise runs.RunError(f"the shards disagree on the config: {first.name} has {a}; {sf.name} has {b}")
    seen: dict[int, ShardFolder] = {}
    for sf, _ in found:
        if sf.shard.index in seen:
            raise runs.RunError(f"the shards overlap: shard {sf.shard.spec} is given twice "
                                f"({seen[sf.shard.index].display} and {sf.display})")
        if any(sf.folder.resolve() == o.folder.resolve() for o in seen.values()):
            raise runs.RunError(f"the shards overlap: {sf.display} is given twice")
        seen[sf.shard.index] = sf
    try:
        cfg = config_from_dict(first_config)
    except runs.RunError as exc:
        raise runs.RunError(f"{first.name}: config.json is not a sweep config of this version ({exc})") from None
    n = counts.pop()
    try:
        share_of(cfg, Shard(n, n))
    except ValueError as exc:
        raise runs.RunError(f"{first.name}: {exc}") from None
    missing = [Shard(i, n) for i in range(1, n + 1) if i not in seen]
    if missing:
        shares = [share_of(cfg, s) for s in missing]
        what = [f"{sum(len(grid_keys(cfg, groups=sh.groups)) for sh in shares)} of {len(grid_keys(cfg))} cells"]
        nn = [x for sh in shares for x in sh.nn_subjects]
        what += [f"the NN trade-off of {', '.join(nn)}"] if nn else []
        what += ["the population"] if any(sh.population for sh in shares) else []
        raise runs.RunError(f"shard{'s' if len(missing) > 1 else ''} {', '.join(s.spec for s in missing)} missing "
                            f"({len(missing)} of {n} shards: {', '.join(what)}): pass every shard's folder (run a "
                            f"missing one with danceestim sweep --shard {missing[0].spec} and the shards' settings)")
    return cfg, [seen[i] for i in sorted(seen)]


def _shard_table(sf: ShardFolder, name: str, fields: list[str]) -> list[dict]:
    """The rows of one shard's result file (none if it is missing), with this version's columns."""
    path = sf.folder / name
    if not path.exists():
        return []
    try:
        header, rows, _ = read_rows(path)  # a torn last line is left out (its cell is then missing)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise runs.RunError(f"{sf.name}: cannot read {name}: {exc}") from None
    if header == [f for f in fields if f != runs.DIGEST_FIELD]:
        raise runs.RunError(f"{sf.name}: {name} has no {runs.DIGEST_FIELD} column (written by an older version, "
                            f"whose rows cannot be checked): rerun that shard with --fresh")
    if header != fields:
        raise runs.RunError(f"{sf.name}: {name} has other columns than this version writes")
    return rows


def _check_intact(sf: ShardFolder, name: str, fields: list[str], i: int, row: dict, label: str) -> None:
    """Row ``i`` of a shard's ``name`` holds the values it was written with (its digest)."""
    if not _row_intact(row, fields):
        raise runs.RunError(f"{sf.name}: {name} line {i + 2} ({label}) was changed after the shard wrote it (its "
                            f"values do not match its {runs.DIGEST_FIELD}): rerun that shard with --fresh")


def _shard_rows(sf: ShardFolder, name: str, fields: list[str], fp: str, key, expect: set, what: str) -> dict:
    """The rows of one shard's result file by key: each must carry the shard's fingerprint and
    the digest of its values, belong to its share (``expect``), and every key of the share must
    be there."""
    got: dict[tuple, dict] = {}
    for i, r in enumerate(_shard_table(sf, name, fields)):
        try:
            k = key(r)
            ok = r.get("fingerprint") == runs.row_fingerprint(fp, k)
        except (KeyError, TypeError, ValueError):
            k, ok = None, False
        if not ok:
            raise runs.RunError(f"{sf.name}: {name} has rows without this shard's fingerprint (made by another run, "
                                f"shard or version)")
        _check_intact(sf, name, fields, i, r, f"{what} {k}")
        if k not in expect:
            raise runs.RunError(f"{sf.name}: {name} holds {what} {k} outside the shard's share: the shards overlap")
        if k in got:
            raise runs.RunError(f"{sf.name}: {name} holds {what} {k} twice")
        got[k] = r
    lacking = len(expect) - len(got)
    if lacking:
        raise runs.RunError(f"{sf.name} is incomplete: {lacking} of its {len(expect)} {what}s missing from {name}; "
                            f"finish it first (rerun its command: it resumes)")
    return got


def _merged_rows(cfg: SweepConfig, shards: list[ShardFolder]) -> tuple[dict, dict, list]:
    """Every cell, NN trade-off row and population row of the shards, checked (see :func:`_shard_rows`)."""
    cells, nn, pop = {}, {}, []
    kappas = [float(k) for k in cfg.kappa]
    for sf in shards:
        share, arts = share_of(cfg, sf.shard), artefacts(cfg, sf.shard)
        if runs.read_record(sf.folder).get("grid") != grid_of(cfg):
            raise runs.RunError(f"{sf.name}: its {runs.RECORD_NAME} records another grid than its config.json")
        cells.update(_shard_rows(sf, "cells.csv", CELL_FIELDS, arts["cells.csv"].fingerprint, _cell_key,
                                 set(grid_keys(cfg, groups=share.groups)), "cell"))
        if share.nn_subjects:
            nn.update(_shard_rows(sf, "nn_tradeoff.csv", NN_FIELDS, arts["nn_tradeoff.csv"].fingerprint, _nn_key,
                                  {(s, k) for s in share.nn_subjects for k in kappas}, "NN trade-off row"))
        if share.population:
            pop = _population_rows(sf, cfg, arts["population.csv"])
    return cells, nn, pop


def _population_rows(sf: ShardFolder, cfg: SweepConfig, art: runs.Artefact) -> list[dict]:
    """The population's rows (written whole by the shard that owns it), checked."""
    path = sf.folder / "population.csv"
    if not path.exists():
        raise runs.RunError(f"{sf.name} is incomplete: population.csv missing; finish it first (rerun its command: "
                            f"it resumes)")
    rows = _shard_table(sf, "population.csv", POPULATION_FIELDS)
    for i, r in enumerate(rows):
        try:
            ok = r.get("fingerprint") == runs.row_fingerprint(art.fingerprint, _pop_key(r))
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise runs.RunError(f"{sf.name}: population.csv has rows without this shard's fingerprint (made by "
                                f"another run, shard or version)")
        _check_intact(sf, "population.csv", POPULATION_FIELDS, i, r, f"subject {r.get('subject')}")
    if len(rows) != cfg.population:
        raise runs.RunError(f"{sf.name} is incomplete: population.csv has {len(rows)} of {cfg.population} subjects; "
                            f"finish it first (rerun its command: it resumes)")
    return rows


def merge_shards(folders, out, *, progress: bool = False, fresh: bool = False) -> dict:
    """Join finished shards (their folders) into ``out``: what one unsharded run of their
    config writes there (see the module docstring). Every check runs before ``out`` is
    touched: no shard is still being written (its ``run.lock``), every row carries its shard's
    fingerprint and the digest of its values (an edited row is refused, named), and ``out``
    is neither a shard's folder nor inside one (the shards under ``out``, the default layout,
    are fine). ``out`` is then claimed like a sweep's folder (lock, stale results refused,
    ``fresh``). Returns the contents of ``summary.json``; errors are RunErrors (one line)."""
    cfg, shards = load_shards(folders)
    for sf in shards:
        if runs.same_path(out, sf.folder):
            raise runs.RunError(f"--out {out} is the folder of {sf.name}: merge into another folder")
        if runs.inside(out, sf.folder):
            raise runs.RunError(f"--out {out} is inside the folder of {sf.name}: merge into another folder")
    rows = _merged_rows(cfg, shards)
    work = functools.partial(_write_merged, shards=shards, rows=rows)
    return runs.run_in_folder(cfg, out, _prepare, work, progress=progress, fresh=fresh)


def _copy_dances(out: pathlib.Path, arts: dict, shards: list[ShardFolder]) -> None:
    """The shards' simulated dances (all the same: the shard is not part of their fingerprint)
    into ``out``, so that the merged folder resumes like an unsharded run's."""
    for name in ("train.npz", "test.npz"):
        fp = arts[name].fingerprint
        if (out / name).exists() and runs.dataset_fingerprint(out / name) == fp:
            continue
        for sf in shards:
            src = sf.folder / name
            if src.exists() and runs.dataset_fingerprint(src) == fp:
                with open(src, "rb") as fh_in, files.atomic_open(out / name, "wb") as fh_out:
                    shutil.copyfileobj(fh_in, fh_out)
                break


def _write_merged(cfg: SweepConfig, out: pathlib.Path, arts: dict, progress: bool, *, shards: list[ShardFolder],
                  rows: tuple) -> dict:
    t_start = time.perf_counter()
    cells, nn, pop = rows
    _copy_dances(out, arts, shards)
    order = cell_order(cfg)
    refp = lambda r, fp, key: {**r, "fingerprint": runs.row_fingerprint(fp, key(r))}  # noqa: E731
    fp = arts["cells.csv"].fingerprint
    merged = [refp(cells[k], fp, _cell_key) for k in sorted(cells, key=order.__getitem__)]
    files.write_csv(out / "cells.csv", sealed(merged, CELL_FIELDS), CELL_FIELDS)
    fp = arts["nn_tradeoff.csv"].fingerprint
    files.write_csv(out / "nn_tradeoff.csv", sealed([refp(nn[(s, float(k))], fp, _nn_key) for s in cfg.sim.subjects
                                                     for k in cfg.kappa], NN_FIELDS), NN_FIELDS)
    summary = {"cells": len(order), "cells_done": len(cells), "groups": len(cfg.groups()),
               "merged_from": [{"folder": sf.display, "shard": sf.shard.spec, **_share_json(share_of(cfg, sf.shard))}
                               for sf in shards]}
    if cfg.population > 0:
        fp = arts["population.csv"].fingerprint
        pop = sealed([refp(r, fp, _pop_key) for r in pop], POPULATION_FIELDS)
        files.write_csv(out / "population.csv", pop, POPULATION_FIELDS)
        summary["population"] = _skill_figure(out, pop)
    make_sweep_figures(cfg, out)
    summary["parquet"] = runs.write_parquet_copies(out, RESULT_CSVS)
    summary["total_s"] = time.perf_counter() - t_start
    files.write_json(out / "summary.json", summary)
    return summary
