"""The paper's experiment (Section V) on the simulator's default subjects.

For each subject: simulate training dances (each paper sequence ``train_trials`` times, so
every transition has V = ``train_trials`` training windows), train every method on them, then
simulate the test, 15 trials of sequence 1 and 15 of sequence 2 (the robot does not know the
sequence: every transition is estimated from its previous step and the force data alone), and
estimate every transition with every method. Training and test dances use different keys.

Outputs under ``out``: ``table1.{csv,md}``, ``table2.{csv,md}``, ``results.json``,
``fig11_<subject>.png``, ``fig12_13_fy.png``, plus ``config.json`` (the resolved config),
``train.npz`` / ``test.npz`` (the simulated dances, cached: a rerun or a resumed run of the same
config skips the simulation) and ``run.json`` (what determines each output, see
:mod:`experiments.runs`). A folder holding a paper run with other settings is refused before
anything runs (``--fresh`` starts over); ``run.lock`` keeps a second run out while one runs.

``results.json`` layout (version 1, stable)::

    {"version": 1, "config": {...}, "seeds": {"seed", "train_key", "test_key"},
     "results": {subject: {method: {"success", "stop", "mistake", "transitions", "sequences",
                                    "successful_sequences", "rate_method1", "rate_method2"}}},
     "confusion": {subject: {method: [[5 x 6 counts: true step x decided step, last = STOP]]}},
     "nn_selected": {subject: {"width", "learning_rate", "val_loss"}},
     "timings_s": {stage: seconds}, "figures": [file names],
     "fingerprint": of the config that made it (also in run.json)}
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import numpy as np
from tqdm.auto import tqdm

import sim
from danceestim import files
from danceestim.baselines import NeuralNetwork, ThresholdRules
from danceestim.estimator import StepEstimator
from danceestim.knowledge import PAPER_SEQUENCES
from danceestim.metrics import confusion, format_table, summarize
from experiments import figures, runs
from experiments.configs import PaperConfig, to_dict

RESULTS_VERSION = 1
METHOD_ORDER = ("hmm", "hmm_mmi", "nn", "rules")
KIND = "paper"
RESULT_FILES = ("table1.csv", "table1.md", "table2.csv", "table2.md", "results.json", "fig11_*.png", "fig12_13_fy.png")
OUTPUTS = ("train.npz", "test.npz", "config.json") + RESULT_FILES
"""Every file a paper run writes (``--fresh`` deletes these and nothing else)."""


def artefacts(cfg: PaperConfig) -> dict[str, runs.Artefact]:
    """What determines each output: the dances their seed and ``sim`` settings (``chunk_size``
    too: batching changes the float32 rounding), the results all of the config."""
    flat = runs.flatten(to_dict(cfg))
    pick = lambda *keys: {k: flat[k] for k in keys}  # noqa: E731
    dances = ("seed", "sim.subjects", "sim.decimate", "sim.chunk_size")
    arts = [
        runs.Artefact("train.npz", ("train.npz",), pick(*dances, "sim.train_trials")),
        runs.Artefact("test.npz", ("test.npz",), pick(*dances, "sim.test_trials")),
        runs.Artefact("results", RESULT_FILES, flat),
    ]
    for a in arts:
        a.kind = KIND
    return {a.name: a for a in arts}


def _results_fingerprint(paths, art) -> bool:
    res = [p for p in paths if p.name == "results.json"]
    if not res:
        return True  # tables or figures of an interrupted write stage: run.json decides
    try:
        return json.loads(res[0].read_text()).get("fingerprint") == art.fingerprint
    except (OSError, ValueError, AttributeError):
        return False


def _verifiers():
    return {
        "train.npz": lambda paths, a: runs.dataset_fingerprint(paths[0]) == a.fingerprint,
        "test.npz": lambda paths, a: runs.dataset_fingerprint(paths[0]) == a.fingerprint,
        "results": _results_fingerprint,
    }


def simulate_split(cfg: PaperConfig, progress: bool, out: pathlib.Path | None = None, arts: dict | None = None):
    """Training and test dances (cached in ``out`` with their fingerprints when given)."""
    key = jax.random.key(cfg.seed)
    k_train, k_test = jax.random.split(key)
    s = cfg.sim
    kw = dict(decimate=s.decimate, chunk_size=s.chunk_size, progress=progress)
    make_train = lambda: sim.simulate(list(s.subjects), PAPER_SEQUENCES, s.train_trials, key=k_train, **kw)  # noqa: E731
    make_test = lambda: sim.simulate(list(s.subjects), PAPER_SEQUENCES, s.test_trials, key=k_test, **kw)  # noqa: E731
    if out is None:
        train, test = make_train(), make_test()
    else:
        arts = artefacts(cfg) if arts is None else arts
        train = runs.cached_dataset(out, arts["train.npz"], make_train)
        test = runs.cached_dataset(out, arts["test.npz"], make_test)
    seeds = {"seed": cfg.seed, "train_key": train.meta["key"], "test_key": test.meta["key"]}
    return train, test, seeds


def _prepare(cfg: PaperConfig, folder: pathlib.Path, display: str, fresh: bool) -> dict:
    runs.clean_temp_files(folder, OUTPUTS + (runs.RECORD_NAME,))
    if fresh:
        runs.check_kind(folder, KIND, display=display)
        runs.remove_outputs(folder, OUTPUTS)
    arts = artefacts(cfg)
    runs.check_folder(folder, KIND, arts.values(), display=display, verify=_verifiers())
    runs.write_record(folder, KIND, arts.values())
    files.write_json(folder / "config.json", to_dict(cfg))
    return arts


def saved_note(cfg: PaperConfig, out) -> str:
    """What an interrupted paper run left in ``out`` (for the one-line interrupt message)."""
    folder = pathlib.Path(out)
    sims = [n for n in ("train.npz", "test.npz") if (folder / n).exists()]
    if sims:
        return f"simulated dances ({', '.join(sims)}) saved in {out}; training and estimation run again"
    return f"nothing saved yet in {out}"


def run_paper(cfg: PaperConfig, out, *, progress: bool = True, fresh: bool = False) -> dict:
    """Run the paper's experiment into ``out`` (see the module docstring).

    Raises:
        ValueError: a bad config (before anything runs), or :class:`experiments.runs.RunError`:
            ``out`` cannot be written, is in use by another run, or holds another run's results.
    """
    cfg.validate()
    folder = runs.check_writable(out)
    with runs.RunLock(folder, display=str(out)):
        arts = _prepare(cfg, folder, str(out), fresh)
        return _run(cfg, folder, arts, progress)


def _run(cfg: PaperConfig, out: pathlib.Path, arts: dict, progress: bool) -> dict:
    timings = {}
    stages = tqdm(total=4, desc="paper experiment", unit="stage", disable=not progress)

    t0 = time.perf_counter()
    stages.set_postfix_str("simulate")
    train, test, seeds = simulate_split(cfg, progress, out, arts)
    timings["simulate"] = time.perf_counter() - t0
    stages.update()

    t0 = time.perf_counter()
    stages.set_postfix_str("train")
    methods_by_subject: dict[int, dict] = {}
    hmm = StepEstimator(cfg.hmm).fit(train, by_subject=True)  # all subjects x 12 models: one call
    mmi = None
    if cfg.discriminative:
        mmi = StepEstimator(dataclasses.replace(cfg.hmm, discriminative_steps=cfg.discriminative_steps)).fit(train, by_subject=True)
    nn_selected = {}
    subj_names = train.subject_names
    for s, name in enumerate(tqdm(subj_names, desc="baselines", disable=not progress, leave=False)):
        tr = train.select(train.subject == s)
        nn = NeuralNetwork(dataclasses.replace(cfg.nn, seed=cfg.nn.seed + s)).fit(tr)
        rules = ThresholdRules(t_instant=cfg.rules.t_instant, coverage=cfg.rules.coverage).fit(tr)
        methods_by_subject[s] = {"nn": nn, "rules": rules}
        nn_selected[name] = {"width": nn.width, "learning_rate": nn.learning_rate, "val_loss": nn.val_loss}
    timings["train"] = time.perf_counter() - t0
    stages.update()

    t0 = time.perf_counter()
    stages.set_postfix_str("estimate")
    table = test.transitions()
    decisions_all = {"hmm": hmm.predict(test, table)}
    if mmi is not None:
        decisions_all["hmm_mmi"] = mmi.predict(test, table)
    results, conf, per_subject_decisions = {}, {}, {}
    for s, name in enumerate(subj_names):
        sel = table.subject == s
        sub_table = table.select(sel)
        dec = {m: d[sel] for m, d in decisions_all.items()}  # the HMMs scored all subjects at once
        dec["nn"] = methods_by_subject[s]["nn"].predict(test, sub_table)
        dec["rules"] = methods_by_subject[s]["rules"].predict(test, sub_table)
        dec = {m: dec[m] for m in METHOD_ORDER if m in dec}
        results[name] = {m: summarize(d, sub_table) for m, d in dec.items()}
        conf[name] = {m: confusion(d, sub_table.next).tolist() for m, d in dec.items()}
        per_subject_decisions[name] = (sub_table, dec)
    timings["estimate"] = time.perf_counter() - t0
    stages.update()

    t0 = time.perf_counter()
    stages.set_postfix_str("write")
    rows1, rows2 = [], []
    for name, by_m in results.items():
        for m, r in by_m.items():
            rows1.append({"subject": name, "method": m, "success": r["success"], "stop": r["stop"],
                          "mistake": r["mistake"], "transitions": r["transitions"]})
            rows2.append({"subject": name, "method": m, "rate_method1": r["rate_method1"],
                          "rate_method2": r["rate_method2"], "sequences": r["sequences"],
                          "successful_sequences": r["successful_sequences"]})
    for fname, rows in (("table1", rows1), ("table2", rows2)):
        files.write_csv(out / f"{fname}.csv", rows)
    md1 = format_table(rows1, list(rows1[0]))
    md2 = format_table(rows2, list(rows2[0]))
    files.write_text(out / "table1.md", "# Table I: estimates per subject and method\n\n" + md1 + "\n")
    files.write_text(out / "table2.md", "# Table II: success rates [%] (method 1: transitions, method 2: sequences)\n\n" + md2 + "\n")
    figs = []
    seq_of = np.asarray(test.meta["sequence"])
    for name, (sub_table, dec) in per_subject_decisions.items():
        f = f"fig11_{name}.png"
        figures.outcome_grid(out / f, name, sub_table, dec, seq_of)
        figs.append(f)
    overlay = {n: test.select(test.subject == i) for i, n in enumerate(subj_names) if n in ("A", "C")}
    if overlay:
        figures.fy_overlay(out / "fig12_13_fy.png", overlay)
        figs.append("fig12_13_fy.png")
    timings["write"] = time.perf_counter() - t0
    stages.update()
    stages.close()
    res = {"version": RESULTS_VERSION, "config": to_dict(cfg), "seeds": seeds, "results": results,
           "confusion": conf, "nn_selected": nn_selected, "timings_s": timings, "figures": figs,
           "fingerprint": arts["results"].fingerprint}
    files.write_json(out / "results.json", res)
    return res


def print_summary(res: dict) -> None:
    print("\nTable I (success / STOP / mistake):")
    rows = [{"subject": s, "method": m, "success": r["success"], "stop": r["stop"], "mistake": r["mistake"]}
            for s, by in res["results"].items() for m, r in by.items()]
    print(format_table(rows, ["subject", "method", "success", "stop", "mistake"]))
    print("\nTable II (success rate [%]):")
    rows = [{"subject": s, "method": m, "method 1": r["rate_method1"], "method 2": r["rate_method2"]}
            for s, by in res["results"].items() for m, r in by.items()]
    print(format_table(rows, ["subject", "method", "method 1", "method 2"]))
    print("\ntimings [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in res["timings_s"].items()))
