"""Package-private kernels of the engine (siblings import this module, never its names).

The per-model halves of scoring and training around the recursions of
:mod:`~danceestim.hmm.filtering`: one model and one sequence in log space (:func:`filter_one`),
many models and windows batch-minor (:func:`filter_many`, the Calculator's layout, public as
:func:`~danceestim.hmm.score_final_states_many`), the E-step (:func:`estep`); the validation
of the public entry points (values only of host data) and the batching prologue (nested
``vmap`` broadcasting, see ``_batch``). Padding frames (``t >= length``) are no-ops.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from danceestim.hmm import _checks, filtering
from danceestim.hmm._batch import broadcast_apply, broadcast_shape
from danceestim.hmm._stats import channel_scale, lse_leading
from danceestim.hmm.emissions import Prepared, component_log_probs, prepare
from danceestim.hmm.params import EVENT_DIMS, HMMParams


def valid_frames(obs, length):
    """Replace padding frames by zeros so they can never inject NaN."""
    t = jnp.arange(obs.shape[0])[:, None]
    return jnp.where(t < length, obs, jnp.zeros_like(obs))


def filter_one(params: HMMParams, obs: jax.Array, length) -> tuple[jax.Array, jax.Array]:
    """``(log P(O), log P(q_T = i | O))`` for one model and one sequence."""
    prep = prepare(params)
    obs = valid_frames(obs.astype(params.means.dtype), length)
    log_b = lse_leading(component_log_probs(prep, obs))
    mask = jnp.arange(obs.shape[0]) < length
    final = filtering.banded_forward(prep.log_init, filtering.band_into(prep.band), log_b, mask)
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
    x = jnp.transpose(obs.astype(dtype), (2, 3, 0, 1))[:, :, :, None, :]  # [T, D, G, 1, B]
    log_cb = minor_component_log_probs(prep, x, lambda a: a[..., None])  # [T, N, M, G, P, B]
    log_b = lse_leading([log_cb[:, :, m] for m in range(log_cb.shape[2])])  # [T, N, G, P, B]
    band_into = jax.vmap(jax.vmap(filtering.band_into))(prep.band)  # [G, P, J+1, N]
    into = jnp.transpose(band_into, (2, 3, 0, 1))[..., None]  # [J+1, N, G, P, 1]
    log_init = jnp.moveaxis(prep.log_init, -1, 0)[..., None]  # [N, G, P, 1]
    final = filtering.banded_forward(log_init, into, log_b)  # [N, G, P, B]: the sequences minor
    ll = lse_leading([final[i] for i in range(final.shape[0])])
    return ll, final - ll[None]


def estep(params: HMMParams, obs: jax.Array, length):
    """E-step statistics of one sequence (:func:`~danceestim.hmm.filtering.scaled_forward_backward`).

    Returns ``(log P(O), gamma [T, N], mixture responsibilities [T, N, M], expected
    transition counts [N, N])``, zero on padding frames.
    """
    with jax.named_scope("emissions"):
        prep = prepare(params)
        obs = valid_frames(obs.astype(params.means.dtype), length)
        log_cb = component_log_probs(prep, obs)  # [M, T, N]
        log_b = lse_leading(log_cb)  # [T, N]
    valid = jnp.arange(log_b.shape[0]) < length
    ll, gamma, counts = filtering.scaled_forward_backward(params.log_init, params.log_trans, log_b, valid)
    within = jnp.moveaxis(jax.nn.softmax(jnp.where(jnp.isfinite(log_b)[None], log_cb, 0.0), axis=0), 0, -1)
    mixture = gamma[..., None] * within  # [T, N, M]
    return ll, gamma, mixture, counts


def validate(params: HMMParams, obs, lengths, seq_rank: int = 2) -> bool:
    """The checks of a public entry point: shapes and dtypes always; values only of what is on
    the host already (``_checks.on_host``: NumPy arrays, lists), so ``jax.Array`` inputs are
    never copied back. Returns whether ``obs`` (and ``lengths``) came from the host: then the
    caller checks its scores too (``_checks.check_scores_finite``: a host-level call)."""
    _checks.check_params(params, values=_checks.on_host(params))
    _checks.check_obs(obs, params.n_features, min_rank=seq_rank)
    host = _checks.on_host(obs) and _checks.on_host(lengths)
    _checks.check_lengths(lengths, tuple(np.shape(obs)), values=_checks.on_host(lengths))
    if host:
        _checks.check_obs_values(obs, lengths, params.dtype)
    broadcast_shape(params.batch_shape, tuple(np.shape(obs))[: np.ndim(obs) - seq_rank])
    return host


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


