"""The paper's comparison methods, on the instantaneous force/moment at the transition.

* :class:`ThresholdRules` (after Kosuge et al., IROS 2003): production rules on force/moment
  thresholds. For every previous step and each of its candidates, one rule "channel d lies in
  [lo, hi]" learned from the training data: the interval is the candidate's central
  ``coverage`` quantile range on the channel that best excludes the other candidates' training
  samples, widened halfway to the nearest sample of another candidate (the class boundary).
  STOP when no rule fires or several fire.
* :class:`NeuralNetwork` (after Hirata et al., ROBIO 2005): an MLP (optax, Adam) from the
  standardised instantaneous F/T vector plus the previous step (one-hot) to the next step,
  softmax masked to the candidates. A K-fold committee (``NNConfig.folds``, default 4): the
  training samples are cut into K equal parts; for each width x learning rate of a small
  search one network per part is trained on the other parts and early-stopped on its own
  (best validation epoch); the setting with the lowest pooled out-of-fold loss is kept, and
  the committee's output is the mean of its K networks' probabilities. The kappa STOP rule on
  those probabilities, its kappa chosen on the out-of-fold decisions (unless given).
  ``folds=1``: one network on a ``val_fraction`` hold-out.

  Why a committee: with one 25 % hold-out, the NN's test success on the paper run's novice C
  ranged over 56-76 % across 8 seeds of the NN alone (the same seed-0 dances); the 4-fold
  committee over 71-78 %, so the baseline's result reflects the leads more than its own
  random split.

Both share :class:`~danceestim.estimator.StepEstimator`'s ``fit(dataset)`` / ``predict(dataset)``.
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int

from danceestim import online
from danceestim.data import Dataset, Transitions, check_table
from danceestim.evaluator import check_kappa, decide
from danceestim.features import extract_instant, segment_edges
from danceestim.knowledge import Step, candidate_table, successors
from danceestim.parallel import cpu_compiler_options
from danceestim.shapes import ArrayLike
from danceestim.validation import check_int, check_real

__all__ = ["ThresholdRules", "NeuralNetwork", "NNConfig", "NNState", "nn_inputs", "nn_log_probs", "nn_decide",
           "nn_core"]


def _check_dataset(name: str, dataset) -> Dataset:
    if not isinstance(dataset, Dataset):
        raise TypeError(f"{name}: dataset must be a Dataset, got {type(dataset).__name__}")
    return dataset


def _table(name: str, dataset, table) -> Transitions:
    _check_dataset(name, dataset)
    return dataset.transitions() if table is None else check_table(table, dataset)


def _sequence(name: str, value, check) -> tuple:
    """A non-empty tuple/list of items, each passed through ``check(f"{name}[i]", item)``."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)):
        raise TypeError(f"{name} must be a non-empty tuple, got {type(value).__name__} {value!r}")
    if len(value) == 0:
        raise ValueError(f"{name} must not be empty")
    return tuple(check(f"{name}[{i}]", v) for i, v in enumerate(value))


class ThresholdRules:
    name = "rules"

    def __init__(self, *, t_instant: float = 0.02, coverage: float = 0.9):
        t_instant = check_real("t_instant", t_instant, lo=0.0, lo_open=True)
        coverage = check_real("coverage", coverage, lo=0.0, lo_open=True, hi=1.0)
        self.t_instant, self.coverage = t_instant, coverage
        self.rules: dict[int, list[tuple[int, float, float]]] | None = None

    def fit(self, dataset: Dataset) -> "ThresholdRules":
        table = _table("ThresholdRules.fit", dataset, None)
        x = extract_instant(dataset, table, t_instant=self.t_instant)
        q = (1 - self.coverage) / 2
        self.rules = {}
        for s in Step:
            rules = []
            for n in successors(s):
                own = x[(table.prev == s) & (table.next == n)]
                other = x[(table.prev == s) & (table.next != n)]
                if len(own) == 0:
                    raise ValueError(f"no training samples for {s.name}->{n.name}")
                a, b = np.quantile(own, q, axis=0), np.quantile(own, 1 - q, axis=0)
                if len(other):
                    excl = np.mean((other < a) | (other > b), axis=0)
                    spread = x[table.prev == s].std(0) + 1e-9
                    below = np.where(other < a, other, -np.inf).max(0)
                    above = np.where(other > b, other, np.inf).min(0)
                    gap = np.minimum(a - below, above - b) / spread  # margin to the nearest other
                    d = int(np.lexsort((-np.minimum(gap, 1e6), -excl))[0])  # most exclusive, then widest
                    # thresholds halfway to the nearest other candidate's samples
                    lo = (a[d] + below[d]) / 2 if np.isfinite(below[d]) else -np.inf
                    hi = (b[d] + above[d]) / 2 if np.isfinite(above[d]) else np.inf
                else:
                    d, lo, hi = 0, -np.inf, np.inf
                rules.append((d, float(lo), float(hi)))
            self.rules[int(s)] = rules
        return self

    def predict(self, dataset: Dataset, table: Transitions | None = None) -> np.ndarray:
        if self.rules is None:
            raise ValueError("ThresholdRules is not fitted: call fit() first")
        table = _table("ThresholdRules.predict", dataset, table)
        x = extract_instant(dataset, table, t_instant=self.t_instant)
        out = np.full(len(table), -1, np.int32)
        for i, (p, xi) in enumerate(zip(table.prev, x)):
            fired = [n for n, (d, lo, hi) in zip(successors(int(p)), self.rules[int(p)]) if lo <= xi[d] <= hi]
            if len(fired) == 1:
                out[i] = int(fired[0])
        return out


@dataclasses.dataclass(frozen=True)
class NNConfig:
    widths: tuple[int, ...] = (16, 64)
    learning_rates: tuple[float, ...] = (3e-3, 1e-2)
    epochs: int = 1500  # full-batch steps; the best validation epoch is kept (early stopping)
    folds: int = 4  # committee size: K-fold cross-validation; 1: one network on a val_fraction hold-out
    val_fraction: float = 0.25  # folds = 1 only
    kappa: float | None = None  # None: chosen on the out-of-fold decisions from kappa_grid
    kappa_grid: tuple[float, ...] = (1.0, 1.2, 1.5, 2.0, 3.0)
    t_instant: float = 0.02
    seed: int = 0

    def validate(self) -> "NNConfig":
        """Check every field (each error names it); returns ``self``."""
        _sequence("widths", self.widths, lambda n, v: check_int(n, v, lo=1))
        _sequence("learning_rates", self.learning_rates, lambda n, v: check_real(n, v, lo=0.0, lo_open=True))
        check_int("epochs", self.epochs, lo=1)
        check_int("folds", self.folds, lo=1)
        check_real("val_fraction", self.val_fraction, lo=0.0, lo_open=True)
        if not self.val_fraction < 1:
            raise ValueError(f"val_fraction must be < 1, got {self.val_fraction}")
        if self.kappa is not None:
            check_real("kappa", self.kappa, lo=1.0)
        _sequence("kappa_grid", self.kappa_grid, lambda n, v: check_real(n, v, lo=1.0))
        check_real("t_instant", self.t_instant, lo=0.0, lo_open=True)
        check_int("seed", self.seed, lo=0, hi=2**63 - 1)
        return self


def _mlp_init(key, n_in, width, n_out):
    k1, k2, k3 = jax.random.split(key, 3)
    return {
        "w1": jax.random.normal(k1, (n_in, width)) * jnp.sqrt(2.0 / n_in), "b1": jnp.zeros(width),
        "w2": jax.random.normal(k2, (width, width)) * jnp.sqrt(2.0 / width), "b2": jnp.zeros(width),
        "w3": jax.random.normal(k3, (width, n_out)) * 0.1 / jnp.sqrt(width), "b3": jnp.zeros(n_out),
    }


def _mlp(p, x):
    """``x [B, F]`` -> logits ``[B, 5]``."""
    h = jax.nn.relu(x @ p["w1"] + p["b1"][None, :])
    h = jax.nn.relu(h @ p["w2"] + p["b2"][None, :])
    return h @ p["w3"] + p["b3"][None, :]


def _masked_logp(p, x, mask):
    return jax.nn.log_softmax(jnp.where(mask, _mlp(p, x), -1e9), axis=-1)


def _train_one(key, x, y, mask, w, xv, yv, maskv, wv, lr, epochs, width):
    """One network: full-batch Adam on the samples weighted ``w`` (0: padding), the epoch with
    the lowest weighted validation loss kept; returns (params, that loss)."""
    p = _mlp_init(key, x.shape[1], width, mask.shape[1])
    opt = optax.adam(lr)

    def loss(p, x, y, m, w):
        nll = -jnp.take_along_axis(_masked_logp(p, x, m), y[:, None], 1)[:, 0]
        return jnp.sum(w * nll) / jnp.sum(w)

    def step(carry, _):
        p, s, best, best_loss = carry
        g = jax.grad(loss)(p, x, y, mask, w)
        u, s = opt.update(g, s, p)
        p = optax.apply_updates(p, u)
        vl = loss(p, xv, yv, maskv, wv)
        better = vl < best_loss
        best = jax.tree.map(lambda a, b: jnp.where(better, a, b), p, best)
        return (p, s, best, jnp.minimum(vl, best_loss)), vl

    (_, _, best, best_loss), _ = jax.lax.scan(step, (p, opt.init(p), p, jnp.inf), None, length=epochs)
    return best, best_loss


# The training program's XLA:CPU code generation, whatever the process's XLA_FLAGS say: the
# fusion emitters (XLA's default). Measured on a 2-core host for a committee of 2 learning rates
# x 4 folds, 300 samples, 200 epochs: compiled in 3.5 s and run in 0.13 s, against 6.5 s and
# 0.16 s with ``--xla_cpu_use_fusion_emitters=false`` (which suits the EM program's compile).
TRAIN_XLA_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": True}


def _train_impl(keys, x, y, mask, w, xv, yv, maskv, wv, lr, epochs, width):
    """:func:`_train_one` for every learning rate and fold at once: ``lr [G]``, ``keys [G, F]``,
    the data ``[F, ...]``; returns params and losses with leading axes ``[G, F]``."""
    fn = partial(_train_one, epochs=epochs, width=width)
    per_fold = jax.vmap(fn, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, 0, None))
    return jax.vmap(per_fold, in_axes=(0,) + (None,) * 8 + (0,))(keys, x, y, mask, w, xv, yv, maskv, wv, lr)


@functools.cache
def _train():
    """The training program (:func:`_train_impl`, jitted with :data:`TRAIN_XLA_CPU_OPTIONS`;
    built on first use: the options are checked against the backend)."""
    return jax.jit(_train_impl, static_argnames=("epochs", "width"),
                   compiler_options=cpu_compiler_options(TRAIN_XLA_CPU_OPTIONS))


def _folds(n: int, folds: int, val_fraction: float, seed: int) -> list[np.ndarray]:
    """The validation rows of each committee member (a permutation by ``seed``): ``folds``
    equal parts, or for ``folds = 1`` one hold-out of ``val_fraction`` of the rows."""
    perm = np.random.default_rng(seed).permutation(n)
    if folds == 1:
        return [perm[: max(1, int(round(val_fraction * n)))]]
    return np.array_split(perm, folds)


def _padded(rows: list[np.ndarray], *arrays):
    """Stack each array's ``rows[f]`` over f, padded to the longest with row 0 at weight 0:
    ``(weights [F, R], then each array [F, R, ...])``."""
    size = max(len(r) for r in rows)
    idx = np.stack([np.pad(r, (0, size - len(r))) for r in rows])
    w = np.stack([np.arange(size) < len(r) for r in rows]).astype(np.float32)
    return (w,) + tuple(a[idx] for a in arrays)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NNState:
    """A fitted network, as a pytree: MLP weights, input standardisation, the STOP threshold.

    Attributes:
        params: MLP weights (``w1 b1 w2 b2 w3 b3``), one set per committee member (a leading
            axis of ``NNConfig.folds`` members).
        mean, std: ``[F]`` standardisation of the inputs (F/T channels, then the one-hot
            previous step, which stays as is: mean 0, std 1).
        kappa: the Evaluator's threshold on the committee's probabilities (scalar).
        val_loss: the chosen setting's validation loss, pooled over the folds (scalar).
        width, learning_rate: the chosen hyperparameters (static metadata).
    """

    # Leaves are typed Any: JAX's tree utilities put non-array values in them (shapes above).
    params: Any
    mean: Any
    std: Any
    kappa: Any
    val_loss: Any
    width: int = dataclasses.field(metadata=dict(static=True))
    learning_rate: float = dataclasses.field(metadata=dict(static=True))


def nn_inputs(instant: Float[ArrayLike, "*batch D"], prev: Int[ArrayLike, "*batch"]) -> Float[Array, "*batch F"]:
    """The network's input: the instantaneous F/T vector and the previous step one-hot."""
    instant = jnp.asarray(instant, jnp.float32)
    return jnp.concatenate([instant, jax.nn.one_hot(jnp.asarray(prev), len(Step), dtype=instant.dtype)], -1)


def nn_log_probs(state: NNState, instant: Float[ArrayLike, "*batch D"],
                 prev: Int[ArrayLike, "*batch"]) -> Float[Array, "*batch K"]:
    """Log-probabilities of ``prev``'s candidates (``-inf`` padding): the log of the mean of
    the committee's probabilities; pure and traceable."""
    _, next_step, valid = candidate_table()
    prev = jnp.asarray(prev)
    x = nn_inputs(instant, prev)
    xs = (x - jnp.broadcast_to(state.mean, x.shape)) / jnp.broadcast_to(state.std, x.shape)
    flat = xs.reshape(-1, xs.shape[-1])
    logits = jax.vmap(_mlp, in_axes=(0, None))(state.params, flat)  # [F, B, 5]
    logits = logits.reshape(logits.shape[:1] + xs.shape[:-1] + (len(Step),))
    cand = jnp.take_along_axis(logits, jnp.asarray(next_step)[prev][None], -1)
    member = jax.nn.log_softmax(jnp.where(jnp.asarray(valid)[prev][None], cand, -jnp.inf), axis=-1)
    return jax.scipy.special.logsumexp(member, axis=0) - jnp.log(member.shape[0])


def _nn_scores(state, subjects, window, prev, subject, n_last):
    """The online core's scores: :func:`nn_log_probs` of the window's one segment mean."""
    return nn_log_probs(state, window[0], prev)


def nn_core(state: NNState, rate_hz: float, t_instant: float) -> online.OnlineCore:
    """The ``online.OnlineCore`` of a fitted NN (``NNState``): its input is the mean of the last
    ``t_instant`` seconds, the same as ``features.extract_instant``."""
    spec = online.OnlineSpec(float(rate_hz), tuple(float(e) for e in segment_edges(t_instant, 1, rate_hz)), 0)
    return online.OnlineCore(state, None, jnp.log(jnp.asarray(state.kappa, jnp.float32)), jnp.asarray(1, jnp.int32),
                             spec, "nn", _nn_scores, 1)


def nn_decide(state: NNState, instant: Float[ArrayLike, "*batch D"], prev: Int[ArrayLike, "*batch"],
              kappa: Float[ArrayLike, ""] | float | None = None) -> Int[Array, "*batch"]:
    """The NN method's decision (Step value or -1 STOP); ``kappa`` defaults to the fitted one."""
    k = state.kappa if kappa is None else jnp.asarray(kappa, jnp.float32)
    return decide(nn_log_probs(state, instant, prev), prev, jnp.log(k))


class NeuralNetwork:
    """The NN baseline: a thin convenience over :class:`NNState`, :func:`nn_log_probs` and
    :func:`nn_decide`; ``fit`` runs the width x learning-rate search and the kappa choice."""

    name = "nn"

    def __init__(self, config: NNConfig | None = None, **overrides):
        if config is not None and not isinstance(config, NNConfig):
            raise TypeError(f"config must be an NNConfig, got {type(config).__name__}")
        known = {f.name for f in dataclasses.fields(NNConfig)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise TypeError(f"NeuralNetwork: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        self.config = dataclasses.replace(config or NNConfig(), **overrides).validate()
        self.state: NNState | None = None

    # read-only views of the fitted state (names outside scripts use)
    params = property(lambda self: None if self.state is None else self.state.params)
    kappa = property(lambda self: self.config.kappa if self.state is None else float(self.state.kappa))
    width = property(lambda self: None if self.state is None else self.state.width)
    learning_rate = property(lambda self: None if self.state is None else self.state.learning_rate)
    val_loss = property(lambda self: None if self.state is None else float(self.state.val_loss))

    def _instant(self, dataset, table):
        return extract_instant(dataset, table, t_instant=self.config.t_instant)

    def fit(self, dataset: Dataset) -> "NeuralNetwork":
        c = self.config
        table = _table("NeuralNetwork.fit", dataset, None)
        n = len(table)
        folds = _folds(n, c.folds, c.val_fraction, c.seed)
        if c.folds > 1 and n < c.folds:
            raise ValueError(f"NeuralNetwork.fit: {n} transition(s) are too few for folds={c.folds} "
                             f"(need at least one sample in every fold)")
        if c.folds == 1 and n - len(folds[0]) < 1:
            raise ValueError(
                f"NeuralNetwork.fit: {n} transition(s) are too few to split with "
                f"val_fraction={c.val_fraction} (need at least one training and one validation sample)"
            )
        instant = self._instant(dataset, table)
        x = np.asarray(nn_inputs(instant, table.prev))
        mean, std = x.mean(0), x.std(0) + 1e-6
        mean[-len(Step):], std[-len(Step):] = 0.0, 1.0  # one-hot stays as is
        xs = (x - mean) / std
        _, next_step, valid = candidate_table()
        mask = np.zeros((n, len(Step)), bool)
        rows = np.arange(n)
        for k in range(next_step.shape[1]):  # allowed successors only (padding columns skipped)
            mask[rows, next_step[table.prev, k]] |= valid[table.prev, k]
        y = np.asarray(table.next)
        train_rows = [np.setdiff1d(rows, va) for va in folds]
        tr = _padded(train_rows, xs, y, mask)
        va = _padded(folds, xs, y, mask)
        n_val = sum(len(f) for f in folds)  # n, or the hold-out's size for folds = 1
        pooled = np.array([len(f) for f in folds], np.float32) / n_val
        best = None
        key = jax.random.key(c.seed)
        lrs = np.asarray(c.learning_rates, np.float32)
        for width in c.widths:  # every learning rate and fold of a width in one call
            key, sub = jax.random.split(key)
            keys = jax.random.split(sub, (len(lrs), len(folds)))
            p, vl = _train()(keys, tr[1], tr[2], tr[3], tr[0], va[1], va[2], va[3], va[0], lrs, c.epochs, width)
            scores = np.asarray(vl) @ pooled  # [G]: the out-of-fold loss per sample
            for g, lr in enumerate(c.learning_rates):
                if best is None or float(scores[g]) < best[0]:
                    best = (float(scores[g]), jax.tree.map(lambda a, g=g: a[g], p), width, lr)
        val_loss, params, width, lr = best
        state = NNState(params=params, mean=jnp.asarray(mean), std=jnp.asarray(std),
                        kappa=jnp.float32(1.0 if c.kappa is None else c.kappa), val_loss=jnp.float32(val_loss),
                        width=int(width), learning_rate=float(lr))
        if c.kappa is None:
            # The STOP threshold on this committee's probabilities, chosen like its width and
            # learning rate: best out-of-fold success (each validation sample decided by the
            # member that did not train on it; ties: the larger, safer kappa). The committee's
            # mean is flatter than one member's, so it may STOP a little more than this saw.
            members = [(dataclasses.replace(state, params=jax.tree.map(lambda a, i=i: a[i:i + 1], params)),
                        instant[f], table.prev[f], y[f]) for i, f in enumerate(folds)]
            best_k, best_rate = None, -1.0
            for k in sorted(c.kappa_grid):
                hits = sum(int(np.sum(np.asarray(nn_decide(m, inst, prev, k)) == nxt))
                           for m, inst, prev, nxt in members)
                rate = hits / n_val
                if rate >= best_rate:
                    best_k, best_rate = k, rate
            state = dataclasses.replace(state, kappa=jnp.float32(best_k))
        self.state = state
        return self

    def online_core(self, rate_hz: float):
        """The fitted network's online decision as a pytree (``danceestim.online.OnlineCore``):
        the mean of the last ``t_instant`` seconds of the stream, then :func:`nn_decide`."""
        self._check_fitted()
        return nn_core(self.state, rate_hz, self.config.t_instant)

    def online(self, rate_hz: float):
        """A streaming ``danceestim.online.OnlineEstimator`` of the fitted network."""
        return online.OnlineEstimator(self.online_core(rate_hz), n_features=int(self.state.mean.shape[-1]) - len(Step))

    def _check_fitted(self):
        if self.state is None:
            raise ValueError("NeuralNetwork is not fitted: call fit() first")

    def log_probs(self, dataset: Dataset, table: Transitions | None = None) -> np.ndarray:
        self._check_fitted()
        table = _table("NeuralNetwork.log_probs", dataset, table)
        return np.asarray(nn_log_probs(self.state, self._instant(dataset, table), table.prev))

    def predict(self, dataset: Dataset, table: Transitions | None = None, *, kappa=None) -> np.ndarray:
        self._check_fitted()
        table = _table("NeuralNetwork.predict", dataset, table)
        kap = float(check_kappa(self.kappa if kappa is None else check_real("kappa", kappa, lo=1.0)))
        return np.asarray(nn_decide(self.state, self._instant(dataset, table), table.prev, kap))
