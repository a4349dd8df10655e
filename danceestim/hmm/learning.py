"""Baum-Welch (EM) for left-to-right GMM-HMMs over a training set of V sequences.

The M-step is exact (up to the round-off bound of :data:`CANCELLATION_BITS`) under one
constraint: every
covariance's eigenvalues are at least ``cov_floor`` times the training data's per-channel
variance. Clipping the eigenvalues of the weighted sample covariance at that bound is the exact
maximiser of the Gaussian likelihood under the constraint, so EM stays an EM and the
log-likelihood never decreases even when the floor is active (V = 15 sequences in D = 6 with
M = 3 give about 5 frames a component: singular without the floor).

The moments of every component come from one contraction of the responsibilities with the
frames' features ``[y, vech(y y^T)]``, ``y`` the frame minus the model's mean frame (so an
offset of the data, e.g. +1000, cancels exactly), and the covariance is ``E[y y^T] - (mu -
c)(mu - c)^T``. That form loses ``log2(E[y_i^2] / var_i)`` bits to cancellation; where any
component of a batch would lose more than :data:`CANCELLATION_BITS`, that iteration takes
the exact two-pass form for the batch (accumulated around the new means, any spread). The
one contraction is the faster form (``benchmarks/population.py --profile`` times the phases);
the paper run's fits never take the fallback.

Degenerate cases keep finite, sensible parameters: a component with no responsibility keeps
its mean and covariance (its weight goes to zero, as EM says), a state never visited keeps all
of its parameters and its transition row; transitions outside the band are never touched, so
they stay exactly zero.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Shaped

from danceestim import parallel
from danceestim.hmm import _checks, _kernels, _smallla
from danceestim.hmm._batch import broadcast_shape
from danceestim.hmm._stats import DEFAULT_COV_FLOOR, floor_covariance, safe_log
from danceestim.hmm.params import EVENT_DIMS, HMMParams
from danceestim.parallel import FIT_CHUNK, FIT_SPLIT, ROUND_CHUNKS
from danceestim.shapes import ArrayLike
from danceestim.validation import check_int, check_real

__all__ = ["baum_welch", "training_batch", "em_steps", "iteration_rounds", "FIT_CHUNK", "FIT_SPLIT", "ROUND_CHUNKS"]

CANCELLATION_BITS = 10
"""The M-step's covariances come from one contraction over the frames (centred one-pass, see
:func:`_m_step_moments`) unless some component of the batch would lose more than this many
bits to cancellation; then the whole batch takes the exact two-pass form. 10 of float32's 23
mantissa bits keep every covariance entry to ~1e-4 of its (floored) variance; another dtype
allows the same share of its own mantissa (float64: 23 of 52 bits)."""


def _centred_features(obs, mask):
    """``(c [D], features [V, T, D + D (D + 1) / 2])`` of a training set ``obs [V, T, D]``:
    ``c`` the mean valid frame, the features ``[y, vech(y y^T)]`` of ``y = x - c`` (zero on
    padding frames). They depend on the data only: computed once per fit, not per iteration."""
    d = obs.shape[-1]
    w = mask.astype(obs.dtype)[..., None]
    c = jnp.sum(w * obs, axis=(0, 1)) / jnp.maximum(jnp.sum(w), 1.0)  # [D]
    y = jnp.where(mask[..., None], obs - c[None, None], 0.0)  # [V, T, D]
    il, jl = np.tril_indices(d)
    return c, jnp.concatenate([y, y[..., il] * y[..., jl]], axis=-1)


def _m_step_moments(params: HMMParams, centred, gamma, mixture, counts, scale, cov_floor):
    """The exact M-step from the summed sufficient statistics of V sequences, all but the
    covariance floor and factorisation: ``(params with the new init, transitions, weights
    and means, weighted sample covariances [N, M, D, D] around the new means, alive [N, M],
    risk)``.

    The moments of every component are one contraction of the responsibilities ``[V T, N M]``
    with the frames' features ``[y, vech(y y^T)]`` (``centred``, :func:`_centred_features`),
    ``y`` the frame minus the model's mean valid frame ``c`` (so an offset of the data cancels
    exactly); the covariance is then
    ``E[y y^T] - (mu - c)(mu - c)^T``, which loses ``log2(E[y_i^2] / var_i)`` bits to
    cancellation. ``risk`` is True where some live component would lose more than
    :data:`CANCELLATION_BITS` (its variance measured against the floor it will get, ``cov_floor
    * scale^2``); the caller then recomputes the batch two-pass (:func:`_two_pass_cov`)."""
    dtype = params.means.dtype
    eps = jnp.finfo(dtype).eps
    c, feats = centred
    v, d = feats.shape[0], c.shape[0]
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
    # Means and covariances from one contraction over the frames (padding frames are zero in
    # y and carry no responsibility).
    alive = nk > eps * v  # [N, M]
    denom = jnp.where(alive, nk, 1.0)
    il, jl = np.tril_indices(d)
    n, m = nk.shape
    mom = jnp.einsum("vtk,vtf->kf", mixture.reshape(v, -1, n * m), feats.reshape(v, -1, feats.shape[-1]),
                     precision=lax.Precision.HIGHEST).reshape(n, m, -1) / denom[..., None]
    mc = mom[..., :d]  # mu - c
    means = jnp.where(alive[..., None], c[None, None] + mc, params.means)
    second = mom[..., d:]  # E[y_i y_j], lower triangle
    tri = second - mc[..., il] * mc[..., jl]
    cov = _from_tril(tri, d)
    var = jnp.maximum(jnp.diagonal(cov, axis1=-2, axis2=-1), (cov_floor * scale**2)[None, None])  # [N, M, D]
    sq = second[..., np.flatnonzero(il == jl)]  # E[y_i^2], [N, M, D]
    allowed = 2.0 ** (CANCELLATION_BITS * jnp.finfo(dtype).nmant / jnp.finfo(jnp.float32).nmant)
    risk = jnp.any(alive[..., None] & (sq > allowed * var))
    new = params.replace(log_init=log_init, log_trans=log_trans, log_weights=log_weights, means=means)
    return new, cov, alive, risk


def _from_tril(tri, d: int):
    """Symmetric ``[..., D, D]`` from its lower triangle ``[..., D (D + 1) / 2]`` in
    ``np.tril_indices`` order."""
    pos = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(*np.tril_indices(d)))}
    rows = [jnp.stack([tri[..., pos[max(i, j), min(i, j)]] for j in range(d)], axis=-1) for i in range(d)]
    return jnp.stack(rows, axis=-2)


def _two_pass_cov(obs, mask, mixture, means, alive):
    """Weighted sample covariances ``[N, M, D, D]`` around ``means``, accumulated two-pass
    (around the means themselves, never ``E[x x^T] - mu mu^T``): exact for any spread.

    One einsum, not the D (D + 1) / 2 unrolled entry reductions this M-step used before its
    one-pass form: the fallback rarely runs, and it is compiled into every fit program (a
    48-model program compiled in 4.4-4.6 s with the einsum, 4.6-4.8 s with the unrolled
    entries; 3 alternating compiles each)."""
    denom = jnp.where(alive, jnp.sum(mixture, axis=(0, 1)), 1.0)
    diff = obs[:, :, None, None, :] - means[None, None]  # [V, T, N, M, D]
    diff = jnp.where(mask[:, :, None, None, None], diff, 0.0)
    return (jnp.einsum("vtnm,vtnmi,vtnmj->nmij", mixture, diff, diff, precision=lax.Precision.HIGHEST)
            / denom[..., None, None])


def _floored_cholesky(cov, scale, cov_floor, basis=None):
    """Cholesky factors of the covariances ``[B, N, M, D, D]`` floored at ``cov_floor`` times the
    per-channel variance ``scale [B, D]`` of each model's data (``_stats.floor_covariance``'s
    projection: clip the eigenvalues in channel-whitened coordinates).

    For D <= ``_smallla.MAX_D`` the whole batch is one batch-minor ``[D, D, B N M]`` problem
    (Jacobi eigenvalues, unrolled Cholesky: vectorised over every matrix of every model);
    above it LAPACK, one matrix at a time. ``chol(S C S) = S chol(C)`` for ``S = diag(scale)``.

    ``basis``: the whitened covariances' eigenvectors from the previous EM iteration
    (``_smallla.floor_eigenvalues``'s ``v0``, or None above ``MAX_D``). EM's covariances move
    little from one iteration to the next, so the Jacobi sweeps start close to diagonal.
    Returns ``(factors, the new basis)``.
    """
    d = cov.shape[-1]
    outer = scale[:, None, None, :, None] * scale[:, None, None, None, :]  # [B, 1, 1, D, D]
    white = cov / outer
    if d > _smallla.MAX_D:
        floored = floor_covariance(white, jnp.ones((d,), cov.dtype), cov_floor)
        return jnp.linalg.cholesky(floored) * scale[:, None, None, :, None], None
    c = _smallla.to_minor(white)
    c = 0.5 * (c + jnp.swapaxes(c, 0, 1))  # as compiled, cov / outer is not bitwise symmetric (measured)
    if basis is None:
        basis = _smallla.start_basis(d, c.shape[-1], c.dtype)
    floored, basis = _smallla.floor_eigenvalues(c, cov_floor, basis)
    low = _smallla.cholesky(floored)
    return _smallla.from_minor(low, cov.shape[:-2]) * scale[:, None, None, :, None], basis


def iteration_rounds(n_iter: int) -> int:
    """Rows of the log-likelihood trace of a fit of ``n_iter`` iterations: the next power of two
    (1, 2, 4, 8, 16, 32, ...). ``n_iter`` itself is data in the program (:func:`em_steps`'s
    loop count), so every ``n_iter`` up to the same power of two runs one compiled program."""
    return 1 << (int(n_iter) - 1).bit_length()


def em_steps(params: HMMParams, obs, lengths, mask, scale, n_iter, tol, cov_floor, rounds: int | None = None):
    """``n_iter`` EM iterations on a flat batch (pure, traceable, unvalidated): ``params`` batch
    ``[B]`` and each model's training frames (:func:`training_batch`): ``obs [B, V, T, D]``
    with padding zeroed, ``lengths [B, V]``, ``mask [B, V, T]``, the channel scale
    ``scale [B, D]``; ``tol`` (``None``: never stop) and ``cov_floor`` as in
    :func:`baum_welch` (may be traced). ``n_iter`` may be traced too (at most ``rounds``,
    static; default ``n_iter``, which must then be a Python int): the loop runs ``n_iter``
    iterations. Returns (params, loglik ``[B, rounds]``), whose entries from ``n_iter`` on
    repeat the last iteration's.

    The E-step and the moments are per model (vmapped over B); the covariance floor and the
    factorisation run once over the whole batch (see :func:`_floored_cholesky`).
    """
    dtype = params.means.dtype
    estep = jax.vmap(jax.vmap(_kernels.estep, in_axes=(None, 0, 0)))
    centred = jax.vmap(_centred_features)(obs, mask)
    moments = jax.vmap(_m_step_moments, in_axes=(0, 0, 0, 0, 0, 0, None))
    two_pass = jax.vmap(_two_pass_cov)
    cov_floor = jnp.asarray(cov_floor, dtype)
    tol = jnp.asarray(-jnp.inf if tol is None else tol, dtype)

    if rounds is None:
        rounds = int(n_iter)
    n_iter = jnp.asarray(n_iter, jnp.int32)

    def iteration(carry):
        p, prev_ll, done, basis = carry
        with jax.named_scope("estep"):  # named scopes: the profile's phases (benchmarks/population.py --profile)
            ll, gamma, mixture, counts = estep(p, obs, lengths)
        total = jnp.sum(ll, axis=-1)  # [B]
        with jax.named_scope("moments"):
            new, cov, alive, risk = moments(p, centred, gamma, mixture, counts, scale, cov_floor)
        # One branch runs (a cond on the whole batch, not a select): the exact two-pass
        # covariances only where cancellation would cost precision.
        with jax.named_scope("two_pass"):
            cov = lax.cond(jnp.any(risk), lambda: two_pass(obs, mask, mixture, new.means, alive), lambda: cov)
        with jax.named_scope("floor"):
            chol, basis = _floored_cholesky(cov, scale, cov_floor, basis)
        # A dead component keeps its factor exactly. Cholesky of a matrix floored at
        # cov_floor * s^2 cannot fail in exact arithmetic; guard round-off by falling back to
        # the previous factor rather than emitting NaN.
        ok = alive & jnp.all(jnp.isfinite(chol), axis=(-1, -2))
        new = new.replace(chol=jnp.where(ok[..., None, None], chol, p.chol))
        converged = done | (total - prev_ll < tol)
        keep = lambda a, b: jnp.where(converged.reshape(converged.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        p_next = jax.tree.map(keep, p, new)
        total = jnp.where(done, prev_ll, total)
        return (p_next, total, converged, basis), total

    def body(i, state):
        carry, trace = state
        carry, total = iteration(carry)
        return carry, trace.at[i].set(total)

    b = obs.shape[0]
    n, m, d = params.means.shape[-3:]
    basis = None if d > _smallla.MAX_D else _smallla.start_basis(d, b * n * m, dtype)
    init = (params, jnp.full((b,), -jnp.inf, dtype), jnp.zeros((b,), bool), basis)
    # A loop of n_iter iterations (a while loop when n_iter is traced) writing into a trace of
    # `rounds` rows; the rows from n_iter on repeat the last iteration's log-likelihood.
    (params, _, _, _), trace = lax.fori_loop(0, n_iter, body, (init, jnp.zeros((rounds, b), dtype)))
    trace = jnp.where(jnp.arange(rounds)[:, None] < n_iter, trace, trace[jnp.clip(n_iter - 1, 0, rounds - 1)])
    return params, jnp.moveaxis(trace, 0, -1)


@partial(jax.jit, static_argnames=("full",))
def training_batch(params: HMMParams, obs, lengths, full: tuple[int, ...]):
    """``(params, frames)`` of a fit, flat: the batch axes of params, obs and lengths
    broadcast to ``full`` and flattened, and every model's training frames
    (``_kernels.training_frames``: ``(obs, lengths, mask, scale)``, padding zeroed) for
    :func:`em_steps`, in one program (pure, traceable, unvalidated; ``lengths`` may be None).
    The host-level fit (``baum_welch(devices=...)``) computes the frames in this program of
    their own, not in the EM program: fused into it, XLA rounds the channel scale differently
    in a one-device program and in an SPMD one (measured), and the fit must give the same
    numbers on any devices."""
    v, t, d = obs.shape[-3:]
    flat = int(np.prod(full, dtype=np.int64))
    p = jax.tree.map(
        lambda x, r: jnp.broadcast_to(x, full + x.shape[x.ndim - r:]).reshape((flat,) + x.shape[x.ndim - r:]),
        params, params.replace(**EVENT_DIMS))
    o = jnp.broadcast_to(obs, full + (v, t, d)).reshape((flat, v, t, d))
    if lengths is None:
        lens = jnp.full((flat, v), t, jnp.int32)
    else:
        lens = jnp.broadcast_to(jnp.asarray(lengths, jnp.int32), full + (v,)).reshape((flat, v))
    return p, jax.vmap(_kernels.training_frames)(o.astype(p.means.dtype), lens)


@partial(jax.jit, static_argnames=("full",))
def _unflatten(tree, full: tuple[int, ...]):
    """The flat batch axis back to the broadcast batch shape ``full`` (one program, not one
    eager reshape per leaf)."""
    return jax.tree.map(lambda x: x.reshape(full + x.shape[1:]), tree)


@partial(jax.jit, static_argnames=("full", "rounds"))
def _fit(params, obs, lengths, n_iter, tol, cov_floor, *, full: tuple[int, ...], rounds: int):
    """The whole fit as one program: :func:`training_batch`, :func:`em_steps` (``n_iter`` as
    data, ``rounds`` rounds), the batch shape back (``baum_welch`` without ``devices``)."""
    p, frames = training_batch(params, obs, lengths, full)
    return _unflatten(em_steps(p, *frames, n_iter, tol, cov_floor, rounds), full)


@functools.cache
def _em_chunk(rounds: int):
    """``em_steps`` as :func:`danceestim.parallel.map_chunks`' ``fn`` (one object per loop
    length, so its program is compiled once for every ``n_iter`` it serves)."""

    def fn(batch, n_iter, tol, cov_floor):
        p, frames = batch
        return em_steps(p, *frames, n_iter, tol, cov_floor, rounds)

    return fn


def baum_welch(
    params: HMMParams,
    obs: Shaped[ArrayLike, "*batch V T D"],
    lengths: Shaped[ArrayLike, "*#batch V"] | None = None,
    *,
    n_iter: int,
    tol: float | None = None,
    cov_floor: float = DEFAULT_COV_FLOOR,
    devices: Sequence[jax.Device] | str | None = None,
) -> tuple[HMMParams, Float[Array, "... n_iter"]]:
    """Re-estimate all parameters by Baum-Welch from V training sequences.

    Args:
        params: starting model(s), batch shape ``P``.
        obs: ``[*S, V, T, D]``: for each batch entry a training set of V sequences.
        lengths: optional ``[*S, V]`` true lengths (sequences padded to ``T``).
        n_iter: number of EM iterations (data: every ``n_iter`` up to the same power of two
            runs one compiled program, :func:`iteration_rounds`).
        tol: stop a model once an iteration improves its total log-likelihood by less than
            ``tol`` (absolute, like hmmlearn); its parameters and log-likelihood then stay put.
        cov_floor: eigenvalue floor of each covariance, relative to the per-channel variance of
            that model's training data.
        devices: ``None`` (default): a pure function, one program on the default device (or
            the caller's), the same numbers called directly as under a caller's ``jit``; it
            composes with ``jit`` and ``vmap``, and given ``jax.Array`` inputs it copies
            nothing back to the host (the value checks run on host data only, see
            :mod:`danceestim.hmm`). A sequence of ``jax.Device``, or ``"local"`` for every
            local device (the host's cores as the CLI configures them; a GPU): a host-level
            call that splits the batch over them (:func:`danceestim.parallel.map_chunks`):
            a batch of more than :data:`FIT_CHUNK` models (or of at least :data:`FIT_SPLIT`)
            runs as equal chunks spread evenly over the devices by one program compiled once
            for all of them (a device named twice counts once), a smaller batch on the first.
            Its results are the same bit for bit on any devices of one platform, land on the
            first, and are checked to be finite. The two placements round differently
            (float32 round-off); the estimator and the sweep pass ``"local"``. Not under a
            trace (``jit``, ``vmap``).

    Returns:
        ``(params, loglik)``: the re-estimated parameters (batch ``broadcast(P, S)``) and
        ``[*broadcast(P, S), n_iter]`` total log-likelihood of the training set under the
        parameters *entering* each iteration (non-decreasing).
    """
    check_int("n_iter", n_iter, lo=1)
    check_real("cov_floor", cov_floor, lo=0.0, lo_open=True)
    if tol is not None:
        check_real("tol", tol, lo=0.0)
    host = _kernels.validate(params, obs, lengths, seq_rank=3)
    if np.shape(obs)[-3] < 1:
        raise ValueError("obs has no training sequences (V=0): Baum-Welch needs at least one per model")
    if devices is not None:
        devices = parallel.local_devices(devices)
    obs = _kernels.as_array(obs)
    lengths = None if lengths is None else _kernels.as_array(lengths)
    shapes = [params.batch_shape, obs.shape[:-3]] + ([] if lengths is None else [np.shape(lengths)[:-1]])
    full = tuple(int(x) for x in broadcast_shape(*shapes))
    n_iter, rounds = int(n_iter), iteration_rounds(n_iter)
    if devices is None:
        new, trace = _fit(params, obs, lengths, np.int32(n_iter), tol, cov_floor, full=full, rounds=rounds)
        trace = trace[..., :n_iter]
        if host:
            _checks.check_scores_finite(trace)
        return new, trace
    if not all(_checks.is_concrete(x) for x in jax.tree.leaves((params, obs, lengths))):
        raise ValueError("baum_welch(devices=...) is a host-level call; under jit or vmap leave devices=None")
    p, frames = training_batch(params, obs, lengths, full)
    dtype = p.means.dtype
    scalars = (np.int32(n_iter), np.asarray(-np.inf if tol is None else tol, dtype), np.asarray(cov_floor, dtype))
    # FIT_CHUNK and FIT_SPLIT as this module has them (danceestim.parallel's), read at each call
    new, trace = parallel.map_chunks(_em_chunk(rounds), (p, frames), *scalars, devices=devices,
                                     chunk=FIT_CHUNK, split=FIT_SPLIT)
    new, trace = _unflatten((new, trace[..., :n_iter]), full)
    _checks.check_scores_finite(trace)
    return new, trace
