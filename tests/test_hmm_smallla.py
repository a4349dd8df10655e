"""The batch-minor small linear algebra of Baum-Welch's M-step (``hmm._smallla``) against numpy
(LAPACK in float64): Cholesky, triangular inverse, Jacobi eigenvalues and the eigenvalue floor."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from danceestim.hmm import _smallla as la

DIMS = [1, 2, 3, 5, 6, 8]


def _minor(a):
    return jnp.asarray(np.moveaxis(a, 0, -1))


def _major(a):
    return np.moveaxis(np.asarray(a), -1, 0)


def _spd(rng, k, d, frames=None, dtype=np.float32):
    """Sample covariances of ``frames`` points (rank-deficient when frames <= d)."""
    x = rng.normal(size=(k, d, frames or d + 3)) * rng.uniform(0.1, 10.0, size=(k, d, 1))
    return (x @ np.swapaxes(x, 1, 2) / x.shape[-1]).astype(dtype)


def _hard_cases(d, dtype):
    """Already diagonal, repeated eigenvalues, zero, rank one, a wide dynamic range."""
    rng = np.random.default_rng(d)
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    spread = np.diag(np.logspace(-6, 6, d)) if d > 1 else np.eye(1)
    v = rng.normal(size=(d, 1))
    cases = [np.diag(np.arange(1.0, d + 1)), 3.0 * np.eye(d), np.zeros((d, d)), v @ v.T, q @ spread @ q.T,
             q @ np.diag(np.r_[np.ones(d - 1), 1e-3]) @ q.T]
    return np.stack(cases).astype(dtype)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_cholesky_and_inverse_match_lapack(rng, d, dtype):
    a = _spd(rng, 64, d, dtype=dtype) + np.eye(d, dtype=dtype)
    with jax.enable_x64(dtype == np.float64):
        low = _major(jax.jit(la.cholesky)(_minor(a)))
        inv = _major(jax.jit(la.tril_inverse)(_minor(low)))
    ref = np.linalg.cholesky(a.astype(np.float64))
    tol = 1e-5 if dtype == np.float32 else 1e-12
    scale = np.abs(ref).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(low / scale, ref / scale, atol=tol)
    assert np.all(np.triu(low, 1) == 0) and np.all(np.triu(inv, 1) == 0)
    np.testing.assert_allclose(inv @ low, np.broadcast_to(np.eye(d), inv.shape), atol=10 * tol)


def test_cholesky_of_an_indefinite_matrix_is_nan():
    a = np.array([[[1.0, 2.0], [2.0, 1.0]]], np.float32)
    assert np.isnan(_major(la.cholesky(_minor(a)))).any()


def _check_eigh(a, evals, vecs, tol):
    a64 = a.astype(np.float64)
    ref = np.linalg.eigvalsh(a64)
    norm = np.maximum(np.linalg.norm(a64, axis=(1, 2)), 1e-30)[:, None]
    np.testing.assert_allclose(np.sort(evals, -1) / norm, ref / norm, atol=tol)
    d = a.shape[-1]
    np.testing.assert_allclose(np.swapaxes(vecs, 1, 2) @ vecs, np.broadcast_to(np.eye(d), vecs.shape), atol=tol)
    rec = np.einsum("kij,kj,klj->kil", vecs, evals, vecs)
    np.testing.assert_allclose(rec / norm[..., None], a64 / norm[..., None], atol=tol)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_jacobi_eigh_matches_lapack(rng, d, dtype):
    a = np.concatenate([_spd(rng, 200, d, frames=max(d - 2, 1), dtype=dtype), _spd(rng, 200, d, dtype=dtype),
                        _hard_cases(d, dtype)])
    with jax.enable_x64(dtype == np.float64):
        evals, vecs = jax.jit(la.eigh)(_minor(a))
        assert evals.dtype == dtype
    _check_eigh(a, _major(evals), _major(vecs), 2e-6 if dtype == np.float32 else 1e-13)


def test_jacobi_empty_batch_and_nan_terminate():
    evals, vecs = la.eigh(jnp.zeros((6, 6, 0), jnp.float32))
    assert evals.shape == (6, 0) and vecs.shape == (6, 6, 0)
    bad = np.full((1, 4, 4), np.nan, np.float32)
    evals, _ = jax.jit(la.eigh)(_minor(bad))  # the sweep cap bounds the loop: NaN in, NaN out
    assert np.isnan(np.asarray(evals)).all()


def _floor_reference(a, floor):
    w, v = np.linalg.eigh(a.astype(np.float64))
    return np.einsum("kij,kj,klj->kil", v, np.maximum(w, floor), v)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_floor_eigenvalues_is_the_clipped_projection(rng, d, dtype):
    a = np.concatenate([_spd(rng, 300, d, frames=d + 1, dtype=dtype), _hard_cases(d, dtype)])
    floor = 0.05
    with jax.enable_x64(dtype == np.float64):
        got = _major(jax.jit(la.floor_eigenvalues)(_minor(a), jnp.asarray(floor, dtype)))
    ref = _floor_reference(a, floor)
    norm = np.maximum(np.linalg.norm(ref, axis=(1, 2)), 1.0)[:, None, None]
    np.testing.assert_allclose(got / norm, ref / norm, atol=3e-6 if dtype == np.float32 else 1e-13)
    assert np.all(got == np.swapaxes(got, 1, 2))
    # The floor holds to the matrix's own round-off (eps times its norm: the 1e-6..1e6 case
    # cannot resolve 0.05 in float32).
    eps = np.finfo(dtype).eps
    slack = 8 * eps * np.linalg.norm(a.astype(np.float64), axis=(1, 2))
    assert np.all(np.linalg.eigvalsh(got.astype(np.float64)).min(-1) >= floor * (1 - 1e-4) - slack)
    # Matrices whose eigenvalues all clear the floor come back bit for bit.
    clear = np.linalg.eigvalsh(a.astype(np.float64)).min(-1) > 1.01 * floor
    assert clear.any() and (~clear).any()
    np.testing.assert_array_equal(got[clear], a[clear])


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_floor_eigenvalues_warm_start(rng, d, dtype):
    """Warm-started from the basis of a nearby matrix, of an unrelated one, of the identity or
    of NaN (which restarts cold), the floor is the same projection as from cold, and the basis
    it returns diagonalises the input. Chained over many calls (as EM chains its iterations),
    the basis stays orthonormal to round-off: no drift accumulates."""
    a = np.concatenate([_spd(rng, 300, d, frames=d + 1, dtype=dtype), _hard_cases(d, dtype)])
    floor = 0.05
    k, n = a.shape[0], d + d % 2
    tol = 3e-6 if dtype == np.float32 else 1e-13
    ref = _floor_reference(a, floor)
    norm = np.maximum(np.linalg.norm(ref, axis=(1, 2)), 1.0)[:, None, None]
    warm = jax.jit(la.floor_eigenvalues)
    with jax.enable_x64(dtype == np.float64):
        cold = np.asarray(jax.jit(la.floor_eigenvalues)(_minor(a), jnp.asarray(floor, dtype)))
        near = a + (1e-3 * _spd(rng, k, d, dtype=dtype)).astype(dtype)
        _, basis_near = warm(_minor(near), jnp.asarray(floor, dtype), la.start_basis(d, k, dtype))
        other = _spd(rng, k, d, dtype=dtype)
        _, basis_other = warm(_minor(other), jnp.asarray(floor, dtype), la.start_basis(d, k, dtype))
        nan = jnp.full((n, n, k), jnp.nan, dtype)
        for v0 in (la.start_basis(d, k, dtype), basis_near, basis_other, nan):
            got, basis = warm(_minor(a), jnp.asarray(floor, dtype), v0)
            got = _major(got)
            np.testing.assert_allclose(got / norm, ref / norm, atol=tol)
            assert np.all(got == np.swapaxes(got, 1, 2))
            clear = np.linalg.eigvalsh(a.astype(np.float64)).min(-1) > 1.01 * floor
            np.testing.assert_array_equal(got[clear], a[clear])  # pass-through bit for bit
            np.testing.assert_array_equal(got[clear], _major(cold)[clear])
            v = _major(basis)[:, :d].astype(np.float64)  # [K, D, n]: the first D rows
            lam = np.einsum("kij,kil,klm->kjm", v, a.astype(np.float64), v)
            off = lam - np.einsum("kjj->kj", lam)[..., None] * np.eye(n)
            anorm = np.maximum(np.linalg.norm(a.astype(np.float64), axis=(1, 2)), 1e-30)[:, None, None]
            assert np.abs(off / anorm).max() < 10 * tol
        basis = la.start_basis(d, k, dtype)
        x = a
        for _ in range(60):
            x = (x + 1e-3 * _spd(rng, k, d, dtype=dtype)).astype(dtype)
            _, basis = warm(_minor(x), jnp.asarray(floor, dtype), basis)
    b = _major(basis).astype(np.float64)
    np.testing.assert_allclose(np.swapaxes(b, 1, 2) @ b, np.broadcast_to(np.eye(n), b.shape), atol=10 * tol)


def test_m_step_floor_above_max_d_uses_lapack(rng):
    """D > MAX_D takes the LAPACK branch of the M-step: same projection."""
    from danceestim.hmm import learning

    d = la.MAX_D + 1
    cov = _spd(rng, 6, d, frames=d - 2).reshape(1, 2, 3, d, d)
    scale = rng.uniform(0.5, 2.0, size=(1, d)).astype(np.float32)
    low, basis = learning._floored_cholesky(jnp.asarray(cov), jnp.asarray(scale), 0.05)
    assert basis is None
    low = np.asarray(low)
    s = scale[0]
    ref = _floor_reference((cov / np.outer(s, s)).reshape(-1, d, d), 0.05) * np.outer(s, s)
    np.testing.assert_allclose(low.reshape(-1, d, d) @ np.swapaxes(low.reshape(-1, d, d), 1, 2), ref,
                               rtol=1e-4, atol=1e-4 * np.abs(ref).max())
