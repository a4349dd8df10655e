"""The sweep's grid: its cells, and every cell computed with few compiled programs.

How the grid is computed (one scoring pass per trained group):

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

Rows go to ``cells.csv`` group by group (:mod:`experiments.sweep.store`); a group is only
recomputed for its missing cells (:func:`run_grid`).

Imports JAX, the ``danceestim`` library, :mod:`experiments.configs`, :mod:`experiments.runs`
and :mod:`experiments.sweep.store` only.
"""

from __future__ import annotations

import dataclasses
import itertools
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from danceestim import hmm
from danceestim.calculator import tails_for_windows
from danceestim.data import Dataset
from danceestim.estimator import decide_grid, subject_positions, training_set
from danceestim.experiments import runs
from danceestim.experiments.configs import GRID_KEYS, SweepConfig
from danceestim.experiments.sweep.store import CellWriter, cell_key, read_done
from danceestim.features import windows_for
from danceestim.metrics import summarize


def grid_keys(cfg: SweepConfig, *, groups=None) -> list[tuple]:
    """Every cell of the grid (or of its ``groups`` (T, N) only), in grid order (L values above
    a group's N are skipped)."""
    groups = cfg.groups() if groups is None else [tuple(g) for g in groups]
    return [
        cell_key({"subject": n, "kappa": k, "n_last": l_, "n_mix": m, "n_states": ns, "n_segments": t,
                  "t_effective": te})
        for n, k, l_, m, (t, ns), te in itertools.product(cfg.sim.subjects, cfg.kappa, cfg.n_last, cfg.n_mix, groups,
                                                          cfg.t_effective)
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
            key = cell_key({"subject": subj, "kappa": k, "n_last": l_, "n_mix": m, "n_states": ns, "n_segments": t,
                             "t_effective": te})
            order.setdefault(key, len(order))
    return order


def grid_of(cfg: SweepConfig) -> dict:
    """The grid part of the config (``run.json``): what may change between reruns in one folder."""
    g = {k: list(getattr(cfg, k)) for k in GRID_KEYS}
    if cfg.n_states:
        g["hmm.n_segments"] = cfg.hmm.n_segments  # the fixed T of every group
    return g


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
    params, _ = hmm.baum_welch(p0, obs, n_iter=cfg.hmm.n_iter, cov_floor=cfg.hmm.cov_floor,
                               devices="local")  # as the estimator fits: split over every local device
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
        if cell_key(row) in todo:
            sel = table.subject == s
            row.update(summarize(dec[j, li, ki][sel], table.select(sel)))
            rows.append(row)
    return rows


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
                r["fingerprint"] = runs.row_fingerprint(cells_fp, cell_key(r))
            writer.write(rows)
            done |= {cell_key(r) for r in rows}
            computed += len(rows)
            trained.append([t, ns])
    return {"cells": len(all_keys), "cells_done": len(done & all_keys), "cells_reused": reused,
            "cells_computed": computed, "groups": len(groups), "groups_trained": trained}
