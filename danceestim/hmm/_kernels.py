"""Package-private kernels of the engine (siblings import this module, never its names).

The forward algorithm for one left-to-right GMM-HMM and one sequence in log space (scoring:
:func:`filter_one`), the scaled forward-backward E-step (training and posteriors:
:func:`estep`), time in ``lax.scan``; host-side validation of the public entry points and the
batching prologue (nested ``vmap`` broadcasting, see ``_batch``).

The transition step is banded: with ``max_jump = J`` only ``J + 1`` diagonals are non-zero
(paper eq. 9), so one step costs ``N (J+1)`` instead of ``N^2``. Padding frames (``t >=
length``) are no-ops in every recursion.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import logsumexp

from danceestim.hmm import _checks
from danceestim.hmm._batch import broadcast_apply, broadcast_shape
from danceestim.hmm._stats import channel_scale, lse_leading
from danceestim.hmm.emissions import Prepared, component_log_probs, prepare
from danceestim.hmm.params import EVENT_DIMS, HMMParams


def _shift_right(x: jax.Array, d: int) -> jax.Array:
    """``y[j] = x[j - d]``, ``-inf`` where ``j < d``."""
    if d == 0:
        return x
    pad = jnp.full((d,), -jnp.inf, x.dtype)
    return jnp.concatenate([pad, x[:-d]])


def _band_into(band: jax.Array) -> jax.Array:
    """``[J+1, N]`` with entry ``[d, j] = log a_{j-d, j}`` (``-inf`` for ``j < d``)."""
    return jnp.stack([_shift_right(band[:, d], d) for d in range(band.shape[-1])])


def banded_predict(log_alpha: jax.Array, into: jax.Array) -> jax.Array:
    """``log sum_i alpha_i a_ij`` for a banded ``a`` given as ``into = _band_into(band)``.

    The state vector is padded once with ``J`` leading ``-inf`` and sliced, which is much
    faster under ``vmap`` than shifting each diagonal separately.
    """
    width = into.shape[0]
    n = log_alpha.shape[-1]
    padded = jnp.concatenate([jnp.full((width - 1,), -jnp.inf, log_alpha.dtype), log_alpha])
    return lse_leading([padded[width - 1 - d: width - 1 - d + n] + into[d] for d in range(width)])


def forward(prep: Prepared, log_b: jax.Array, length) -> jax.Array:
    """Unnormalised log forward variables ``log alpha_t(i)``, ``[T, N]``; frozen past length."""
    t_max = log_b.shape[0]
    first = prep.log_init + log_b[0]
    into = _band_into(prep.band)

    def step(log_alpha, inputs):
        ll_t, t = inputs
        new = banded_predict(log_alpha, into) + ll_t
        new = jnp.where(t < length, new, log_alpha)
        return new, new

    _, rest = lax.scan(step, first, (log_b[1:], jnp.arange(1, t_max)))
    return jnp.concatenate([first[None], rest])


def valid_frames(obs, length):
    """Replace padding frames by zeros so they can never inject NaN."""
    t = jnp.arange(obs.shape[0])[:, None]
    return jnp.where(t < length, obs, jnp.zeros_like(obs))


def filter_one(params: HMMParams, obs: jax.Array, length) -> tuple[jax.Array, jax.Array]:
    """``(log P(O), log P(q_T = i | O))`` for one model and one sequence."""
    prep = prepare(params)
    obs = valid_frames(obs.astype(params.means.dtype), length)
    log_b = lse_leading(component_log_probs(prep, obs))
    log_alpha = forward(prep, log_b, length)
    final = log_alpha[-1]
    ll = logsumexp(final)
    return ll, final - ll


def minor_component_log_probs(prep: Prepared, x: jax.Array, to_cols) -> jax.Array:
    """:func:`component_log_probs` batch-minor: ``[T, N, M, *C]`` for frames ``x [T, D, *C]``.

    ``prep`` holds the models on its leading axes ``[*Pm]``; ``to_cols`` maps an array
    ``[..., *Pm]`` (model axes moved last) to one that broadcasts against the columns ``C``
    (e.g. adds a trailing window axis). Each model's own centre is subtracted first (exact for
    offset data), then the lower-triangular whitening is unrolled into fused multiply-adds.
    """
    nb = prep.center.ndim - 1  # model axes
    last = lambda a, k: jnp.moveaxis(a, tuple(range(nb)), tuple(range(a.ndim - nb, a.ndim)))  # noqa: E731
    d = x.shape[1]
    xc = x - to_cols(last(prep.center, 1))[None]  # [T, D, *C]
    u = to_cols(last(prep.inv_chol, 4))  # [N, M, D, D, ...]
    wm = to_cols(last(prep.white_means, 3))  # [N, M, D, ...]
    acc = jnp.zeros((), x.dtype)
    for e in range(d):  # U is lower-triangular: D (D + 1) / 2 fused multiply-adds
        z = -wm[:, :, e][None]
        for k in range(e + 1):
            z = z + u[:, :, e, k][None] * xc[:, k][:, None, None]
        acc = acc + z * z  # [T, N, M, *C]
    return to_cols(last(prep.log_norm, 2))[None] - 0.5 * acc


def filter_many(params: HMMParams, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`filter_one` for ``G`` groups of ``P`` models, each group scoring its own ``B``
    full-length sequences, laid out batch-minor.

    ``params`` has batch shape ``[G, P]``, ``obs`` is ``[G, B, T, D]``; returns ``(log P(O)
    [G, P, B], log P(q_T = i | O) [N, G, P, B])``. Same arithmetic as :func:`filter_one` (each
    model's own centring, the same whitening order, the log-space recursion), arranged for the
    CPU vectoriser: under ``vmap`` the batch axes lead and the state axis (N ~ 8) is the minor
    one, so the banded shifts of each forward step and the short reductions over D and M run
    as scalar code. Here every intermediate is ``[..., G, P, B]`` with the sequences minor, and
    the state, mixture and feature axes are leading axes combined elementwise (measured 3-5x
    faster than the vmapped kernel for 10,000 windows x 12 models). Not differentiated
    (training uses :func:`estep`, gradients :func:`filter_one`).
    """
    prep = jax.vmap(jax.vmap(prepare))(params)
    dtype = params.means.dtype
    width = params.max_jump + 1
    x = jnp.transpose(obs.astype(dtype), (2, 3, 0, 1))[:, :, :, None, :]  # [T, D, G, 1, B]
    log_cb = minor_component_log_probs(prep, x, lambda a: a[..., None])  # [T, N, M, G, P, B]
    log_b = lse_leading([log_cb[:, :, m] for m in range(log_cb.shape[2])])  # [T, N, G, P, B]
    band_into = jax.vmap(jax.vmap(_band_into))(prep.band)  # [G, P, J+1, N]
    into = jnp.transpose(band_into, (2, 3, 0, 1))[..., None]  # [J+1, N, G, P, 1]
    n = log_b.shape[1]

    def step(log_alpha, t):  # log_alpha [N, G, P, B]; the band's shifts are along a leading axis
        pad = jnp.full((width - 1,) + log_alpha.shape[1:], -jnp.inf, dtype)
        padded = jnp.concatenate([pad, log_alpha])
        pred = lse_leading([padded[width - 1 - j: width - 1 - j + n] + into[j] for j in range(width)])
        return pred + lax.dynamic_index_in_dim(log_b, t, keepdims=False), None

    first = jnp.moveaxis(prep.log_init, -1, 0)[..., None] + log_b[0]
    final, _ = lax.scan(step, first, jnp.arange(1, log_b.shape[0]))  # log_b indexed, not sliced
    ll = lse_leading([final[i] for i in range(final.shape[0])])
    return ll, final - ll[None]


def estep(params: HMMParams, obs: jax.Array, length):
    """E-step statistics of one sequence by the *scaled* forward-backward algorithm.

    Returns ``(log P(O), gamma [T, N], mixture responsibilities [T, N, M], expected
    transition counts [N, N])``, zero on padding frames.

    Probabilities, not logs: each forward step is a matmul with the ``[N, N]`` transition
    matrix and one ``exp`` per state, normalised to sum one (the scale ``c_t``); ``log P(O) =
    sum_t log c_t + m_t``. The emissions of step t are taken relative to ``m_t``, the largest
    log-emission among the states the chain can be in (``pred > 0``), so the best reachable
    term is exactly 1 and ``c_t >= 1``-ish: no step can underflow to 0 or divide by 0, however
    far the data lie from the model. A state whose emission is more than ~87 nats (float32)
    below the best reachable one gets responsibility exactly 0 instead of ``e^-87``: nothing a
    training statistic can see. Several times faster than log-space recursions (no
    logsumexp per band entry); scoring keeps the log-space forward (:func:`filter_one`), where
    tiny final-state posteriors matter to eq. 13.
    """
    with jax.named_scope("emissions"):
        prep = prepare(params)
        obs = valid_frames(obs.astype(params.means.dtype), length)
        log_cb = component_log_probs(prep, obs)  # [M, T, N]
        log_b = lse_leading(log_cb)  # [T, N]
    t_max, n = log_b.shape
    valid = jnp.arange(t_max) < length
    trans = jnp.exp(params.log_trans)  # [N, N], exactly 0 outside the band
    zero = jnp.zeros((), log_b.dtype)

    def scaled(pred, lb):
        reach = pred > 0
        m = jnp.max(jnp.where(reach, lb, -jnp.inf))
        b = jnp.where(reach, jnp.exp(lb - jnp.where(jnp.isfinite(m), m, zero)), zero)
        new = pred * b
        c = jnp.sum(new)
        return new / c, b, c, m

    a0, b0, c0, m0 = scaled(jnp.exp(params.log_init), log_b[0])

    def fstep(a, inputs):
        lb, ok = inputs
        new, b, c, m = scaled(a @ trans, lb)
        one = jnp.ones((), c.dtype)
        return jnp.where(ok, new, a), (jnp.where(ok, new, a), jnp.where(ok, b, one), jnp.where(ok, c, one),
                                        jnp.where(ok, m, zero))

    with jax.named_scope("forward"):
        _, (alphas, bs, cs, ms) = lax.scan(fstep, a0, (log_b[1:], valid[1:]))
    alpha = jnp.concatenate([a0[None], alphas])
    b = jnp.concatenate([b0[None], bs])
    c = jnp.concatenate([c0[None], cs])
    ll = jnp.sum(jnp.log(c) + jnp.concatenate([m0[None], ms]))

    def bstep(beta, inputs):
        b1, c1, ok = inputs
        new = (trans @ (b1 * beta)) / c1
        return jnp.where(ok, new, beta), jnp.where(ok, new, beta)

    last = jnp.ones((n,), log_b.dtype)
    with jax.named_scope("backward"):
        _, betas = lax.scan(bstep, last, (b[1:], c[1:], valid[1:]), reverse=True)
    beta = jnp.concatenate([betas, last[None]])
    gamma = jnp.where(valid[:, None], alpha * beta, zero)
    within = jnp.moveaxis(jax.nn.softmax(jnp.where(jnp.isfinite(log_b)[None], log_cb, 0.0), axis=0), 0, -1)
    mixture = gamma[..., None] * within  # [T, N, M]
    xi = alpha[:-1, :, None] * trans[None] * ((b[1:] * beta[1:]) / c[1:, None])[:, None, :]
    counts = jnp.sum(jnp.where(valid[1:, None, None], xi, zero), axis=0)
    return ll, gamma, mixture, counts


def validate(params: HMMParams, obs, lengths, seq_rank: int = 2) -> None:
    _checks.check_params(params)
    _checks.check_obs(obs, params.n_features, min_rank=seq_rank)
    _checks.check_lengths(lengths, tuple(np.shape(obs)))
    _checks.check_obs_values(obs, lengths, params.dtype)
    broadcast_shape(params.batch_shape, tuple(np.shape(obs))[: np.ndim(obs) - seq_rank])


def as_array(x):
    return x if isinstance(x, jax.Array) else jnp.asarray(x)


def apply(kernel, params, obs, lengths, seq_rank: int = 2):
    """Run ``kernel(params_1, obs_1, length(s))`` over broadcast batch axes.

    ``seq_rank`` is the event rank of one kernel call's ``obs``: 2 for a sequence ``[T, D]``,
    3 for a training set ``[V, T, D]`` (then lengths are ``[V]``). Missing lengths are T.
    """
    obs = as_array(obs)
    lens = None if lengths is None else jnp.asarray(lengths, jnp.int32)
    fn = lambda p, o, l: kernel(p, o, obs.shape[-2] if l is None else l)  # noqa: E731
    return broadcast_apply(fn, [params, obs, lens], [params.replace(**EVENT_DIMS), seq_rank, seq_rank - 2])


def training_frames(obs, lengths):
    """Common prologue of the training kernels for ``obs [V, T, D]``.

    Returns ``(obs, lengths [V], mask [V, T], scale [D])`` with padding frames zeroed and the
    per-channel scale of the valid frames (see ``_stats.channel_scale``).
    """
    v, t_max, _ = obs.shape
    lengths = jnp.broadcast_to(jnp.asarray(lengths, jnp.int32), (v,))
    mask = jnp.arange(t_max)[None, :] < lengths[:, None]
    obs = jnp.where(mask[..., None], obs, 0.0)
    return obs, lengths, mask, channel_scale(obs, mask)


