"""Maximum-likelihood fitting by gradient (optax), as an alternative to Baum-Welch.

Unconstrained parameterisation of the same model class:

* initial and transition probabilities: masked softmax over logits, the mask being the
  starting model's support (so the band, and ``pi = (1, 0, ...)``, stay exactly zero);
* mixture weights: softmax over logits;
* covariances: ``Sigma = L L^T + floor * diag(s^2)`` with ``L`` lower-triangular, diagonal
  ``exp(raw)``; ``s`` is the per-channel scale of the training data, as for Baum-Welch.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax
from jaxtyping import Array, Float, Shaped

from danceestim.hmm import _checks, _kernels
from danceestim.hmm._stats import DEFAULT_COV_FLOOR
from danceestim.hmm.params import HMMParams
from danceestim.shapes import ArrayLike
from danceestim.validation import check_int, check_real

__all__ = ["fit_gradient", "Unconstrained", "to_unconstrained", "from_unconstrained"]


class Unconstrained(NamedTuple):
    """The unconstrained parameters :func:`fit_gradient` (and the MMI fine-tuning) optimise."""

    init_logits: jax.Array
    trans_logits: jax.Array
    weight_logits: jax.Array
    means: jax.Array
    chol_raw: jax.Array


def to_unconstrained(params: HMMParams, scale: Float[Array, " D"],
                     cov_floor: Float[ArrayLike, ""] | float) -> Unconstrained:
    """Map one model (traceable) to the unconstrained parameters; inverse of
    :func:`from_unconstrained` for covariances above the floor ``cov_floor * diag(scale^2)``.

    Log-probabilities become logits (``-inf`` entries become 0; the template's support keeps
    them out), the covariance less its floor becomes a lower factor with log diagonal.
    """
    d = params.n_features
    cov = params.chol @ jnp.swapaxes(params.chol, -1, -2)
    floor = cov_floor * jnp.diag(scale**2)
    floor = floor.reshape((1,) * (cov.ndim - 2) + floor.shape)
    # Remove the floor part so the round trip starts from the same covariance. A covariance
    # sitting on the floor (an eigenvalue clipped by Baum-Welch) leaves a singular remainder:
    # there, remove only half of it (a slightly wider start, but finite).
    exact = jnp.linalg.cholesky(cov - floor)
    half = jnp.linalg.cholesky(cov - 0.5 * floor)
    tiny = jnp.finfo(cov.dtype).tiny ** 0.5
    ok = jnp.all(jnp.isfinite(exact), axis=(-1, -2)) & jnp.all(jnp.diagonal(exact, axis1=-2, axis2=-1) > tiny, axis=-1)
    chol = jnp.where(ok[..., None, None], exact, half)
    ok_half = (jnp.all(jnp.isfinite(chol), axis=(-1, -2))
               & jnp.all(jnp.diagonal(chol, axis1=-2, axis2=-1) > tiny, axis=-1))
    chol = jnp.where(ok_half[..., None, None], chol, params.chol)
    diag = jnp.diagonal(chol, axis1=-2, axis2=-1)
    raw = jnp.tril(chol, -1) + jnp.einsum("...i,ij->...ij", jnp.log(diag), jnp.eye(d, dtype=chol.dtype))
    fin = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)  # noqa: E731
    return Unconstrained(fin(params.log_init), fin(params.log_trans), fin(params.log_weights), params.means, raw)


def from_unconstrained(
    raw: Unconstrained, template: HMMParams, scale: Float[Array, " D"], cov_floor: Float[ArrayLike, ""] | float
) -> HMMParams:
    """Map unconstrained parameters back to a valid model (traceable, differentiable).

    ``template`` gives the support (entries ``-inf`` in its ``log_init``/``log_trans`` stay
    exactly ``-inf``: the band and ``pi = (1, 0, ...)``) and ``max_jump``.
    """
    init_mask = jnp.isfinite(template.log_init)
    trans_mask = jnp.isfinite(template.log_trans)
    log_init = jax.nn.log_softmax(jnp.where(init_mask, raw.init_logits, -jnp.inf))
    log_trans = jax.nn.log_softmax(jnp.where(trans_mask, raw.trans_logits, -jnp.inf), axis=-1)
    log_w = jax.nn.log_softmax(raw.weight_logits, axis=-1)
    d = raw.means.shape[-1]
    eye = jnp.eye(d, dtype=raw.means.dtype)
    eye = eye.reshape((1,) * (raw.chol_raw.ndim - 2) + eye.shape)
    lower = jnp.tril(raw.chol_raw, -1) + jnp.exp(jnp.diagonal(raw.chol_raw, axis1=-2, axis2=-1))[..., None] * eye
    floor = (cov_floor * jnp.diag(scale**2)).reshape(eye.shape)
    cov = lower @ jnp.swapaxes(lower, -1, -2) + floor
    return template.replace(
        log_init=jnp.where(init_mask, log_init, -jnp.inf),
        log_trans=jnp.where(trans_mask, log_trans, -jnp.inf),
        log_weights=log_w,
        means=raw.means,
        chol=jnp.linalg.cholesky(cov),
    )


def _fit_one(params: HMMParams, obs, lengths, n_steps: int, learning_rate, cov_floor):
    dtype = params.means.dtype
    obs, lengths, mask, scale = _kernels.training_frames(obs.astype(dtype), lengths)
    n_frames = jnp.sum(mask).astype(dtype)
    raw = to_unconstrained(params, scale, cov_floor)
    opt = optax.adam(learning_rate)

    def total_ll(r):
        p = from_unconstrained(r, params, scale, cov_floor)
        ll = jax.vmap(lambda o, l: _kernels.filter_one(p, o, l)[0])(obs, lengths)
        return jnp.sum(ll)

    loss = lambda r: -total_ll(r) / n_frames  # noqa: E731

    def step(carry, _):
        r, state = carry
        val, g = jax.value_and_grad(loss)(r)
        updates, state = opt.update(g, state, r)
        return (optax.apply_updates(r, updates), state), -val * n_frames

    (raw, _), trace = lax.scan(step, (raw, opt.init(raw)), None, length=n_steps)
    return from_unconstrained(raw, params, scale, cov_floor), trace


@partial(jax.jit, static_argnames=("n_steps",))
def _fit_gradient_jit(params, obs, lengths, n_steps, learning_rate, cov_floor):
    return _kernels.apply(lambda p, o, l: _fit_one(p, o, l, n_steps, learning_rate, cov_floor),
                          params, obs, lengths, seq_rank=3)


def fit_gradient(
    params: HMMParams,
    obs: Shaped[ArrayLike, "*batch V T D"],
    lengths: Shaped[ArrayLike, "*#batch V"] | None = None,
    *,
    n_steps: int = 500,
    learning_rate: float = 0.03,
    cov_floor: float = DEFAULT_COV_FLOOR,
) -> tuple[HMMParams, Float[Array, "... n_steps"]]:
    """Maximise the training log-likelihood by Adam (optax), batched like :func:`baum_welch`.

    Args:
        params: starting model(s); their zero pattern (band, ``pi``) is kept exactly.
        obs: ``[*S, V, T, D]`` training sequences; ``lengths`` optional ``[*S, V]``.
        n_steps: optimiser steps (static).
        learning_rate: Adam step size.
        cov_floor: every covariance is ``L L^T + cov_floor * diag(s^2)``.

    Returns:
        ``(params, loglik [..., n_steps])``: final model(s) and the total log-likelihood before
        each step.

    Given ``jax.Array`` inputs it copies nothing back to the host (the value checks run on host
    data only, see :mod:`danceestim.hmm`); ``learning_rate`` and ``cov_floor`` are sent as data.
    """
    check_int("n_steps", n_steps, lo=1)
    check_real("learning_rate", learning_rate, lo=0.0, lo_open=True)
    check_real("cov_floor", cov_floor, lo=0.0, lo_open=True)
    host = _kernels.validate(params, obs, lengths, seq_rank=3)
    if np.shape(obs)[-3] < 1:
        raise ValueError("obs has no training sequences (V=0): fit_gradient needs at least one per model")
    new, trace = _fit_gradient_jit(params, _kernels.as_array(obs), lengths, int(n_steps), learning_rate, cov_floor)
    if host:
        _checks.check_scores_finite(trace)
    return new, trace
