"""The Evaluator (paper eqs. 1-3) in log space: output the best candidate step if
``log P_kmax - log P_k2nd > log kappa``, otherwise STOP.

A tie is a STOP, so is a ratio exactly at kappa, and so is every score being ``-inf``; a
previous step with a single candidate would be decided by the rules alone (no waltz step has
one: K is 2 or 3). :func:`evaluate` and :func:`decide` are pure, traceable kernels (kappa as
data: one compiled program serves every kappa); :func:`check_kappa` and :func:`check_l`
validate grids on the host.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from danceestim.knowledge import STOP, candidate_table
from danceestim.shapes import ArrayLike
from danceestim.validation import is_concrete

__all__ = ["evaluate", "decide", "check_kappa", "check_l"]


def check_kappa(kappa) -> np.ndarray:
    """kappa (scalar or 1-D grid) as float64; each a real number >= 1."""
    if isinstance(kappa, (str, bytes)) or np.asarray(kappa).dtype.kind not in "iuf":
        raise TypeError(f"kappa must be a real number >= 1 or an array of them, got {kappa!r}")
    k = np.asarray(kappa, np.float64)
    if k.ndim > 1 or k.size == 0:
        raise ValueError(f"kappa must be a scalar or a non-empty 1-D grid, got shape {k.shape}")
    if not np.all(np.isfinite(k)) or np.any(k < 1):
        raise ValueError(f"kappa must be >= 1 (a ratio of the two best probabilities), got {kappa}")
    return k


def check_l(n_last, n_states) -> np.ndarray:
    """L (scalar or 1-D grid) as int64; each an integer in 1..N."""
    l_ = np.asarray(n_last)
    if l_.dtype.kind not in "iu":
        raise TypeError(f"L (n_last) must be an integer in 1..N={n_states} or an array of them, got {n_last!r}")
    if l_.ndim > 1 or l_.size == 0 or np.any(l_ < 1) or np.any(l_ > n_states):
        raise ValueError(f"L must be an integer in 1..N={n_states}, got {n_last}")
    return l_.astype(np.int64)


def evaluate(
    log_p: Float[ArrayLike, "*batch K"], valid: Bool[ArrayLike, "*batch K"], log_kappa: Float[ArrayLike, "..."] | float
) -> Int[Array, "*batch"]:
    """Evaluator (eqs. 1-3) on candidate log reference probabilities.

    Args:
        log_p: ``[..., K]`` log P_k (``-inf`` allowed).
        valid: ``[..., K]`` which candidates exist.
        log_kappa: scalar or broadcastable threshold ``log kappa >= 0``.

    Returns:
        ``[...]`` int32: index of the chosen candidate, or ``-1`` for STOP. A lone valid
        candidate is chosen by the rules alone; all-``-inf`` scores are a STOP.
    """
    if is_concrete(log_p) and np.any(np.isnan(np.asarray(log_p))):
        raise ValueError("log_p contains NaN (reference log-probabilities are finite or -inf)")
    log_p = jnp.where(valid, log_p, -jnp.inf)
    order = jnp.argsort(-log_p, axis=-1)
    top = jnp.take_along_axis(log_p, order[..., :1], -1)[..., 0]
    second = (jnp.take_along_axis(log_p, order[..., 1:2], -1)[..., 0] if log_p.shape[-1] > 1
              else jnp.full_like(top, -jnp.inf))
    n_valid = jnp.sum(valid, axis=-1)
    finite_top = jnp.isfinite(top)
    # margin: +inf if the runner-up is impossible; guarded so -inf - -inf never appears.
    margin = jnp.where(jnp.isfinite(second), top - jnp.where(jnp.isfinite(second), second, 0.0), jnp.inf)
    confident = finite_top & (margin > log_kappa)
    choose = (n_valid == 1) | confident
    return jnp.where(choose & (n_valid > 0), order[..., 0], -1).astype(jnp.int32)


def decide(
    log_p: Float[ArrayLike, "*batch K"], prev: Int[ArrayLike, "..."] | int, log_kappa: Float[ArrayLike, "..."] | float
) -> Int[Array, "*batch"]:
    """Evaluator over previous steps: ``log_p [B, K_max]`` in candidate order -> next step or -1."""
    _, next_step, valid = candidate_table()
    prev = jnp.asarray(prev)
    log_p = jnp.asarray(log_p)
    cand_valid = jnp.broadcast_to(jnp.asarray(valid)[prev], log_p.shape)  # leading axes: L grid
    cand_step = jnp.broadcast_to(jnp.asarray(next_step)[prev], log_p.shape)
    choice = evaluate(log_p, cand_valid, log_kappa)
    steps = jnp.take_along_axis(cand_step, jnp.maximum(choice, 0)[..., None], -1)[..., 0]
    return jnp.where(choice >= 0, steps, int(STOP))
