"""Inference for left-to-right GMM-HMMs (paper eqs. 4-13): the public, validated entry points.

Each public function checks its inputs (``_kernels.validate``: shapes and dtypes always, values
only of data on the host, see :mod:`danceestim.hmm`), then runs one ``jit`` that broadcasts
batch axes by nested ``vmap``; the kernels (one model, one sequence, log space, time in
``lax.scan``) live in the package-private ``_kernels``. Given ``jax.Array`` inputs they copy
nothing to the host and never wait for the result. :func:`score_final_states` is the
Calculator's kernel itself, unvalidated and unjitted, for use inside a caller's own ``jit``,
``vmap`` or ``lax.scan`` (the online estimator, the discriminative objective);
:func:`score_final_states_many` the same for many models and windows, batch-minor (the
Calculator's batch path).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, Shaped

from danceestim.hmm import _checks, _kernels
from danceestim.hmm.params import HMMParams
from danceestim.shapes import ArrayLike

__all__ = [
    "log_likelihood",
    "final_state_posterior",
    "final_state_log_posterior",
    "posteriors",
    "Posteriors",
    "score_final_states",
    "score_final_states_many",
]


def score_final_states(
    params: HMMParams, obs: Float[Array, "T D"], length: Int[ArrayLike, ""] | int | None = None
) -> tuple[Float[Array, ""], Float[Array, " N"]]:
    """The Calculator's kernel: ``(log P(O | lambda), log P(q(T) = s_i | O, lambda))``.

    For one (unbatched) model and one sequence; pure and traceable (no validation, no ``jit``),
    so it composes with ``vmap``, ``jit``, ``grad`` and ``lax.scan``. Frames at ``t >= length``
    are padding and never read.

    Args:
        params: one model (``params.batch_shape == ()``).
        obs: ``[T, D]`` one observation sequence.
        length: true length (default ``T``); may be traced.

    Returns:
        The log-likelihood (scalar) and the final-state log posterior ``[N]`` (log space).
    """
    return _kernels.filter_one(params, obs, obs.shape[0] if length is None else length)


def score_final_states_many(
    params: HMMParams, obs: Float[Array, "G B T D"]
) -> tuple[Float[Array, "G P B"], Float[Array, "N G P B"]]:
    """:func:`score_final_states` for ``G`` groups of ``P`` models, each group scoring its own
    ``B`` full-length sequences, laid out batch-minor (pure and traceable, like it).

    ``params`` has batch shape ``[G, P]``, ``obs`` is ``[G, B, T, D]``; returns ``(log P(O)
    [G, P, B], log P(q_T = i | O) [N, G, P, B])``, the sequences the minor axis of every
    intermediate (the layout XLA:CPU vectorises: 3-5x faster than ``vmap`` of
    :func:`score_final_states` for 10,000 windows x 12 models), with the same arithmetic.
    """
    return _kernels.filter_many(params, obs)


class Posteriors(NamedTuple):
    """Forward-backward results for one sequence (or a batch of them).

    Attributes:
        log_likelihood: ``[...]`` log P(O | lambda).
        state: ``[..., T, N]`` P(q_t = s_i | O), zero on padding frames.
        mixture: ``[..., T, N, M]`` P(q_t = s_i, m_t = m | O), zero on padding frames.
        trans_counts: ``[..., N, N]`` expected transition counts sum_t P(q_t = i, q_{t+1} = j | O).
    """

    log_likelihood: jax.Array
    state: jax.Array
    mixture: jax.Array
    trans_counts: jax.Array


def _posteriors_one(params: HMMParams, obs, length) -> Posteriors:
    return Posteriors(*_kernels.estep(params, obs, length))


# --------------------------------------------------------------------------- public API


@jax.jit
def _log_likelihood_jit(params, obs, lengths):
    return _kernels.apply(lambda p, o, l: _kernels.filter_one(p, o, l)[0], params, obs, lengths)


@jax.jit
def _final_log_post_jit(params, obs, lengths):
    return _kernels.apply(lambda p, o, l: _kernels.filter_one(p, o, l), params, obs, lengths)


@jax.jit
def _posteriors_jit(params, obs, lengths):
    return _kernels.apply(_posteriors_one, params, obs, lengths)


def log_likelihood(
    params: HMMParams, obs: Shaped[ArrayLike, "*batch T D"], lengths: Shaped[ArrayLike, "*#batch"] | None = None
) -> Float[Array, "..."]:
    """Log-likelihood ``log P(O | lambda)`` by the forward algorithm (log space).

    Args:
        params: model(s) with batch shape ``P``.
        obs: ``[*S, T, D]`` observation sequences.
        lengths: optional ``[*S]`` (broadcastable) true lengths of sequences padded to ``T``.

    Returns:
        ``broadcast(P, S)`` array of log-likelihoods.
    """
    host = _kernels.validate(params, obs, lengths)
    ll = _log_likelihood_jit(params, obs, lengths)
    if host:
        _checks.check_scores_finite(ll)
    return ll


def final_state_log_posterior(
    params: HMMParams, obs: Shaped[ArrayLike, "*batch T D"], lengths: Shaped[ArrayLike, "*#batch"] | None = None
) -> tuple[Float[Array, "..."], Float[Array, "... N"]]:
    """Log-likelihood and ``log P(q(T) = s_i | O, lambda)`` for every state, from one forward pass.

    Returns:
        ``(log_lik [B], log_post [B, N])`` with ``B = broadcast(P, S)``; ``q(T)`` is the state at
        each sequence's own last frame.
    """
    host = _kernels.validate(params, obs, lengths)
    ll, log_post = _final_log_post_jit(params, obs, lengths)
    if host:
        _checks.check_scores_finite(ll)
    return ll, log_post


def final_state_posterior(
    params: HMMParams, obs: Shaped[ArrayLike, "*batch T D"], lengths: Shaped[ArrayLike, "*#batch"] | None = None
) -> Float[Array, "... N"]:
    """``P(q(T) = s_i | O, lambda)`` for every state ``i``: ``[*broadcast(P, S), N]``.

    The paper's eq. 13 sums the last ``L`` entries; all of them come from one forward pass.
    """
    _, log_post = final_state_log_posterior(params, obs, lengths)
    return jnp.exp(log_post)


def posteriors(
    params: HMMParams, obs: Shaped[ArrayLike, "*batch T D"], lengths: Shaped[ArrayLike, "*#batch"] | None = None
) -> Posteriors:
    """Forward-backward posteriors: state and mixture responsibilities, transition counts."""
    host = _kernels.validate(params, obs, lengths)
    post = _posteriors_jit(params, obs, lengths)
    if host:
        _checks.check_scores_finite(post.log_likelihood)
    return post
