"""Hyperparameter sweeps: kappa x L x M x N (= T) x T_effective, per subject; and skill.

How the grid is computed (few compiled programs, one scoring pass per trained group):

* kappa and L need no retraining: one forward pass gives the final-state posterior over all N
  states, hence every L (reverse cumulative logsumexp), and the Evaluator is vectorised over
  kappa. Every (kappa, L) cell of a trained model set comes from one call.
* M is padded: a model with M < M_max components gets M_max - M extra components of weight
  exactly zero, which Baum-Welch keeps at zero (no responsibility ever reaches them), so it is
  the same model. All M values and all T_effective values of one T train together, all
  subjects too: ``[n_teff x n_M, S, 12]`` models in one ``baum_welch`` call.
* N = T changes the window shape, so each T is one group: ``len(n_segments)`` training
  programs and as many scoring programs in all. With ``n_states`` given, T stays at
  ``hmm.n_segments`` and each N is a group, initialised by ``init_left_to_right``.

Results are one tidy CSV (``cells.csv``), one row per (subject, kappa, L, M, N, T_effective),
appended group by group with flush + fsync as groups finish. On restart the finished cells
are read back and skipped; a group is only recomputed for its missing cells, which are then
the only rows written: no cell is lost or written twice. Simulated data are cached in the
output folder.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import sim
from danceestim import hmm
from danceestim.data import Dataset
from danceestim.estimator import StepEstimator, _gather_candidates, _score_tail, decide
from danceestim.features import windows_for
from danceestim.knowledge import PAPER_SEQUENCES
from danceestim.metrics import summarize
from experiments import figures
from experiments.configs import SweepConfig, to_dict

FIELDS = ["subject", "kappa", "n_last", "n_mix", "n_states", "n_segments", "t_effective", "success", "stop",
          "mistake", "transitions", "sequences", "successful_sequences", "rate_method1", "rate_method2"]
KEY_FIELDS = ("subject", "kappa", "n_last", "n_mix", "n_states", "n_segments", "t_effective")


def _cell_key(row) -> tuple:
    return (str(row["subject"]), float(row["kappa"]), int(row["n_last"]), int(row["n_mix"]), int(row["n_states"]),
            int(row["n_segments"]), round(float(row["t_effective"]), 6))


def groups_of(cfg: SweepConfig) -> list[tuple[int, int]]:
    """The trained groups as ``(T, N)`` pairs."""
    if cfg.n_states:
        return [(cfg.hmm.n_segments, int(n)) for n in cfg.n_states]
    return [(int(t), int(t)) for t in cfg.n_segments]


def read_done(path: pathlib.Path) -> set:
    """Keys of finished cells; a torn last line (interrupted write) is dropped from the file."""
    if not path.exists():
        return set()
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
        path.write_text(text)
    rows = list(csv.DictReader(text.splitlines()))
    return {_cell_key(r) for r in rows}


class CellWriter:
    def __init__(self, path: pathlib.Path):
        self.path = path
        new = not path.exists() or path.stat().st_size == 0
        self.fh = open(path, "a", newline="")
        self.w = csv.DictWriter(self.fh, fieldnames=FIELDS)
        if new:
            self.w.writeheader()
            self._sync()

    def write(self, rows):
        self.w.writerows(rows)
        self._sync()

    def _sync(self):
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self):
        self.fh.close()


def _cached_simulation(out: pathlib.Path, name: str, make) -> Dataset:
    path = out / f"{name}.npz"
    if path.exists():
        return Dataset.load(path)
    ds = make()
    ds.save(path)
    return ds


def pad_mixtures(params: hmm.HMMParams, m_max: int) -> hmm.HMMParams:
    """Add zero-weight components so every model has ``m_max`` (the same model)."""
    extra = m_max - params.n_mix
    if extra == 0:
        return params
    rep = lambda x, axis: jnp.concatenate([x] + [jnp.take(x, jnp.array([0]), axis=axis)] * extra, axis=axis)  # noqa: E731
    ax_w = params.log_weights.ndim - 1
    return params.replace(
        log_weights=jnp.concatenate([params.log_weights, jnp.full(params.log_weights.shape[:-1] + (extra,), -jnp.inf, params.log_weights.dtype)], axis=ax_w),
        means=rep(params.means, params.means.ndim - 2),
        chol=rep(params.chol, params.chol.ndim - 3),
    )


def train_group(cfg: SweepConfig, train: Dataset, n_segments: int, n_states: int | None = None):
    """Train every (T_effective, M) for one (T, N), all subjects, in one baum_welch call.

    Returns ``params`` with batch ``[n_teff, n_M, S, 12]`` and the subject ids.
    """
    table = train.transitions()
    subs = tuple(int(s) for s in np.unique(table.subject))
    per_teff = []
    for te in cfg.t_effective:
        est = StepEstimator(dataclasses.replace(cfg.hmm, n_segments=n_segments, n_states=None, t_effective=te))
        sets = [est.training_set(train, table.select(table.subject == s)) for s in subs]
        v = min(x.shape[1] for x in sets)
        per_teff.append(np.stack([x[:, :v] for x in sets]))  # [S, 12, V, T, D]
    v = min(x.shape[2] for x in per_teff)
    data = np.stack([x[:, :, :v] for x in per_teff])  # [n_teff, S, 12, V, T, D]
    m_max = max(cfg.n_mix)
    inits = []
    n_states = n_segments if n_states is None else n_states
    for m in cfg.n_mix:
        if n_states == n_segments:
            p = hmm.init_paper(data, m, cov_floor=cfg.hmm.cov_floor)
        else:
            p = hmm.init_left_to_right(data, None, n_states, m, jax.random.fold_in(jax.random.key(cfg.hmm.seed), m),
                                       cov_floor=cfg.hmm.cov_floor)
        inits.append(pad_mixtures(p, m_max))
    p0 = jax.tree.map(lambda *x: jnp.stack(x, axis=1), *inits)  # [n_teff, n_M, S, 12]
    obs = np.broadcast_to(data[:, None], (data.shape[0], len(cfg.n_mix)) + data.shape[1:])
    params, _ = hmm.baum_welch(p0, obs, n_iter=cfg.hmm.n_iter, cov_floor=cfg.hmm.cov_floor)
    return params, subs


def score_group(cfg: SweepConfig, test: Dataset, params, subs, n_segments: int, subject_names, todo: set,
                n_states: int | None = None):
    """All (kappa, L) cells of one trained group from one scoring pass per T_effective."""
    n_states = n_segments if n_states is None else n_states
    table = test.transitions()
    kappas = np.asarray(cfg.kappa, np.float64)
    log_k = jnp.asarray(np.log(kappas), jnp.float32)
    ls = [l for l in cfg.n_last if l <= n_states]
    rows = []
    for i, te in enumerate(cfg.t_effective):
        w = windows_for(test, table, t_effective=te, n_segments=n_segments)
        tail = _score_tail(params[i], jnp.asarray(w))  # [B, n_M, S, 12, N]
        pos = np.searchsorted(np.asarray(subs), table.subject)
        tail = tail[jnp.arange(len(w)), :, jnp.asarray(pos)]  # [B, n_M, 12, N]
        for j, m in enumerate(cfg.n_mix):
            for l_ in ls:
                lp = _gather_candidates(tail[:, j, :, l_ - 1], jnp.asarray(table.prev))
                dec = np.asarray(jax.vmap(lambda k: decide(lp, jnp.asarray(table.prev), k))(log_k))  # [n_kappa, B]
                for ki, kap in enumerate(kappas):
                    for s in subs:
                        name = subject_names[s]
                        row = {"subject": name, "kappa": float(kap), "n_last": l_, "n_mix": m, "n_states": n_states,
                               "n_segments": n_segments, "t_effective": float(te)}
                        if _cell_key(row) not in todo:
                            continue
                        sel = table.subject == s
                        row.update(summarize(dec[ki][sel], table.select(sel)))
                        rows.append(row)
    return rows


def run_sweep(cfg: SweepConfig, out, *, progress: bool = True) -> dict:
    out = figures.ensure_dir(out)
    (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    t_start = time.perf_counter()
    key = jax.random.key(cfg.seed)
    k_train, k_test, k_pop = jax.random.split(key, 3)
    s = cfg.sim
    train = _cached_simulation(out, "train", lambda: sim.simulate(list(s.subjects), PAPER_SEQUENCES, s.train_trials, key=k_train, decimate=s.decimate, progress=progress))
    test = _cached_simulation(out, "test", lambda: sim.simulate(list(s.subjects), PAPER_SEQUENCES, s.test_trials, key=k_test, decimate=s.decimate, progress=progress))
    t_sim = time.perf_counter() - t_start
    cells_path = out / "cells.csv"
    done = read_done(cells_path)
    all_keys = {
        _cell_key({"subject": n, "kappa": k, "n_last": l_, "n_mix": m, "n_states": ns, "n_segments": t, "t_effective": te})
        for n, k, l_, m, (t, ns), te in itertools.product(train.subject_names, cfg.kappa, cfg.n_last, cfg.n_mix, groups_of(cfg), cfg.t_effective)
        if l_ <= ns
    }
    writer = CellWriter(cells_path)
    groups = groups_of(cfg)
    n_compiled = 0
    bar = tqdm(groups, desc="sweep groups (T, N)", disable=not progress)
    for t, ns in bar:
        todo = {k for k in all_keys - done if k[4] == ns and k[5] == t}
        if not todo:
            continue
        params, subs = train_group(cfg, train, t, ns)
        rows = score_group(cfg, test, params, subs, t, train.subject_names, todo, ns)
        writer.write(rows)
        done |= {_cell_key(r) for r in rows}
        n_compiled += len(cfg.n_mix) + 2  # init_paper per M, one baum_welch, one scoring pass
    writer.close()
    summary = {"cells": len(all_keys), "cells_done": len(done & all_keys), "groups": len(groups),
               "compiled_programs_this_run": n_compiled, "simulate_s": t_sim,
               "grid_total_s": time.perf_counter() - t_start}  # simulation + every grid cell
    if cfg.population > 0:
        summary["population"] = run_population(cfg, out, k_pop, progress)
    nn_tradeoff(cfg, train, test, out)
    make_sweep_figures(cfg, out)
    summary["total_s"] = time.perf_counter() - t_start
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def run_population(cfg: SweepConfig, out: pathlib.Path, key, progress: bool) -> dict:
    """Success rate against skill for a sampled population, at the config's hyperparameters."""
    k_sub, k_train, k_test = jax.random.split(key, 3)
    skills = np.linspace(0.0, 1.0, cfg.population)
    pop = sim.sample_subjects(k_sub, cfg.population, skill=skills)
    n = cfg.population_trials
    train = sim.simulate(pop, PAPER_SEQUENCES, n, key=k_train, decimate=cfg.sim.decimate, progress=progress)
    test = sim.simulate(pop, PAPER_SEQUENCES, n, key=k_test, decimate=cfg.sim.decimate, progress=progress)
    est = StepEstimator(cfg.hmm).fit(train, by_subject=True)
    table = test.transitions()
    dec = est.predict(test, table)
    rows = []
    for i, subj in enumerate(pop):
        sel = table.subject == i
        r = summarize(dec[sel], table.select(sel))
        rows.append({"subject": subj.name, "skill": float(skills[i]), **r})
    with open(out / "population.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    figures.skill_curve(out / "skill.png", skills, {"hmm": np.array([r["rate_method1"] for r in rows])})
    return {"subjects": len(rows), "mean_rate_method1": float(np.mean([r["rate_method1"] for r in rows]))}


def nn_tradeoff(cfg: SweepConfig, train: Dataset, test: Dataset, out: pathlib.Path) -> None:
    """The NN baseline's STOP/mistake trade-off over the same kappa values (``nn_tradeoff.csv``)."""
    path = out / "nn_tradeoff.csv"
    if path.exists():
        return
    from danceestim.baselines import NeuralNetwork

    table = test.transitions()
    rows = []
    for s, name in enumerate(train.subject_names):
        nn = NeuralNetwork(seed=s).fit(train.select(train.subject == s))
        sel = table.subject == s
        sub = table.select(sel)
        for k in cfg.kappa:
            rows.append({"subject": name, "method": "nn", "kappa": float(k), **summarize(nn.predict(test, sub, kappa=k), sub)})
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def load_cells(path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def make_sweep_figures(cfg: SweepConfig, out: pathlib.Path) -> None:
    rows = load_cells(out / "cells.csv")
    if not rows:
        return
    num = lambda r, k: float(r[k])  # noqa: E731
    subjects = sorted({r["subject"] for r in rows})
    groups = groups_of(cfg)
    ref = (cfg.hmm.n_segments, cfg.hmm.states)
    t_ref, n_ref = ref if ref in groups else groups[-1]
    te_ref = cfg.hmm.t_effective if cfg.hmm.t_effective in cfg.t_effective else cfg.t_effective[0]
    m_ref = cfg.hmm.n_mix if cfg.hmm.n_mix in cfg.n_mix else cfg.n_mix[0]
    l_ref = cfg.hmm.n_last if cfg.hmm.n_last in cfg.n_last else cfg.n_last[0]
    k_ref = cfg.hmm.kappa if cfg.hmm.kappa in cfg.kappa else cfg.kappa[0]
    n_axis = [ns for _, ns in groups]

    def at(r, t=None, n=None, m=None, te=None, l_=None, k=None):
        return ((t is None or int(r["n_segments"]) == t) and (n is None or int(r["n_states"]) == n)
                and (m is None or int(r["n_mix"]) == m) and (te is None or abs(num(r, "t_effective") - te) < 1e-9)
                and (l_ is None or int(r["n_last"]) == l_) and (k is None or abs(num(r, "kappa") - k) < 1e-9))

    for subj in subjects:
        sr = [r for r in rows if r["subject"] == subj]
        # kappa x L at the reference M, (T, N), T_effective
        mat = np.full((len(cfg.n_last), len(cfg.kappa)), np.nan)
        for r in sr:
            if at(r, t=t_ref, n=n_ref, m=m_ref, te=te_ref):
                mat[cfg.n_last.index(int(r["n_last"])), list(cfg.kappa).index(num(r, "kappa"))] = num(r, "rate_method1")
        figures.heatmap(out / f"heat_kappa_L_{subj}.png", mat, [f"{k:g}" for k in cfg.kappa], [str(l) for l in cfg.n_last],
                        "kappa", "L", f"subject {subj}: M={m_ref}, T={t_ref}, N={n_ref}, T_eff={te_ref}s")
        mat = np.full((len(n_axis), len(cfg.n_mix)), np.nan)
        for r in sr:
            if at(r, l_=l_ref, k=k_ref, te=te_ref) and int(r["n_states"]) in n_axis:
                mat[n_axis.index(int(r["n_states"])), cfg.n_mix.index(int(r["n_mix"]))] = num(r, "rate_method1")
        figures.heatmap(out / f"heat_M_N_{subj}.png", mat, [str(m) for m in cfg.n_mix], [str(n) for n in n_axis],
                        "M", "N" + (" = T" if not cfg.n_states else f" (T={cfg.hmm.n_segments})"),
                        f"subject {subj}: kappa={k_ref:g}, L={l_ref}, T_eff={te_ref}s")
    curves = {}
    for subj in subjects:
        sr = [r for r in rows if r["subject"] == subj and at(r, t=t_ref, n=n_ref, m=m_ref, te=te_ref, l_=l_ref)]
        sr.sort(key=lambda r: num(r, "kappa"))
        n = np.array([num(r, "transitions") for r in sr])
        curves[f"{subj} (hmm)"] = (100 * np.array([num(r, "stop") for r in sr]) / n, 100 * np.array([num(r, "mistake") for r in sr]) / n)
    if (out / "nn_tradeoff.csv").exists():
        nn_rows = load_cells(out / "nn_tradeoff.csv")
        for subj in subjects:
            sr = sorted([r for r in nn_rows if r["subject"] == subj], key=lambda r: num(r, "kappa"))
            n = np.array([num(r, "transitions") for r in sr])
            curves[f"{subj} (nn)"] = (100 * np.array([num(r, "stop") for r in sr]) / n, 100 * np.array([num(r, "mistake") for r in sr]) / n)
    figures.tradeoff(out / "tradeoff_stop_mistake.png", curves, "STOP vs mistakes as kappa grows (per subject and method)")
