"""Full-covariance Gaussian-mixture emission log-densities (paper eqs. 10-11).

For speed the per-model work is done once (:func:`prepare`): the inverse Cholesky factors
``U = L^{-1}`` and the whitened means ``U (mu - c)``. Scoring a frame against every component
is then ``log N(x; mu, Sigma) = -1/2 |U (x - c) - U (mu - c)|^2 - sum log diag L - D/2 log 2 pi``.
For D <= 8 the whitening ``U (x - c)`` is unrolled into D (D + 1) / 2 fused multiply-adds per
component (``U`` is lower triangular), which XLA vectorises over frames and components better
than a small matmul; above that it is one einsum. ``c`` is the model's mean of component means;
centring on it keeps float32 exact for data far from the origin (the quadratic-feature form
``[1, x, vech(x x^T)]`` loses ~|x|^2 / sigma^2 ulps to cancellation, e.g. data offset by +1000).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from danceestim.hmm import _smallla
from danceestim.hmm.filtering import band_of
from danceestim.hmm.params import HMMParams

__all__ = ["Prepared", "prepare", "component_log_probs", "log_trans_band"]


class Prepared(NamedTuple):
    """Per-model quantities precomputed once for scoring (unbatched)."""

    log_init: jax.Array  # [N]
    band: jax.Array  # [N, J+1]: band[i, d] = log a_{i, i+d} (-inf past the end)
    center: jax.Array  # [D]
    inv_chol: jax.Array  # [N, M, D, D]
    white_means: jax.Array  # [N, M, D]
    log_norm: jax.Array  # [N, M]: log c_im - sum log diag L - D/2 log 2 pi


log_trans_band = band_of
"""Diagonals of a ``[N, N]`` log transition matrix: ``[N, max_jump + 1]``
(:func:`~danceestim.hmm.filtering.band_of`)."""


def prepare(params: HMMParams) -> Prepared:
    """Precompute the scoring quantities of one (unbatched) model."""
    n, m, d = params.means.shape
    dtype = params.means.dtype
    if d <= _smallla.MAX_D:  # unrolled forward substitution over all N M factors at once
        inv_chol = _smallla.from_minor(_smallla.tril_inverse(_smallla.to_minor(params.chol)), (n, m))
    else:  # LAPACK, one factor at a time
        eye = jnp.broadcast_to(jnp.eye(d, dtype=dtype), params.chol.shape)
        inv_chol = solve_triangular(params.chol, eye, lower=True)
    center = jnp.mean(params.means, axis=(0, 1))
    white_means = jnp.einsum("nmij,nmj->nmi", inv_chol, params.means - center[None, None, :])
    log_diag = jnp.log(jnp.diagonal(params.chol, axis1=-2, axis2=-1))
    log_norm = params.log_weights - jnp.sum(log_diag, -1) - 0.5 * d * jnp.log(2 * jnp.pi).astype(dtype)
    return Prepared(
        log_init=params.log_init,
        band=log_trans_band(params.log_trans, params.max_jump),
        center=center,
        inv_chol=inv_chol,
        white_means=white_means,
        log_norm=log_norm,
    )


_UNROLL_MAX_D = 8  # up to this D the whitening is unrolled into fused elementwise code


def _whitened_sq_norm(prep: Prepared, xc: jax.Array) -> jax.Array:
    """``|U (x - c) - U (mu - c)|^2`` for every frame and component, ``[M, T, N]``."""
    d = xc.shape[-1]
    u = jnp.moveaxis(prep.inv_chol, (0, 1), (-2, -1))  # [E, D, N, M]
    wm = jnp.moveaxis(prep.white_means, -1, 0)  # [E, N, M]
    if d > _UNROLL_MAX_D:
        z = jnp.einsum("td,ednm->etnm", xc, u) - wm[:, None]
        return jnp.moveaxis(jnp.sum(z * z, axis=0), -1, 0)
    acc = jnp.zeros((), xc.dtype)
    for e in range(d):  # static, tiny: D(D+1)/2 fused multiply-adds (U is lower-triangular)
        z = -wm[e][None]
        for k in range(e + 1):
            z = z + u[e, k][None] * xc[:, k][:, None, None]
        acc = acc + z * z
    return jnp.moveaxis(acc, -1, 0)  # [M, T, N]


def component_log_probs(prep: Prepared, obs: jax.Array) -> jax.Array:
    """``log c_im + log N(o_t; mu_im, Sigma_im)`` for every component, ``[M, T, N]``.

    The mixture axis leads so that ``_stats.lse_leading`` can reduce it cheaply.
    """
    xc = obs - prep.center[None, :]
    return jnp.moveaxis(prep.log_norm, -1, 0)[:, None, :] - 0.5 * _whitened_sq_norm(prep, xc)
