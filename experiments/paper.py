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
     "lead_forces": {subject: {"CCR->CCL" | "CCR->RT": {"fy_range": [p5, p95] (N, instantaneous Fy at
         the boundary over the test trials), "fy_median", "n", "mean_curve", "t"}}} (Sec. V-C),
     "nn_selected": {subject: {"width", "learning_rate", "val_loss"}},
     "timings_s": {stage: seconds}, "figures": [file names],
     "compiles": {"compiled", "loaded_from_cache", "compile_s"}: XLA programs of this run,
     "fingerprint": of the config that made it (also in run.json),
     "closed_loop" (with --closed-loop): {"halt" | "recover": {subject: {method: {"success",
         "stop", "mistake", "not_reached", "transitions", "sequences", "completed_sequences",
         "rate_method1" (reached transitions), "rate_method1_all" (never-reached ones failed),
         "rate_method2", "peak_force_{success,mistake,stop}_n", "sim_completed", "sim_detected",
         "sim_false_alarms", "sim_peak_force_{correct,error}" (the simulator's closed_loop_summary:
         completion as the robot sees it, detections, median peak forces)}}}}}

Methods: ``hmm`` (the paper's estimator), ``hmm_mmi`` (the same models fine-tuned
discriminatively, ``hmm_mmi_steps``; 0 leaves it out), ``nn`` and ``rules`` (the baselines).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import NamedTuple

import jax
import numpy as np
from tqdm.auto import tqdm

from danceestim import files
from danceestim.baselines import NeuralNetwork, NNConfig, ThresholdRules
from danceestim.data import Dataset, Transitions
from danceestim.estimator import StepEstimator
from danceestim.experiments import figures, runs
from danceestim.experiments.configs import PaperConfig, to_dict
from danceestim.metrics import confusion, format_table, lead_forces, summarize

RESULTS_VERSION = 1
METHOD_ORDER = ("hmm", "hmm_mmi", "nn", "rules")
KIND = "paper"
TABLE1 = ("success", "stop", "mistake", "transitions")
TABLE2 = ("rate_method1", "rate_method2", "sequences", "successful_sequences")
TABLE1_TITLE = "Table I: estimates per subject and method"
TABLE2_TITLE = "Table II: success rates [%] (method 1: transitions, method 2: sequences)"
RESULT_CSVS = ("table1.csv", "table2.csv", "closed_loop_*.csv")  # each with a Parquet copy (runs.write_parquet_copies)
RESULT_FILES = ("table1.csv", "table1.md", "table2.csv", "table2.md", "results.json", "fig11_*.png", "fig12_13_fy.png",
                "closed_loop_*.csv", "closed_loop_*.md") + runs.parquet_names(RESULT_CSVS)
OUTPUTS = ("train.npz", "test.npz", "config.json") + RESULT_FILES
"""Every file a paper run writes (``--fresh`` deletes these and nothing else)."""


def artefacts(cfg: PaperConfig) -> dict[str, runs.Artefact]:
    """What determines each output: the dances their seed and ``sim`` settings
    (:func:`experiments.runs.dance_artefacts`), the results all of the config."""
    flat = runs.flatten(to_dict(cfg))
    arts = runs.dance_artefacts(flat) + [runs.Artefact("results", RESULT_FILES, flat)]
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
    return {"train.npz": runs.carries_fingerprint, "test.npz": runs.carries_fingerprint,
            "results": _results_fingerprint}


def split_keys(key) -> tuple:
    """The training and test keys of a paper run from its seed's key (the test dances are
    other dances than the training ones); ``experiments.calibrate`` splits its keys so too."""
    k_train, k_test = jax.random.split(key)
    return k_train, k_test


def simulate_split(cfg: PaperConfig, out: pathlib.Path, arts: dict, *, progress: bool):
    """Training and test dances (other keys), cached in ``out`` with their fingerprints."""
    k_train, k_test = split_keys(jax.random.key(cfg.seed))
    train = runs.cached_dances(out, arts["train.npz"], cfg.sim, cfg.sim.train_trials, key=k_train, progress=progress)
    test = runs.cached_dances(out, arts["test.npz"], cfg.sim, cfg.sim.test_trials, key=k_test, progress=progress)
    seeds = {"seed": cfg.seed, "train_key": train.meta["key"], "test_key": test.meta["key"]}
    return train, test, seeds


def fit_subject_nn(config: NNConfig, train: Dataset, subject: int) -> NeuralNetwork:
    """The NN baseline of one subject (seed ``config.seed + subject``), as the paper's table and
    the sweep's STOP/mistake trade-off both use it."""
    return NeuralNetwork(dataclasses.replace(config, seed=config.seed + subject)).fit(
        train.select(train.subject == subject))


def _prepare(cfg: PaperConfig, folder: pathlib.Path, display: str, fresh: bool) -> dict:
    arts = artefacts(cfg)
    runs.claim_folder(folder, KIND, OUTPUTS, arts.values(), display=display, fresh=fresh, verify=_verifiers())
    runs.drop_parquet_copies(folder, RESULT_CSVS)
    runs.record_run(folder, KIND, arts.values(), to_dict(cfg))
    return arts


def saved_note(cfg: PaperConfig, out) -> str:
    """What an interrupted paper run left in ``out`` (for the one-line interrupt message)."""
    folder = pathlib.Path(out)
    sims = [n for n in ("train.npz", "test.npz") if (folder / n).exists()]
    if sims:
        return f"simulated dances ({', '.join(sims)}) saved in {out}; training and estimation run again"
    return f"nothing saved yet in {out}"


def run_paper(cfg: PaperConfig, out, *, progress: bool = True, fresh: bool = False) -> dict:
    """Run the paper's experiment into ``out`` (see the module docstring); returns the contents
    of ``results.json``. Errors before any work: see :func:`experiments.runs.run_in_folder`."""
    return runs.run_in_folder(cfg, out, _prepare, _run, progress=progress, fresh=fresh)


def _run(cfg: PaperConfig, out: pathlib.Path, arts: dict, progress: bool) -> dict:
    compiles = runs.CompileCount()
    stages = runs.Stages("paper experiment", 5 if cfg.closed_loop else 4, progress=progress)  # closed loop: a 5th
    with stages.stage("simulate"):
        train, test, seeds = simulate_split(cfg, out, arts, progress=progress)
    with stages.stage("train"):
        methods = train_methods(cfg, train, progress=progress)
    with stages.stage("estimate"):
        decisions = estimate_all(methods, test)
        results = {name: {m: summarize(d, table) for m, d in dec.items()} for name, (table, dec) in decisions.items()}
        conf = {name: {m: confusion(d, table.next).tolist() for m, d in dec.items()}
                for name, (table, dec) in decisions.items()}
    closed = None
    if cfg.closed_loop:
        with stages.stage("closed loop"):
            closed = closed_loop(cfg, methods, test, progress=progress)
    with stages.stage("write"):
        write_tables(out, results)
        figs = write_figures(out, test, decisions, cfg.hmm)
        if closed is not None:
            write_closed_loop_tables(out, closed, results)
        parquet = runs.write_parquet_copies(out, RESULT_CSVS)
    stages.close()
    nn_selected = {name: {"width": nn.width, "learning_rate": nn.learning_rate, "val_loss": nn.val_loss}
                   for name, nn in zip(train.subject_names, methods.nn)}
    res = {"version": RESULTS_VERSION, "config": to_dict(cfg), "seeds": seeds, "results": results,
           "confusion": conf, "lead_forces": lead_forces(test), "nn_selected": nn_selected,
           "timings_s": stages.timings, "figures": figs,
           "compiles": compiles.so_far(), "fingerprint": arts["results"].fingerprint, "parquet": parquet}
    if closed is not None:
        res["closed_loop"] = closed
    files.write_json(out / "results.json", res)
    return res


class Methods(NamedTuple):
    """Every method, trained: the HMMs of all subjects (one estimator each, fitted per subject;
    ``hmm_mmi`` None when left out), the baselines one per subject (in subject order)."""

    hmm: StepEstimator
    hmm_mmi: StepEstimator | None
    nn: list[NeuralNetwork]
    rules: list[ThresholdRules]


def train_methods(cfg: PaperConfig, train: Dataset, *, progress: bool) -> Methods:
    """Train every method on the training dances: the HMMs of all subjects x 12 models in one
    call each, the baselines subject by subject."""
    hmm = StepEstimator(cfg.hmm).fit(train, by_subject=True)
    mmi = None if cfg.mmi is None else StepEstimator(cfg.mmi).fit(train, by_subject=True)
    subjects = range(len(train.subject_names))
    nns = [fit_subject_nn(cfg.nn, train, s)
           for s in tqdm(subjects, desc="baselines", disable=not progress, leave=False)]
    rules = [ThresholdRules(t_instant=cfg.rules.t_instant, coverage=cfg.rules.coverage)
             .fit(train.select(train.subject == s))
             for s in subjects]
    return Methods(hmm, mmi, nns, rules)


def estimate_all(methods: Methods, test: Dataset) -> dict[str, tuple[Transitions, dict[str, np.ndarray]]]:
    """Every transition of the test dances estimated by every method: per subject name, its
    transitions and each method's decisions (in :data:`METHOD_ORDER`)."""
    table = test.transitions()
    hmms = {"hmm": methods.hmm, "hmm_mmi": methods.hmm_mmi}
    pooled = {m: est.predict(test, table) for m, est in hmms.items() if est is not None}  # all subjects at once
    out = {}
    for s, name in enumerate(test.subject_names):
        sel = table.subject == s
        sub_table = table.select(sel)
        dec = {m: d[sel] for m, d in pooled.items()}
        dec["nn"] = methods.nn[s].predict(test, sub_table)
        dec["rules"] = methods.rules[s].predict(test, sub_table)
        out[name] = (sub_table, {m: dec[m] for m in METHOD_ORDER if m in dec})
    return out


SIM_ONLY = ("completed", "detected", "false_alarms", "peak_force_correct", "peak_force_error")
"""Of ``sim.rollout.closed_loop_summary``, what the Tables I/II counts do not already hold:
completion as the robot sees it (recover: it dances the leader's last step), detections and
the median peak forces (the counts themselves come from ``metrics.summarize_closed_loop``)."""


def closed_loop(cfg: PaperConfig, methods: Methods, test: Dataset, *, progress: bool) -> dict:
    """The test dances again, closed loop: the robot executes each method's online decisions.

    The same subjects, sequences, trials and key as the open-loop test (:func:`simulate_split`),
    so a closed-loop dance equals its open-loop twin until its first STOP or mistake. The HMMs
    (one model set per subject) run all subjects in one simulation; each subject's NN runs the
    whole test with its own network and keeps its own subject's dances. Returns
    ``{mode: {subject: {method: Tables I/II counts (metrics.summarize_closed_loop) plus the
    simulator's closed-loop summary (completion, detections, peak forces)}}}``.
    """
    from danceestim import sim
    from danceestim.knowledge import PAPER_SEQUENCES
    from danceestim.metrics import summarize_closed_loop
    from danceestim.sim.rollout import closed_loop_summary

    _, key = jax.random.split(jax.random.key(cfg.seed))  # the test dances' key (simulate_split)
    subjects = list(cfg.sim.subjects)
    modes = tuple(cfg.closed_loop_modes)
    out: dict = {mode: {name: {} for name in test.subject_names} for mode in modes}
    runs_ = [(m, getattr(methods, m)) for m in ("hmm", "hmm_mmi") if getattr(methods, m) is not None]
    runs_ += [("nn", (s, nn)) for s, nn in enumerate(methods.nn)]
    bar = tqdm(total=len(runs_) * len(modes), desc="closed loop", unit="run", disable=not progress, leave=False)
    for mode in modes:
        for name, method in runs_:
            only = None
            if name == "nn":
                only, method = method
            ds = sim.simulate(subjects, PAPER_SEQUENCES, cfg.sim.test_trials, key=key, decimate=cfg.sim.decimate,
                              chunk_size=cfg.sim.chunk_size, progress=False, estimator=method, on_error=mode)
            table = ds.transitions()
            for s, subj in enumerate(ds.subject_names):
                if only is not None and s != only:
                    continue
                sel = ds.subject == s
                row = summarize_closed_loop(ds.decisions, table.select(table.subject == s), ds.peak_force)
                extra = closed_loop_summary(ds.select(sel))  # what only the simulator knows
                row.update({f"sim_{k}": extra[k] for k in SIM_ONLY})
                out[mode][subj][name] = {k: None if isinstance(v, float) and not np.isfinite(v) else v
                                         for k, v in row.items()}  # strict JSON: no NaN
            bar.update()
    bar.close()
    return out


CLOSED_LOOP_COLUMNS = ("success", "stop", "mistake", "not_reached", "transitions", "rate_method1", "rate_method1_all",
                       "rate_method2", "completed_sequences", "peak_force_success_n", "peak_force_mistake_n")


def write_closed_loop_tables(out: pathlib.Path, closed: dict, offline: dict) -> None:
    """``closed_loop_{mode}.{csv,md}``: Tables I/II of the closed loop per subject and method,
    beside the offline rates of the same method (same test dances, decisions without
    consequences)."""
    for mode, by_subject in closed.items():
        rows = []
        for subj, by_m in by_subject.items():
            for m, r in by_m.items():
                off = offline.get(subj, {}).get(m, {})
                rows.append({"subject": subj, "method": m, **{k: r.get(k) for k in CLOSED_LOOP_COLUMNS},
                             "offline_rate_method1": off.get("rate_method1"),
                             "offline_rate_method2": off.get("rate_method2")})
        files.write_csv(out / f"closed_loop_{mode}.csv", rows)
        title = ("Closed loop, halt (the paper's protocol: a dance ends at its first STOP or mistake)" if mode == "halt"
                 else "Closed loop, recover (the robot detects a wrong step, stops and rejoins at the next boundary)")
        files.write_text(out / f"closed_loop_{mode}.md", f"# {title}\n\n" + format_table(rows, list(rows[0])) + "\n")


def write_tables(out: pathlib.Path, results: dict) -> None:
    """Tables I and II (CSV and Markdown) from ``results[subject][method]``."""
    rows1, rows2 = [], []
    for name, by_m in results.items():
        for m, r in by_m.items():
            rows1.append({"subject": name, "method": m, **{k: r[k] for k in TABLE1}})
            rows2.append({"subject": name, "method": m, **{k: r[k] for k in TABLE2}})
    for fname, rows, title in (("table1", rows1, TABLE1_TITLE), ("table2", rows2, TABLE2_TITLE)):
        files.write_csv(out / f"{fname}.csv", rows)
        files.write_text(out / f"{fname}.md", f"# {title}\n\n" + format_table(rows, list(rows[0])) + "\n")


def write_figures(out: pathlib.Path, test: Dataset, decisions: dict, hmm_config=None) -> list[str]:
    """Fig. 11 per subject and Figs. 12/13 (subjects A and C, where run; the T_effective window
    of ``hmm_config`` shaded); returns the names."""
    figs = []
    seq_of = np.asarray(test.meta["sequence"])
    for name, (sub_table, dec) in decisions.items():
        figures.outcome_grid(out / f"fig11_{name}.png", name, sub_table, dec, seq_of)
        figs.append(f"fig11_{name}.png")
    overlay = {n: test.select(test.subject == i) for i, n in enumerate(test.subject_names) if n in ("A", "C")}
    if overlay:
        kw = {} if hmm_config is None else dict(t_effective=hmm_config.t_effective, offset=hmm_config.offset)
        figures.fy_overlay(out / "fig12_13_fy.png", overlay, **kw)
        figs.append("fig12_13_fy.png")
    return figs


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
