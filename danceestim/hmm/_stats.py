"""Leaf module of the engine: numerics and data statistics shared by every other module.

Nothing here imports another engine module, so every module can import this one at the top
(no import cycles): the one covariance floor default, the per-channel data scale it is
relative to, the exact constrained covariance projection, one safe log and one logsumexp.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from danceestim.shapes import ArrayLike

__all__ = ["DEFAULT_COV_FLOOR", "RESOLUTION_ULPS", "safe_log", "lse_leading", "channel_scale", "floor_covariance"]

DEFAULT_COV_FLOOR = 1e-2
"""Eigenvalue floor of every covariance, relative to the training data's per-channel variance.

The one default of the engine, the estimator and the discriminative fine-tuning: the value the
estimator used for every result in the README.
With V = 15 windows, M = 2 and D = 6 a component holds ~7 frames, so without a floor its
covariance is nearly singular; the floor is a regulariser, not a parameter of the paper."""

RESOLUTION_ULPS = 1e4
"""A channel's scale is never taken below this many float ulps of its magnitude."""


def safe_log(x):
    """``log x`` for ``x >= 0`` with ``log 0 = -inf`` and no NaN in the gradient (double where)."""
    x = jnp.asarray(x)
    pos = x > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, x, 1.0)), -jnp.inf)


def lse_leading(x: Float[Array, "K *rest"] | Sequence[Float[Array, "*rest"]]) -> Float[Array, "*rest"]:
    """``logsumexp`` over the leading axis as elementwise ops (fast for a short axis).

    Slices of a short leading axis are combined elementwise, which XLA fuses and vectorises
    over the long trailing axes; a reduction over a short *last* axis does not vectorise.
    All ``-inf`` gives ``-inf`` (double-where: no NaN). A list of equal-shape arrays is combined
    as a chain of elementwise ops (no stack, no reduction), which fuses into its consumer.
    """
    if isinstance(x, (list, tuple)):  # a chain of elementwise ops: one loop fusion, no reduction
        m = functools.reduce(jnp.maximum, x)
        finite = jnp.isfinite(m)
        ms = jnp.where(finite, m, 0.0)
        total = functools.reduce(jnp.add, [jnp.exp(y - ms) for y in x])
    else:
        m = jnp.max(x, axis=0)
        finite = jnp.isfinite(m)
        ms = jnp.where(finite, m, 0.0)
        total = jnp.sum(jnp.exp(x - ms[None]), axis=0)
    return jnp.where(finite, ms + jnp.log(jnp.where(finite, total, 1.0)), m)


def channel_scale(obs: Float[Array, "V T D"], mask: Bool[Array, "V T"]) -> Float[Array, " D"]:
    """Per-channel scale (> 0) of the valid frames of ``obs`` ``[V, T, D]`` (``mask [V, T]``).

    The standard deviation, but at least ``RESOLUTION_ULPS`` ulps of the channel's mean
    magnitude: a channel that varies less than that (a near-constant sensor axis) is below
    what the float type resolves, and a floor scaled to its spread would let EM fit
    round-off. A channel that is exactly constant falls back to the largest other scale.
    """
    w = mask.astype(obs.dtype)[..., None]
    n = jnp.maximum(jnp.sum(w), 1.0)
    mean = jnp.sum(w * obs, axis=(0, 1)) / n
    var = jnp.sum(w * (obs - mean[None, None, :]) ** 2, axis=(0, 1)) / n
    eps = jnp.finfo(obs.dtype).eps
    var = jnp.maximum(var, (RESOLUTION_ULPS * eps * jnp.abs(mean)) ** 2)
    pos = var > 0
    fallback = jnp.where(jnp.any(pos), jnp.max(jnp.where(pos, var, 0.0)), 1.0)
    var = jnp.where(pos, var, fallback)
    return jnp.sqrt(var)


def floor_covariance(
    cov: Float[Array, "*batch D D"], scale: Float[Array, " D"], cov_floor: Float[ArrayLike, ""] | float
) -> Float[Array, "*batch D D"]:
    """Project a symmetric ``[..., D, D]`` covariance onto ``{Sigma >= floor * diag(scale^2)}``.

    Works in channel-whitened coordinates (``Sigma / (s s^T)``), where the constraint is an
    eigenvalue lower bound: clip the eigenvalues, transform back. Clipping is the exact
    maximiser of the Gaussian likelihood under the constraint, so EM stays monotone.
    """
    outer = scale[:, None] * scale[None, :]
    outer = outer.reshape((1,) * (cov.ndim - 2) + outer.shape)  # explicit batch axes
    c = cov / outer
    c = 0.5 * (c + jnp.swapaxes(c, -1, -2))
    evals, evecs = jnp.linalg.eigh(c)
    evals = jnp.maximum(evals, cov_floor)
    c = jnp.einsum("...ij,...j,...kj->...ik", evecs, evals, evecs)
    c = 0.5 * (c + jnp.swapaxes(c, -1, -2))
    return c * outer
