"""The NN baseline's STOP/mistake trade-off over the sweep's kappa values (``nn_tradeoff.csv``).

Imports the ``danceestim`` library, :mod:`experiments.paper` (the paper's NN),
:mod:`experiments.configs`, :mod:`experiments.runs` and, of :mod:`experiments.sweep`,
``store`` and ``folder`` only.
"""

from __future__ import annotations

import pathlib

from danceestim import files
from danceestim.data import Dataset
from danceestim.experiments import runs
from danceestim.experiments.configs import SweepConfig
from danceestim.experiments.paper import fit_subject_nn
from danceestim.experiments.sweep.folder import artefacts
from danceestim.experiments.sweep.store import NN_FIELDS, nn_key, read_rows, rows_verify, sealed
from danceestim.metrics import summarize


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
    if path.exists() and rows_verify(path, NN_FIELDS, art.fingerprint, nn_key):
        old = {nn_key(r): r for r in read_rows(path)[1]}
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
            r["fingerprint"] = runs.row_fingerprint(art.fingerprint, nn_key(r))
            rows.append(r)
        by_subject[name] = rows
        _write_nn(path, by_subject)
        changed = False
    if changed or not path.exists():
        _write_nn(path, by_subject)


def _write_nn(path: pathlib.Path, by_subject: dict) -> None:
    files.write_csv(path, sealed([r for rs in by_subject.values() for r in rs if r is not None], NN_FIELDS), NN_FIELDS)
