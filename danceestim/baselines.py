"""The paper's comparison methods, on the instantaneous force/moment at the transition.

* :class:`ThresholdRules` (after Kosuge et al., IROS 2003): production rules on force/moment
  thresholds. For every previous step and each of its candidates, one rule "channel d lies in
  [lo, hi]" learned from the training data: the interval is the candidate's central
  ``coverage`` quantile range on the channel that best excludes the other candidates' training
  samples, widened halfway to the nearest sample of another candidate (the class boundary).
  STOP when no rule fires or several fire.
* :class:`NeuralNetwork` (after Hirata et al., ROBIO 2005): an MLP (optax, Adam) from the
  standardised instantaneous F/T vector plus the previous step (one-hot) to the next step,
  softmax masked to the candidates; validation split, early stopping (best validation epoch),
  a small search over width and learning rate on the training split only; the kappa STOP rule
  on the output probabilities, its kappa chosen on the same validation split (unless given).

Both share :class:`~danceestim.estimator.StepEstimator`'s ``fit(dataset)`` / ``predict(dataset)``.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from danceestim.data import Dataset, Transitions, check_table
from danceestim.estimator import check_kappa, decide
from danceestim.features import extract_instant
from danceestim.knowledge import Step, candidate_table, successors
from danceestim.validation import check_int, check_real

__all__ = ["ThresholdRules", "NeuralNetwork", "NNConfig", "METHODS"]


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
    val_fraction: float = 0.25
    kappa: float | None = None  # None: chosen on the validation split from kappa_grid
    kappa_grid: tuple[float, ...] = (1.0, 1.2, 1.5, 2.0, 3.0)
    t_instant: float = 0.02
    seed: int = 0

    def validate(self) -> "NNConfig":
        """Check every field (each error names it); returns ``self``."""
        _sequence("widths", self.widths, lambda n, v: check_int(n, v, lo=1))
        _sequence("learning_rates", self.learning_rates, lambda n, v: check_real(n, v, lo=0.0, lo_open=True))
        check_int("epochs", self.epochs, lo=1)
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


@partial(jax.jit, static_argnames=("epochs", "width"))
def _train(key, x, y, mask, xv, yv, maskv, lr, epochs, width):
    p = _mlp_init(key, x.shape[1], width, mask.shape[1])
    opt = optax.adam(lr)

    def loss(p, x, y, m):
        return -jnp.mean(jnp.take_along_axis(_masked_logp(p, x, m), y[:, None], 1))

    def step(carry, _):
        p, s, best, best_loss = carry
        g = jax.grad(loss)(p, x, y, mask)
        u, s = opt.update(g, s, p)
        p = optax.apply_updates(p, u)
        vl = loss(p, xv, yv, maskv)
        better = vl < best_loss
        best = jax.tree.map(lambda a, b: jnp.where(better, a, b), p, best)
        return (p, s, best, jnp.minimum(vl, best_loss)), vl

    (_, _, best, best_loss), _ = jax.lax.scan(step, (p, opt.init(p), p, jnp.inf), None, length=epochs)
    return best, best_loss


class NeuralNetwork:
    name = "nn"

    def __init__(self, config: NNConfig | None = None, **overrides):
        if config is not None and not isinstance(config, NNConfig):
            raise TypeError(f"config must be an NNConfig, got {type(config).__name__}")
        known = {f.name for f in dataclasses.fields(NNConfig)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise TypeError(f"NeuralNetwork: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        self.config = dataclasses.replace(config or NNConfig(), **overrides).validate()
        self.params = None
        self.kappa = self.config.kappa

    def _inputs(self, dataset, table):
        x = extract_instant(dataset, table, t_instant=self.config.t_instant)
        return np.concatenate([x, np.eye(len(Step), dtype=np.float32)[table.prev]], 1)

    def fit(self, dataset: Dataset) -> "NeuralNetwork":
        c = self.config
        table = _table("NeuralNetwork.fit", dataset, None)
        n_val = max(1, int(round(c.val_fraction * len(table))))
        if len(table) - n_val < 1:
            raise ValueError(
                f"NeuralNetwork.fit: {len(table)} transition(s) are too few to split with "
                f"val_fraction={c.val_fraction} (need at least one training and one validation sample)"
            )
        x = self._inputs(dataset, table)
        self.mean, self.std = x.mean(0), x.std(0) + 1e-6
        self.mean[-len(Step):], self.std[-len(Step):] = 0.0, 1.0  # one-hot stays as is
        xs = (x - self.mean) / self.std
        _, next_step, valid = candidate_table()
        mask = np.zeros((len(table), len(Step)), bool)
        rows = np.arange(len(table))[:, None]
        for k in range(next_step.shape[1]):  # allowed successors only (padding columns skipped)
            mask[rows[:, 0], next_step[table.prev, k]] |= valid[table.prev, k]
        rng = np.random.default_rng(c.seed)
        perm = rng.permutation(len(table))
        va, tr = perm[:n_val], perm[n_val:]
        best = None
        key = jax.random.key(c.seed)
        for width in c.widths:
            for lr in c.learning_rates:
                key, sub = jax.random.split(key)
                p, vl = _train(sub, xs[tr], table.next[tr], mask[tr], xs[va], table.next[va], mask[va], lr, c.epochs, width)
                if best is None or float(vl) < best[0]:
                    best = (float(vl), p, width, lr)
        self.val_loss, self.params, self.width, self.learning_rate = best
        if c.kappa is None:
            # The STOP threshold on this network's own probabilities, chosen like its width and
            # learning rate: best validation success (ties: the larger, safer kappa).
            lp = self._log_probs_std(xs[va], table.prev[va])
            best_k, best_rate = None, -1.0
            for k in sorted(c.kappa_grid):
                dec = np.asarray(decide(jnp.asarray(lp, jnp.float32), jnp.asarray(table.prev[va]), jnp.float32(np.log(k))))
                rate = float(np.mean(dec == table.next[va]))
                if rate >= best_rate:
                    best_k, best_rate = k, rate
            self.kappa = float(best_k)
        else:
            self.kappa = float(c.kappa)
        return self

    def _log_probs_std(self, xs, prev):
        _, next_step, valid = candidate_table()
        lp = np.asarray(_mlp(self.params, jnp.asarray(xs)))
        out = np.where(valid[prev], np.take_along_axis(lp, next_step[prev], 1), -np.inf)
        top = out.max(1, keepdims=True)
        return out - top - np.log(np.sum(np.exp(out - top), 1, keepdims=True))  # log softmax over candidates

    def log_probs(self, dataset: Dataset, table: Transitions | None = None) -> np.ndarray:
        if self.params is None:
            raise ValueError("NeuralNetwork is not fitted: call fit() first")
        table = _table("NeuralNetwork.log_probs", dataset, table)
        xs = (self._inputs(dataset, table) - self.mean) / self.std
        return self._log_probs_std(xs, table.prev)

    def predict(self, dataset: Dataset, table: Transitions | None = None, *, kappa=None) -> np.ndarray:
        if self.params is None:
            raise ValueError("NeuralNetwork is not fitted: call fit() first")
        table = _table("NeuralNetwork.predict", dataset, table)
        kap = check_kappa(self.kappa if kappa is None else check_real("kappa", kappa, lo=1.0))
        lp = jnp.asarray(self.log_probs(dataset, table), jnp.float32)
        return np.asarray(decide(lp, jnp.asarray(table.prev), jnp.float32(np.log(kap))))


def _methods():
    from danceestim.estimator import StepEstimator

    return {"hmm": StepEstimator, "nn": NeuralNetwork, "rules": ThresholdRules}


METHODS = _methods()
"""Every method by name: ``METHODS[name]()`` has ``fit(dataset)`` and ``predict(dataset, table)``."""
