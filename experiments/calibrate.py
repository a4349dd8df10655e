"""Calibrate the simulated novice C against the paper's evidence, with the simulator and the
estimators in the loop.

Targets (paper Sec. V): C's instantaneous Fy at the boundary, CCR->CCL 40-60 N and CCR->RT
30-50 N (read as the 5th-95th percentiles over the test trials, as ``danceestim paper`` writes
them to ``results.json["lead_forces"]``, :func:`danceestim.metrics.lead_forces`), the gap of
their medians (CCL ~10 N above RT: the ranges' midpoints), and C's success rates, HMM
89.29 % / 50.00 % and NN 71.28 % / 10.00 % (method 1 / method 2), with the paper run's
estimator settings (``PaperConfig().hmm``, ``.nn``). A and B (experienced, reported
qualitatively) are checked, not fitted: near-perfect rates, HMM >= NN, their two leads of
Figs. 12/13 separated.

Every evaluation is the paper run's protocol (:func:`evaluate_candidates`): one
``sim.simulate`` call of both paper sequences for all leaders (each its own trial draws, as a
subject of ``danceestim paper``), training and test keys split from one key as the paper run
splits its seed, the HMM fitted per subject, each subject's NN by
``experiments.paper.fit_subject_nn`` (its own seed), Fy from the test dances. A candidate may
dance ``replicates`` independent copies of the experiment in the same call (each a subject of
its own), its metrics the mean over them: one paper run's NN rate varies by ~5 points
(method 1) from key to key, so a single run says little about the leader.

The search (cheap on a 2-core host: one compiled simulation per round for every candidate):

1. a coarse Latin-hypercube batch of candidate C leaders over :data:`SPACE` (C's other
   parameters stay as in ``sim.SUBJECTS["C"]``);
2. refinement rounds: Gaussian perturbations (in the unit cube, shrinking) of the best so far,
   ranked by their *smoothed* score (the score of their metrics averaged with their nearest
   evaluated neighbours': a candidate's own rates are noisy, see :func:`_smoothed_scores`);
3. finalists: half the points a quadratic response surface of every metric over the
   refinement rounds predicts best (:func:`_surrogate_points`: it averages the loop's noise),
   half the best candidates (smoothed), and the incumbent (``base``, by default today's
   ``sim.SUBJECTS["C"]``: a new search never adopts a leader that fits worse than the one it
   started from, judged on the same keys and replicate counts); each re-run
   ``final_replicates`` times on each of ``final_seeds`` fresh calibration keys; the lowest
   score of the mean metrics (the expected paper run) wins;
4. the report: on *another* seed (``report_seed``), A, B and the calibrated C exactly as
   ``danceestim paper --seed report_seed`` runs them (the same dances, bit for bit): the
   residual table, target against expected (finals) and simulated (report), and A's and B's
   checks.

Score: the sum over targets of ``((simulated - target) / scale)^2`` (:data:`SCALES`: method 2
counts dances, so it is noisier and weighs less).

Outputs in ``out`` (each written whole, crash-safe): ``candidates.csv`` (every candidate
evaluated: round, parameters, metrics, score; rewritten after each round), ``state.json``
(the settings and the stages done: a rerun with the same settings resumes after the last
finished stage, other settings are refused unless ``fresh``), ``calibration.json`` (the chosen
parameters, the residuals, the checks, a ``sim.Subject`` literal to paste into
``sim/human.py``), ``residuals.csv`` and ``calibration.md``.

Run: ``danceestim calibrate`` or ``python -m danceestim.experiments.calibrate [--out
results/calibration]``; ``--set``, ``--show-config`` and ``--list-keys`` as for every command
(the settings: :class:`experiments.calibrate_config.CalibrationConfig`).

Imports: NumPy, ``danceestim.files`` and ``experiments.calibrate_config``; JAX, the simulator,
the estimators and the other experiment modules inside the functions that run them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import sys
import time
from collections.abc import Sequence

import numpy as np

from danceestim import files
from danceestim.experiments.calibrate_config import SIGMA_MAX, CalibrationConfig

__all__ = ["PAPER_TARGETS", "SCALES", "SPACE", "SIGMA_MAX", "CalibrationConfig", "CalibrationError",
           "run_calibration", "evaluate_candidates", "score", "command", "main"]

PAPER_TARGETS = {
    "fy_ccl_p5": 40.0, "fy_ccl_p95": 60.0, "fy_rt_p5": 30.0, "fy_rt_p95": 50.0,
    "fy_gap_median": 10.0,
    "hmm_rate_method1": 89.29, "hmm_rate_method2": 50.00, "nn_rate_method1": 71.28, "nn_rate_method2": 10.00,
}
"""Subject C in the paper: Fy ranges at CCR->CCL and CCR->RT (Sec. V-C), the gap of their
medians (CCL's above RT's: the ranges' midpoints, 50 and 40 N), Table II's rates."""

SCALES = {"fy_ccl_p5": 3.0, "fy_ccl_p95": 3.0, "fy_rt_p5": 3.0, "fy_rt_p95": 3.0, "fy_gap_median": 2.5,
          "hmm_rate_method1": 2.5, "hmm_rate_method2": 7.5, "nn_rate_method1": 2.5, "nn_rate_method2": 7.5}
"""What one unit of the score is per target (N, rate points). Method 2 counts 30 dances at the
paper's trial counts (a 50 % rate has a sampling error of ~9 points in one run), method 1 180
transitions (~2.3 points at 89 %), the Fy percentiles 15-30 test values each (~3 N); the
finals average ``final_seeds x final_replicates`` runs, so these are tolerances of the expected
run rather than of one run. The Fy targets weigh about as much as the rates (a looser Fy
tolerance lets the search trade a much too wide range for a point of rate)."""

SPACE: tuple[tuple[str, float, float], ...] = (
    ("lead_gain", 100.0, 260.0),  # N: rigid-equivalent push k * d (the hands 7-17 cm ahead at k = 1500 N/m)
    ("twist_gain", 0.0, 15.0),  # N m: frame turn of the turning steps
    ("distinctness", 0.1, 0.5),  # share of the step's own lead (the rest: the candidates' mean lead)
    ("intent_advance", 0.05, 0.25),  # s: the own lead peaks this long before the boundary
    ("intent_std", 0.0, 0.8),  # relative variation of the own lead per boundary
    ("amp_std", 0.02, 0.20),  # relative lead amplitude variation per boundary
    ("dir_std", 0.02, 0.15),  # rad: direction error per boundary
    ("jitter_std", 0.02, 0.08),  # s: timing error per boundary (at least the experienced A's)
    ("lead_time", 0.15, 0.40),  # s: how long the lead builds up
    ("lag_std", 0.02, 0.08),  # s: per-trial lag of the hands behind the music (at least A's)
    ("tempo_std", 1.0, 4.0),  # bpm: per-trial tempo variation (A's 1 .. 4)
)
"""The searched parameters of subject C with their bounds: physical ranges, narrowed to the
region where a wider search of them found the targets; a novice's timing (``jitter_std``,
``lag_std``) no better than the experienced A's (0.02 s)."""

STATE_VERSION = 3
"""The version of ``state.json`` (and ``calibration.json``): a folder holding another version's
state is refused like one of other settings."""
SMOOTH_K = 5  # candidates whose metrics are averaged to rank one (itself and its nearest neighbours)
SMOOTH_RADIUS = 0.15  # ... within this distance in the unit cube (the coarse round's points are farther apart)
LITERAL_DIGITS = 4  # decimals of the calibrated parameters (the sim.Subject literal and the report's C)
PARENT_DIST = 0.1  # refinement parents are at least this far apart in the unit cube (several basins)
class CalibrationError(ValueError):
    """The output folder cannot take this calibration (another one's state, unreadable state)."""


# ----------------------------------------------------------------------------- evaluation


def _features_md5() -> str:
    import danceestim.features as features

    return hashlib.md5(pathlib.Path(features.__file__).read_bytes()).hexdigest()


METRICS = tuple(PAPER_TARGETS) + ("fy_ccl_median", "fy_rt_median")
"""What :func:`evaluate_candidates` averages over a candidate's replicates (besides the counts)."""


def _replicate_name(name: str, r: int, replicates: int) -> str:
    return name if replicates == 1 else f"{name}~{r}"


def evaluate_candidates(subjects, key, *, train_trials: int, test_trials: int, chunk_size: int = 256,
                        progress: bool = True, replicates: int = 1, paper_config=None) -> list[dict]:
    """Simulate, train and test every subject of ``subjects`` (``sim.Subject`` objects, unique
    names) with the paper's HMM and NN, as ``danceestim paper`` does; one row of metrics per
    subject.

    The paper run's protocol: training and test keys split from ``key`` as the paper run
    splits its seed's key, one ``sim.simulate`` call of both paper sequences for all subjects
    (each with its own trial draws), the HMM fitted per subject, each subject's NN by
    ``experiments.paper.fit_subject_nn`` (its own seed), Fy at the boundary from the test
    dances (``results.json["lead_forces"]``). With ``subjects = [A, B, C]`` and ``key =
    jax.random.key(seed)`` it reproduces ``danceestim paper --seed seed`` (same dances, bit for
    bit, same NN seeds).

    Args:
        subjects: the leaders (candidates; or A, B, C for the report).
        key: PRNG key.
        train_trials, test_trials: trials of each paper sequence.
        replicates: independent copies of the experiment per subject (each a subject of the
            simulation, named ``name~r``, with its own draws and NN seed); the row holds the
            mean of every metric over them and, for the targets, ``<metric>_sd`` their spread.
        paper_config: an ``experiments.configs.PaperConfig`` (default: the paper run's) whose
            ``hmm`` and ``nn`` settings are used.

    Returns:
        Per subject: ``hmm_rate_method1/2``, ``nn_rate_method1/2``, the counts (summed over
        replicates), ``fy_ccl_p5/p95/median``, ``fy_rt_p5/p95/median`` (the percentiles of the
        instantaneous Fy at CCR->CCL and CCR->RT over the test dances) and ``fy_gap_median``
        (CCL's median minus RT's).
    """
    from tqdm.auto import tqdm

    from danceestim import PAPER_SEQUENCES, sim
    from danceestim.estimator import StepEstimator
    from danceestim.experiments.configs import PaperConfig
    from danceestim.experiments.paper import fit_subject_nn, split_keys
    from danceestim.metrics import lead_forces, summarize
    from danceestim.validation import check_int

    replicates = check_int("replicates", replicates, lo=1)
    cfg = paper_config or PaperConfig()
    copies = [dataclasses.replace(s, name=_replicate_name(s.name, r, replicates))
              for s in subjects for r in range(replicates)]
    k_train, k_test = split_keys(key)
    kw = dict(key=None, decimate=cfg.sim.decimate, chunk_size=chunk_size, progress=progress)
    train = sim.simulate(copies, PAPER_SEQUENCES, train_trials, **{**kw, "key": k_train})
    test = sim.simulate(copies, PAPER_SEQUENCES, test_trials, **{**kw, "key": k_test})
    hmm = StepEstimator(cfg.hmm).fit(train, by_subject=True)
    table = test.transitions()
    dec_hmm = hmm.predict(test, table)
    fy = lead_forces(test)
    per_copy = []
    for s in tqdm(range(len(copies)), desc="NN baselines", unit="subject", disable=not progress, leave=False):
        name = test.subject_names[s]
        sel = table.subject == s
        sub = table.select(sel)
        nn = fit_subject_nn(cfg.nn, train, s)
        res_h, res_n = summarize(dec_hmm[sel], sub), summarize(nn.predict(test, sub), sub)
        row = {}
        for m, r in (("hmm", res_h), ("nn", res_n)):
            for k in ("rate_method1", "rate_method2", "success", "stop", "mistake"):
                row[f"{m}_{k}"] = r[k]
        for t, tag in (("CCR->CCL", "ccl"), ("CCR->RT", "rt")):
            e = fy.get(name, {}).get(t)
            lo, hi = e["fy_range"] if e else (float("nan"), float("nan"))
            row[f"fy_{tag}_p5"], row[f"fy_{tag}_p95"] = float(lo), float(hi)
            row[f"fy_{tag}_median"] = float(e["fy_median"]) if e else float("nan")
        row["fy_gap_median"] = row["fy_ccl_median"] - row["fy_rt_median"]
        per_copy.append(row)
    rows = []
    for i, subj in enumerate(subjects):
        reps = per_copy[i * replicates:(i + 1) * replicates]
        row = {"subject": subj.name, "replicates": replicates}
        for k in reps[0]:
            vals = [r[k] for r in reps]
            row[k] = int(sum(vals)) if isinstance(vals[0], (int, np.integer)) else float(np.mean(vals))
        if replicates > 1:
            for k in PAPER_TARGETS:
                row[f"{k}_sd"] = float(np.std([r[k] for r in reps]))
        rows.append(row)
    return rows


def score(row: dict, targets: dict = PAPER_TARGETS, scales: dict = SCALES) -> float:
    """Sum over the targets of ``((row[k] - target) / scale)^2`` (inf where a metric is NaN)."""
    total = 0.0
    for k, target in targets.items():
        v = float(row[k])
        if not np.isfinite(v):
            return float("inf")
        total += ((v - target) / scales[k]) ** 2
    return total


# ----------------------------------------------------------------------------- the search


def _to_params(u: np.ndarray) -> list[dict]:
    lo = np.array([b[1] for b in SPACE])
    hi = np.array([b[2] for b in SPACE])
    x = lo + np.clip(u, 0.0, 1.0) * (hi - lo)
    return [{name: float(v) for (name, _, _), v in zip(SPACE, row)} for row in x]


def _to_unit(params: dict) -> np.ndarray:
    return np.array([(params[n] - lo) / (hi - lo) for n, lo, hi in SPACE])


def _latin_hypercube(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """``n`` points in ``[0, 1]^d``, one per stratum of every axis."""
    u = (np.arange(n)[:, None] + rng.uniform(size=(n, d))) / n
    for j in range(d):
        u[:, j] = u[rng.permutation(n), j]
    return u


def _candidates(base, params: list[dict], prefix: str):
    return [dataclasses.replace(base, name=f"{prefix}{i:04d}", **p).check() for i, p in enumerate(params)]


def _smoothed_scores(rows: list[dict], k: int = SMOOTH_K) -> np.ndarray:
    """Per candidate, the score of its metrics averaged with its ``k - 1`` nearest evaluated
    neighbours (unit cube): the loop's rates are noisy (a few test dances, the NN's own
    training), neighbours share the trial draws and differ little in parameters, so the mean
    ranks candidates by their expected score better than their own noisy one. Only neighbours
    within :data:`SMOOTH_RADIUS` count."""
    if not rows:
        return np.zeros(0)
    u = np.stack([_to_unit(r) for r in rows])
    m = np.array([[r[t] for t in PAPER_TARGETS] for r in rows], np.float64)
    d = np.linalg.norm(u[:, None, :] - u[None, :, :], axis=-1)
    near = np.argsort(d, axis=1)[:, : min(k, len(rows))]
    close = np.take_along_axis(d, near, 1) <= SMOOTH_RADIUS  # itself always (distance 0)
    mean = np.nansum(m[near] * close[..., None], axis=1) / close.sum(1, keepdims=True)
    return np.array([score(dict(zip(PAPER_TARGETS, row))) for row in mean])


def _ranked(rows: list[dict]) -> list[dict]:
    smooth = _smoothed_scores(rows)
    return [rows[i] for i in np.lexsort((np.array([r["score"] for r in rows]), smooth))]


def _quadratic_features(u: np.ndarray, center: np.ndarray) -> np.ndarray:
    x = u - center
    iu = np.triu_indices(x.shape[1])
    return np.concatenate([np.ones((len(x), 1)), x, (x[:, :, None] * x[:, None, :])[:, iu[0], iu[1]]], 1)


def _surrogate_points(rows: list[dict], n: int, rng: np.random.Generator, *, pool: int = 20000,
                      ridge: float = 1e-2, spread: float = 0.02,
                      min_dist: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` points the response surface predicts best: per target metric a quadratic
    ridge regression on the unit-cube parameters of ``rows`` (the refinement rounds: a local
    region), minimised over ``pool`` points drawn around them (``spread`` in the unit cube; at
    least ``min_dist`` apart). Returns ``(points [n, d], predicted scores [n])``; it averages the
    loop's noise over every evaluated candidate instead of trusting any one."""
    u = np.stack([_to_unit(r) for r in rows])
    m = np.array([[r[t] for t in PAPER_TARGETS] for r in rows], np.float64)
    ok = np.isfinite(m).all(1)
    u, m = u[ok], m[ok]
    center = u.mean(0)
    f = _quadratic_features(u, center)
    scale = np.linalg.norm(f, axis=0) + 1e-12
    fs = f / scale
    coef = np.linalg.solve(fs.T @ fs + ridge * np.eye(fs.shape[1]), fs.T @ m)  # [features, targets]
    # interpolation only: the pool lies near evaluated points (a quadratic extrapolates badly)
    cand = np.clip(u[rng.integers(len(u), size=pool)] + spread * rng.normal(size=(pool, u.shape[1])), 0.0, 1.0)
    pred = (_quadratic_features(cand, center) / scale) @ coef
    scores = np.array([score(dict(zip(PAPER_TARGETS, row))) for row in pred])
    chosen: list[int] = []
    for i in np.argsort(scores):
        if all(np.linalg.norm(cand[i] - cand[j]) >= min_dist for j in chosen):
            chosen.append(int(i))
        if len(chosen) == n:
            break
    return cand[chosen], scores[chosen]


def _round_points(cfg: CalibrationConfig, r: int, rows: list[dict]) -> np.ndarray:
    rng = np.random.default_rng([cfg.seed, r])
    if r == 0:
        return _latin_hypercube(rng, cfg.coarse, len(SPACE))
    parents: list[np.ndarray] = []
    for row in _ranked(rows):  # the best, at least PARENT_DIST apart (not all from one basin)
        x = _to_unit(row)
        if all(np.linalg.norm(x - p) >= PARENT_DIST for p in parents):
            parents.append(x)
        if len(parents) == cfg.parents:
            break
    parents = np.stack(parents)
    n, sigma = cfg.refine[r - 1], cfg.refine_sigma[r - 1]
    pick = parents[np.arange(n) % len(parents)]
    return np.clip(pick + sigma * rng.normal(size=pick.shape), 0.0, 1.0)


def _say(progress: bool, msg: str) -> None:
    if progress:
        print(msg, file=sys.stderr, flush=True)


def _load_state(out: pathlib.Path, cfg: CalibrationConfig, fresh: bool) -> dict:
    path = out / "state.json"
    want = {"version": STATE_VERSION, "config": dataclasses.asdict(cfg)}
    if path.exists() and not fresh:
        try:
            state = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise CalibrationError(f"{path}: unreadable calibration state ({exc}); use fresh=True (--fresh) to start "
                                   "over") from None
        if state.get("version") != STATE_VERSION or state.get("config") != json.loads(json.dumps(want["config"])):
            raise CalibrationError(f"{out} holds a calibration with other settings; use fresh=True (--fresh) or "
                                   "another folder")
        return state
    return {**want, "done": [], "rows": [], "features_md5": _features_md5()}


def _save(out: pathlib.Path, state: dict) -> None:
    files.write_json(out / "state.json", state)
    if state["rows"]:
        cols = list(dict.fromkeys(k for r in state["rows"] for k in r))
        files.write_csv(out / "candidates.csv", state["rows"], cols)


def run_calibration(out="results/calibration", config: CalibrationConfig | None = None, *, progress: bool = True,
                    fresh: bool = False, base=None) -> dict:
    """The calibration (see the module docstring) into ``out``; returns ``calibration.json``'s
    contents.

    Args:
        out: the output folder (created; a file there, or a folder that cannot be written, is a
            one-line ValueError before any work).
        config: the settings (default :class:`CalibrationConfig`).
        progress: progress bars and one line per stage on stderr.
        fresh: start over in a folder holding another calibration (or this one's stages).
        base: the ``sim.Subject`` whose other parameters the candidates keep (default
            ``sim.SUBJECTS["C"]``); A and B of the report are ``sim.SUBJECTS``'.
    """
    import jax

    from danceestim import sim

    cfg = (config or CalibrationConfig()).validate()
    out = pathlib.Path(out)
    _check_out(out)
    state = _load_state(out, cfg, fresh)
    base = base or sim.SUBJECTS["C"]
    t_start = time.perf_counter()
    n_rounds = 1 + len(cfg.refine)
    for r in range(n_rounds):
        tag = f"round{r}"
        if tag in state["done"]:
            continue
        u = _round_points(cfg, r, state["rows"])
        params = _to_params(u)
        t0 = time.perf_counter()
        _say(progress, f"calibrate: {tag}: {len(params)} candidates ({'Latin hypercube' if r == 0 else 'refinement'})")
        rows = evaluate_candidates(_candidates(base, params, f"R{r}_"), jax.random.fold_in(jax.random.key(cfg.seed), r),
                                   train_trials=cfg.loop_train_trials, test_trials=cfg.loop_test_trials,
                                   chunk_size=cfg.chunk_size, progress=progress, replicates=cfg.loop_replicates)
        for i, (p, row) in enumerate(zip(params, rows)):
            state["rows"].append({"round": r, "index": i, **p, **{k: v for k, v in row.items()
                                                                   if k not in ("subject", "replicates")},
                                  "score": score(row)})
        for row, sm in zip(state["rows"], _smoothed_scores(state["rows"])):
            row["smoothed_score"] = float(sm)
        state["done"].append(tag)
        state.setdefault("timings_s", {})[tag] = time.perf_counter() - t0
        _save(out, state)
        best = _ranked(state["rows"])[0]
        _say(progress, f"calibrate: {tag} done in {state['timings_s'][tag]:.0f} s; best so far: smoothed score "
                       f"{best['smoothed_score']:.2f}, own {best['score']:.2f} "
                       f"(round {best['round']} #{best['index']})")

    if "final" not in state["done"]:
        t0 = time.perf_counter()
        # half the finalists from the response surface over the refinement rounds, half the best
        # candidates evaluated (smoothed score)
        local = [r for r in state["rows"] if r["round"] >= 1] or state["rows"]
        d = len(SPACE)
        n_feat = 1 + d + d * (d + 1) // 2
        n_sur = cfg.final // 2 if len(local) >= 1.5 * n_feat else 0  # enough points for a (ridge) quadratic fit
        sur, sur_scores = _surrogate_points(local, n_sur, np.random.default_rng([cfg.seed, 999])) if n_sur else ([], [])
        top = _ranked(state["rows"])[: cfg.final - len(sur)]
        params = _to_params(np.asarray(sur).reshape(-1, len(SPACE))) + [{n: row[n] for n, _, _ in SPACE} for row in top]
        params.append({n: float(getattr(base, n)) for n, _, _ in SPACE})  # the incumbent (see the module docstring)
        state["surrogate_predicted"] = [float(x) for x in sur_scores]
        _say(progress, f"calibrate: final: the best {len(params) - 1} and the incumbent, {cfg.final_replicates} "
                       f"paper run(s) each on "
                       f"{cfg.final_seeds} fresh key(s)")
        per_seed = []
        for j in range(cfg.final_seeds):
            key = jax.random.fold_in(jax.random.key(cfg.seed), 1000 + j)
            per_seed.append(evaluate_candidates(_candidates(base, params, f"F{j}_"), key, train_trials=cfg.train_trials,
                                                test_trials=cfg.test_trials, chunk_size=cfg.chunk_size,
                                                progress=progress, replicates=cfg.final_replicates))
        finals = []
        runs_per = cfg.final_seeds * cfg.final_replicates
        for i, p in enumerate(params):  # ranked by the score of the mean over every run: the expected paper run
            mean = {k: float(np.mean([runs[i][k] for runs in per_seed])) for k in PAPER_TARGETS}
            # the spread of one run: within keys (replicates) and between them
            sd = {k: float(np.sqrt(np.mean([runs[i].get(f"{k}_sd", 0.0) ** 2 + (runs[i][k] - mean[k]) ** 2
                                            for runs in per_seed]))) for k in PAPER_TARGETS}
            finals.append({"params": p, "incumbent": i == len(params) - 1, "metrics": mean, "metrics_sd": sd,
                           "runs": runs_per, "score": score(mean),
                           "mean_key_score": float(np.mean([score(runs[i]) for runs in per_seed])),
                           "per_seed": [{k: runs[i][k] for k in PAPER_TARGETS} for runs in per_seed]})
        state["final"] = sorted(finals, key=lambda x: x["score"])
        state["done"].append("final")
        state.setdefault("timings_s", {})["final"] = time.perf_counter() - t0
        _save(out, state)
        _say(progress, f"calibrate: final done; chosen score {state['final'][0]['score']:.2f}"
                       + (" (the incumbent)" if state["final"][0]["incumbent"] else ""))

    # the report's C is the literal sim/human.py gets (LITERAL_DIGITS decimals): pasted, it dances the report's dances
    chosen = {k: round(v, LITERAL_DIGITS) for k, v in state["final"][0]["params"].items()}
    calibrated_c = dataclasses.replace(base, name="C", **chosen).check()
    if "report" not in state["done"]:
        t0 = time.perf_counter()
        subjects = [sim.SUBJECTS["A"], sim.SUBJECTS["B"], calibrated_c]
        _say(progress, f"calibrate: report: A, B and the calibrated C, the paper's protocol on seed {cfg.report_seed}")
        rows = evaluate_candidates(subjects, jax.random.key(cfg.report_seed), train_trials=cfg.train_trials,
                                   test_trials=cfg.test_trials, chunk_size=cfg.chunk_size, progress=progress)
        state["report"] = rows
        state["done"].append("report")
        state.setdefault("timings_s", {})["report"] = time.perf_counter() - t0
        _save(out, state)
    result = _result(cfg, state, calibrated_c)
    result["timings_s"]["this_call"] = time.perf_counter() - t_start
    files.write_json(out / "calibration.json", result)
    files.write_csv(out / "residuals.csv", result["residuals"])
    files.write_text(out / "calibration.md", _markdown(result))
    return result


def _subject_literal(s) -> str:
    from danceestim.sim.human import _FIELDS

    vals = ", ".join(f"{f}={round(getattr(s, f), LITERAL_DIGITS)!r}" for f in _FIELDS)
    return f"Subject({s.name!r}, {vals})"


def _result(cfg: CalibrationConfig, state: dict, calibrated_c) -> dict:
    report = {r["subject"]: r for r in state["report"]}
    c = report["C"]
    chosen = state["final"][0]
    residuals = [{"target": k, "paper": t, "expected": chosen["metrics"][k], "expected_sd": chosen["metrics_sd"][k],
                  "simulated": c[k], "residual": c[k] - t, "scale": SCALES[k]} for k, t in PAPER_TARGETS.items()]
    checks = {}
    for name in ("A", "B"):
        r = report[name]
        checks[name] = {
            "hmm_rate_method1": r["hmm_rate_method1"], "hmm_rate_method2": r["hmm_rate_method2"],
            "nn_rate_method1": r["nn_rate_method1"], "nn_rate_method2": r["nn_rate_method2"],
            "hmm_ge_nn": bool(r["hmm_rate_method1"] >= r["nn_rate_method1"]
                              and r["hmm_rate_method2"] >= r["nn_rate_method2"]),
            "fy_ccl": [r["fy_ccl_p5"], r["fy_ccl_p95"]], "fy_rt": [r["fy_rt_p5"], r["fy_rt_p95"]],
            "leads_separated": bool(r["fy_rt_p95"] < r["fy_ccl_p5"] or r["fy_ccl_p95"] < r["fy_rt_p5"]),
        }
    return {
        "version": STATE_VERSION, "config": state["config"], "features_md5": state["features_md5"],
        "space": [list(b) for b in SPACE], "targets": PAPER_TARGETS, "scales": SCALES,
        "chosen": state["final"][0], "finalists": state["final"], "subject_c": dataclasses.asdict(calibrated_c),
        "subject_literal": _subject_literal(calibrated_c), "report_seed": cfg.report_seed,
        "report": state["report"], "residuals": residuals, "report_score": score(c), "checks": checks,
        "candidates": len(state["rows"]), "timings_s": dict(state.get("timings_s", {})),
    }


def _markdown(res: dict) -> str:
    from danceestim.metrics import format_table

    lines = ["# Calibration of subject C", "",
             f"{res['candidates']} candidates in the loop (calibration seed {res['config']['seed']}, each one paper "
             f"run per replicate: {res['config']['loop_replicates']}), the best {len(res['finalists']) - 1} re-run "
             f"{res['chosen']['runs']} times each on fresh calibration keys (with them the incumbent C, the one the "
             f"search started from{': it won' if res['chosen'].get('incumbent') else ''}); report on seed "
             f"{res['report_seed']} "
             f"(exactly `danceestim paper --seed {res['report_seed']}`'s dances). features.py md5 "
             f"{res['features_md5']}.", "",
             "## Subject C: paper vs simulated", "",
             f"expected: the chosen C's mean over its {res['chosen']['runs']} final runs (sd: of one run); simulated: "
             f"the report seed's single run; residual: simulated - paper.", "",
             format_table([{k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items()}
                           for r in res["residuals"]],
                          ["target", "paper", "expected", "expected_sd", "simulated", "residual", "scale"]),
             "", f"Score (sum of squared scaled residuals): expected {res['chosen']['score']:.2f}, report seed "
             f"{res['report_score']:.2f}", "",
             "## Subjects A and B (checked, not fitted)", ""]
    rows = [{"subject": n, **{k: (round(v, 2) if isinstance(v, float) else v) for k, v in c.items()
                              if not isinstance(v, list)},
             "fy_ccl": "{:.1f}..{:.1f}".format(*c["fy_ccl"]), "fy_rt": "{:.1f}..{:.1f}".format(*c["fy_rt"])}
            for n, c in res["checks"].items()]
    lines.append(format_table(rows, list(rows[0])))
    lines += ["", "## Calibrated C", "", "```python", res["subject_literal"], "```", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line


def _error(msg) -> None:
    text = " ".join(str(msg).split()) or type(msg).__name__
    print(f"danceestim calibrate: error: {text}", file=sys.stderr, flush=True)


def _check_out(out) -> None:
    """``--out`` is a folder that takes files (created if missing; a RunError otherwise)."""
    from danceestim.experiments import runs

    path = pathlib.Path(out)
    if path.exists() and not path.is_dir():
        raise CalibrationError(f"--out {out} is a file: the calibration writes a folder; choose another --out")
    runs.check_writable(path)


def command(args) -> int:
    """``danceestim calibrate`` for options parsed by :func:`experiments.parser.calibrate_parser`
    (or the ``calibrate`` command of the CLI's parser): exit status 0; 2 with one line on
    stderr for bad settings (checked before any work), an ``--out`` that is a file or cannot be
    written, or a folder holding another calibration; 1 with one line for a file system failure
    during the run. The settings: the defaults, then ``--set``, then the options that name a
    setting (``--coarse 8`` is ``--set coarse=8``)."""
    from danceestim.experiments import settings

    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(CalibrationConfig)
             if getattr(args, f.name, None) is not None}
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
    try:
        cfg = settings.apply_overrides(CalibrationConfig(), args.overrides, validate=False)
        cfg = dataclasses.replace(cfg, **given).validate()
    except (TypeError, ValueError) as exc:
        _error(exc)
        return 2
    if args.show_config:
        return settings.print_config(cfg)
    if args.list_keys:
        return settings.print_keys("calibrate", cfg)
    try:
        res = run_calibration(args.out, cfg, progress=not args.quiet, fresh=args.fresh)
    except ValueError as exc:  # CalibrationError, RunError: the folder cannot take this calibration
        _error(exc)
        return 2
    except OSError as exc:  # the file system failed during the run; the stages done so far are kept
        _error(f"{exc}; the finished stages are kept in {args.out}: rerun the same command to resume")
        return 1
    if not args.quiet:
        print(_markdown(res))
    return 0


def main(argv: Sequence[str] | None = None, *, program: bool = False) -> int:
    """``python -m danceestim.experiments.calibrate ARGS`` (the same options and exit statuses
    as ``danceestim calibrate``: :func:`command`). ``program``: this call owns the process, which
    it sets up once the options are parsed (``experiments.startup.set_up_process``, as the
    ``danceestim`` script does)."""
    from danceestim.experiments.parser import calibrate_parser

    args = calibrate_parser().parse_args(argv)
    if program:
        from danceestim.experiments.startup import set_up_process

        set_up_process(compile_cache=not args.no_compile_cache)
    return command(args)


if __name__ == "__main__":
    sys.exit(main(program=True))
