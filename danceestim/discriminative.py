"""Discriminative (MMI-style) fine-tuning of the 12 transition HMMs (beyond the paper).

After Baum-Welch, the models of one subject are adjusted jointly with Adam to maximise the
conditional log-probability of the correct candidate under the reference probabilities:

    sum_windows log softmax_{k in candidates(prev)} (log P_k)[true next]
      + gen_weight * (mean per-frame generative log-likelihood of each model's own windows)

The generative term (weight ``gen_weight``) keeps the models density models so that the
final-state posterior of eq. 13 stays meaningful on few training windows. The parameterisation
is :mod:`danceestim.hmm.gradient`'s (band and ``pi`` support kept exactly).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from danceestim.calculator import tail_log_probs
from danceestim.hmm import DEFAULT_COV_FLOOR, channel_scale, from_unconstrained, to_unconstrained
from danceestim.knowledge import WALTZ, candidate_table

__all__ = ["fine_tune"]


def _tail_logp(params, windows, n_last):
    """[B, 12] log P_k (eq. 13, the Calculator's kernel) for windows [B, T, D] against 12 models."""
    return jax.vmap(lambda o: tail_log_probs(params, o)[:, n_last - 1])(windows)


def _fine_tune_one(params, train, n_last, n_steps, lr, cov_floor, gen_weight):
    k, v, t, d = train.shape
    mask = jnp.ones((v, t), bool)
    scales = jax.vmap(lambda o: channel_scale(o, mask))(train)  # [12, D]
    raw = jax.vmap(lambda p, s: to_unconstrained(p, s, cov_floor))(params, scales)
    model_idx, _, valid = candidate_table()
    prev = np.array([int(tr.prev) for tr in WALTZ])
    # windows of model j are examples with prev = WALTZ[j].prev, target = position of j
    target = np.array([list(model_idx[p]).index(j) for j, p in enumerate(prev)])
    cand = jnp.asarray(model_idx[prev])  # [12, K]
    cvalid = jnp.asarray(valid[prev])
    windows = train.reshape(k * v, t, d)
    rows = jnp.repeat(jnp.arange(k), v)
    opt = optax.adam(lr)

    def loss(r):
        p = jax.vmap(lambda rr, tmpl, s: from_unconstrained(rr, tmpl, s, cov_floor))(r, params, scales)
        lp = _tail_logp(p, windows, n_last)  # [B, 12]
        c = jnp.where(cvalid[rows], jnp.take_along_axis(lp, cand[rows], 1), -jnp.inf)
        cond = jax.nn.log_softmax(c, axis=-1)[jnp.arange(k * v), jnp.asarray(target)[rows]]
        own = lp[jnp.arange(k * v), rows]  # generative (with the eq. 13 tail), per window
        return -(jnp.mean(cond) + gen_weight * jnp.mean(own) / t)

    def step(carry, _):
        r, s = carry
        val, g = jax.value_and_grad(loss)(r)
        u, s = opt.update(g, s, r)
        return (optax.apply_updates(r, u), s), val

    (raw, _), trace = jax.lax.scan(step, (raw, opt.init(raw)), None, length=n_steps)
    return jax.vmap(lambda rr, tmpl, s: from_unconstrained(rr, tmpl, s, cov_floor))(raw, params, scales), trace


@partial(jax.jit, static_argnames=("n_last", "n_steps"))
def _fine_tune_jit(params, train, n_last, n_steps, lr, cov_floor, gen_weight):
    lead = train.shape[:-4]
    if not lead:
        return _fine_tune_one(params, train, n_last, n_steps, lr, cov_floor, gen_weight)
    flat_p = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[len(lead):]), params)
    flat_t = train.reshape((-1,) + train.shape[len(lead):])
    out = jax.vmap(lambda p, o: _fine_tune_one(p, o, n_last, n_steps, lr, cov_floor, gen_weight))(flat_p, flat_t)
    return jax.tree.map(lambda x: x.reshape(lead + x.shape[1:]), out)


def fine_tune(params, train, *, n_last: int, n_steps: int = 100, learning_rate: float = 1e-2,
              cov_floor: float = DEFAULT_COV_FLOOR, gen_weight: float = 1.0):
    """Fine-tune ``params [..., 12]`` on their training windows ``train [..., 12, V, T, D]``.

    Returns:
        ``(params, loss [..., n_steps])``.
    """
    train = jnp.asarray(train, jnp.float32)
    if train.ndim < 4 or train.shape[-4] != len(WALTZ):
        raise ValueError(f"train must be [..., 12, V, T, D], got {train.shape}")
    if n_steps < 1 or not learning_rate > 0 or gen_weight < 0:
        raise ValueError("n_steps >= 1, learning_rate > 0 and gen_weight >= 0 are required")
    return _fine_tune_jit(params, train, int(n_last), int(n_steps), learning_rate, cov_floor, gen_weight)
