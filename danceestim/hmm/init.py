"""Initial values for Baum-Welch.

* :func:`init_paper`: the paper's initialisation (Section IV, eq. 12, Fig. 8). ``N = T``,
  state ``i`` <-> time segment ``i``; at each segment the V training samples are split into
  M clusters of equal size (sizes differ by at most one when M does not divide V) minimising
  the summed within-cluster Euclidean distances; ``c = 1/M``, means and covariances from the
  clusters, ``pi = (1, 0, ...)`` and uniform transitions over the band (eqs. 8-9).
* :func:`init_left_to_right`: any ``N``, ragged data: frames are assigned to states by uniform
  segmentation of each sequence's own length, then M components per state by weighted k-means.

Equal-size clustering is NP-hard in general; :func:`equal_size_clusters` runs best-improvement
pairwise-swap local search (a swap keeps the sizes) from several deterministic starts (sorted
along principal axes and along each coordinate) and keeps the best. The test suite compares it
with exhaustive search on small cases.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Int, Key, Shaped, UInt32

from danceestim.hmm import _checks
from danceestim.hmm._stats import DEFAULT_COV_FLOOR, channel_scale, floor_covariance, safe_log
from danceestim.hmm.params import HMMParams, band_mask
from danceestim.shapes import ArrayLike
from danceestim.validation import check_float_dtype, check_int, check_real

__all__ = ["init_paper", "init_left_to_right", "equal_size_clusters", "cluster_cost"]


def _pairwise_dist(x):
    sq = jnp.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=-1)
    # Double-where: sqrt has an infinite derivative at 0; keep the diagonal exactly 0.
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def cluster_cost(x: Float[Array, "V D"], labels: Int[Array, " V"]) -> Float[Array, ""]:
    """Sum over clusters of the Euclidean distances between all pairs in the same cluster."""
    d = _pairwise_dist(x)
    same = labels[:, None] == labels[None, :]
    return 0.5 * jnp.sum(jnp.where(same, d, 0.0))


def _chunk_labels(v: int, m: int) -> np.ndarray:
    """Labels ``0..m-1`` in sorted order with sizes as equal as possible (np.array_split)."""
    sizes = [len(c) for c in np.array_split(np.arange(v), m)]
    return np.repeat(np.arange(m), sizes).astype(np.int32)


def _local_search(d, labels, n_clusters: int, max_iter: int):
    v = d.shape[0]
    scale = jnp.maximum(jnp.mean(d), jnp.finfo(d.dtype).tiny)
    thresh = -1e-6 * scale

    def cost_cols(lab):
        return d @ jax.nn.one_hot(lab, n_clusters, dtype=d.dtype)  # S[a, c]

    def cond(state):
        _, it, improved = state
        return improved & (it < max_iter)

    def body(state):
        lab, it, _ = state
        s = cost_cols(lab)
        s_al = s[:, lab]  # S[a, label[b]]
        s_own = jnp.take_along_axis(s, lab[:, None], axis=1)[:, 0]
        delta = s_al - s_own[:, None] + s_al.T - s_own[None, :] - 2.0 * d
        delta = jnp.where(lab[:, None] == lab[None, :], jnp.inf, delta)
        flat = jnp.argmin(delta)
        a, b = flat // v, flat % v
        best = delta.reshape(-1)[flat]
        improved = best < thresh
        la, lb = lab[a], lab[b]
        swapped = lab.at[a].set(lb).at[b].set(la)
        lab = jnp.where(improved, swapped, lab)
        return lab, it + 1, improved

    lab, _, _ = lax.while_loop(cond, body, (labels, jnp.asarray(0), jnp.asarray(True)))
    return lab


def equal_size_clusters(x: Float[Array, "V D"], n_clusters: int, *, max_iter: int | None = None) -> Int[Array, " V"]:
    """Equal-size clustering of ``x [V, D]`` minimising summed within-cluster distances.

    Traceable; ``vmap`` it for batches. Returns int32 labels ``[V]`` in ``0..n_clusters-1``.
    """
    v, dim = x.shape
    if n_clusters > v:
        raise ValueError(f"cannot split V={v} samples into M={n_clusters} non-empty clusters")
    max_iter = 4 * v * v if max_iter is None else max_iter
    base = jnp.asarray(_chunk_labels(v, n_clusters))
    xc = x - jnp.mean(x, axis=0, keepdims=True)
    cov = xc.T @ xc
    _, evecs = jnp.linalg.eigh(cov)
    dirs = jnp.concatenate([evecs[:, ::-1][:, : min(2, dim)].T, jnp.eye(dim, dtype=x.dtype)], axis=0)
    d = _pairwise_dist(x)

    def run(u):
        order = jnp.argsort(xc @ u)
        start = jnp.zeros((v,), jnp.int32).at[order].set(base)
        lab = _local_search(d, start, n_clusters, max_iter)
        return lab, 0.5 * jnp.sum(jnp.where(lab[:, None] == lab[None, :], d, 0.0))

    labs, costs = jax.vmap(run)(dirs)
    return labs[jnp.argmin(costs)]


def _uniform_band_trans(n: int, max_jump: int) -> np.ndarray:
    mask = band_mask(n, max_jump).astype(np.float64)
    return mask / mask.sum(-1, keepdims=True)


def _weighted_gauss(x, w, scale, cov_floor):
    """Weighted mean and (floored) covariance of ``x [F, D]`` with weights ``w [F]``."""
    n = jnp.maximum(jnp.sum(w), jnp.finfo(x.dtype).tiny)
    mu = jnp.sum(w[:, None] * x, axis=0) / n
    dx = x - mu[None, :]
    cov = jnp.einsum("f,fi,fj->ij", w, dx, dx) / n
    return mu, floor_covariance(cov, scale, cov_floor)


def _paper_one(obs, n_mix: int, max_jump: int, cov_floor):
    v, t_max, dim = obs.shape
    dtype = obs.dtype
    mask = jnp.ones((v, t_max), bool)
    scale = channel_scale(obs, mask)

    def segment(x_t):
        lab = equal_size_clusters(x_t, n_mix)
        onehot = jax.nn.one_hot(lab, n_mix, dtype=dtype)  # [V, M]
        return jax.vmap(lambda w: _weighted_gauss(x_t, w, scale, cov_floor), in_axes=1)(onehot)

    means, covs = jax.vmap(segment, in_axes=1)(obs)  # [T, M, D], [T, M, D, D]
    n = t_max
    log_init = jnp.full((n,), -jnp.inf, dtype).at[0].set(0.0)
    trans = _uniform_band_trans(n, max_jump)
    log_trans = safe_log(jnp.asarray(trans, dtype))
    log_weights = jnp.full((n, n_mix), -jnp.log(jnp.asarray(n_mix, dtype)), dtype)
    return HMMParams(log_init, log_trans, log_weights, means, jnp.linalg.cholesky(covs), max_jump)


@partial(jax.jit, static_argnames=("n_mix", "max_jump"))
def _init_paper_jit(obs, n_mix, max_jump, cov_floor):
    batch = obs.shape[:-3]
    flat = obs.reshape((-1,) + obs.shape[-3:])
    out = jax.vmap(lambda o: _paper_one(o, n_mix, max_jump, cov_floor))(flat)
    return jax.tree.map(lambda y: y.reshape(batch + y.shape[1:]), out)


def _check_common(obs, n_mix, max_jump, cov_floor):
    shape = tuple(np.shape(obs))
    if len(shape) < 3:
        raise ValueError(f"obs must have shape [..., V, T, D], got {shape}")
    check_int("n_mix (M)", n_mix, lo=1)
    _checks.check_max_jump(max_jump)
    check_real("cov_floor", cov_floor, lo=0.0, lo_open=True)
    check_float_dtype("obs", obs)
    if shape[-1] < 1 or shape[-2] < 1 or shape[-3] < 1:
        raise ValueError(f"obs has an empty axis (V, T and D must be >= 1): {shape}")
    if any(s_ == 0 for s_ in shape[:-3]):
        raise ValueError(f"obs has an empty batch axis: {shape}")


def init_paper(
    obs: Shaped[ArrayLike, "*batch V T D"], n_mix: int, *, max_jump: int = 2, cov_floor: float = DEFAULT_COV_FLOOR
) -> HMMParams:
    """The paper's initial model(s) from training sequences ``obs [*S, V, T, D]`` (N = T).

    Args:
        obs: V equal-length training sequences per batch entry.
        n_mix: M, mixture components per state; needs V >= M.
        max_jump: left-to-right band width (paper: 2).
        cov_floor: relative eigenvalue floor of the covariances (clusters of fewer than D+1
            samples are singular).

    Returns:
        :class:`HMMParams` with batch shape ``S`` and ``N = T``.
    """
    _check_common(obs, n_mix, max_jump, cov_floor)
    v = np.shape(obs)[-3]
    if v < n_mix:
        raise ValueError(f"init_paper needs at least M={n_mix} training sequences per model, got V={v}")
    obs = jnp.asarray(obs)
    _checks.check_obs_values(obs, None, obs.dtype)
    return _init_paper_jit(obs, int(n_mix), int(max_jump), cov_floor)


def _kmeans_weighted(key, x, w, n_mix: int, n_iter: int = 10):
    """Weighted Lloyd's k-means on ``x [F, D]`` with membership weights ``w [F]``."""
    f = x.shape[0]
    p = w / jnp.maximum(jnp.sum(w), jnp.finfo(x.dtype).tiny)
    idx = jax.random.choice(key, f, (n_mix,), replace=f < n_mix, p=p)
    centers = x[idx]

    def step(c, _):
        d = jnp.sum((x[:, None, :] - c[None]) ** 2, -1)
        lab = jnp.argmin(d, axis=1)
        oh = jax.nn.one_hot(lab, n_mix, dtype=x.dtype) * w[:, None]
        cnt = jnp.sum(oh, 0)
        new = (oh.T @ x) / jnp.maximum(cnt, jnp.finfo(x.dtype).tiny)[:, None]
        return jnp.where(cnt[:, None] > 0, new, c), None

    centers, _ = lax.scan(step, centers, None, length=n_iter)
    lab = jnp.argmin(jnp.sum((x[:, None, :] - centers[None]) ** 2, -1), axis=1)
    return jax.nn.one_hot(lab, n_mix, dtype=x.dtype) * w[:, None]


def _ltr_one(key, obs, lengths, n_states: int, n_mix: int, max_jump: int, cov_floor):
    v, t_max, dim = obs.shape
    dtype = obs.dtype
    mask = jnp.arange(t_max)[None, :] < lengths[:, None]
    obs = jnp.where(mask[..., None], obs, 0.0)
    scale = channel_scale(obs, mask)
    state_of = (jnp.arange(t_max)[None, :] * n_states) // lengths[:, None]  # [V, T]
    member = jax.nn.one_hot(state_of, n_states, dtype=dtype) * mask[..., None]  # [V, T, N]
    x = obs.reshape(-1, dim)
    member = member.reshape(-1, n_states)
    keys = jax.random.split(key, n_states)

    def state(k, w):
        resp = _kmeans_weighted(k, x, w, n_mix)  # [F, M]
        cnt = jnp.sum(resp, 0)
        tot = jnp.maximum(jnp.sum(cnt), jnp.finfo(dtype).tiny)
        mu_s, cov_s = _weighted_gauss(x, w, scale, cov_floor)
        mus, covs = jax.vmap(lambda r: _weighted_gauss(x, r, scale, cov_floor), in_axes=1)(resp)
        alive = cnt > 0
        mus = jnp.where(alive[:, None], mus, mu_s[None])
        covs = jnp.where(alive[:, None, None], covs, cov_s[None])
        wts = jnp.maximum(cnt / tot, 1.0 / (100.0 * n_mix))  # no dead component at the start
        return jnp.log(wts / jnp.sum(wts)), mus, covs

    log_w, means, covs = jax.vmap(state, in_axes=(0, 1))(keys, member)
    log_init = jnp.full((n_states,), -jnp.inf, dtype).at[0].set(0.0)
    trans = _uniform_band_trans(n_states, max_jump)
    log_trans = safe_log(jnp.asarray(trans, dtype))
    return HMMParams(log_init, log_trans, log_w.astype(dtype), means, jnp.linalg.cholesky(covs), max_jump)


@partial(jax.jit, static_argnames=("n_states", "n_mix", "max_jump"))
def _init_ltr_jit(key, obs, lengths, n_states, n_mix, max_jump, cov_floor):
    batch = obs.shape[:-3]
    flat = obs.reshape((-1,) + obs.shape[-3:])
    flat_len = jnp.broadcast_to(lengths, obs.shape[:-2]).reshape(flat.shape[:2])
    keys = jax.random.split(key, flat.shape[0])
    out = jax.vmap(lambda k, o, l: _ltr_one(k, o, l, n_states, n_mix, max_jump, cov_floor))(keys, flat, flat_len)
    return jax.tree.map(lambda y: y.reshape(batch + y.shape[1:]), out)


def init_left_to_right(
    obs: Shaped[ArrayLike, "*batch V T D"],
    lengths: Shaped[ArrayLike, "*#batch V"] | None,
    n_states: int,
    n_mix: int,
    *,
    key: Key[Array, ""] | UInt32[Array, "2"],
    max_jump: int = 2,
    cov_floor: float = DEFAULT_COV_FLOOR,
) -> HMMParams:
    """General left-to-right initial model(s) for ``N`` states on ragged data.

    Args:
        obs: ``[*S, V, T, D]`` training sequences padded to T.
        lengths: ``[*S, V]`` true lengths (or None for all T); each must be >= ``n_states``.
        n_states: N.
        n_mix: M.
        key: PRNG key for the k-means starts (one child per batch entry and state).
    """
    _check_common(obs, n_mix, max_jump, cov_floor)
    check_int("n_states (N)", n_states, lo=1)
    if not (hasattr(key, "dtype")
            and (jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) or key.dtype == jnp.uint32)):
        raise TypeError(f"key must be a JAX PRNG key (jax.random.key(seed)), got {type(key).__name__}")
    shape = tuple(np.shape(obs))
    _checks.check_lengths(lengths, shape)
    _checks.check_obs_values(obs, lengths, jnp.asarray(obs).dtype)
    if lengths is None:
        lengths = np.full(shape[:-2], shape[-2], np.int32)
    lh = np.asarray(lengths)
    if np.any(lh < n_states):
        raise ValueError(f"every sequence needs at least N={n_states} frames; the shortest has {lh.min()}")
    obs = jnp.asarray(obs)
    return _init_ltr_jit(key, obs, jnp.asarray(lengths, jnp.int32), int(n_states), int(n_mix), int(max_jump), cov_floor)
