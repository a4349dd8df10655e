"""The sweep's population: success rate against skill for sampled subjects (``population.csv``, ``skill.png``).

Imports JAX, numpy, the simulator, the ``danceestim`` library, :mod:`experiments.figures`,
:mod:`experiments.configs`, :mod:`experiments.runs` and, of :mod:`experiments.sweep`,
``store`` and ``folder`` only.
"""

from __future__ import annotations

import pathlib
import time

import jax
import numpy as np

from danceestim import files, sim
from danceestim.estimator import StepEstimator
from danceestim.experiments import figures, runs
from danceestim.experiments.configs import SweepConfig
from danceestim.experiments.sweep.folder import artefacts
from danceestim.experiments.sweep.store import POPULATION_FIELDS, pop_key, read_rows, rows_verify, sealed
from danceestim.knowledge import PAPER_SEQUENCES
from danceestim.metrics import summarize


def run_population(cfg: SweepConfig, out: pathlib.Path, *, key, progress: bool,
                   art: runs.Artefact | None = None) -> dict:
    """Success rate against skill for a sampled population, at the config's hyperparameters
    (``population.csv``, reused when it carries this run's fingerprint). Returns the population
    part of ``summary.json``, with each phase's time and compiles when it was computed here."""
    art = artefacts(cfg)["population.csv"] if art is None else art
    path = out / "population.csv"
    rows = read_rows(path)[1] if path.exists() else []
    phases = None
    if len(rows) != cfg.population or not rows_verify(path, POPULATION_FIELDS, art.fingerprint, pop_key):
        clock = _Phases()
        k_sub, k_train, k_test = jax.random.split(key, 3)
        skills = np.linspace(0.0, 1.0, cfg.population)
        pop = sim.sample_subjects(k_sub, cfg.population, skill=skills)
        clock.done("sample")
        n = cfg.population_trials
        kw = {"decimate": cfg.sim.decimate, "chunk_size": cfg.sim.chunk_size, "progress": progress}
        train = sim.simulate(pop, PAPER_SEQUENCES, n, key=k_train, **kw)
        clock.done("simulate_train")
        test = sim.simulate(pop, PAPER_SEQUENCES, n, key=k_test, **kw)
        clock.done("simulate_test")
        est = StepEstimator(cfg.hmm).fit(train, by_subject=True)
        clock.done("fit")
        table = test.transitions()
        dec = est.predict(test, table)
        clock.done("predict")
        rows = []
        for i, subj in enumerate(pop):
            sel = table.subject == i
            r = {"subject": subj.name, "skill": float(skills[i]), **summarize(dec[sel], table.select(sel))}
            r["fingerprint"] = runs.row_fingerprint(art.fingerprint, pop_key(r))
            rows.append(r)
        rows = sealed(rows, POPULATION_FIELDS)
        files.write_csv(path, rows, POPULATION_FIELDS)
        clock.done("summarize")
        phases = clock.phases
    summary = skill_figure(out, rows)
    return summary if phases is None else summary | {"phases": phases}


class _Phases:
    """Wall time and XLA compiles of each phase of a population run, in order (``summary.json``'s
    ``population.phases``: ``{phase: {"s", "compiled", "compile_s"}}``; the simulator's and the
    estimator's results are host arrays, so each phase has finished when it returns)."""

    def __init__(self):
        self.phases: dict[str, dict] = {}
        self._start()

    def _start(self) -> None:
        self._t, self._count = time.perf_counter(), runs.CompileCount()  # a count from here

    def done(self, name: str) -> None:
        c = self._count.so_far()
        self.phases[name] = {"s": round(time.perf_counter() - self._t, 3), "compiled": c["compiled"],
                             "compile_s": c["compile_s"]}
        self._start()


def skill_figure(out: pathlib.Path, rows: list[dict]) -> dict:
    """``skill.png`` from the population's rows; returns the population part of ``summary.json``."""
    skills = np.array([float(r["skill"]) for r in rows])
    rates = np.array([float(r["rate_method1"]) for r in rows])
    figures.skill_curve(out / "skill.png", skills, {"hmm": rates})
    return {"subjects": len(rows), "mean_rate_method1": float(np.mean(rates))}
