"""Baum-Welch (EM) for left-to-right GMM-HMMs over a training set of V sequences.

The M-step is exact (two-pass: covariances are accumulated around the *new* means, never
``E[x x^T] - mu mu^T``, so float32 survives data offset by +1000) under one constraint: every
covariance's eigenvalues are at least ``cov_floor`` times the training data's per-channel
variance. Clipping the eigenvalues of the weighted sample covariance at that bound is the exact
maximiser of the Gaussian likelihood under the constraint, so EM stays an EM and the
log-likelihood never decreases even when the floor is active (V = 15 sequences in D = 6 with
M = 3 give about 5 frames a component: singular without the floor).

Degenerate cases keep finite, sensible parameters: a component with no responsibility keeps
its mean and covariance (its weight goes to zero, as EM says), a state never visited keeps all
of its parameters and its transition row; transitions outside the band are never touched, so
they stay exactly zero.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from danceestim.hmm import _checks
from danceestim.validation import check_int, check_real

from jaxtyping import Array, Float, Shaped

from danceestim.hmm import _kernels
from danceestim.shapes import ArrayLike
from danceestim.hmm._stats import DEFAULT_COV_FLOOR, floor_covariance, safe_log
from danceestim.hmm.params import HMMParams

__all__ = ["baum_welch"]

_UNROLL_MAX_D = 8  # up to this D the scatter matrix is D (D + 1) / 2 fused reductions


def _weighted_scatter(w, diff):
    """``sum_{v,t} w[v,t,n,m] diff[v,t,n,m,i] diff[v,t,n,m,j]`` ``[N, M, D, D]``.

    For small D each lower-triangle entry is one fused multiply-reduce over the frames, which
    XLA vectorises across states and components; a batched matmul of [D, VT] x [VT, D] blocks
    is far slower for these sizes. Exactly symmetric by construction.
    """
    d = diff.shape[-1]
    if d > _UNROLL_MAX_D:
        return jnp.einsum("vtnm,vtnmi,vtnmj->nmij", w, diff, diff)
    entry = {}
    for i in range(d):
        wi = w * diff[..., i]
        for j in range(i + 1):
            entry[i, j] = jnp.sum(wi * diff[..., j], axis=(0, 1))  # [N, M]
    rows = [jnp.stack([entry[max(i, j), min(i, j)] for j in range(d)], axis=-1) for i in range(d)]
    return jnp.stack(rows, axis=-2)


def _m_step(params: HMMParams, obs, mask, gamma, mixture, counts, scale, cov_floor) -> HMMParams:
    """Exact constrained M-step from the summed sufficient statistics of V sequences."""
    dtype = params.means.dtype
    eps = jnp.finfo(dtype).eps
    v = obs.shape[0]
    # Initial distribution: mean posterior of the first frame.
    log_init = safe_log(jnp.sum(gamma[:, 0], axis=0) / v)
    log_init = jnp.where(jnp.isfinite(params.log_init), log_init, -jnp.inf)
    # Transitions on the band; rows with no mass keep their old values; the support (the band,
    # and entries that reached exactly 0) is kept exactly.
    allowed = jnp.isfinite(params.log_trans)
    tot = jnp.sum(jnp.where(allowed, counts, 0.0), axis=0)  # [N, N]
    row = jnp.sum(tot, axis=-1, keepdims=True)
    new_trans = safe_log(tot) - jnp.log(jnp.where(row > 0, row, 1.0))
    # A row with one allowed successor (the final state's self-loop) is exactly log 1 = 0:
    # XLA's fused log may round log(x) - log(x) to an ulp off zero.
    lone = jnp.sum(allowed, axis=-1, keepdims=True) == 1
    new_trans = jnp.where(allowed, jnp.where(lone, 0.0, new_trans), -jnp.inf)
    log_trans = jnp.where(row > 0, new_trans, params.log_trans)
    # Mixture weights.
    nk = jnp.sum(mixture, axis=(0, 1))  # [N, M]
    occ = jnp.sum(nk, axis=-1, keepdims=True)  # [N, 1]
    visited = occ > eps * v
    log_weights = jnp.where(visited, safe_log(nk) - jnp.log(jnp.where(visited, occ, 1.0)), params.log_weights)
    # Means (first pass) and covariances around the new means (second pass).
    alive = nk > eps * v  # [N, M]
    denom = jnp.where(alive, nk, 1.0)[..., None]
    sx = jnp.einsum("vtnm,vtd->nmd", mixture, obs)
    means = jnp.where(alive[..., None], sx / denom, params.means)
    diff = obs[:, :, None, None, :] - means[None, None]  # [V, T, N, M, D]
    diff = jnp.where(mask[:, :, None, None, None], diff, 0.0)
    sxx = _weighted_scatter(mixture, diff)
    cov = floor_covariance(sxx / denom[..., None], scale, cov_floor)
    chol = jnp.linalg.cholesky(cov)
    # A dead component keeps its factor exactly. Cholesky of a matrix floored at
    # cov_floor * s^2 cannot fail in exact arithmetic; guard round-off by falling back to the
    # previous factor rather than emitting NaN.
    ok = alive & jnp.all(jnp.isfinite(chol), axis=(-1, -2))
    chol = jnp.where(ok[..., None, None], chol, params.chol)
    return params.replace(log_init=log_init, log_trans=log_trans, log_weights=log_weights, means=means, chol=chol)


def _em_one(params: HMMParams, obs, lengths, n_iter: int, tol, cov_floor):
    """EM on one model with one training set ``obs [V, T, D]``; returns (params, loglik [n_iter])."""
    dtype = params.means.dtype
    obs, lengths, mask, scale = _kernels.training_frames(obs.astype(dtype), lengths)
    estep = jax.vmap(_kernels.estep, in_axes=(None, 0, 0))
    cov_floor = jnp.asarray(cov_floor, dtype)
    tol = jnp.asarray(-jnp.inf if tol is None else tol, dtype)

    def body(carry, _):
        p, prev_ll, done = carry
        ll, gamma, mixture, counts = estep(p, obs, lengths)
        total = jnp.sum(ll)
        new = _m_step(p, obs, mask, gamma, mixture, counts, scale, cov_floor)
        converged = done | (total - prev_ll < tol)
        keep = lambda a, b: jnp.where(converged, a, b)  # noqa: E731
        p_next = jax.tree.map(keep, p, new)
        total = jnp.where(done, prev_ll, total)
        return (p_next, total, converged), total

    init = (params, jnp.asarray(-jnp.inf, dtype), jnp.asarray(False))
    (params, _, _), trace = lax.scan(body, init, None, length=n_iter)
    return params, trace


@partial(jax.jit, static_argnames=("n_iter",))
def _baum_welch_jit(params, obs, lengths, n_iter, tol, cov_floor):
    return _kernels.apply(lambda p, o, l: _em_one(p, o, l, n_iter, tol, cov_floor), params, obs, lengths, seq_rank=3)


def baum_welch(
    params: HMMParams,
    obs: Shaped[ArrayLike, "*batch V T D"],
    lengths: Shaped[ArrayLike, "*#batch V"] | None = None,
    *,
    n_iter: int,
    tol: float | None = None,
    cov_floor: float = DEFAULT_COV_FLOOR,
) -> tuple[HMMParams, Float[Array, "... n_iter"]]:
    """Re-estimate all parameters by Baum-Welch from V training sequences.

    Args:
        params: starting model(s), batch shape ``P``.
        obs: ``[*S, V, T, D]``: for each batch entry a training set of V sequences.
        lengths: optional ``[*S, V]`` true lengths (sequences padded to ``T``).
        n_iter: number of EM iterations (static: one compile per value).
        tol: stop a model once an iteration improves its total log-likelihood by less than
            ``tol`` (absolute, like hmmlearn); its parameters and log-likelihood then stay put.
        cov_floor: eigenvalue floor of each covariance, relative to the per-channel variance of
            that model's training data.

    Returns:
        ``(params, loglik)``: the re-estimated parameters (batch ``broadcast(P, S)``) and
        ``[*broadcast(P, S), n_iter]`` total log-likelihood of the training set under the
        parameters *entering* each iteration (non-decreasing).
    """
    check_int("n_iter", n_iter, lo=1)
    check_real("cov_floor", cov_floor, lo=0.0, lo_open=True)
    if tol is not None:
        check_real("tol", tol, lo=0.0)
    _kernels.validate(params, obs, lengths, seq_rank=3)
    if np.shape(obs)[-3] < 1:
        raise ValueError("obs has no training sequences (V=0): Baum-Welch needs at least one per model")
    obs = jnp.asarray(obs)
    new, trace = _baum_welch_jit(params, obs, lengths, int(n_iter), tol, cov_floor)
    _checks.check_scores_finite(trace)
    return new, trace
