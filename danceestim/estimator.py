"""The Step Estimator (paper Fig. 4): Feature Extractor -> Calculator -> Evaluator.

One left-to-right GMM-HMM per waltz transition (12), trained with
:func:`~danceestim.hmm.init_paper` + :func:`~danceestim.hmm.baum_welch` in one compiled call
(all transitions, and all subjects when fitted per subject); the Calculator's eq. 13
(:mod:`danceestim.calculator`) and the Evaluator's kappa rule (:mod:`danceestim.evaluator`).

Fitted state is data: :class:`EstimatorState` is a frozen, registered pytree (models, subject
ids, training traces; the config as static metadata). The functions are functions:

* :func:`training_set` ``(config, dataset) -> windows [(S,) 12, V, T, D]`` (the one place
  that stacks training windows per transition and per subject);
* :func:`fit` ``(config, windows, *, subjects=None) -> EstimatorState``;
* :func:`estimate` ``(state, prev, window, *, kappa, n_last, subject=None) -> decision``, pure
  and traceable for one window, kappa and L as data (``jit``, ``vmap`` over windows, use inside
  a ``lax.scan``); :func:`subject_models` picks a subject's 12 models.

:class:`StepEstimator` is the convenience over them: ``fit(dataset)``, batched and validated
``estimate``/``reference_log_probs`` over grids of kappa x L from one scoring pass, ``predict``,
``save``/``load`` (the whole state round-trips).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, Shaped

from danceestim import hmm, online
from danceestim.calculator import bucket_size, candidate_log_probs, reference_log_probs, tails_for_windows
from danceestim.data import Dataset, FormatError, Transitions, load_npz, save_npz
from danceestim.discriminative import fine_tune
from danceestim.evaluator import check_kappa, check_l, decide, evaluate
from danceestim.features import windows_for
from danceestim.knowledge import N_TRANSITIONS, WALTZ, Step
from danceestim.shapes import ArrayLike
from danceestim.validation import as_array, check_float_dtype, check_int, check_int_array, check_real

__all__ = [
    "EstimatorConfig",
    "EstimatorState",
    "StepEstimator",
    "training_set",
    "fit",
    "estimate",
    "decide_grid",
    "subject_models",
    "subject_positions",
    "evaluate",
    "decide",
    "check_kappa",
    "check_l",
    "FORMAT_VERSION",
]

FORMAT_VERSION = 2  # 2: the whole fitted state (training traces too)
PARAM_LEAVES = ("log_init", "log_trans", "log_weights", "means", "chol")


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
    cov_floor: float = hmm.DEFAULT_COV_FLOOR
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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EstimatorState:
    """The fitted HMM Step Estimator, as a pytree (arrays are leaves, the config is static).

    Attributes:
        params: the transition models, batch ``[12]`` (pooled) or ``[S, 12]`` (per subject),
            in ``WALTZ`` order.
        subjects: ``[S]`` sorted subject ids of the ``S`` axis, or ``None`` (pooled).
        train_loglik: ``[..., 12, n_iter]`` Baum-Welch training log-likelihood trace.
        discriminative_loss: ``[..., steps]`` MMI fine-tuning loss trace, or ``None``.
        config: the :class:`EstimatorConfig` it was fitted with (static metadata).
    """

    # Leaves are typed Any: JAX's tree utilities put non-array values in them (shapes above).
    params: Any
    subjects: Any
    train_loglik: Any
    discriminative_loss: Any
    config: EstimatorConfig = dataclasses.field(metadata=dict(static=True))


def training_set(config: EstimatorConfig, dataset: Dataset, table: Transitions | None = None, *,
                 by_subject: bool = False) -> tuple[np.ndarray, tuple[int, ...] | None]:
    """Training windows of every transition: ``([12, V, T, D] or [S, 12, V, T, D], subjects)``.

    V is the smallest count over the transitions (and subjects); each transition needs at
    least M windows. ``subjects`` is the sorted tuple of subject ids (``None`` when pooled).
    """
    table = dataset.transitions() if table is None else table
    obs = windows_for(dataset, table, t_effective=config.t_effective, n_segments=config.n_segments,
                      offset=config.offset)

    def per_transition(sel, who):
        idx = [np.flatnonzero(sel & (table.prev == t.prev) & (table.next == t.next)) for t in WALTZ]
        missing = [str(t) for t, i in zip(WALTZ, idx) if len(i) == 0]
        if missing:
            raise ValueError(f"no training windows{who} for transitions {', '.join(missing)}")
        v = min(len(i) for i in idx)
        if v < config.n_mix:
            raise ValueError(f"need at least M={config.n_mix} training windows per transition{who}, smallest has {v}")
        return idx, v

    if not by_subject:
        idx, v = per_transition(np.ones(len(table), bool), "")
        return np.stack([obs[i[:v]] for i in idx]), None
    subjects = tuple(int(s) for s in np.unique(table.subject))
    sets = [per_transition(table.subject == s, f" of subject {s}") for s in subjects]
    v = min(v_ for _, v_ in sets)
    return np.stack([np.stack([obs[i[:v]] for i in idx]) for idx, _ in sets]), subjects


def fit(config: EstimatorConfig, windows: Float[ArrayLike, "*S 12 V T D"], *,
        subjects: tuple[int, ...] | None = None) -> EstimatorState:
    """Train the 12 transition models (of every subject) from ready windows, in one call each
    for initialisation, Baum-Welch and (if configured) MMI fine-tuning.

    Args:
        config: hyperparameters (validated).
        windows: ``[12, V, T, D]`` pooled, or ``[S, 12, V, T, D]`` per subject.
        subjects: the ``S`` subject ids (sorted, unique); default ``0..S-1`` for 5-D windows.
    """
    c = config.validate()
    check_float_dtype("training windows", windows)
    shape = np.shape(windows)
    if len(shape) not in (4, 5) or shape[-4] != N_TRANSITIONS or shape[-2] != c.n_segments:
        raise ValueError(f"training windows must be [(S,) 12, V, T={c.n_segments}, D], got {tuple(shape)}")
    hmm.check_obs_values(windows, None, np.float32, what="training windows")
    train = np.asarray(windows, np.float32)
    if len(shape) == 5:
        subjects = tuple(range(shape[0])) if subjects is None else tuple(subjects)
        for s_ in subjects:
            check_int("subject id", s_, lo=0)
        if len(subjects) != shape[0] or list(subjects) != sorted(set(subjects)):
            raise ValueError(f"subjects must be {shape[0]} sorted unique ids, got {subjects}")
    elif subjects is not None:
        raise ValueError("subjects given but the windows are pooled ([12, V, T, D])")
    if c.states == c.n_segments:
        p0 = hmm.init_paper(train, c.n_mix, cov_floor=c.cov_floor)
    else:
        p0 = hmm.init_left_to_right(train, None, c.states, c.n_mix, key=jax.random.key(c.seed), cov_floor=c.cov_floor)
    # host level: the models split over every local device (the same numbers on any of them)
    params, ll = hmm.baum_welch(p0, train, n_iter=c.n_iter, cov_floor=c.cov_floor, devices="local")
    loss = None
    if c.discriminative_steps > 0:
        params, loss = fine_tune(params, train, n_last=c.n_last, n_steps=c.discriminative_steps,
                                 learning_rate=c.discriminative_lr, cov_floor=c.cov_floor,
                                 gen_weight=c.discriminative_gen_weight)
    subj = None if subjects is None else jnp.asarray(subjects, jnp.int32)
    return EstimatorState(params=params, subjects=subj, train_loglik=ll, discriminative_loss=loss, config=c)


def subject_positions(subjects: Int[ArrayLike, " S"], subject: Int[ArrayLike, "..."]) -> Int[Array, "..."]:
    """Position of each ``subject`` id on the sorted ``subjects`` axis (traceable; the one
    per-subject pick of the estimator, the sweep and the online estimator)."""
    return jnp.searchsorted(jnp.asarray(subjects), jnp.asarray(subject))


def subject_models(state: EstimatorState, subject: Int[ArrayLike, ""] | int | None = None) -> hmm.HMMParams:
    """The 12 models a window of ``subject`` is scored against (batch ``[12]``); traceable."""
    if state.subjects is None:
        return state.params
    pos = subject_positions(state.subjects, subject)
    return jax.tree.map(lambda x: x[pos], state.params)


def estimate(state: EstimatorState, prev: Int[ArrayLike, ""] | int, window: Float[Array, "T D"], *,
             kappa: Float[ArrayLike, ""] | float, n_last: Int[ArrayLike, ""] | int,
             subject: Int[ArrayLike, ""] | int | None = None) -> Int[Array, ""]:
    """Decide one window: the next step (a Step value) or -1 (STOP). Pure and traceable.

    ``kappa`` and ``n_last`` are data (one compiled program serves any); inputs are not
    validated (``StepEstimator.estimate`` validates batches; the online estimator its stream).
    """
    lp = reference_log_probs(subject_models(state, subject), prev, window, n_last)
    return decide(lp, prev, jnp.log(jnp.asarray(kappa, lp.dtype)))


@jax.jit
def decide_grid(tails: Float[Array, "B 12 N"], prev: Int[Array, " B"], n_last: Int[Array, " nL"],
                log_kappa: Float[Array, " nk"]) -> tuple[Int[Array, "nL nk B"], Float[Array, "nL B K"]]:
    """The Calculator's candidates and the Evaluator for a grid of L and kappa from one scoring
    pass: ``tails [B, 12, N]`` (``calculator.tails_for_windows``), ``prev [B]``, L grid
    ``[nL]``, ``log kappa [nk]`` -> decisions ``[nL, nk, B]`` and reference log-probabilities
    ``[nL, B, K]``. The estimator's and the sweep's one decision grid (vmap it over more axes)."""
    lp = jax.vmap(lambda l_: jax.vmap(candidate_log_probs, (0, 0, None))(tails, prev, l_))(n_last)
    dec = jax.vmap(lambda k: decide(lp, prev[None], k), out_axes=1)(log_kappa)
    return dec, lp


def _check_subject_names(names, subjects) -> tuple[str, ...] | None:
    """``names`` (None, or distinct non-empty strings, one per id up to the largest of
    ``subjects``) as a tuple."""
    if names is None:
        return None
    if isinstance(names, str) or not isinstance(names, (list, tuple)):
        raise TypeError(f"subject_names must be a list of names, got {type(names).__name__}")
    if not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names):
        raise ValueError(f"subject_names must be distinct non-empty strings, got {list(names)!r}")
    if subjects is not None and len(subjects) and max(subjects) >= len(names):
        raise ValueError(f"subject_names {list(names)} name ids 0..{len(names) - 1}, but the models include "
                         f"subject id {max(subjects)}")
    return tuple(names)


class StepEstimator:
    """The paper's HMM step estimator: a thin, validating convenience over
    :func:`training_set`, :func:`fit` and :func:`estimate`.

    ``fit(dataset)`` trains the 12 transition models (pooled over subjects, or one set per
    subject with ``by_subject=True``); ``estimate(prev, windows)`` decides the next steps. The
    fitted state is :attr:`state` (an :class:`EstimatorState`); ``params``, ``subjects``,
    ``train_loglik`` and ``discriminative_loss`` read it.
    """

    name = "hmm"

    def __init__(self, config: EstimatorConfig | None = None, **overrides):
        cfg = EstimatorConfig() if config is None else config
        if not isinstance(cfg, EstimatorConfig):
            raise TypeError(f"config must be an EstimatorConfig, got {type(cfg).__name__}")
        known = [f.name for f in dataclasses.fields(EstimatorConfig)]
        unknown = sorted(set(overrides) - set(known))
        if unknown:
            raise TypeError(f"unknown EstimatorConfig field(s) {', '.join(unknown)}; the fields are {', '.join(known)}")
        self.config = dataclasses.replace(cfg, **overrides).validate()
        self.state: EstimatorState | None = None
        self.subject_names: tuple[str, ...] | None = None
        """The leaders' names behind the subject ids (``subject_names[i]`` is id ``i``'s), or
        ``None``: set by :meth:`fit` from the dataset, saved inside the model file; a
        per-subject estimator's :meth:`predict` matches a dataset's leaders to models by them."""

    @classmethod
    def from_state(cls, state: EstimatorState) -> "StepEstimator":
        est = cls(state.config)
        est.state = state
        est._check_ready()
        return est

    # ------------------------------------------------------------------ fitted state
    @property
    def params(self) -> hmm.HMMParams | None:
        return None if self.state is None else self.state.params

    @params.setter
    def params(self, value) -> None:  # replacing the models keeps the rest; checked on use
        if self.state is None:
            self.state = EstimatorState(value, None, jnp.zeros((0,)), None, self.config)
        else:
            self.state = dataclasses.replace(self.state, params=value)

    @property
    def subjects(self) -> tuple[int, ...] | None:
        if self.state is None or self.state.subjects is None:
            return None
        return tuple(int(s) for s in np.asarray(self.state.subjects))

    @subjects.setter
    def subjects(self, value) -> None:
        subj = None if value is None else jnp.asarray(value, jnp.int32)
        if self.state is None:
            self.state = EstimatorState(None, subj, jnp.zeros((0,)), None, self.config)
        else:
            self.state = dataclasses.replace(self.state, subjects=subj)

    @property
    def train_loglik(self) -> np.ndarray | None:
        return None if self.state is None else np.asarray(self.state.train_loglik)

    @property
    def discriminative_loss(self) -> np.ndarray | None:
        if self.state is None or self.state.discriminative_loss is None:
            return None
        return np.asarray(self.state.discriminative_loss)

    # ------------------------------------------------------------------ training
    def windows(self, dataset: Dataset, table: Transitions) -> Float[np.ndarray, "B T D"]:
        """Feature Extractor with this config: ``[B, T, D]`` windows of the table's transitions."""
        c = self.config
        return windows_for(dataset, table, t_effective=c.t_effective, n_segments=c.n_segments, offset=c.offset)

    def training_set(self, dataset: Dataset, table: Transitions | None = None) -> Float[np.ndarray, "12 V T D"]:
        """``[12, V, T, D]`` pooled training windows (see :func:`training_set`)."""
        return training_set(self.config, dataset, table)[0]

    def fit(self, dataset: Dataset, *, by_subject: bool = False) -> "StepEstimator":
        """Train the 12 transition models on ``dataset``'s transitions: pooled over its leaders,
        or one set per leader (``by_subject=True``); records the leaders' names."""
        if not isinstance(dataset, Dataset):
            raise TypeError(f"dataset must be a danceestim Dataset, got {type(dataset).__name__}")
        train, subjects = training_set(self.config, dataset, by_subject=by_subject)
        return self.fit_windows(train, subjects=subjects, subject_names=dataset.subject_names)

    def fit_windows(self, train: Float[ArrayLike, "*S 12 V T D"], *, subjects: tuple[int, ...] | None = None,
                    subject_names=None) -> "StepEstimator":
        """Train from ready windows ``[(S,) 12, V, T, D]`` (one compiled call for all).

        ``subject_names``: the leaders' names by id (every id in ``subjects`` must have one),
        kept in :attr:`subject_names` and saved with the model."""
        names = _check_subject_names(subject_names, subjects)
        self.state = fit(self.config, train, subjects=subjects)
        self.subject_names = names
        return self

    # ------------------------------------------------------------------ scoring
    def _check_ready(self):
        """The fitted state is usable: models exist and match the config (also after a user
        replaced ``params`` or loaded a file)."""
        if self.state is None or self.state.params is None:
            raise ValueError("this StepEstimator is not fitted: call fit() or load() first")
        hmm.check_params(self.params, what="StepEstimator.params")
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
        shape = as_array("windows", windows).shape
        if len(shape) != 3 or shape[1:] != (c.n_segments, self.params.n_features):
            raise ValueError(
                f"windows must have shape [B, T={c.n_segments}, D={self.params.n_features}], got {tuple(shape)}"
            )
        check_float_dtype("windows", windows)
        hmm.check_obs_values(windows, None, self.params.dtype, what="windows")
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
        elif subject is not None:
            raise ValueError("this estimator is pooled (one model set for every leader): subject= does not apply")
        return prev, windows, subject

    def _tails(self, windows, subject):
        """``[B, 12, N]``: each window against its own (subject's) models, B padded to a bucket."""
        pos = None if self.state.subjects is None else np.asarray(subject_positions(self.state.subjects, subject))
        tails = tails_for_windows(self.params, windows, pos)
        hmm.check_scores_finite(tails[..., -1], what="windows")  # L = N: the log-likelihood itself
        return tails

    def _grid(self, prev, windows, subject, kappa, n_last):
        """``(decisions [nL, nk, B], log P_k [nL, B, K])`` from one scoring pass."""
        b = len(windows)
        ls = np.atleast_1d(check_l(self.config.n_last if n_last is None else n_last, self.params.n_states))
        kap = np.atleast_1d(check_kappa(self.config.kappa if kappa is None else kappa))
        tails = self._tails(windows, subject)
        width = bucket_size(b)  # pad B: a new number of windows in the bucket does not recompile
        tails = jnp.concatenate([tails, jnp.zeros((width - b,) + tails.shape[1:], tails.dtype)])
        prev_p = jnp.asarray(np.concatenate([prev, np.zeros(width - b, np.int64)]), jnp.int32)
        dec, lp = decide_grid(tails, prev_p, jnp.asarray(ls, jnp.int32), jnp.asarray(np.log(kap), tails.dtype))
        return np.asarray(dec[..., :b]), np.asarray(lp[:, :b])

    def reference_log_probs(self, prev: Any, windows: Shaped[ArrayLike, "B T D"], *, n_last: Any = None,
                            subject: Any = None) -> Float[np.ndarray, "*nL B K"]:
        """log P_k (eq. 13) of every candidate of ``prev``: ``[B, K_max]`` (``-inf`` = none).

        With ``n_last`` an array of L values, returns ``[len(L), B, K_max]`` from one pass.
        """
        self._check_ready()
        prev, windows, subject = self._check_inputs(prev, windows, subject)
        _, lp = self._grid(prev, windows, subject, None, n_last)
        return lp if np.ndim(self.config.n_last if n_last is None else n_last) else lp[0]

    def estimate(self, prev: Any, windows: Shaped[ArrayLike, "B T D"], *, kappa: Any = None, n_last: Any = None,
                 subject: Any = None) -> Int[np.ndarray, "*grid B"]:
        """Decide the next step of each window: Step values, or -1 (STOP). ``[B]``.

        ``kappa`` / ``n_last`` may be arrays: the result is then ``[len(L), len(kappa), B]``
        (a scalar one drops its axis). One scoring pass serves the whole grid.
        """
        self._check_ready()
        prev, windows, subject = self._check_inputs(prev, windows, subject)
        dec, _ = self._grid(prev, windows, subject, kappa, n_last)
        if not np.ndim(self.config.kappa if kappa is None else kappa):
            dec = dec[:, 0]
        if not np.ndim(self.config.n_last if n_last is None else n_last):
            dec = dec[0]
        return dec

    def online_core(self, rate_hz: float, *, kappa: Any = None, n_last: Any = None):
        """The fitted estimator's online decision as a pytree (``danceestim.online.OnlineCore``)
        for F/T streams at ``rate_hz``: what a simulated robot carries into its control loop."""
        self._check_ready()
        spec = online.online_spec(self.config, rate_hz)
        return online.hmm_core(self.params, self.subjects, spec, kappa=self.config.kappa if kappa is None else kappa,
                               n_last=self.config.n_last if n_last is None else n_last)

    def online(self, rate_hz: float, *, subject: Any = None, kappa: Any = None, n_last: Any = None):
        """A streaming ``danceestim.online.OnlineEstimator`` of this fitted estimator for F/T
        samples at ``rate_hz`` (``subject=`` picks a per-subject estimator's models)."""
        core = self.online_core(rate_hz, kappa=kappa, n_last=n_last)
        if self.subjects is not None:
            if subject is None:
                raise ValueError("this estimator was fitted per subject: pass subject=")
            check_int_array("subject", subject)
            if int(subject) not in self.subjects:
                raise ValueError(f"no models for subject {int(subject)}; fitted: {list(self.subjects)}")
            subject = int(subject)
        elif subject is not None:
            raise ValueError("this estimator is pooled (one model set for every leader): subject= does not apply")
        return online.OnlineEstimator(core, subject=subject, n_features=self.params.n_features)

    def model_subjects(self, dataset: Dataset) -> np.ndarray:
        """Per subject id of ``dataset`` the model's subject id that scores it (``-1``: a
        leader the models do not know). Matched by name where both have names, else by id."""
        if self.subjects is None:
            raise ValueError("this estimator is pooled (one model set for every leader): it has no subject ids")
        n = len(dataset.subject_names)
        if self.subject_names is None:
            return np.asarray([s if s in self.subjects else -1 for s in range(n)], np.int64)
        by_name = {self.subject_names[s]: s for s in self.subjects}
        return np.asarray([by_name.get(name, -1) for name in dataset.subject_names], np.int64)

    def predict(self, dataset: Dataset, table: Transitions | None = None, **kw) -> np.ndarray:
        """Decisions for every transition of ``dataset`` (the methods' common interface).

        A per-subject estimator scores each dance with its leader's models, found by name
        (:attr:`subject_names`); a leader it has no models for is a ``ValueError``."""
        if not isinstance(dataset, Dataset):
            raise TypeError(f"dataset must be a danceestim Dataset, got {type(dataset).__name__}")
        table = dataset.transitions() if table is None else table
        subject = None
        if self.subjects is not None:
            ids = self.model_subjects(dataset)
            subject = ids[np.asarray(table.subject, np.int64)]
            if np.any(subject < 0):
                unknown = sorted({dataset.subject_names[s] for s in np.asarray(table.subject)[subject < 0]})
                have = [self.subject_names[s] for s in self.subjects] if self.subject_names else list(self.subjects)
                raise ValueError(f"no models for leader(s) {', '.join(unknown)} of the data; this estimator was "
                                 f"fitted per subject on {', '.join(map(str, have))}")
        return self.estimate(table.prev, self.windows(dataset, table), subject=subject, **kw)

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Write the whole fitted state (config, subjects, models, training traces), atomically."""
        self._check_ready()
        st = self.state
        header = dict(version=FORMAT_VERSION, config=dataclasses.asdict(self.config), subjects=self.subjects,
                      max_jump=self.params.max_jump,
                      subject_names=None if self.subject_names is None else list(self.subject_names))
        arrays = {name: np.asarray(getattr(self.params, name)) for name in PARAM_LEAVES}
        arrays["train_loglik"] = np.asarray(st.train_loglik)
        if st.discriminative_loss is not None:
            arrays["discriminative_loss"] = np.asarray(st.discriminative_loss)
        save_npz(path, header, arrays, kind="estimator")

    @classmethod
    def load(cls, path) -> "StepEstimator":
        """Read a file written by :meth:`save`; every problem is a :class:`FormatError` naming it.

        The config, the subject ids and the models are validated as if they had been passed in
        by hand (finite, normalised, band respected, 12 models per subject, N matching).
        """
        header, z = load_npz(path, FORMAT_VERSION, "estimator", required=PARAM_LEAVES + ("train_loglik",))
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
            params = hmm.HMMParams(**{k: jnp.asarray(z[k]) for k in PARAM_LEAVES},
                                   max_jump=check_int("max_jump", header["max_jump"], lo=0))
            est.state = EstimatorState(
                params=params, subjects=None if subjects is None else jnp.asarray(subjects, jnp.int32),
                train_loglik=jnp.asarray(z["train_loglik"]),
                discriminative_loss=jnp.asarray(z["discriminative_loss"]) if "discriminative_loss" in z else None,
                config=est.config,
            )
            est._check_ready()
            est.subject_names = _check_subject_names(header.get("subject_names"), est.subjects)
        except FormatError:
            raise
        except (TypeError, ValueError) as exc:
            raise FormatError(f"{path}: not a valid estimator file: {exc}") from None
        return est


