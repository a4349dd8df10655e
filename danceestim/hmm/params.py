"""Parameters of a continuous left-to-right HMM with full-covariance GMM emissions.

Layout (per model; any number of leading batch axes ``P`` in front of every leaf):

* ``log_init``    ``[N]``         log initial state probabilities (paper eq. 8)
* ``log_trans``   ``[N, N]``      log transition probabilities, ``-inf`` outside the band (eq. 9)
* ``log_weights`` ``[N, M]``      log mixture weights ``c_im`` (eq. 11)
* ``means``       ``[N, M, D]``   component means ``mu_im``
* ``chol``        ``[N, M, D, D]`` lower Cholesky factors of the covariances ``Sigma_im``

``max_jump`` (how far a transition may jump forward; the paper's 2) is static metadata: it is
part of the model class and the shapes the inference kernels compile for.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Shaped

from danceestim.hmm import _checks
from danceestim.hmm._checks import band_mask
from danceestim.hmm._stats import safe_log
from danceestim.shapes import ArrayLike
from danceestim.validation import check_int

__all__ = ["HMMParams", "from_probs", "to_probs", "pad_mixtures", "band_mask", "EVENT_DIMS"]


Leaf = Any  # an array in a fitted model; any value inside JAX's tree utilities


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HMMParams:
    """A (batch of) left-to-right GMM-HMM(s). All probabilities are stored in log space.

    Leaves (shapes in the module docstring: ``[*P, N]``, ``[*P, N, N]``, ``[*P, N, M]``,
    ``[*P, N, M, D]``, ``[*P, N, M, D, D]``) are typed ``Leaf``: JAX's own tree utilities
    (``vmap`` axis specs, ``tree.map`` to ranks) put non-array values in them.
    """

    log_init: Leaf
    log_trans: Leaf
    log_weights: Leaf
    means: Leaf
    chol: Leaf
    max_jump: int = dataclasses.field(default=2, metadata=dict(static=True))

    @property
    def n_states(self) -> int:
        return self.means.shape[-3]

    @property
    def n_mix(self) -> int:
        return self.means.shape[-2]

    @property
    def n_features(self) -> int:
        return self.means.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.means.shape[:-3])

    @property
    def dtype(self):
        return self.means.dtype

    def replace(self, **kw) -> "HMMParams":
        return dataclasses.replace(self, **kw)

    def __getitem__(self, idx) -> "HMMParams":
        """Index the batch axes (``params[3]``, ``params[:, 0]``).

        An integer on the first batch axis is one compiled program for every leaf (index as
        data: any position, no recompile), not one eager op per leaf; other indices index
        each leaf."""
        batch = self.batch_shape
        if isinstance(idx, (int, np.integer)) and not isinstance(idx, bool) and batch:
            if not -batch[0] <= idx < batch[0]:
                raise IndexError(f"index {idx} is out of bounds for the first batch axis of size {batch[0]}")
            return _first_axis(self, jnp.asarray(idx % batch[0], jnp.int32))
        return jax.tree.map(lambda x: x[idx], self)


@jax.jit
def _first_axis(params: HMMParams, i) -> HMMParams:
    return jax.tree.map(lambda x: lax.dynamic_index_in_dim(x, i, keepdims=False), params)


# Event rank of each leaf, used to find and broadcast the batch axes.
EVENT_DIMS = {"log_init": 1, "log_trans": 2, "log_weights": 2, "means": 3, "chol": 4}


def from_probs(
    pi: Shaped[ArrayLike, "*P N"],
    A: Shaped[ArrayLike, "*P N N"],
    weights: Shaped[ArrayLike, "*P N M"],
    means: Shaped[ArrayLike, "*P N M D"],
    covs: Shaped[ArrayLike, "*P N M D D"],
    max_jump: int = 2,
    *,
    dtype=None,
) -> HMMParams:
    """Build parameters from plain probability arrays (hmmlearn's layout).

    Args:
        pi: ``[*P, N]`` initial probabilities.
        A: ``[*P, N, N]`` transition matrix, rows sum to one, zero outside the band.
        weights: ``[*P, N, M]`` mixture weights, rows sum to one.
        means: ``[*P, N, M, D]``.
        covs: ``[*P, N, M, D, D]`` symmetric positive-definite covariances.
        max_jump: the left-to-right band width (paper eq. 9: 2).
        dtype: floating dtype of the result (default: float32, or float64 under x64 if the
            inputs are float64).

    Raises:
        ValueError: on wrong shapes, non-finite values, rows that do not sum to one, a
            transition outside the band or a covariance that is not positive definite.
    """
    arrs = [np.asarray(x) for x in (pi, A, weights, means, covs)]
    if dtype is None:
        dtype = np.result_type(*[a.dtype if np.issubdtype(a.dtype, np.floating) else np.float32 for a in arrs])
        dtype = jax.dtypes.canonicalize_dtype(dtype)  # float32 unless x64 is enabled
    pi, A, weights, means, covs = arrs
    _checks.check_prob_arrays(pi, A, weights, means, covs, max_jump)
    chol = np.linalg.cholesky(covs.astype(np.float64))
    return HMMParams(
        log_init=safe_log(jnp.asarray(pi, dtype)),
        log_trans=safe_log(jnp.asarray(A, dtype)),
        log_weights=safe_log(jnp.asarray(weights, dtype)),
        means=jnp.asarray(means, dtype),
        chol=jnp.asarray(chol, dtype),
        max_jump=int(max_jump),
    )


def to_probs(params: HMMParams) -> tuple[
    Float[Array, "*P N"], Float[Array, "*P N N"], Float[Array, "*P N M"], Float[Array, "*P N M D"],
    Float[Array, "*P N M D D"]
]:
    """Inverse of :func:`from_probs`: ``(pi, A, weights, means, covs)`` as probabilities."""
    _checks.check_params(params)
    covs = params.chol @ jnp.swapaxes(params.chol, -1, -2)
    return (
        jnp.exp(params.log_init),
        jnp.exp(params.log_trans),
        jnp.exp(params.log_weights),
        params.means,
        covs,
    )


def pad_mixtures(params: HMMParams, n_mix: int) -> HMMParams:
    """The same model(s) with ``n_mix >= M`` components: the extra ones have weight exactly 0.

    The padding components copy component 0's mean and factor (finite, valid). Baum-Welch
    keeps a zero weight at zero (no responsibility ever reaches it) and scoring ignores it,
    so models with different M can train and score together in one batch (the sweep does).
    """
    _checks.check_params(params)
    extra = check_int("n_mix", n_mix, lo=params.n_mix) - params.n_mix
    if extra == 0:
        return params
    return _pad_mixtures(params, extra)


@partial(jax.jit, static_argnames=("extra",))
def _pad_mixtures(params: HMMParams, extra: int) -> HMMParams:
    """:func:`pad_mixtures`' padding, one program (not one eager op per leaf and step)."""

    def rep(x, axis):
        return jnp.concatenate([x] + [jnp.take(x, jnp.array([0]), axis=axis)] * extra, axis=axis)

    lw = params.log_weights
    return params.replace(
        log_weights=jnp.concatenate([lw, jnp.full(lw.shape[:-1] + (extra,), -jnp.inf, lw.dtype)], axis=lw.ndim - 1),
        means=rep(params.means, params.means.ndim - 2),
        chol=rep(params.chol, params.chol.ndim - 3),
    )
