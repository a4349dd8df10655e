"""The Step Estimator (paper Fig. 4): Feature Extractor -> Calculator -> Evaluator.

* Calculator: one left-to-right GMM-HMM per waltz transition (12), trained with
  :func:`~danceestim.hmm.init_paper` + :func:`~danceestim.hmm.baum_welch` in one compiled
  call (all transitions, and all subjects when fitted per subject). Reference probability of
  eq. 13 in log space: ``log P_k = log P(O | lambda_k) + log sum_{l=1..L} P(q(T) = s_{N-L+l} | O)``.
* Evaluator (eqs. 1-3) in log space: output the best candidate if
  ``log P_kmax - log P_k2nd > log kappa``, else STOP. A previous step with a single candidate
  would be decided by the rules alone (no waltz step has one: K is 2 or 3).

``kappa`` and ``L`` are applied after scoring: one scoring pass gives the final-state
posterior over all N states, from which every L follows (a reverse cumulative logsumexp), so
changing them needs no retraining and scoring a grid of them costs one pass.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from danceestim import hmm
from danceestim.hmm import _checks as hmm_checks
from danceestim.data import Dataset, FormatError, Transitions, load_npz, save_npz
from danceestim.features import windows_for
from danceestim.knowledge import N_TRANSITIONS, STOP, WALTZ, Step, candidate_table
from danceestim.validation import check_float_dtype, check_int, check_int_array, check_real, is_concrete

__all__ = ["EstimatorConfig", "StepEstimator", "evaluate", "decide", "FORMAT_VERSION"]

FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Hyperparameters of the HMM step estimator (defaults: see README, "Defaults")."""

    n_segments: int = 8  # T
    n_states: int | None = None  # N; None = T (the paper's initialisation)
    n_mix: int = 2  # M
    t_effective: float = 0.3  # seconds of data before the boundary
    offset: float = 0.0  # window end relative to the boundary (s)
    kappa: float = 2.0
    n_last: int = 4  # L
    cov_floor: float = 1e-2
    n_iter: int = 20
    seed: int = 0  # only for init_left_to_right when N != T
    discriminative_steps: int = 0  # > 0: MMI-style fine-tuning after Baum-Welch (beyond the paper)
    discriminative_lr: float = 1e-2
    discriminative_gen_weight: float = 1.0

    def validate(self) -> "EstimatorConfig":
        """Check every field's type and range, and their combinations; returns ``self``."""
        check_int("n_segments", self.n_segments, lo=1)
        if self.n_states is not None:
            check_int("n_states", self.n_states, lo=1)
        check_int("n_mix", self.n_mix, lo=1)
        check_real("t_effective", self.t_effective, lo=0.0, lo_open=True)
        check_real("offset", self.offset)
        check_real("kappa", self.kappa, lo=1.0)
        check_int("n_last", self.n_last, lo=1, hi=self.states)
        check_real("cov_floor", self.cov_floor, lo=0.0, lo_open=True)
        check_int("n_iter", self.n_iter, lo=1)
        check_int("seed", self.seed, lo=0)
        check_int("discriminative_steps", self.discriminative_steps, lo=0)
        check_real("discriminative_lr", self.discriminative_lr, lo=0.0, lo_open=True)
        check_real("discriminative_gen_weight", self.discriminative_gen_weight, lo=0.0)
        return self

    @property
    def states(self) -> int:
        return self.n_segments if self.n_states is None else self.n_states


def check_kappa(kappa) -> np.ndarray:
    """kappa (scalar or 1-D grid) as float64; each a real number >= 1."""
    if isinstance(kappa, (str, bytes)) or np.asarray(kappa).dtype.kind not in "iuf":
        raise TypeError(f"kappa must be a real number >= 1 or an array of them, got {kappa!r}")
    k = np.asarray(kappa, np.float64)
    if k.ndim > 1 or k.size == 0:
        raise ValueError(f"kappa must be a scalar or a non-empty 1-D grid, got shape {k.shape}")
    if not np.all(np.isfinite(k)) or np.any(k < 1):
        raise ValueError(f"kappa must be >= 1 (a ratio of the two best probabilities), got {kappa}")
    return k


def check_l(n_last, n_states) -> np.ndarray:
    """L (scalar or 1-D grid) as int64; each an integer in 1..N."""
    l_ = np.asarray(n_last)
    if l_.dtype.kind not in "iu":
        raise TypeError(f"L (n_last) must be an integer in 1..N={n_states} or an array of them, got {n_last!r}")
    if l_.ndim > 1 or l_.size == 0 or np.any(l_ < 1) or np.any(l_ > n_states):
        raise ValueError(f"L must be an integer in 1..N={n_states}, got {n_last}")
    return l_.astype(np.int64)


def evaluate(log_p, valid, log_kappa):
    """Evaluator (eqs. 1-3) on candidate log reference probabilities.

    Args:
        log_p: ``[..., K]`` log P_k (``-inf`` allowed).
        valid: ``[..., K]`` which candidates exist.
        log_kappa: scalar or broadcastable threshold ``log kappa >= 0``.

    Returns:
        ``[...]`` int32: index of the chosen candidate, or ``-1`` for STOP. A lone valid
        candidate is chosen by the rules alone; all-``-inf`` scores are a STOP.
    """
    if is_concrete(log_p) and np.any(np.isnan(np.asarray(log_p))):
        raise ValueError("log_p contains NaN (reference log-probabilities are finite or -inf)")
    log_p = jnp.where(valid, log_p, -jnp.inf)
    order = jnp.argsort(-log_p, axis=-1)
    top = jnp.take_along_axis(log_p, order[..., :1], -1)[..., 0]
    second = jnp.take_along_axis(log_p, order[..., 1:2], -1)[..., 0] if log_p.shape[-1] > 1 else jnp.full_like(top, -jnp.inf)
    n_valid = jnp.sum(valid, axis=-1)
    finite_top = jnp.isfinite(top)
    # margin: +inf if the runner-up is impossible; guarded so -inf - -inf never appears.
    margin = jnp.where(jnp.isfinite(second), top - jnp.where(jnp.isfinite(second), second, 0.0), jnp.inf)
    confident = finite_top & (margin > log_kappa)
    choose = (n_valid == 1) | confident
    return jnp.where(choose & (n_valid > 0), order[..., 0], -1).astype(jnp.int32)


def decide(log_p, prev, log_kappa):
    """Evaluator over previous steps: ``log_p [B, K_max]`` in candidate order -> next step or -1."""
    _, next_step, valid = candidate_table()
    prev = jnp.asarray(prev)
    log_p = jnp.asarray(log_p)
    cand_valid = jnp.broadcast_to(jnp.asarray(valid)[prev], log_p.shape)  # leading axes: L grid
    cand_step = jnp.broadcast_to(jnp.asarray(next_step)[prev], log_p.shape)
    choice = evaluate(log_p, cand_valid, log_kappa)
    steps = jnp.take_along_axis(cand_step, jnp.maximum(choice, 0)[..., None], -1)[..., 0]
    return jnp.where(choice >= 0, steps, int(STOP))


@jax.jit
def _score_tail(params, windows):
    """log P(O|lambda_k) + log sum of the last l final-state posteriors, for every l: [B, 12, N]."""
    expand = windows.reshape(windows.shape[:1] + (1,) * len(params.batch_shape) + windows.shape[1:])
    ll, log_post = hmm.inference._final_log_post_jit(params, expand, None)
    # reverse cumulative logsumexp: tail[..., l-1] = log sum_{i >= N-l} post_i
    rev = jnp.flip(log_post, -1)
    tail = jax.lax.cumlogsumexp(rev, axis=rev.ndim - 1)
    return ll[..., None] + tail


def _gather_candidates(tail_l, prev):
    """``tail_l [B, 12]`` -> ``[B, K_max]`` in each previous step's candidate order."""
    model_idx, _, valid = candidate_table()
    idx = jnp.asarray(model_idx)[prev]
    out = jnp.take_along_axis(tail_l, idx, axis=-1)
    return jnp.where(jnp.asarray(valid)[prev], out, -jnp.inf)


class StepEstimator:
    """The paper's HMM step estimator.

    ``fit(dataset)`` trains the 12 transition models (pooled over subjects, or one set per
    subject with ``by_subject=True``); ``estimate(prev, windows)`` decides the next steps.
    """

    name = "hmm"

    def __init__(self, config: EstimatorConfig | None = None, **overrides):
        cfg = config or EstimatorConfig()
        self.config = dataclasses.replace(cfg, **overrides).validate()
        self.params: hmm.HMMParams | None = None
        self.subjects: tuple[int, ...] | None = None  # subject ids when fitted per subject
        self.train_loglik: np.ndarray | None = None

    # ------------------------------------------------------------------ training
    def windows(self, dataset: Dataset, table: Transitions) -> np.ndarray:
        c = self.config
        return windows_for(dataset, table, t_effective=c.t_effective, n_segments=c.n_segments, offset=c.offset)

    def training_set(self, dataset: Dataset, table: Transitions | None = None) -> np.ndarray:
        """``[12, V, T, D]`` training windows, V = the smallest count over transitions."""
        table = dataset.transitions() if table is None else table
        obs = self.windows(dataset, table)
        idx = [np.flatnonzero((table.prev == t.prev) & (table.next == t.next)) for t in WALTZ]
        v = min(len(i) for i in idx)
        missing = [str(t) for t, i in zip(WALTZ, idx) if len(i) == 0]
        if missing:
            raise ValueError(f"no training windows for transitions {', '.join(missing)}")
        if v < self.config.n_mix:
            raise ValueError(f"need at least M={self.config.n_mix} training windows per transition, smallest has {v}")
        return np.stack([obs[i[:v]] for i in idx])

    def fit(self, dataset: Dataset, *, by_subject: bool = False) -> "StepEstimator":
        table = dataset.transitions()
        if by_subject:
            subs = tuple(int(s) for s in np.unique(table.subject))
            sets = [self.training_set(dataset, table.select(table.subject == s)) for s in subs]
            v = min(s.shape[1] for s in sets)
            train = np.stack([s[:, :v] for s in sets])  # [S, 12, V, T, D]
            self.subjects = subs
        else:
            train = self.training_set(dataset, table)
            self.subjects = None
        self.fit_windows(train)
        return self

    def fit_windows(self, train) -> "StepEstimator":
        """Train from ready windows ``[..., 12, V, T, D]`` (one compiled call for all)."""
        c = self.config
        check_float_dtype("training windows", train)
        hmm_checks.check_obs_values(train, None, np.float32, what="training windows")
        train = np.asarray(train, np.float32)
        if train.ndim < 4 or train.shape[-4] != N_TRANSITIONS or train.shape[-2] != c.n_segments:
            raise ValueError(f"training windows must be [..., 12, V, T={c.n_segments}, D], got {train.shape}")
        if c.n_states is None or c.n_states == c.n_segments:
            p0 = hmm.init_paper(train, c.n_mix, cov_floor=c.cov_floor)
        else:
            p0 = hmm.init_left_to_right(train, None, c.n_states, c.n_mix, key=jax.random.key(c.seed), cov_floor=c.cov_floor)
        params, ll = hmm.baum_welch(p0, train, n_iter=c.n_iter, cov_floor=c.cov_floor)
        self.params, self.train_loglik = params, np.asarray(ll)
        self.discriminative_loss = None
        if c.discriminative_steps > 0:
            from danceestim.discriminative import fine_tune

            self.params, loss = fine_tune(
                params, train, n_last=c.n_last, n_steps=c.discriminative_steps, learning_rate=c.discriminative_lr,
                cov_floor=c.cov_floor, gen_weight=c.discriminative_gen_weight,
            )
            self.discriminative_loss = np.asarray(loss)
        return self

    # ------------------------------------------------------------------ scoring
    def _check_ready(self):
        """The fitted state is usable: models exist and match the config (also after a user
        replaced ``params`` or loaded a file)."""
        if self.params is None:
            raise ValueError("this StepEstimator is not fitted: call fit() or load() first")
        hmm_checks.check_params(self.params, what="StepEstimator.params")
        want = (N_TRANSITIONS,) if self.subjects is None else (len(self.subjects), N_TRANSITIONS)
        if self.params.batch_shape != want:
            who = "pooled" if self.subjects is None else f"fitted per subject ({len(self.subjects)} subjects)"
            raise ValueError(
                f"StepEstimator.params must hold {want} models ({who}: one per waltz transition), "
                f"got batch shape {self.params.batch_shape}"
            )
        if self.params.n_states != self.config.states:
            raise ValueError(
                f"StepEstimator.params have N={self.params.n_states} states but the config says N={self.config.states}"
            )

    def _check_inputs(self, prev, windows, subject):
        c = self.config
        shape = np.shape(windows)
        if len(shape) != 3 or shape[1:] != (c.n_segments, self.params.n_features):
            raise ValueError(
                f"windows must have shape [B, T={c.n_segments}, D={self.params.n_features}], got {tuple(shape)}"
            )
        check_float_dtype("windows", windows)
        hmm_checks.check_obs_values(windows, None, self.params.dtype, what="windows")
        windows = np.asarray(windows, np.float32)
        b = shape[0]
        if np.asarray(prev).dtype.kind in "OUS":
            prev = np.asarray([Step.parse(p) for p in np.atleast_1d(prev)], np.int64).reshape(np.shape(prev))
        ph = check_int_array("prev", prev)
        if ph is not None and ph.size and (ph.min() < 0 or ph.max() >= len(Step)):
            raise ValueError(
                f"unknown previous step in prev: {sorted(set(ph[(ph < 0) | (ph >= len(Step))].tolist()))[:5]} "
                f"(Step values are 0..{len(Step) - 1}: {', '.join(s_.name for s_ in Step)})"
            )
        try:
            prev = np.broadcast_to(np.asarray(prev, np.int64), (b,))
        except ValueError:
            raise ValueError(f"prev of shape {np.shape(prev)} does not match B={b} windows") from None
        if self.subjects is not None:
            if subject is None:
                raise ValueError("this estimator was fitted per subject: pass subject=")
            check_int_array("subject", subject)
            try:
                subject = np.broadcast_to(np.asarray(subject, np.int64), (b,))
            except ValueError:
                raise ValueError(f"subject of shape {np.shape(subject)} does not match B={b} windows") from None
            unknown = set(np.unique(subject).tolist()) - set(self.subjects)
            if unknown:
                raise ValueError(f"no models for subject(s) {sorted(unknown)}; fitted: {list(self.subjects)}")
        return prev, windows, subject

    def _tail(self, windows, subject):
        """[B, 12, N] for each window against its own (subject's) models."""
        tail = _score_tail(self.params, jnp.asarray(windows))
        hmm_checks.check_scores_finite(tail[..., -1], what="windows")  # L = N: the log-likelihood itself
        if self.subjects is None:
            return tail
        # params [S, 12]: tail is [B, S, 12, N]; pick each window's subject.
        pos = np.searchsorted(np.asarray(self.subjects), subject)
        return tail[jnp.arange(tail.shape[0]), jnp.asarray(pos)]

    def reference_log_probs(self, prev, windows, *, n_last=None, subject=None) -> np.ndarray:
        """log P_k (eq. 13) of every candidate of ``prev``: ``[B, K_max]`` (``-inf`` = none).

        With ``n_last`` an array of L values, returns ``[len(L), B, K_max]`` from one pass.
        """
        self._check_ready()
        prev, windows, subject = self._check_inputs(prev, windows, subject)
        return self._reference_log_probs(prev, windows, n_last, subject)

    def _reference_log_probs(self, prev, windows, n_last, subject):
        """:meth:`reference_log_probs` on inputs already checked by ``_check_inputs``."""
        ls = check_l(self.config.n_last if n_last is None else n_last, self.params.n_states)
        tail = self._tail(windows, subject)
        out = jnp.stack([_gather_candidates(tail[..., int(l) - 1], jnp.asarray(prev)) for l in np.atleast_1d(ls)])
        return np.asarray(out if np.ndim(ls) else out[0])

    def estimate(self, prev, windows, *, kappa=None, n_last=None, subject=None) -> np.ndarray:
        """Decide the next step of each window: Step values, or -1 (STOP). ``[B]``.

        ``kappa`` / ``n_last`` may be arrays: the result is then ``[len(L), len(kappa), B]``.
        """
        self._check_ready()
        prev_arr, windows, subject = self._check_inputs(prev, windows, subject)
        kap = check_kappa(self.config.kappa if kappa is None else kappa)
        lp = self._reference_log_probs(prev_arr, windows, n_last, subject)
        lk = jnp.asarray(np.log(kap), jnp.float32)
        if np.ndim(kap):
            out = jax.vmap(lambda k: decide(lp, prev_arr, k), out_axes=-2)(lk)  # [..., nk, B]
        else:
            out = decide(lp, prev_arr, lk)
        return np.asarray(out)

    def predict(self, dataset: Dataset, table: Transitions | None = None, **kw) -> np.ndarray:
        """Decisions for every transition of ``dataset`` (the methods' common interface)."""
        table = dataset.transitions() if table is None else table
        subject = table.subject if self.subjects is not None else None
        return self.estimate(table.prev, self.windows(dataset, table), subject=subject, **kw)

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Write the fitted estimator (config, subjects, models) to an npz file, atomically."""
        self._check_ready()
        header = dict(version=FORMAT_VERSION, config=dataclasses.asdict(self.config),
                      subjects=None if self.subjects is None else list(self.subjects), max_jump=self.params.max_jump)
        arrays = {name: np.asarray(getattr(self.params, name)) for name in PARAM_LEAVES}
        save_npz(path, header, arrays, kind="estimator")

    @classmethod
    def load(cls, path) -> "StepEstimator":
        """Read a file written by :meth:`save`; every problem is a :class:`FormatError` naming it.

        The config, the subject ids and the models are validated as if they had been passed in
        by hand (finite, normalised, band respected, 12 models per subject, N matching).
        """
        header, z = load_npz(path, FORMAT_VERSION, "estimator", required=PARAM_LEAVES)
        try:
            cfg = header["config"]
            if not isinstance(cfg, dict):
                raise TypeError(f"config must be a JSON object, got {type(cfg).__name__}")
            known = {f.name for f in dataclasses.fields(EstimatorConfig)}
            unknown = sorted(set(cfg) - known)
            if unknown:
                raise ValueError(f"unknown config fields {unknown}")
            est = cls(EstimatorConfig(**cfg))
            subjects = header["subjects"]
            if subjects is not None:
                if not isinstance(subjects, list) or not subjects:
                    raise TypeError(f"subjects must be null or a non-empty list of ids, got {subjects!r}")
                for s_ in subjects:
                    check_int("subject id", s_, lo=0)
                if len(set(subjects)) != len(subjects) or subjects != sorted(subjects):
                    raise ValueError(f"subjects must be sorted unique ids, got {subjects}")
            est.params = hmm.HMMParams(**{k: jnp.asarray(z[k]) for k in PARAM_LEAVES},
                                       max_jump=check_int("max_jump", header["max_jump"], lo=0))
            est.subjects = None if subjects is None else tuple(int(s_) for s_ in subjects)
            est._check_ready()
        except FormatError:
            raise
        except (TypeError, ValueError) as exc:
            raise FormatError(f"{path}: not a valid estimator file: {exc}") from None
        return est


PARAM_LEAVES = ("log_init", "log_trans", "log_weights", "means", "chol")
