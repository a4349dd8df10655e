"""The Calculator (paper Fig. 4, eq. 13): reference log-probabilities of the candidate steps.

For a window ``O`` and the model ``lambda_k`` of each candidate transition,

    log P_k = log P(O | lambda_k) + log sum_{l=1..L} P(q(T) = s_{N-(L-l)} | O, lambda_k)

(log space throughout). One forward pass per model gives the final-state posterior over all N
states, hence every L at once: :func:`tail_log_probs` returns the whole ``[N]`` tail (entry
``L - 1`` is eq. 13 with that L), so a grid of L costs one pass.

Kernels (pure, traceable, for one window; ``vmap`` them, use them under ``jit`` or inside a
``lax.scan``):

* :func:`tail_log_probs` ``(params [*P], window [T, D]) -> [*P, N]``
* :func:`candidate_log_probs` ``(tail [12, N], prev, n_last) -> [K]``: a previous step's
  candidates in their fixed order (``-inf`` for padding columns), ``L`` given as data;
* :func:`reference_log_probs`: the two composed, for one subject's 12 models.

Batch entry point (host level): :func:`tails_for_windows` scores many windows, each against
*its own* subject's models only (windows are grouped by subject and padded to a bucketed size,
so the cost is windows, not windows x subjects, and a new B within a bucket does not
recompile). Its program is pure (:func:`_tails_grouped`); where it runs is
:func:`danceestim.parallel.map_slices`' business (the windows sliced over the local devices
from :data:`SCORE_SPLIT` on; ``calculator.SCORE_SPLIT`` is the one it passes, read at each call).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Int

from danceestim import parallel
from danceestim.hmm import HMMParams, score_final_states, score_final_states_many
from danceestim.knowledge import N_TRANSITIONS, candidate_table
from danceestim.parallel import SCORE_SPLIT
from danceestim.shapes import ArrayLike

__all__ = ["tail_log_probs", "candidate_log_probs", "reference_log_probs", "tails_for_windows", "bucket_size",
           "SCORE_SPLIT"]


def tail_log_probs(params: HMMParams, window: Float[Array, "T D"]) -> Float[Array, "*P N"]:
    """Eq. 13 for every L: ``[*P, N]``, entry ``l - 1`` = ``log P(O|lambda) + log sum`` of the
    last ``l`` final-state posteriors. ``params`` may have any batch shape ``P`` (e.g. the 12
    transition models); the model-only work (inverse factors) is not repeated under a ``vmap``
    over windows."""
    batch = params.batch_shape
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[len(batch):]), params)
    ll, log_post = jax.vmap(score_final_states, in_axes=(0, None))(flat, window)  # [P], [P, N]
    n = log_post.shape[-1]
    # tail[l-1] = log sum_{i >= N-l} post_i, as a masked [N, N] logsumexp: N is small, and unlike
    # lax.cumlogsumexp its gradient is finite (the discriminative fine-tuning differentiates it).
    last_l = jnp.arange(n)[None, :] >= (n - 1 - jnp.arange(n))[:, None]  # [l-1, i]
    masked = jnp.where(last_l[None], log_post[:, None, :], -jnp.inf)  # [P, N(l), N(i)]
    tail = ll[:, None] + jax.scipy.special.logsumexp(masked, axis=-1)
    return tail.reshape(batch + tail.shape[-1:])


def candidate_log_probs(
    tail: Float[Array, "*Q 12 N"], prev: Int[ArrayLike, ""] | int, n_last: Int[ArrayLike, ""] | int
) -> Float[Array, "*Q K"]:
    """``log P_k`` of ``prev``'s candidates (``-inf`` on padding columns) for ``L = n_last``.

    ``prev`` and ``n_last`` may be traced: one compiled program serves every L.
    """
    model_idx, _, valid = candidate_table()
    prev = jnp.asarray(prev)
    tail_l = jnp.take(tail, jnp.asarray(n_last) - 1, axis=-1)  # [*Q, 12]
    idx = jnp.asarray(model_idx)[prev]  # [K]
    out = jnp.take(tail_l, idx, axis=-1)
    return jnp.where(jnp.asarray(valid)[prev], out, -jnp.inf)


def reference_log_probs(
    params: HMMParams, prev: Int[ArrayLike, ""] | int, window: Float[Array, "T D"], n_last: Int[ArrayLike, ""] | int
) -> Float[Array, " K"]:
    """The Calculator for one window: ``log P_k`` of ``prev``'s candidates under one subject's
    12 models (``params`` batch ``[12]``), for ``L = n_last`` (data, not static)."""
    return candidate_log_probs(tail_log_probs(params, window), prev, n_last)


def bucket_size(n: int, minimum: int = 8, fine: int = 128, step: int = 1024) -> int:
    """Padded batch size for ``n`` items: the next power of two (at least ``minimum``) up to
    ``fine``, then the next multiple of ``fine`` up to ``step``, then of ``step``. Few programs
    (4 powers, 7 multiples of 128, then one per 1,024), and at most ~20 % padding above 128 items
    (10,000 windows pad to 10,240; 16 subjects of ~625 windows each to 16 x 640, not 16 x 1,024)."""
    n = max(int(n), 1)
    if n <= fine:
        return max(minimum, 1 << (n - 1).bit_length())
    if n <= step:
        return -(-n // fine) * fine
    return -(-n // step) * step


@jax.jit
def _tails_grouped(params: HMMParams, windows: jax.Array) -> jax.Array:
    """:func:`tail_log_probs` of each group's windows under its own models: ``params [S, *P]``,
    ``windows [S, Bg, T, D]`` -> ``[S, *P, N, Bg]`` (windows minor; see :func:`_pick`). Computed
    batch-minor by the engine's :func:`~danceestim.hmm.score_final_states_many` (vmapping
    ``tail_log_probs`` leaves the short state axis minor, where XLA:CPU does not vectorise the
    forward step's shifts); the same values (tested)."""
    batch = params.batch_shape
    flat = jax.tree.map(lambda x: x.reshape(batch[:1] + (-1,) + x.shape[len(batch):]), params)
    ll, log_post = score_final_states_many(flat, windows)  # [S, P, B], [N, S, P, B]
    n = log_post.shape[0]
    # Running log-sum of the last l posteriors, l = 1..N (not differentiated here;
    # tail_log_probs keeps the gradient-safe masked form). A scan over states, not a Python
    # chain: fused into one loop, each element of the chain's l-th step would recompute the
    # steps before it (measured 74 ms against ~2 ms for 10,000 x 12 windows).
    def add(run, x):
        run = jnp.logaddexp(run, x)
        return run, run

    _, rest = lax.scan(add, log_post[n - 1], log_post[n - 2:: -1])
    run = jnp.concatenate([log_post[n - 1][None], rest])  # [N(l), S, P, B]
    tail = jnp.moveaxis(run + ll[None], 0, -2)  # [S, P, N, B]: windows stay minor
    return tail.reshape(batch + tail.shape[-2:])


@jax.jit
def _pick(tails: jax.Array, group: jax.Array, slot: jax.Array) -> jax.Array:
    """``tails [S, *P, N, Bg]`` -> ``[B, *P, N]``: each window's row, by group and slot. A
    program of its own: fused into ``_tails_grouped``, the transpose to windows-major would
    recompute the tail chain per output element in scalar code (XLA:CPU drops optimisation
    barriers, measured 67 ms against 1 ms materialised for 10,000 x 12 windows)."""
    return tails[group, ..., slot]


@partial(jax.jit, static_argnames=("axis",))
def _groups_first(params: HMMParams, axis: int | None) -> HMMParams:
    """The subjects' batch axis ``axis`` moved first (``None``: a new group axis of 1), in one
    program (not one eager op per leaf)."""
    if axis is None:
        return jax.tree.map(lambda x: x[None], params)
    return jax.tree.map(lambda x: jnp.moveaxis(x, axis, 0), params)


def tails_for_windows(
    params: HMMParams,
    windows: Float[ArrayLike, "B T D"],
    subject_pos: Int[ArrayLike, " B"] | None = None,
    *,
    devices: Sequence[jax.Device] | str | None = None,
) -> Float[Array, "B *Q 12 N"]:
    """Eq. 13 tails of many windows, each against its own subject's models: ``[B, *Q, 12, N]``.

    Args:
        params: ``[*Q, S, 12]`` models per subject (``subject_pos`` given), or ``[*Q, 12]``
            shared by every window (``subject_pos=None``). ``Q`` are extra model-set axes
            (e.g. the sweep's grid of M), scored together.
        windows: ``[B, T, D]`` observation sequences.
        subject_pos: ``[B]`` position of each window's subject on the ``S`` axis.
        devices: where the windows are scored (:func:`danceestim.parallel.map_slices`), an
            equal slice each, from :data:`SCORE_SPLIT` padded windows a subject on (default:
            every local device; ``"local"`` says the same). The same numbers on any devices of
            one platform; the result lands on the first.

    Inputs are not validated here (the estimator validates them once per call).
    """
    windows = np.asarray(windows)
    b = windows.shape[0]
    batch = params.batch_shape
    if batch[-1:] != (N_TRANSITIONS,):
        raise ValueError(f"params must end with the {N_TRANSITIONS} transition models, got batch shape {batch}")
    if subject_pos is None:
        params = _groups_first(params, None)  # one group: S = 1
        subject_pos = np.zeros(b, np.int64)
    else:
        params = _groups_first(params, len(batch) - 2)  # [S, *Q, 12]
        subject_pos = np.asarray(subject_pos, np.int64)
    n_groups = params.batch_shape[0]
    counts = np.bincount(subject_pos, minlength=n_groups)
    width = bucket_size(int(counts.max()) if b else 1)
    order = np.argsort(subject_pos, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.empty(b, np.int64)
    slot[order] = np.arange(b) - np.repeat(starts, counts)
    grid = np.zeros((n_groups, width), np.int64)  # padding slots repeat a real window (finite)
    grid[:] = order[0] if b else 0
    grid[subject_pos, slot] = np.arange(b)
    grouped = windows[grid] if b else np.zeros((n_groups, width) + windows.shape[1:], windows.dtype)
    # The windows are the minor axis of every op of _tails_grouped: sliced over the devices.
    out = parallel.map_slices(_tails_grouped, params, grouped, axis=1, devices=devices,
                              split=SCORE_SPLIT)  # [S, *Q, 12, N, width]
    return _pick(out, jnp.asarray(subject_pos), jnp.asarray(slot))
