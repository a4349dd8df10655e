"""kappa x L in closed loop: the estimator drives the simulated robot (``closed_loop.csv``, ``closed_loop.png``).

Imports numpy, tqdm, the simulator, the ``danceestim`` library, :mod:`experiments.figures`,
:mod:`experiments.configs`, :mod:`experiments.runs` and :mod:`experiments.sweep.store` only.
"""

from __future__ import annotations

import itertools
import pathlib
import time

import numpy as np
from tqdm.auto import tqdm

from danceestim import files, sim
from danceestim.data import Dataset
from danceestim.estimator import StepEstimator
from danceestim.experiments import figures, runs
from danceestim.experiments.configs import SweepConfig
from danceestim.experiments.sweep.store import CLOSED_FIELDS, closed_key, read_rows, rows_verify, sealed
from danceestim.knowledge import PAPER_SEQUENCES
from danceestim.metrics import summarize, summarize_closed_loop


def run_closed_loop(cfg: SweepConfig, train: Dataset, test: Dataset, out: pathlib.Path, *, key,
                    art: runs.Artefact, progress: bool) -> dict:
    """kappa x L in closed loop (``closed_loop.csv``, ``closed_loop.png``): the HMM estimator
    at ``cfg.hmm`` (per subject) drives the simulated robot through the test dances (the same
    key as the open-loop test, the paper's halt protocol) once per (kappa, L); kappa and L are
    data of the online core, so every cell runs the one compiled closed-loop program. Each row
    sits beside the offline decisions of the same cell on the open-loop test dances. Rows are
    written after every cell (resumable, fingerprinted)."""
    path = out / "closed_loop.csv"
    rows = {}
    if path.exists() and rows_verify(path, CLOSED_FIELDS, art.fingerprint, closed_key):
        rows = {closed_key(r): r for r in read_rows(path)[1]}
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
            r["fingerprint"] = runs.row_fingerprint(art.fingerprint, closed_key(r))
            rows[closed_key(r)] = r
        files.write_csv(path, sealed(_in_order(rows, order), CLOSED_FIELDS), CLOSED_FIELDS)
    _closed_figure(cfg, out, _in_order(rows, order))
    return {"cells": len(cells), "computed": len(todo), "seconds": time.perf_counter() - t0}


def _in_order(rows: dict, order: dict) -> list[dict]:
    """The rows of the current grid (keys in ``order``), in grid order."""
    return sorted((r for k, r in rows.items() if k in order), key=lambda r: order[closed_key(r)])


def _closed_figure(cfg: SweepConfig, out: pathlib.Path, rows: list[dict]) -> None:
    """``closed_loop.png``: per subject, STOP, mistakes and completed dances against kappa at
    the estimator's L, closed loop (solid) against offline (dashed)."""
    l_ref = cfg.hmm.n_last if cfg.hmm.n_last in cfg.n_last else int(cfg.n_last[0])
    curves = {}
    for subj in cfg.sim.subjects:
        sr = sorted((r for r in rows if r["subject"] == subj and int(r["n_last"]) == l_ref),
                    key=lambda r: float(r["kappa"]))
        if sr:
            curves[subj] = {k: np.array([float(r[k]) for r in sr]) for k in CLOSED_FIELDS[4:17]} | {
                "kappa": np.array([float(r["kappa"]) for r in sr])}
    if curves:
        figures.closed_loop_curves(out / "closed_loop.png", curves, l_ref)
