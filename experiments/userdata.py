"""The data commands: ``danceestim simulate``, ``danceestim fit`` and ``danceestim evaluate``.

* :func:`simulate`: simulated dances for other tools, as ``danceestim paper`` simulates them
  (the default subjects, each paper sequence ``sim.train_trials`` times with the training key,
  or ``sim.test_trials`` times with the test key: ``split``), written in any format of
  :mod:`danceestim.io` (npz, ROS bags, Parquet, CSV).
* :func:`fit`: the HMM Step Estimator (:class:`danceestim.estimator.StepEstimator`) trained on
  recordings in any format :func:`danceestim.io.read_dataset` reads, pooled over the subjects
  or one model set per subject; saved with ``StepEstimator.save`` (a per-subject model file
  carries the leaders' names behind its subject ids: ``StepEstimator.subject_names``) plus a
  small sidecar ``<model>.json`` (:data:`SIDECAR_SUFFIX`: the names again, the recording rate,
  the data and settings, the model file's digest and a digest of the sidecar itself).
* :func:`evaluate`: a saved model on recordings: Tables I and II per subject and per step
  sequence (``danceestim.metrics.summarize``), the Fig. 11 outcome grid per subject, CSV +
  Markdown tables and ``results.json``.

Subjects of a per-subject model are matched by name, the names the model file carries; a
subject of the data the model has no models for is an error, never a silent fallback: a
per-subject model file holds no pooled models, and scoring one leader's dances against
another's models would report another person's numbers. Fit a pooled model (no
``--by-subject``) for leaders it has not seen. A per-subject model whose file names no leaders
(saved by library code without names) is refused: refit it with ``danceestim fit
--by-subject``. The sidecar is optional (the model file is enough), but one that is there must
be intact (:func:`read_sidecar`: readable JSON of this version, its own digest and the model's
matching), else evaluate refuses it rather than ignoring it.

Inputs and outputs never meet (paths compared by identity: links followed):

* ``fit``: neither ``--out`` nor its sidecar may be the ``--data`` file or folder, or lie inside
  the ``--data`` folder (the model would sit among the recordings: a bag-like name would be
  read as one next time, and a re-export of that folder would refuse it). An existing
  ``--out`` is replaced only if it is a model file (an earlier fit), never recordings or a
  file of another program.
* ``simulate``: an existing npz ``--out`` is replaced only if it holds dances (an earlier
  simulate or ``Dataset.save``), never a model; the suffix matches the format (npz: ``.npz``;
  the folder formats: not ``.npz``), so the readers take the output for what it is.
* ``evaluate``: ``--out`` may not be the model, its sidecar or the data, and none of those may
  be a file ``evaluate`` writes in ``--out`` (``results.json``, the tables, ``run.json``, ...).
  An ``--out`` folder inside a data folder is accepted: evaluate writes only its own new files
  there, which no reader of recordings takes for recordings.

Every error is a one-line ``ValueError`` (the CLI prints it and exits with status 2).

Imports: NumPy, the library (``danceestim``), ``experiments.configs``, ``experiments.runs`` and
``experiments.settings``; the simulator, the figures and ``experiments.paper`` inside the commands.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import json
import pathlib
import sys
from collections.abc import Mapping
from typing import Any

import numpy as np

from danceestim.estimator import EstimatorConfig
from danceestim.experiments import configs, runs
from danceestim.experiments.configs import SimConfig
from danceestim.experiments.settings import check_fields, setting
from danceestim.files import json_digest
from danceestim.io import FORMATS

__all__ = ["FORMATS", "SPLITS", "SimulateConfig", "FitConfig", "default_simulate_config", "default_fit_config",
           "simulate", "read_data", "fit", "fit_line", "evaluate", "sequence_names",
           "read_sidecar", "sidecar_path", "saved_note", "print_evaluation",
           "EVALUATE_OUTPUTS", "SIDECAR_SUFFIX"]

SPLITS = ("train", "test")
SIDECAR_SUFFIX = ".json"
SIDECAR_VERSION = 2
SIDECAR_DIGEST = "sidecar_sha256"
"""The sidecar's field holding the SHA-256 of its own content (every other field, canonical JSON)."""
RESULTS_VERSION = 1
EVALUATE_KIND = "evaluate"
EVALUATE_RESULTS = ("table1.csv", "table1.md", "table2.csv", "table2.md", "results.json", "fig11_*.png")
TABLE_CSVS = ("table1.csv", "table2.csv")
EVALUATE_OUTPUTS = EVALUATE_RESULTS + tuple(n[: -len(".csv")] + ".parquet" for n in TABLE_CSVS)  # runs.parquet_names
"""Every file ``danceestim evaluate`` writes in its folder (besides ``run.json``)."""
TABLE1_COLUMNS = ("subject", "sequence", "success", "stop", "mistake", "transitions", "stop_rate", "mistake_rate")
TABLE2_COLUMNS = ("subject", "sequence", "rate_method1", "rate_method2", "sequences", "successful_sequences")
ALL = "all"  # the row over every sequence (of a subject) or every subject


# ---------------------------------------------------------------------------- configs
@dataclasses.dataclass(frozen=True)
class SimulateConfig:
    """What ``danceestim simulate`` simulates: ``danceestim paper``'s dances of one split."""

    seed: int = setting(configs.PaperConfig.seed, "the paper run's seed: its key splits into the training and the "
                        "test dances' keys", seed=True)
    split: str = setting("train", "which dances: train (each paper sequence sim.train_trials times, the training "
                         "key) or test (sim.test_trials times, the test key), bit for bit those of danceestim paper "
                         "with this seed", choices=SPLITS)
    sim: SimConfig = setting(SimConfig(), "the simulated dances")

    def validate(self) -> SimulateConfig:
        return check_fields(self)

    @property
    def n_trials(self) -> int:
        return self.sim.train_trials if self.split == "train" else self.sim.test_trials


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """What ``danceestim fit`` trains: the paper's HMM estimator settings."""

    hmm: EstimatorConfig = setting(configs.PaperConfig().hmm, "the estimator's hyperparameters (the paper run's "
                                   "defaults)")

    def validate(self) -> FitConfig:
        return check_fields(self)


def default_simulate_config() -> SimulateConfig:
    return SimulateConfig()


def default_fit_config() -> FitConfig:
    return FitConfig()


# ---------------------------------------------------------------------------- paths
def _check_file_target(out, what: str, example: str = "model.npz") -> pathlib.Path:
    """``out`` will be written as one file: not a folder, and its folder exists (or is created)
    and takes a file (a one-line error before any work)."""
    path = pathlib.Path(out)
    if path.is_dir():
        raise ValueError(f"{what} {out} is a folder; give a file name (e.g. {path / example})")
    runs.check_writable(path.parent if str(path.parent) else ".")
    return path


_KIND_NAMES = {"dataset": "recordings (a dataset file)", "estimator": "a fitted model",
               "decider": "an exported decider"}


def _npz_header(path) -> dict | None:
    """The JSON header of a danceestim ``.npz`` file; None for any other file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"][()]))
    except Exception:  # noqa: BLE001 -- not a danceestim file, whatever the reason
        return None
    return header if isinstance(header, dict) else None


def _check_replaceable(out, kind: str, keys: tuple[str, ...], command: str) -> None:
    """An existing file at ``out`` is replaced only if it is a danceestim file of ``kind`` (an
    earlier output of this command; a header without a kind counts as one of ``kind`` if it has
    ``keys``), never another command's file (recordings, a model) or another program's."""
    path = pathlib.Path(out)
    if not path.is_file():
        return
    header = _npz_header(path)
    if header is not None and (header.get("kind") == kind or ("kind" not in header and all(k in header for k in keys))):
        return
    other = header.get("kind") if header is not None else None
    found = _KIND_NAMES.get(other, f"a danceestim {other} file") if isinstance(other, str) else "not a danceestim file"
    raise ValueError(f"--out {out} exists and holds {found}, not {_KIND_NAMES[kind]}: danceestim {command} replaces "
                     f"only its own earlier output; choose another --out (or delete that file)")


def _check_fit_paths(data, out) -> None:
    """``fit`` never writes the model or its sidecar over or into its ``--data``, nor over another
    kind of file (see the module docstring)."""
    side = sidecar_path(out)
    d = pathlib.Path(data)
    if d.exists():
        what = "folder" if d.is_dir() else "file"
        for label, p in (("--out", pathlib.Path(out)), (f"--out {out}: its sidecar", side)):
            if runs.same_path(p, d):
                raise ValueError(f"{label} {p} is the --data {what} {data}: fit would replace the recordings it "
                                 f"reads; choose another --out")
            if d.is_dir() and runs.inside(p, d):
                raise ValueError(f"{label} {p} is inside the --data folder {data}: the model would be written among "
                                 f"the recordings; write it outside that folder")
    _check_replaceable(out, "estimator", ("config", "subjects", "max_jump"), "fit")
    if side.is_dir():
        raise ValueError(f"--out {out}: its sidecar {side} is a folder; remove it or choose another --out")


def _check_evaluate_paths(model, data, out) -> None:
    """``evaluate``'s ``--out`` folder is none of its inputs, and no input is a file it writes
    there (see the module docstring)."""
    folder = pathlib.Path(out)
    names = EVALUATE_OUTPUTS + (runs.RECORD_NAME, runs.LOCK_NAME)
    for label, p in (("--model", model), ("--model's sidecar", sidecar_path(model)), ("--data", data)):
        p = pathlib.Path(p)
        if not p.exists():
            continue
        if runs.same_path(folder, p):
            what = "folder" if p.is_dir() else "file"
            raise ValueError(f"--out {out} is the {label} {what} {p}: evaluate writes its results into a folder of "
                             f"their own; choose another --out")
        if folder.is_dir() and runs.same_path(p.parent, folder) and any(fnmatch.fnmatchcase(p.name, n) for n in names):
            raise ValueError(f"{label} {p} is {p.name} in --out {out}, a file evaluate writes there: choose another "
                             f"--out")


def _check_export_folder(out, fmt: str) -> None:
    """A folder ``danceestim.io`` can export into, checked before minutes of simulation: its
    name does not end in ``.npz`` (read back as a file name), its parent takes files (the
    export is built beside it and renamed into place) and it is new, empty or an earlier
    export of this format (io refuses anything else, after the work)."""
    path = pathlib.Path(out)
    if path.suffix == ".npz":
        raise ValueError(f"--out {out} ends in .npz, the npz format's file: the {fmt} format writes a folder; name it "
                         f"without .npz, or use --format npz")
    if path.exists() and not path.is_dir():
        raise ValueError(f"--out {out} is a file; the {fmt} format writes a folder")
    runs.check_writable(path.absolute().parent)
    if path.is_dir():
        if fmt == "rosbag":
            ours = lambda n: n.startswith("dance_")  # noqa: E731  (io.write_rosbag's names)
        else:
            ours = lambda n: n in {f"{a}.{e}" for a in ("samples", "steps") for e in ("csv", "parquet")}  # noqa: E731
        foreign = sorted(c.name for c in path.iterdir() if not ours(c.name))
        if foreign:
            raise ValueError(f"--out {out} holds {', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}: "
                             f"the export replaces the whole folder; choose a new or empty folder")


def _check_folder_target(out) -> pathlib.Path:
    return runs.check_writable(out)  # created and probed: a one-line RunError if it cannot be written


_FLAGS = {"wrench_topic": "--wrench-topic", "step_topic": "--step-topic", "rate_hz": "--rate", "subject": "--subject"}


def read_data(path, **read_kw):
    """The recordings at ``path`` (:func:`danceestim.io.read_dataset`: an npz file, ROS bag(s),
    or a folder of samples/steps tables); a missing path, options that do not apply to this
    kind of data, or data without dances is a one-line ``ValueError``. ``read_kw``: the ROS
    options (None = the reader's default)."""
    from danceestim import io

    p = pathlib.Path(path)
    if not p.exists():
        raise ValueError(f"no such data file or folder: {path}")
    kw = {k: v for k, v in read_kw.items() if v is not None}
    try:
        ds = io.read_dataset(p, **kw)
    except TypeError as exc:  # an option the reader of this kind of data does not take
        if not kw:
            raise
        flags = ", ".join(_FLAGS.get(k, k) for k in kw)
        raise ValueError(f"{flags} do(es) not apply to {path} (the ROS options are for bags; tables take "
                         f"only --rate): {exc}") from None
    if ds.n_rollouts == 0:
        raise ValueError(f"{path} holds no dances")
    if len(ds.transitions()) == 0:
        raise ValueError(f"{path} holds no step transitions")
    return ds


def _check_rate(ds, hmm_cfg, where: str) -> None:
    """The data's rate gives every window segment a sample (else the Feature Extractor fails
    on the first window with a less telling message)."""
    samples = int(round(hmm_cfg.t_effective * ds.rate_hz))
    if samples < hmm_cfg.n_segments:
        need = hmm_cfg.n_segments / hmm_cfg.t_effective
        raise ValueError(f"{where} is recorded at {ds.rate_hz:g} Hz: a window of hmm.t_effective = "
                         f"{hmm_cfg.t_effective:g} s holds {samples} samples, fewer than hmm.n_segments = "
                         f"{hmm_cfg.n_segments} (record at >= {need:g} Hz, or use longer windows or fewer segments)")


# ---------------------------------------------------------------------------- simulate
def simulate(cfg: SimulateConfig, out, fmt: str | None, *, progress: bool = True) -> dict:
    """Simulate ``cfg``'s dances and write them to ``out`` in ``fmt``; returns a summary.

    The dances are those of ``danceestim paper`` with ``cfg.seed`` (the same subjects, paper
    sequences, trials, decimation, chunking and key), so ``--split train`` equals that run's
    ``train.npz`` and ``--split test`` its ``test.npz`` (forces and labels bit for bit).
    """
    if fmt is None:
        if not str(out).endswith(".npz"):
            raise ValueError(f"give --format ({', '.join(FORMATS)}): only an --out ending in .npz implies one")
        fmt = "npz"
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; one of {', '.join(FORMATS)}")
    cfg = cfg.validate()
    if fmt == "npz":
        if pathlib.Path(out).suffix != ".npz":
            raise ValueError(f"--out {out} does not end in .npz: the npz format writes one .npz file, which the "
                             f"readers know by that suffix; name it {pathlib.Path(out).stem}.npz, or choose a folder "
                             f"format ({', '.join(f for f in FORMATS if f != 'npz')})")
        _check_file_target(out, "--out", "dances.npz")
        _check_replaceable(out, "dataset", ("rate_hz", "subject_names"), "simulate")
    else:
        _check_export_folder(out, fmt)
    import jax

    from danceestim import io, sim
    from danceestim.knowledge import PAPER_SEQUENCES

    keys = dict(zip(SPLITS, jax.random.split(jax.random.key(cfg.seed))))  # as paper.simulate_split
    ds = sim.simulate(list(cfg.sim.subjects), PAPER_SEQUENCES, cfg.n_trials, key=keys[cfg.split],
                      decimate=cfg.sim.decimate, chunk_size=cfg.sim.chunk_size, progress=progress)
    ds = dataclasses.replace(ds, meta={**ds.meta, "split": cfg.split, "config": configs.to_dict(cfg)})
    try:
        io.write_dataset(ds, out, fmt)
    except FileExistsError as exc:  # the folder holds something else: a refusal, not a failure
        raise ValueError(str(exc)) from None
    return {"out": str(out), "format": fmt, "split": cfg.split, "subjects": list(ds.subject_names),
            "dances": ds.n_rollouts, "transitions": len(ds.transitions()), "rate_hz": ds.rate_hz}


# ---------------------------------------------------------------------------- fit
def sidecar_path(model) -> pathlib.Path:
    """The sidecar of a model file: ``model.npz`` -> ``model.npz.json``."""
    p = pathlib.Path(model)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def _digest(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _sidecar_digest(side: Mapping[str, Any]) -> str:
    """The SHA-256 of a sidecar's content: every field but :data:`SIDECAR_DIGEST`, as canonical JSON."""
    return json_digest({k: v for k, v in side.items() if k != SIDECAR_DIGEST})


def fit(cfg: FitConfig, data, out, *, by_subject: bool = False, progress: bool = True, **read_kw) -> dict:
    """Train the Step Estimator on the recordings at ``data`` and save it to ``out``
    (``StepEstimator.save``, atomic; a per-subject model with the data's subject names) with
    its sidecar; returns the one-line summary's numbers. ``out`` and its sidecar are checked
    against ``data`` and what ``out`` holds before any work (see the module docstring)."""
    from danceestim import files
    from danceestim.estimator import StepEstimator, training_set

    cfg = cfg.validate()
    _check_fit_paths(data, out)
    out = _check_file_target(out, "--out")
    stages = runs.Stages("fit", 3, progress=progress, leave=False, digits=3)  # read, train, save
    with stages.stage("read"):
        ds = read_data(data, **read_kw)
        _check_rate(ds, cfg.hmm, str(data))
    with stages.stage("train"):  # what StepEstimator.fit(ds, by_subject=...) does, keeping V for the summary
        train, subjects = training_set(cfg.hmm, ds, by_subject=by_subject)
        est = StepEstimator(cfg.hmm).fit_windows(train, subjects=subjects, subject_names=ds.subject_names)
    with stages.stage("save"):
        side_path = sidecar_path(out)
        if side_path.exists():  # the old model's: never left beside the new model (it would not match it)
            side_path.unlink()
        est.save(out)
        ll = np.asarray(est.train_loglik)[..., -1]  # [(S,) 12]: each model's training set, last iteration
        n_subjects = 1 if est.subjects is None else len(est.subjects)
        windows = int(np.prod(train.shape[:-2]))  # (S x) 12 x V
        summary = {
            "model": str(out), "data": str(data), "by_subject": bool(by_subject),
            "subjects": list(ds.subject_names), "models": int(n_subjects * 12),
            "dances": ds.n_rollouts, "transitions": len(ds.transitions()), "rate_hz": float(ds.rate_hz),
            "train_windows": windows, "train_loglik": float(ll.sum()),
            "train_loglik_per_window": float(ll.sum()) / windows,
        }
        side = {"version": SIDECAR_VERSION, "kind": "danceestim fit", "model": out.name, "model_sha256": _digest(out),
                "subject_names": list(ds.subject_names),  # the names of the data's subject ids (the model's ids)
                "fitted_subjects": [ds.subject_names[s] for s in est.subjects] if est.subjects is not None else None,
                **{k: summary[k] for k in ("data", "by_subject", "dances", "transitions", "rate_hz", "train_loglik")},
                "config": configs.to_dict(cfg)}
        side[SIDECAR_DIGEST] = _sidecar_digest(side)
        files.write_json(side_path, side)
    stages.close()
    return summary


def fit_line(s: Mapping[str, Any]) -> str:
    """The one-line summary ``danceestim fit`` prints."""
    who = ", ".join(s["subjects"])
    how = "one model set per subject" if s["by_subject"] else "pooled"
    return (f"fitted {s['models']} HMMs ({how}) on {len(s['subjects'])} subject(s) ({who}): {s['dances']} dances, "
            f"{s['transitions']} transitions at {s['rate_hz']:g} Hz; train log-likelihood {s['train_loglik']:.1f} "
            f"({s['train_loglik_per_window']:.2f} per window, {s['train_windows']} windows) -> {s['model']}")


# ---------------------------------------------------------------------------- evaluate
def read_sidecar(model) -> dict | None:
    """The sidecar of ``model`` (``<model>.json``), or None where there is none.

    A sidecar that is there must be intact: readable JSON of this :data:`SIDECAR_VERSION`
    whose :data:`SIDECAR_DIGEST` matches its content (an edited sidecar does not) and whose
    ``model_sha256`` is the model file's (the sidecar of another model, or of an earlier one at
    this path, does not); anything else is a one-line ValueError naming the sidecar.
    """
    p = sidecar_path(model)
    if not p.exists():
        return None
    fix = f"refit the model with danceestim fit, or delete {p} (the model file alone is enough)"
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read the model's sidecar {p}: {exc.strerror or exc}; {fix}") from None
    try:
        side = json.loads(raw.decode("utf-8"))
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"the model's sidecar {p} is corrupted (not JSON: {exc}); {fix}") from None
    if not isinstance(side, dict):
        raise ValueError(f"the model's sidecar {p} is corrupted (a JSON {type(side).__name__}, not an object); {fix}")
    if side.get("version") != SIDECAR_VERSION:
        raise ValueError(f"the model's sidecar {p} has version {side.get('version')!r}, not {SIDECAR_VERSION} (another "
                         f"version of danceestim fit wrote it); {fix}")
    if side.get(SIDECAR_DIGEST) != _sidecar_digest(side):
        raise ValueError(f"the model's sidecar {p} was changed after danceestim fit wrote it (its content does not "
                         f"match its {SIDECAR_DIGEST}); {fix}")
    if side.get("model_sha256") != _digest(model):
        raise ValueError(f"the model's sidecar {p} belongs to another model (its model_sha256 is not that of "
                         f"{model}); {fix}")
    return side


def _model_subjects(est, ds, model) -> np.ndarray | None:
    """Per dance of ``ds`` the model's subject id to score it with (None: a pooled model),
    matched by the names the model file carries. A per-subject model without names, or a data
    subject it has no models for, is a ValueError."""
    if est.subjects is None:
        return None
    fitted = [int(i) for i in est.subjects]
    names = est.subject_names  # checked by StepEstimator.load: one name per id up to the largest
    if names is None:
        raise ValueError(f"the model {model} was fitted per subject but its file names no leaders (only subject ids "
                         f"{fitted}), so the data's leaders cannot be matched to its models: refit it with "
                         f"danceestim fit --by-subject, which stores the leaders' names in the model file")
    ids = est.model_subjects(ds)  # by name; -1: a leader the model has no models for
    missing = [n for i, n in enumerate(ds.subject_names) if ids[i] < 0 and np.any(ds.subject == i)]
    if missing:
        have = ", ".join(names[i] for i in fitted)
        raise ValueError(f"the model {model} was fitted per subject ({have}) and has no models for subject(s) "
                         f"{', '.join(missing)} of the data: fit a pooled model (danceestim fit without "
                         f"--by-subject) to estimate leaders it has not seen")
    return ids[ds.subject]


def sequence_names(ds) -> tuple[dict[str, tuple[int, ...]], np.ndarray]:
    """The distinct step sequences of the dances, named readably (a paper sequence by its
    name, ``sequence1``; any other by its steps, ``NT-ST-RT``), in order of first appearance,
    and per dance its sequence's position in that order."""
    from danceestim.knowledge import PAPER_SEQUENCES, Step

    paper = {tuple(int(s) for s in seq): name for name, seq in PAPER_SEQUENCES.items()}
    order: dict[tuple[int, ...], int] = {}
    of = np.zeros(ds.n_rollouts, np.int64)
    for r in range(ds.n_rollouts):
        seq = tuple(int(s) for s in ds.steps[r] if s >= 0)
        of[r] = order.setdefault(seq, len(order))
    names = {paper.get(seq) or "-".join(Step(s).name for s in seq): seq for seq in order}
    return names, of


def _rates(row: dict) -> dict:
    n = row["transitions"]
    return {**row, "stop_rate": 100.0 * row["stop"] / n if n else float("nan"),
            "mistake_rate": 100.0 * row["mistake"] / n if n else float("nan")}


def saved_note(command: str, out) -> str:
    """What an interrupted data command left (for the CLI's one-line interrupt message)."""
    if command == "fit":
        return f"no model written to {out} (the model and its sidecar are written whole at the end)"
    if command == "evaluate":
        return f"the results in {out} may be incomplete (results.json, written last, tells a finished evaluation)"
    return f"nothing written to {out}"


def evaluate(model, data, out, *, kappa: float | int | None = None, n_last: int | None = None, progress: bool = True,
             **read_kw) -> dict:
    """Evaluate the saved model ``model`` on the recordings at ``data`` into the folder ``out``
    (``table1.{csv,md}``, ``table2.{csv,md}``, ``results.json``, ``fig11_<subject>.png``);
    returns ``results.json``'s contents. ``kappa`` / ``n_last``: the model's when None. The
    model, its sidecar (:func:`read_sidecar`) and the paths (see the module docstring) are
    checked before any work."""
    from danceestim.estimator import StepEstimator, check_kappa, check_l

    if not pathlib.Path(model).exists():
        raise ValueError(f"no such model file: {model}")
    est = StepEstimator.load(model)  # a FormatError (ValueError) names anything wrong with it
    c = est.config
    kap = float(check_kappa(c.kappa if kappa is None else kappa))
    l_ = int(check_l(c.n_last if n_last is None else n_last, c.states))
    side = read_sidecar(model)
    _check_evaluate_paths(model, data, out)
    folder = _check_folder_target(out)
    stages = runs.Stages("evaluate", 3, progress=progress, leave=False, digits=3)  # read, estimate, write
    with stages.stage("read"):
        ds = read_data(data, **read_kw)
        _check_rate(ds, c, str(data))
        subject = _model_subjects(est, ds, model)
        warnings = []
        fitted_rate = side.get("rate_hz") if side is not None else None
        if isinstance(fitted_rate, (int, float)) and abs(fitted_rate - ds.rate_hz) > 1e-6 * ds.rate_hz:
            warnings.append(f"the model was fitted on data at {fitted_rate:g} Hz, {data} is at {ds.rate_hz:g} Hz "
                            f"(segment means are comparable across rates, their noise is not)")
        for w in warnings:
            print(f"danceestim evaluate: warning: {w}", file=sys.stderr, flush=True)
    with stages.stage("estimate"):
        table = ds.transitions()
        sub = None if subject is None else subject[table.rollout]
        dec = np.asarray(est.estimate(table.prev, est.windows(ds, table), kappa=kap, n_last=l_, subject=sub))
    with stages.stage("write"), runs.RunLock(folder, display=str(out)):
        res = _write_evaluation(folder, str(out), est, side, ds, table, dec, model=model, data=data, kappa=kap,
                                n_last=l_, timings=stages.timings)
    stages.close()
    return res


def _summaries(ds, table, dec, seq_names, seq_of) -> tuple[dict, dict]:
    from danceestim.metrics import confusion, summarize

    names = list(seq_names)
    results, conf = {}, {}
    subjects = [s for s in range(len(ds.subject_names)) if np.any(table.subject == s)]
    for s in subjects:
        by_s = table.subject == s
        row = {}
        for j, name in enumerate(names):
            sel = by_s & (seq_of[table.rollout] == j)
            if sel.any():
                row[name] = _rates(summarize(dec[sel], table.select(sel)))
        row[ALL] = _rates(summarize(dec[by_s], table.select(by_s)))
        results[ds.subject_names[s]] = row
        conf[ds.subject_names[s]] = confusion(dec[by_s], table.next[by_s]).tolist()
    if len(subjects) > 1:
        every = {}
        for j, name in enumerate(names):
            sel = seq_of[table.rollout] == j
            every[name] = _rates(summarize(dec[sel], table.select(sel)))
        every[ALL] = _rates(summarize(dec, table))
        results[ALL] = every
    return results, conf


def _strict(obj):
    """NaN -> None (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_strict(v) for v in obj]
    return None if isinstance(obj, float) and not np.isfinite(obj) else obj


def _claim_evaluate_folder(folder: pathlib.Path, display: str) -> None:
    """An evaluate folder holds one evaluation: a rerun replaces it. A folder of another command
    (its ``run.json``) or holding files of these names that no evaluate wrote is refused."""
    from danceestim.experiments import runs

    runs.clean_temp_files(folder, EVALUATE_OUTPUTS + (runs.RECORD_NAME,))
    rec = runs.check_kind(folder, EVALUATE_KIND, display=display)
    if rec is None:
        foreign = runs.matching(folder, EVALUATE_OUTPUTS)
        if foreign:
            raise runs.RunError(f"{display} holds {', '.join(p.name for p in foreign[:3])} not written by danceestim "
                                f"evaluate: choose another --out")


def _write_evaluation(folder, display, est, side, ds, table, dec, *, model, data, kappa, n_last, timings) -> dict:
    from danceestim import files
    from danceestim.experiments import figures, runs
    from danceestim.experiments.paper import TABLE1_TITLE, TABLE2_TITLE
    from danceestim.knowledge import Step
    from danceestim.metrics import format_table

    _claim_evaluate_folder(folder, display)
    parts = {"model": str(model), "model_sha256": _digest(model), "data": str(data), "kappa": kappa, "n_last": n_last}
    art = runs.Artefact("results", EVALUATE_RESULTS, parts, kind=EVALUATE_KIND)
    runs.write_record(folder, EVALUATE_KIND, [art])
    seq_names, seq_of = sequence_names(ds)
    results, conf = _summaries(ds, table, dec, seq_names, seq_of)
    rows1 = [{"subject": s, "sequence": q, **{k: r[k] for k in TABLE1_COLUMNS[2:]}}
             for s, by in results.items() for q, r in by.items()]
    rows2 = [{"subject": s, "sequence": q, **{k: r[k] for k in TABLE2_COLUMNS[2:]}}
             for s, by in results.items() for q, r in by.items()]
    written = []
    for fname, rows, title, cols in (("table1", rows1, TABLE1_TITLE.replace("method", "sequence"), TABLE1_COLUMNS),
                                     ("table2", rows2, TABLE2_TITLE, TABLE2_COLUMNS)):
        files.write_csv(folder / f"{fname}.csv", rows, cols)
        files.write_text(folder / f"{fname}.md", f"# {title}\n\n" + format_table(rows, list(cols)) + "\n")
        written += [f"{fname}.csv", f"{fname}.md"]
    parquet = runs.write_parquet_copies(folder, TABLE_CSVS)  # as the paper run's tables (none without pyarrow)
    figs = []
    for s, name in enumerate(ds.subject_names):
        sel = table.subject == s
        if not sel.any():
            continue
        fig = f"fig11_{name}.png"
        figures.outcome_grid(folder / fig, name, table.select(sel), {"hmm": dec[sel]}, seq_of, sequences=seq_names,
                             trial_name="dance")
        figs.append(fig)
    res = {
        "version": RESULTS_VERSION, "kind": EVALUATE_KIND, "model": str(model), "data": str(data),
        "kappa": kappa, "n_last": n_last, "by_subject": est.subjects is not None,
        "model_config": dataclasses.asdict(est.config), "model_sidecar": side is not None,
        "rate_hz": float(ds.rate_hz), "subjects": list(ds.subject_names),
        "sequences": {n: [Step(s).name for s in seq] for n, seq in seq_names.items()},
        "results": _strict(results), "confusion": conf, "tables": written, "parquet": parquet, "figures": figs,
        "timings_s": dict(timings), "fingerprint": art.fingerprint,
    }
    files.write_json(folder / "results.json", res)
    keep = set(written) | set(parquet) | set(figs) | {"results.json"}
    for p in runs.matching(folder, EVALUATE_OUTPUTS):  # an earlier evaluation's outputs this one did not make
        if p.name not in keep:
            p.unlink()
    return res


def print_evaluation(res: dict) -> None:
    """Tables I and II of an evaluation, printed."""
    from danceestim.metrics import format_table

    print(f"\nTable I (success / STOP / mistake; kappa {res['kappa']:g}, L {res['n_last']}):")
    rows = [{"subject": s, "sequence": q, **r} for s, by in res["results"].items() for q, r in by.items()]
    print(format_table(rows, ["subject", "sequence", "success", "stop", "mistake", "transitions"]))
    print("\nTable II (success rate [%], method 1: transitions, method 2: sequences):")
    print(format_table([{**r, "method 1": r["rate_method1"], "method 2": r["rate_method2"]} for r in rows],
                       ["subject", "sequence", "method 1", "method 2", "sequences"]))
