"""Dense linear algebra of many tiny matrices, laid out batch-minor (``[D, D, K]``).

Baum-Welch re-estimates one ``D x D`` covariance (D = 6) per component, state and model: at
population scale thousands per EM iteration. XLA:CPU hands ``eigh``, ``cholesky`` and
``triangular_solve`` to LAPACK one matrix at a time (~2.5 us each for ``syevd`` at D = 6,
measured: a third of a 16-subject fit); here the batch is the minor axis and every matrix entry
is a ``[K]`` vector, so each step of the algorithm is one vectorised elementwise op over all K
matrices at once.

* :func:`cholesky` / :func:`tril_inverse`: the textbook recurrences unrolled over the D (D + 1)
  / 2 entries (static D, no pivoting: the matrices are symmetric positive definite by
  construction; a non-positive pivot gives NaN, as LAPACK's factor does).
* :func:`eigh`: cyclic Jacobi in the parallel (round-robin) order: each of the D - 1 rounds of
  a sweep rotates D / 2 disjoint index pairs at once, sweeps repeat until every
  matrix's off-diagonal mass is below round-off (or a fixed cap). Jacobi is accurate to
  ulps of the matrix norm for every eigenvalue (Demmel & Veselic 1992), which is what the
  covariance floor needs.
* :func:`floor_eigenvalues`: the exact projection onto ``{C >= f I}`` (clip the eigenvalues),
  written as ``C + V diag(max(f - lambda, 0)) V^T``: a matrix whose eigenvalues all clear
  the floor is returned bit for bit. Given the eigenvectors of nearby matrices (``v0``, as
  Baum-Welch has them from its previous iteration) the sweeps start in that basis: 9-16
  rounds instead of 22-23 for the fit's covariances (measured), the basis re-orthonormalised
  by one Newton-Schulz step per call so round-off never accumulates.

The matrices of a round, the basis change and the convergence test are stacks ``[n, n, K]``:
each step is one elementwise op (or a static gather) over all pairs and matrices, so the
program stays a few dozen ops whatever D, quick to compile.

All functions work for any static D >= 1 and float32 or float64; D is meant to be small (the
unrolled Cholesky grows as D^3): the callers use them for D <= :data:`MAX_D`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["MAX_D", "cholesky", "tril_inverse", "eigh", "floor_eigenvalues", "start_basis", "to_minor", "from_minor"]

MAX_D = 8
"""Largest D the engine routes through these kernels (above it: LAPACK, one matrix at a time)."""

MAX_SWEEPS = 12
"""Cap on Jacobi sweeps. Convergence is quadratic: D = 6 in float32 takes 4-6 sweeps."""


def to_minor(a):
    """``[..., D, D]`` -> ``[D, D, K]`` (K = prod of the batch axes)."""
    d = a.shape[-1]
    return jnp.moveaxis(a.reshape((-1, d, d)), 0, -1)


def from_minor(a, batch_shape):
    """Inverse of :func:`to_minor`."""
    d = a.shape[0]
    return jnp.moveaxis(a, -1, 0).reshape(tuple(batch_shape) + (d, d))


def _stack(rows):
    return jnp.stack([jnp.stack(r) for r in rows])


def cholesky(a):
    """Lower Cholesky factor of each ``a[:, :, k]`` (symmetric positive definite), ``[D, D, K]``."""
    d = a.shape[0]
    zero = jnp.zeros_like(a[0, 0])
    low = [[zero] * d for _ in range(d)]
    for j in range(d):
        s = a[j, j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        ljj = jnp.sqrt(s)  # NaN for a non-positive pivot, like LAPACK's failed factor
        low[j][j] = ljj
        inv = 1.0 / ljj
        for i in range(j + 1, d):
            s = a[i, j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = s * inv
    return _stack(low)


def tril_inverse(low):
    """Inverse of each lower-triangular ``low[:, :, k]`` (forward substitution), ``[D, D, K]``."""
    d = low.shape[0]
    zero = jnp.zeros_like(low[0, 0])
    inv = [[zero] * d for _ in range(d)]
    diag = [1.0 / low[i, i] for i in range(d)]
    for j in range(d):
        inv[j][j] = diag[j]
        for i in range(j + 1, d):
            s = low[i, j] * inv[j][j]
            for k in range(j + 1, i):
                s = s + low[i, k] * inv[k][j]
            inv[i][j] = -s * diag[i]
    return _stack(inv)


def _next_round(n: int) -> np.ndarray:
    """The relabelling between two rounds of the round-robin ("circle") ordering, arranged so
    that every round rotates the pairs (0, 1), (2, 3), ...: entry ``i`` of the result is the
    current index that becomes index ``i``. n - 1 relabelled rounds meet every pair once."""
    h = n // 2
    slot = {}  # circle position -> index: position i pairs with n - 1 - i
    for i in range(h):
        slot[i], slot[n - 1 - i] = 2 * i, 2 * i + 1
    perm = np.empty(n, int)
    for c in range(n):  # circle position 0 stays; the others move one along (1 .. n-1)
        dest = 0 if c == 0 else 1 + (c % (n - 1))
        perm[slot[dest]] = slot[c]
    return perm


def _interleave(even, odd, axis: int):
    """The stack whose entries ``0, 2, 4, ...`` along ``axis`` are ``even``'s and ``1, 3, ...``
    are ``odd``'s."""
    shape = list(even.shape)
    shape[axis] *= 2
    return jnp.stack([even, odd], axis=axis + 1).reshape(shape)


def _rotate_pairs(a, v):
    """One parallel Jacobi round on stacked ``[n, n, K]`` matrices: annihilate ``a[2k, 2k+1]``
    for every k at once (the disjoint rotations commute), rows then columns of ``a``, columns
    of the eigenvectors ``v``. Each step is one elementwise op over all pairs and matrices."""
    n = a.shape[0]
    ev, od = np.arange(0, n, 2), np.arange(1, n, 2)
    app, aqq, apq = a[ev, ev], a[od, od], a[ev, od]  # [n / 2, K]
    zero = apq == 0
    tau = (aqq - app) / (2.0 * jnp.where(zero, 1.0, apq))
    t = jnp.where(tau >= 0, 1.0, -1.0) / (jnp.abs(tau) + jnp.hypot(1.0, tau))
    t = jnp.where(zero, 0.0, t)  # also t -> 0 for tau -> inf (apq below round-off)
    c = lax.rsqrt(1.0 + t * t)
    s = t * c
    top, bottom = a[0::2], a[1::2]  # rows: R = J^T A
    rows = _interleave(c[:, None] * top - s[:, None] * bottom, s[:, None] * top + c[:, None] * bottom, 0)
    left, right = rows[:, 0::2], rows[:, 1::2]  # columns: A' = R J
    out = _interleave(c[None] * left - s[None] * right, s[None] * left + c[None] * right, 1)
    left, right = v[:, 0::2], v[:, 1::2]  # V' = V J
    vec = _interleave(c[None] * left - s[None] * right, s[None] * left + c[None] * right, 1)
    pairs = np.zeros((n, n, 1), bool)
    pairs[ev, od] = pairs[od, ev] = True
    return jnp.where(pairs, jnp.zeros((), a.dtype), out), vec  # annihilated (exactly, by construction)


def _contract(terms):
    """``terms[0] + terms[1] + ...``, left to right."""
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def _basis(a, v0):
    """``v0^T a v0`` for stacked ``[n, n, K]`` matrices: ``a`` in the orthonormal basis ``v0``,
    as n broadcast multiply-adds of outer products over whole stacks."""
    n = a.shape[0]
    av = _contract([a[:, k][:, None] * v0[k][None, :] for k in range(n)])
    return _contract([v0[k][:, None] * av[k][None, :] for k in range(n)])


def _reorthonormalise(v):
    """One Newton-Schulz step towards the nearest orthogonal matrix, ``v (3 I - v^T v) / 2``,
    on stacked ``[n, n, K]`` matrices: a basis ``eps``-close to orthonormal comes back
    ``eps^2``-close, so the round-off of warm-started sweeps never accumulates over EM
    iterations."""
    n = v.shape[0]
    g = _contract([v[k][:, None] * v[k][None, :] for k in range(n)])  # v^T v
    h = jnp.where(np.eye(n, dtype=bool)[:, :, None], jnp.asarray(3.0, v.dtype), jnp.zeros((), v.dtype)) - g
    return 0.5 * _contract([v[:, k][:, None] * h[k][None, :] for k in range(n)])


def _jacobi(a, max_sweeps: int, v0=None):
    """Jacobi on ``[D, D, K]`` padded to an even ``n``: eigenvalues ``[n, K]``, the eigenvectors
    ``[n, n, K]`` (columns; the first D rows are ``a``'s) and which columns are real (``None``
    when D is even).

    ``v0 [n, n, K]`` (orthonormal columns, as this function returned them for a nearby matrix)
    warm-starts the sweeps: they diagonalise ``v0^T a v0``, which is nearly diagonal when ``a``
    is close to the matrix ``v0`` came from, and the eigenvectors come back as ``v0 W``."""
    d = a.shape[0]
    dtype = a.dtype
    a = 0.5 * (a + jnp.swapaxes(a, 0, 1))
    n = d + (d % 2)
    if n != d:  # an odd D gets one dummy index with a zero row and column: never rotated
        a = jnp.pad(a, ((0, 1), (0, 1), (0, 0)))
    v = start_basis(d, a.shape[-1], dtype)
    if v0 is not None:
        if v0.shape != a.shape:
            raise ValueError(f"v0 must have shape {a.shape} (the padded matrices'), got {v0.shape}")
        # A basis gone non-finite (from a NaN matrix) restarts cold, not poisoning later calls.
        v = jnp.where(jnp.all(jnp.isfinite(v0), axis=(0, 1)), v0.astype(dtype), v)
        v = _reorthonormalise(v)
        a = _basis(a, v)
        a = 0.5 * (a + jnp.swapaxes(a, 0, 1))
    tol = n * jnp.finfo(dtype).eps
    off_diagonal = ~np.eye(n, dtype=bool)[:, :, None]
    perm = _next_round(n) if n > 1 else None

    def unconverged(x):
        sq = x * x
        off = jnp.sum(jnp.where(off_diagonal, sq, 0.0), axis=(0, 1))
        tot = off + jnp.sum(jnp.where(off_diagonal, 0.0, sq), axis=(0, 1))
        return jnp.any(off > (tol * tol) * tot)

    def cond(carry):
        k, x, _ = carry
        return (k < max_sweeps * (n - 1)) & unconverged(x)

    def one_round(carry):
        k, x, vec = carry
        x, vec = _rotate_pairs(x, vec)
        return k + 1, x[perm][:, perm], vec[:, perm]  # relabel rows and columns; the vectors' columns

    if n > 1:
        _, a, v = lax.while_loop(cond, one_round, (jnp.asarray(0), a, v))
    evals = jnp.stack([a[i, i] for i in range(n)])
    real = None if n == d else jnp.abs(v[d]) != 1  # [n, K]: the dummy's column stays +-e_n exactly
    return evals, v, real


def eigh(a, max_sweeps: int = MAX_SWEEPS):
    """Eigenvalues ``[D, K]`` and eigenvectors ``[D, D, K]`` (columns) of symmetric ``[D, D, K]``.

    Unsorted (Jacobi order). Rounds run until every matrix's off-diagonal Frobenius norm is at
    most ``D eps`` times its Frobenius norm (the round-off level Jacobi settles at), at most
    ``max_sweeps`` sweeps. The loop body is one round (D / 2 rotations, then a static
    relabelling of the indices), which keeps the compiled program small.
    """
    evals, vecs, real = _jacobi(a, max_sweeps)
    vecs = vecs[: a.shape[0]]
    if real is None:
        return evals, vecs
    order = jnp.argsort(~real, axis=0, stable=True)[:-1]  # [D, K]: every column but the dummy's
    return jnp.take_along_axis(evals, order, axis=0), jnp.take_along_axis(vecs, order[None], axis=1)


def floor_eigenvalues(c, floor, v0=None):
    """The nearest (Frobenius, and the Gaussian likelihood's constrained maximiser) symmetric
    matrix with every eigenvalue >= ``floor``: ``c + V diag(max(floor - lambda, 0)) V^T``.

    ``c [D, D, K]`` symmetric; a matrix whose eigenvalues all clear the floor is returned as
    it came in (bit for bit), the others exactly symmetric. With ``v0`` (the eigenvectors this
    function returned for nearby matrices, ``[n, n, K]``, n = D rounded up to even) the Jacobi
    sweeps start from that basis and the result is ``(floored, eigenvectors)``; without it, the
    floored matrices.
    """
    evals, vecs_n, real = _jacobi(c, MAX_SWEEPS, v0)
    vecs = vecs_n[: c.shape[0]]
    lift = jnp.maximum(floor - evals, 0.0)  # [n, K]
    if real is not None:
        lift = jnp.where(real, lift, 0.0)
    w = vecs * lift[None]  # column j scaled by lift_j
    corr = sum(w[:, j][:, None] * vecs[:, j][None, :] for j in range(vecs.shape[1]))  # [D, D, K]
    out = c + corr
    out = 0.5 * (out + jnp.swapaxes(out, 0, 1))
    out = jnp.where(jnp.any(lift > 0, axis=0)[None, None], out, c)
    return out if v0 is None else (out, vecs_n)


def start_basis(d: int, k: int, dtype) -> "jnp.ndarray":
    """The cold start for :func:`floor_eigenvalues`'s ``v0``: identities ``[n, n, K]``."""
    n = d + (d % 2)
    return jnp.broadcast_to(jnp.eye(n, dtype=dtype)[:, :, None], (n, n, k))
