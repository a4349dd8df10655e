"""Package-private kernels of the engine (siblings import this module, never its names).

Forward-backward for one left-to-right GMM-HMM and one sequence, in log space, time in
``lax.scan``; the E-step statistics Baum-Welch needs; host-side validation of the public
entry points and the batching prologue (nested ``vmap`` broadcasting, see ``_batch``).

The transition step is banded: with ``max_jump = J`` only ``J + 1`` diagonals are non-zero
(paper eq. 9), so one step costs ``N (J+1)`` instead of ``N^2``. Padding frames (``t >=
length``) are no-ops in both recursions.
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


def _shift_left(x: jax.Array, d: int) -> jax.Array:
    """``y[i] = x[i + d]``, ``-inf`` where ``i + d >= N``."""
    if d == 0:
        return x
    pad = jnp.full((d,), -jnp.inf, x.dtype)
    return jnp.concatenate([x[d:], pad])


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


def banded_backstep(log_beta_ll: jax.Array, band: jax.Array) -> jax.Array:
    """``log sum_j a_ij (b_j beta_j)`` for a banded ``a``: ``[N] -> [N]``."""
    width = band.shape[-1]
    n = log_beta_ll.shape[-1]
    padded = jnp.concatenate([log_beta_ll, jnp.full((width - 1,), -jnp.inf, log_beta_ll.dtype)])
    return lse_leading([band[:, d] + padded[d: d + n] for d in range(width)])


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


def backward(prep: Prepared, log_b: jax.Array, length) -> jax.Array:
    """Log backward variables ``log beta_t(i)``, ``[T, N]``; zero (log 1) from ``length - 1`` on."""
    t_max, n = log_b.shape
    last = jnp.zeros((n,), log_b.dtype)

    def step(log_beta_next, inputs):
        ll_next, t = inputs
        new = banded_backstep(ll_next + log_beta_next, prep.band)
        new = jnp.where(t < length - 1, new, 0.0)
        return new, new

    _, rest = lax.scan(step, last, (log_b[1:], jnp.arange(t_max - 1)), reverse=True)
    return jnp.concatenate([rest, last[None]])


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


def posteriors_band(params: HMMParams, obs: jax.Array, length):
    """E-step for one sequence: loglik, gamma [T,N], mixture resp [T,N,M], band counts [N,J+1]."""
    prep = prepare(params)
    obs = valid_frames(obs.astype(params.means.dtype), length)
    log_cb = jnp.moveaxis(component_log_probs(prep, obs), 0, -1)  # [T, N, M]
    log_b = lse_leading(jnp.moveaxis(log_cb, -1, 0))
    log_alpha = forward(prep, log_b, length)
    log_beta = backward(prep, log_b, length)
    ll = logsumexp(log_alpha[-1])
    t_max = obs.shape[0]
    valid_t = jnp.arange(t_max) < length
    log_gamma = log_alpha + log_beta - ll
    gamma = jnp.where(valid_t[:, None], jnp.exp(log_gamma), 0.0)
    # Within-state component responsibilities; states with log_b = -inf give zeros.
    safe_b = jnp.where(jnp.isfinite(log_b), log_b, 0.0)
    within = jnp.where(jnp.isfinite(log_b)[..., None], jnp.exp(log_cb - safe_b[..., None]), 0.0)
    mixture = gamma[..., None] * within
    # Transition counts on the band: xi_t(i, i+d) for t + 1 < length.
    width = prep.band.shape[-1]
    nxt = log_b[1:] + log_beta[1:]  # [T-1, N]
    log_xi = jnp.stack(
        [log_alpha[:-1] + prep.band[None, :, d] + jax.vmap(_shift_left, (0, None))(nxt, d) for d in range(width)],
        axis=-1,
    ) - ll  # [T-1, N, J+1]
    valid_pair = (jnp.arange(1, t_max) < length)[:, None, None]
    counts = jnp.sum(jnp.where(valid_pair, jnp.exp(log_xi), 0.0), axis=0)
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


