"""The Calculator's batch path (``tails_for_windows``, batch-minor) against brute force and
against the per-window kernel ``tail_log_probs`` it must equal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import LL_RTOL, X64_ATOL, brute_force, random_model

from danceestim import hmm
from danceestim.calculator import tail_log_probs, tails_for_windows


def _models(rng, k, n, m, d, jump, offset=0.0, dtype=jnp.float32):
    """``k`` random models stacked on a batch axis, with their float64 probability arrays."""
    probs = [random_model(rng, n, m, d, max_jump=jump) for _ in range(k)]
    probs = [(pi, a, w, mu + offset, cov) for pi, a, w, mu, cov in probs]
    params = [hmm.from_probs(*p, max_jump=jump, dtype=dtype) for p in probs]
    return jax.tree.map(lambda *x: jnp.stack(x), *params), probs


def _brute_tail(model, x):
    """Eq. 13 for every L from brute-force path enumeration: ``[N]``, float64."""
    ll, _, final = brute_force(*model, x)
    with np.errstate(divide="ignore"):  # unreachable final states: log 0 = -inf, expected
        return ll + np.log(np.cumsum(final[::-1]))


@pytest.mark.parametrize("n,m,d,t,jump", [(3, 2, 2, 4, 1), (4, 1, 3, 4, 3), (3, 3, 2, 5, 0), (4, 2, 2, 4, 2)])
def test_tails_against_brute_force(rng, n, m, d, t, jump):
    params, probs = _models(rng, 12, n, m, d, jump)
    x = rng.normal(scale=2.0, size=(5, t, d))
    got = np.asarray(tails_for_windows(params, x.astype(np.float32)))  # [B, 12, N]
    for b in range(len(x)):
        for k in range(12):
            ref = _brute_tail(probs[k], x[b])
            ok = np.isfinite(ref)  # jump 0 from state 0: only the first state is reachable
            np.testing.assert_array_equal(np.isfinite(got[b, k]), ok)
            np.testing.assert_allclose(got[b, k][ok], ref[ok], rtol=LL_RTOL, atol=1e-4)


@pytest.mark.slow
def test_groups_and_model_axes_equal_the_per_window_kernel(rng):
    """S subjects x Q model sets, windows of uneven group sizes: every window is scored by its
    own subject's models only, exactly as ``tail_log_probs`` on that window."""
    s, q = 3, 2
    sets = [_models(rng, 12, 4, 2, 3, 2)[0] for _ in range(s * q)]
    params = jax.tree.map(lambda *x: jnp.stack(x).reshape((q, s) + x[0].shape), *sets)  # [Q, S, 12]
    subject = np.array([0, 2, 2, 1, 0, 2, 2, 2, 0, 1, 2])
    x = rng.normal(scale=2.0, size=(len(subject), 5, 3)).astype(np.float32)
    got = np.asarray(tails_for_windows(params, x, subject))  # [B, Q, 12, N]
    assert got.shape == (len(subject), q, 12, 4)
    for b, sub in enumerate(subject):
        own = jax.tree.map(lambda p: p[:, sub], params)  # [Q, 12]
        ref = np.asarray(tail_log_probs(own, jnp.asarray(x[b])))
        np.testing.assert_allclose(got[b], ref, rtol=1e-6, atol=1e-4)


def test_a_device_named_twice_scores_as_one(rng, monkeypatch):
    """A device named twice is one device (one slice, the same numbers, also from SCORE_SPLIT
    padded windows a subject on), and a device list must hold devices. The split over several
    real devices, and one device below SCORE_SPLIT: tests/test_devices.py."""
    from danceestim import calculator

    monkeypatch.setattr(calculator, "SCORE_SPLIT", 16)  # small shapes, the same code path
    params, _ = _models(rng, 12, 4, 2, 3, 2)
    x = rng.normal(scale=2.0, size=(30, 5, 3)).astype(np.float32)  # 30 windows: a bucket of 32
    one = np.asarray(tails_for_windows(params, x, devices=jax.devices()[:1]))
    cpu = jax.devices()[0]
    np.testing.assert_array_equal(np.asarray(tails_for_windows(params, x, devices=[cpu, cpu])), one)
    with pytest.raises(TypeError, match="devices must be"):
        tails_for_windows(params, x, devices=[])


@pytest.mark.slow
def test_many_windows_equal_the_vmapped_kernel(rng):
    """A full bucket beyond 1,024 windows (the batch-minor layout at scale) against the vmapped
    per-window kernel, including rows whose tail entries are far below the best one."""
    params, _ = _models(rng, 12, 5, 2, 3, 2)
    x = rng.normal(scale=3.0, size=(1500, 6, 3)).astype(np.float32)
    got = np.asarray(tails_for_windows(params, x))
    ref = np.asarray(jax.jit(jax.vmap(lambda w: tail_log_probs(params, w)))(jnp.asarray(x)))
    assert np.all(np.isfinite(got))
    # float32: the two layouts sum the same terms in a different order (a few ulps of |ref|)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max())


def test_offset_data_stay_accurate(rng):
    """Means and data offset by +1000: float32 tails stay within LL_RTOL of float64 brute force
    on the same float32-rounded inputs (each model's own centre is subtracted before
    whitening, so the offset itself costs nothing beyond the inputs' own rounding)."""
    params, probs = _models(rng, 12, 3, 2, 2, 1, offset=1000.0)
    x32 = (rng.normal(scale=2.0, size=(3, 4, 2)) + 1000.0).astype(np.float32)
    got = np.asarray(tails_for_windows(params, x32))
    means = np.asarray(params.means, np.float64)  # the rounded means the engine holds
    for b in range(len(x32)):
        for k in range(12):
            pi, a, w, _, cov = probs[k]
            ref = _brute_tail((pi, a, w, means[k] - 1000.0, cov), x32[b].astype(np.float64) - 1000.0)
            np.testing.assert_allclose(got[b, k], ref, rtol=LL_RTOL, atol=1e-4)


def test_float64_when_enabled(rng):
    with jax.enable_x64(True):
        params, probs = _models(rng, 12, 3, 2, 2, 2, dtype=jnp.float64)
        x = rng.normal(scale=2.0, size=(4, 4, 2))
        got = tails_for_windows(params, x)
        assert got.dtype == jnp.float64
        got = np.asarray(got)
    for b in range(len(x)):
        for k in range(12):
            np.testing.assert_allclose(got[b, k], _brute_tail(probs[k], x[b]), rtol=0, atol=X64_ATOL)
