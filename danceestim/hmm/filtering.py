"""The engine's forward recursions, over per-frame log-likelihoods: each written once.

* :func:`filter` (log space): ``(log P(O), log P(q_T = i | O))`` from the initial and transition
  log-probabilities and the emissions' log-likelihoods ``[T, N]``, the shape of dynamax's
  ``hmm_filter``. Every score the project computes runs through its recursion,
  :func:`banded_forward`: the public inference functions, the Calculator's eq. 13 over
  thousands of windows (batch-minor layout) and the online decision in the control loop.
* :func:`scaled_forward_backward` (probabilities, rescaled each frame): the E-step of
  Baum-Welch and :func:`~danceestim.hmm.posteriors`.

Both are pure and traceable (no validation, no host transfer): ``jit``, ``vmap`` and
``lax.scan`` compose with them. Left-to-right models are banded (paper eq. 9): with
``max_jump = J`` only ``J + 1`` diagonals of the transition matrix are non-zero, so a step
costs ``N (J + 1)`` instead of ``N^2``. Frames where ``mask`` is False are skipped (the state
carries over), so padded sequences of one shape share one program.

Imports: ``_stats`` only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.special import logsumexp

from danceestim.hmm._stats import lse_leading

__all__ = ["filter", "banded_forward", "band_into", "band_of", "scaled_forward_backward", "ScaledPosteriors"]


def band_of(log_trans: jax.Array, max_jump: int) -> jax.Array:
    """The diagonals of a ``[N, N]`` log transition matrix: ``[N, J + 1]`` with entry
    ``[i, d] = log a_{i, i + d}`` (``-inf`` past the last state)."""
    n = log_trans.shape[-1]
    i = jnp.arange(n)[:, None]
    j = i + jnp.arange(max_jump + 1)[None, :]
    vals = jnp.take_along_axis(log_trans, jnp.minimum(j, n - 1), axis=-1)
    return jnp.where(j < n, vals, -jnp.inf)


def _shift_right(x: jax.Array, d: int) -> jax.Array:
    """``y[j] = x[j - d]`` along the leading axis, ``-inf`` where ``j < d``."""
    if d == 0:
        return x
    pad = jnp.full((d,) + x.shape[1:], -jnp.inf, x.dtype)
    return jnp.concatenate([pad, x[:-d]])


def band_into(band: jax.Array) -> jax.Array:
    """``[J + 1, N]`` with entry ``[d, j] = log a_{j - d, j}`` (``-inf`` for ``j < d``): the
    band (:func:`band_of`) arranged by the state each diagonal leads into."""
    return jnp.stack([_shift_right(band[:, d], d) for d in range(band.shape[-1])])


def _predict(log_alpha: jax.Array, into: jax.Array) -> jax.Array:
    """``log sum_i alpha_i a_ij`` for the band ``into [J + 1, N, *B]``; ``log_alpha [N, *B]``.

    The state vector is padded once with ``J`` leading ``-inf`` and sliced: one slice per
    diagonal, combined elementwise (fast under ``vmap`` and for long trailing batch axes)."""
    width, n = into.shape[0], log_alpha.shape[0]
    pad = jnp.full((width - 1,) + log_alpha.shape[1:], -jnp.inf, log_alpha.dtype)
    padded = jnp.concatenate([pad, log_alpha])
    return lse_leading([padded[width - 1 - d: width - 1 - d + n] + into[d] for d in range(width)])


def banded_forward(log_init: jax.Array, into: jax.Array, log_lik: jax.Array, mask: jax.Array | None = None, *,
                   unroll: bool = False) -> jax.Array:
    """The final unnormalised log forward variables ``log alpha_T(i)``, ``[N, *B]``.

    The one log-space forward recursion of the engine. The state axis leads and any trailing
    batch axes ``*B`` broadcast, so the same code scores one sequence (``*B = ()``, under
    ``vmap``) and thousands of windows batch-minor (``*B`` the models and windows).

    Args:
        log_init: ``[N, *B]`` initial log-probabilities.
        into: ``[J + 1, N, *B]`` the band (:func:`band_into`).
        log_lik: ``[T, N, *B]`` per-frame log-likelihoods of each state.
        mask: ``[T, *B]`` frames to use (True) or skip; ``None``: all. Frame 0 is always used.
        unroll: unroll the recursion over T (short, static T: one fused program, no loop).
    """
    first = log_init + log_lik[0]

    def step(log_alpha, t):
        new = _predict(log_alpha, into) + lax.dynamic_index_in_dim(log_lik, t, keepdims=False)
        if mask is not None:
            new = jnp.where(lax.dynamic_index_in_dim(mask, t, keepdims=False), new, log_alpha)
        return new, None

    final, _ = lax.scan(step, first, jnp.arange(1, log_lik.shape[0]), unroll=True if unroll else 1)
    return final


def filter(log_init: jax.Array, log_trans: jax.Array, log_lik: jax.Array, mask: jax.Array | None = None, *,
           max_jump: int | None = None) -> tuple[jax.Array, jax.Array]:
    """``(log P(O), log P(q_T = i | O))`` of one sequence: the forward algorithm in log space.

    Args:
        log_init: ``[N]`` initial state log-probabilities.
        log_trans: ``[N, N]`` transition log-probabilities.
        log_lik: ``[T, N]`` log-likelihood of each frame under each state.
        mask: ``[T]`` frames to use (frame 0 always is); ``None``: all of them.
        max_jump: a left-to-right model's band (only ``a_ij`` with ``i <= j <= i + J`` are
            read); ``None``: a full transition matrix.

    Returns:
        The log-likelihood (scalar) and the final-state log posterior ``[N]``. ``vmap`` it for
        batches.
    """
    if max_jump is None:
        def step(log_alpha, t):
            new = logsumexp(log_alpha[:, None] + log_trans, axis=0) + log_lik[t]
            return (new if mask is None else jnp.where(mask[t], new, log_alpha)), None

        final, _ = lax.scan(step, log_init + log_lik[0], jnp.arange(1, log_lik.shape[0]))
    else:
        final = banded_forward(log_init, band_into(band_of(log_trans, max_jump)), log_lik, mask)
    ll = logsumexp(final)
    return ll, final - ll


class ScaledPosteriors(NamedTuple):
    """What :func:`scaled_forward_backward` returns for one sequence."""

    log_likelihood: jax.Array  # []
    state: jax.Array  # [T, N] P(q_t = i | O), 0 on skipped frames
    trans_counts: jax.Array  # [N, N] sum_t P(q_t = i, q_t+1 = j | O)


def scaled_forward_backward(log_init: jax.Array, log_trans: jax.Array, log_lik: jax.Array,
                            mask: jax.Array) -> ScaledPosteriors:
    """Forward-backward in probabilities, rescaled at every frame: the E-step's recursion.

    Each forward step is a matmul with the ``[N, N]`` transition matrix and one ``exp`` per
    state, normalised to sum one (the scale ``c_t``); ``log P(O) = sum_t log c_t + m_t``. The
    emissions of step t are taken relative to ``m_t``, the largest log-likelihood among the
    states the chain can be in (``pred > 0``), so the best reachable term is exactly 1: no step
    can underflow to 0 or divide by 0, however far the data lie from the model. A state more
    than ~87 nats (float32) below the best reachable one gets responsibility exactly 0 instead
    of ``e^-87``: nothing a training statistic can see. Several times faster than the
    log-space recursion (no logsumexp per band entry); scoring keeps :func:`filter`, where tiny
    final-state posteriors matter to eq. 13.

    Args:
        log_init: ``[N]``; log_trans: ``[N, N]``; log_lik: ``[T, N]`` (as :func:`filter`).
        mask: ``[T]`` frames to use (a prefix: padding at the end); frame 0 always is.
    """
    t_max, n = log_lik.shape
    trans = jnp.exp(log_trans)  # [N, N], exactly 0 outside the band
    zero = jnp.zeros((), log_lik.dtype)

    def scaled(pred, lb):
        reach = pred > 0
        m = jnp.max(jnp.where(reach, lb, -jnp.inf))
        b = jnp.where(reach, jnp.exp(lb - jnp.where(jnp.isfinite(m), m, zero)), zero)
        new = pred * b
        c = jnp.sum(new)
        return new / c, b, c, m

    a0, b0, c0, m0 = scaled(jnp.exp(log_init), log_lik[0])

    def fstep(a, inputs):
        lb, ok = inputs
        new, b, c, m = scaled(a @ trans, lb)
        one = jnp.ones((), c.dtype)
        return jnp.where(ok, new, a), (jnp.where(ok, new, a), jnp.where(ok, b, one), jnp.where(ok, c, one),
                                        jnp.where(ok, m, zero))

    with jax.named_scope("forward"):
        _, (alphas, bs, cs, ms) = lax.scan(fstep, a0, (log_lik[1:], mask[1:]))
    alpha = jnp.concatenate([a0[None], alphas])
    b = jnp.concatenate([b0[None], bs])
    c = jnp.concatenate([c0[None], cs])
    ll = jnp.sum(jnp.log(c) + jnp.concatenate([m0[None], ms]))

    def bstep(beta, inputs):
        b1, c1, ok = inputs
        new = (trans @ (b1 * beta)) / c1
        return jnp.where(ok, new, beta), jnp.where(ok, new, beta)

    last = jnp.ones((n,), log_lik.dtype)
    with jax.named_scope("backward"):
        _, betas = lax.scan(bstep, last, (b[1:], c[1:], mask[1:]), reverse=True)
    beta = jnp.concatenate([betas, last[None]])
    gamma = jnp.where(mask[:, None], alpha * beta, zero)
    xi = alpha[:-1, :, None] * trans[None] * ((b[1:] * beta[1:]) / c[1:, None])[:, None, :]
    counts = jnp.sum(jnp.where(mask[1:, None, None], xi, zero), axis=0)
    return ScaledPosteriors(ll, gamma, counts)
