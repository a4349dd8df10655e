"""Forward/backward inference against brute-force path enumeration and hmmlearn."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import LL_RTOL, POST_ATOL, brute_force, brute_force_counts, random_model
from hmmlearn.hmm import GMMHMM

from danceestim import hmm

SHAPES = [  # (N, M, D, T, max_jump)
    (3, 1, 2, 4, 2),
    (3, 2, 3, 4, 2),
    (3, 2, 2, 4, 1),
    (4, 3, 2, 5, 3),
]


@pytest.mark.parametrize("n,m,d,t,jump", SHAPES)
def test_against_brute_force(rng, n, m, d, t, jump):
    model = random_model(rng, n, m, d, max_jump=jump)
    params = hmm.from_probs(*model, max_jump=jump)
    x = rng.normal(scale=2.0, size=(t, d))
    ll_ref, gamma_ref, final_ref = brute_force(*model, x)
    ll = hmm.log_likelihood(params, x)
    np.testing.assert_allclose(ll, ll_ref, rtol=LL_RTOL)
    np.testing.assert_allclose(hmm.final_state_posterior(params, x), final_ref, atol=POST_ATOL)
    post = hmm.posteriors(params, x)
    np.testing.assert_allclose(post.log_likelihood, ll_ref, rtol=LL_RTOL)
    np.testing.assert_allclose(post.state, gamma_ref, atol=POST_ATOL)
    np.testing.assert_allclose(post.mixture.sum(-1), gamma_ref, atol=POST_ATOL)
    # Expected transitions, entry by entry: T-1 of them in total, none outside the band.
    np.testing.assert_allclose(post.trans_counts, brute_force_counts(*model, x), atol=POST_ATOL)
    np.testing.assert_allclose(post.trans_counts.sum(), t - 1, rtol=1e-5)
    assert np.all(np.asarray(post.trans_counts)[~hmm.band_mask(n, jump)] == 0)


@pytest.mark.slow
def test_ragged_lengths_match_truncated(rng):
    model = random_model(rng, 3, 2, 2)
    params = hmm.from_probs(*model)
    x = rng.normal(size=(4, 6, 2))
    lengths = np.array([6, 3, 1, 5])
    padded = x.copy()
    padded[1, 3:] = np.nan  # padding content must never matter
    ll = hmm.log_likelihood(params, padded, lengths)
    post = hmm.posteriors(params, padded, lengths)
    fin = hmm.final_state_posterior(params, padded, lengths)
    for i, n_t in enumerate(lengths):
        np.testing.assert_allclose(ll[i], hmm.log_likelihood(params, x[i, :n_t]), rtol=LL_RTOL)
        ref = brute_force(*model, x[i, :n_t])
        np.testing.assert_allclose(post.state[i, :n_t], ref[1], atol=POST_ATOL)
        assert np.all(np.asarray(post.state[i, n_t:]) == 0)
        np.testing.assert_allclose(fin[i], ref[2], atol=POST_ATOL)


def test_broadcasting_models_against_windows(rng):
    models = [random_model(rng, 4, 2, 3) for _ in range(5)]
    params = hmm.from_probs(*[np.stack(z) for z in zip(*models)])
    assert params.batch_shape == (5,)
    windows = rng.normal(size=(7, 1, 6, 3))
    out = hmm.log_likelihood(params, windows)
    assert out.shape == (7, 5)
    for k in range(5):
        single = hmm.from_probs(*models[k])
        np.testing.assert_allclose(out[:, k], hmm.log_likelihood(single, windows[:, 0]), rtol=LL_RTOL)
    ll, lp = hmm.final_state_log_posterior(params, windows)
    assert ll.shape == (7, 5) and lp.shape == (7, 5, 4)
    np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0, rtol=1e-5)


def test_against_hmmlearn_loglik(rng):
    n, m, d = 5, 3, 6
    pi, a, w, mu, cov = random_model(rng, n, m, d)
    ref = GMMHMM(n_components=n, n_mix=m, covariance_type="full", init_params="", params="")
    ref.startprob_, ref.transmat_, ref.weights_, ref.means_, ref.covars_ = pi, a, w, mu, cov
    params = hmm.from_probs(pi, a, w, mu, cov)
    x = rng.normal(scale=2.0, size=(8, 10, d))
    ours = hmm.log_likelihood(params, x)
    theirs = [ref.score(seq) for seq in x]
    np.testing.assert_allclose(ours, theirs, rtol=LL_RTOL)


def test_offset_data_stays_accurate(rng):
    """Data and means offset by +1000: float32 must stay within LL_RTOL of float64."""
    pi, a, w, mu, cov = random_model(rng, 4, 2, 3)
    x = rng.normal(scale=2.0, size=(6, 3))
    ll_ref = brute_force(pi, a, w, mu, cov, x)[0]
    params = hmm.from_probs(pi, a, w, mu + 1000.0, cov)
    np.testing.assert_allclose(hmm.log_likelihood(params, x + 1000.0), ll_ref, rtol=LL_RTOL)


def test_from_probs_round_trip(rng):
    model = random_model(rng, 4, 3, 2)
    back = hmm.to_probs(hmm.from_probs(*model))
    for ref, got in zip(model, back):
        np.testing.assert_allclose(got, ref, atol=1e-5)
    assert np.all(np.asarray(back[1])[~hmm.band_mask(4, 2)] == 0)


def test_indexing_the_batch(rng):
    """params[i] is one program for every leaf (the index as data): the same arrays as indexing
    each leaf, negative positions too, no new compile for another position, IndexError past the
    end; slices and tuples index each leaf."""
    from danceestim.hmm import params as hparams

    stacked = jax.tree.map(lambda *x: jnp.stack(x), *[hmm.from_probs(*random_model(rng, 3, 2, 2)) for _ in range(4)])
    for i in (0, 3, -1, np.int64(2)):
        got, want = stacked[i], jax.tree.map(lambda x: x[i], stacked)
        assert got.batch_shape == () and all(np.array_equal(a, b)
                                             for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)))
    before = hparams._first_axis._cache_size()
    stacked[1]
    assert hparams._first_axis._cache_size() == before
    with pytest.raises(IndexError, match="out of bounds"):
        stacked[4]
    assert stacked[1:3].batch_shape == (2,) and stacked[None, 0].batch_shape == (1,)


def test_no_recompile_on_new_values(rng):
    model = random_model(rng, 3, 2, 2)
    params = hmm.from_probs(*model)
    x = rng.normal(size=(5, 4, 2)).astype(np.float32)
    from danceestim.hmm import inference

    hmm.log_likelihood(params, x)
    before = inference._log_likelihood_jit._cache_size()
    params2 = hmm.from_probs(*random_model(rng, 3, 2, 2))
    hmm.log_likelihood(params2, x + 1.0)
    assert inference._log_likelihood_jit._cache_size() == before


def test_float64_when_enabled(rng):
    model = random_model(rng, 3, 2, 2)
    x = rng.normal(size=(4, 2))
    ll_ref = brute_force(*model, x)[0]
    with jax.enable_x64(True):
        params = hmm.from_probs(*model, dtype=jnp.float64)
        ll = hmm.log_likelihood(params, x)
        assert ll.dtype == jnp.float64
        np.testing.assert_allclose(ll, ll_ref, rtol=1e-12)


@pytest.mark.usefixtures("user_errors")
@pytest.mark.parametrize(
    "change, match",
    [
        (lambda p, x: (p, x[..., :1]), "D=1 features"),
        (lambda p, x: (p, x[0, 0]), "rank"),
        (lambda p, x: (p, np.where(np.arange(4)[:, None] == 2, np.nan, x)), "NaN"),
    ],
)
def test_bad_inputs(rng, change, match):
    params = hmm.from_probs(*random_model(rng, 3, 2, 2))
    x = rng.normal(size=(4, 2))
    p2, x2 = change(params, x)
    with pytest.raises(ValueError, match=match):
        hmm.log_likelihood(p2, x2)


@pytest.mark.usefixtures("user_errors")
def test_bad_lengths_and_probs(rng):
    model = random_model(rng, 3, 2, 2)
    params = hmm.from_probs(*model)
    x = rng.normal(size=(2, 4, 2))
    with pytest.raises(ValueError, match="lengths must lie"):
        hmm.log_likelihood(params, x, np.array([5, 2]))
    with pytest.raises(ValueError, match="lengths must lie"):
        hmm.log_likelihood(params, x, np.array([0, 2]))
    pi, a, w, mu, cov = model
    with pytest.raises(ValueError, match="sum to one"):
        hmm.from_probs(pi * 0.5, a, w, mu, cov)
    bad_a = a.copy()
    bad_a[2, 0] = 0.1
    bad_a[2] /= bad_a[2].sum()
    with pytest.raises(ValueError, match="outside the left-to-right band"):
        hmm.from_probs(pi, bad_a, w, mu, cov)
    with pytest.raises(ValueError, match="positive definite"):
        hmm.from_probs(pi, a, w, mu, cov * 0.0)
    with pytest.raises(ValueError, match="do not broadcast"):
        hmm.log_likelihood(hmm.from_probs(*[np.stack([z, z]) for z in model]), rng.normal(size=(3, 4, 2)))


def test_shape_annotations_are_checked_in_the_suite(rng):
    """The suite runs every danceestim function under jaxtyping + beartype (pyproject)."""
    if not hasattr(hmm.log_likelihood, "__wrapped__"):
        pytest.skip("run without --jaxtyping-packages")
    import jaxtyping

    params = hmm.from_probs(*random_model(rng, 3, 2, 2))
    with pytest.raises(jaxtyping.TypeCheckError, match="obs"):
        hmm.log_likelihood(params, rng.normal(size=(2,)))  # rank 1: not [*batch, T, D]
