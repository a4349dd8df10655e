"""Baum-Welch, initialisation and gradient fitting against references."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import PARAM_ATOL, X64_ATOL, emission_probs, random_model
from hmmlearn.hmm import GMMHMM
from hypothesis import given, settings
from hypothesis import strategies as st

from danceestim import hmm, parallel
from danceestim.hmm import _kernels, learning
from danceestim.hmm import init as hinit

TINY_FLOOR = 1e-7  # a floor that never binds on the well-conditioned data below


def _reference_em_step(pi, a, w, mu, cov, xs):
    """One exact EM step in float64 numpy (forward-backward by dense recursions)."""
    n, m, d = mu.shape
    acc_pi = np.zeros(n)
    acc_xi = np.zeros((n, n))
    acc_g = np.zeros((n, m))
    acc_x = np.zeros((n, m, d))
    resp_all = []
    for x in xs:
        b, comp = emission_probs(w, mu, cov, x)
        t_max = len(x)
        alpha = np.zeros((t_max, n))
        beta = np.ones((t_max, n))
        alpha[0] = pi * b[0]
        for t in range(1, t_max):
            alpha[t] = (alpha[t - 1] @ a) * b[t]
        for t in range(t_max - 2, -1, -1):
            beta[t] = a @ (b[t + 1] * beta[t + 1])
        lik = alpha[-1].sum()
        gamma = alpha * beta / lik
        acc_pi += gamma[0]
        for t in range(t_max - 1):
            acc_xi += alpha[t][:, None] * a * (b[t + 1] * beta[t + 1])[None] / lik
        r = gamma[..., None] * comp / b[..., None]
        resp_all.append(r)
        acc_g += r.sum(0)
        acc_x += np.einsum("tnm,td->nmd", r, x)
    new_mu = acc_x / acc_g[..., None]
    acc_c = np.zeros((n, m, d, d))
    for x, r in zip(xs, resp_all):
        diff = x[:, None, None, :] - new_mu[None]
        acc_c += np.einsum("tnm,tnmi,tnmj->nmij", r, diff, diff)
    return (
        acc_pi / len(xs),
        acc_xi / acc_xi.sum(1, keepdims=True),
        acc_g / acc_g.sum(1, keepdims=True),
        new_mu,
        acc_c / acc_g[..., None, None],
    )


def _data(rng, v=20, t=6, d=2, n=3):
    base = np.linspace(-3, 3, t)[:, None] * np.ones(d)
    return base[None] + rng.normal(size=(v, t, d))


def test_one_em_step_matches_reference_and_hmmlearn(rng):
    n, m, d = 3, 2, 2
    model = random_model(rng, n, m, d, spread=1.0)
    xs = _data(rng)
    ref = _reference_em_step(*model, xs)
    params = hmm.from_probs(*model)
    new, ll = hmm.baum_welch(params, xs, n_iter=1, cov_floor=TINY_FLOOR)
    got = hmm.to_probs(new)
    for name, r, g in zip(["pi", "A", "weights", "means", "covs"], ref, got):
        np.testing.assert_allclose(g, r, atol=PARAM_ATOL, err_msg=name)
    # hmmlearn with its priors neutralised: pi, A, weights and means are the exact M-step.
    # (Its covariance update is centred on the previous means, so it is not compared.)
    hl = GMMHMM(
        n_components=n, n_mix=m, covariance_type="full", init_params="", params="stmcw", n_iter=1,
        covars_prior=np.zeros((n, m, d, d)), covars_weight=np.full((n, m), -(d + 2.0)), tol=-np.inf,
    )
    hl.startprob_, hl.transmat_, hl.weights_, hl.means_, hl.covars_ = model
    hl.fit(xs.reshape(-1, d), lengths=[xs.shape[1]] * xs.shape[0])
    for name, r, g in zip(["pi", "A", "weights", "means"], [hl.startprob_, hl.transmat_, hl.weights_, hl.means_], got):
        np.testing.assert_allclose(g, r, atol=PARAM_ATOL, err_msg=f"hmmlearn {name}")


def test_em_step_float64(rng):
    model = random_model(rng, 3, 2, 2, spread=1.0)
    xs = _data(rng)
    ref = _reference_em_step(*model, xs)
    with jax.enable_x64(True):
        params = hmm.from_probs(*model, dtype=jnp.float64)
        new, _ = hmm.baum_welch(params, xs, n_iter=1, cov_floor=TINY_FLOOR)
        got = hmm.to_probs(new)
        assert new.means.dtype == jnp.float64
        for r, g in zip(ref, got):
            np.testing.assert_allclose(g, r, atol=X64_ATOL)


def _check_em_invariants(params0, new, ll, n):
    ll = np.asarray(ll)
    # Monotone up to float32 round-off of a sum of ~V*T log-densities.
    slack = 1e-5 * np.abs(ll).max(-1, keepdims=True) + 1e-3
    assert np.all(np.diff(ll, axis=-1) >= -slack), np.diff(ll, axis=-1).min()
    pi, a, w, mu, cov = [np.asarray(z) for z in hmm.to_probs(new)]
    for arr in (pi, a, w, mu, cov):
        assert np.all(np.isfinite(arr))
    assert np.all(a[..., ~hmm.band_mask(n, params0.max_jump)] == 0)
    np.testing.assert_allclose(a.sum(-1), 1.0, atol=1e-5)
    assert np.all(np.linalg.eigvalsh(cov.astype(np.float64)) > 0)
    assert np.all(np.isfinite(np.asarray(new.chol)))


@pytest.mark.slow
def test_paper_case_trains_all_models_at_once(rng):
    k, v, t, d, m = 12, 15, 10, 6, 3
    obs = rng.normal(size=(k, v, t, d)) + np.linspace(0, 5, t)[:, None] + rng.normal(size=(k, 1, 1, d))
    p0 = hmm.init_paper(obs, m)
    assert p0.batch_shape == (k,) and p0.n_states == t
    new, ll = hmm.baum_welch(p0, obs, n_iter=15)
    assert ll.shape == (k, 15)
    _check_em_invariants(p0, new, ll, t)
    # With N = T nothing leaves the final state: its row is an exact self-loop.
    np.testing.assert_array_equal(np.asarray(hmm.to_probs(new)[1])[:, -1, -1], 1.0)


@pytest.mark.slow
def test_offset_data_trains(rng):
    obs = rng.normal(size=(15, 8, 3)) + np.linspace(0, 4, 8)[:, None]
    p0 = hmm.init_paper(obs, 3)
    ref, ll_ref = hmm.baum_welch(p0, obs, n_iter=10)
    p_off = hmm.init_paper(obs + 1000.0, 3)
    new, ll = hmm.baum_welch(p_off, obs + 1000.0, n_iter=10)
    _check_em_invariants(p_off, new, ll, 8)
    np.testing.assert_allclose(np.asarray(new.means) - 1000.0, ref.means, atol=2e-2)
    np.testing.assert_allclose(ll, ll_ref, rtol=1e-3)


@pytest.mark.slow
def test_v_equal_m_and_empty_components(rng):
    obs = rng.normal(size=(3, 5, 2))
    p0 = hmm.init_paper(obs, 3)  # one sample per cluster: covariances entirely floored
    new, ll = hmm.baum_welch(p0, obs, n_iter=10)
    _check_em_invariants(p0, new, ll, 5)
    # A component far from every frame gets no responsibility but stays finite.
    far = p0.replace(means=p0.means.at[:, 2].set(1e4))
    new, ll = hmm.baum_welch(far, obs, n_iter=5)
    _check_em_invariants(far, new, ll, 5)
    np.testing.assert_allclose(new.means[:, 2], 1e4)


# V from a few values (each training-set shape is one more EM program to compile): the
# smallest, V = M + 1 and the paper's regime of V well above M
@settings(max_examples=12, deadline=None)
@given(
    v=st.sampled_from([2, 3, 6]),
    m=st.integers(1, 2),
    near_constant=st.booleans(),
    duplicate=st.booleans(),
    seed=st.integers(0, 2**16),
)
@pytest.mark.slow
def test_em_property_sweep(v, m, near_constant, duplicate, seed):
    rng = np.random.default_rng(seed)
    t, d = 5, 3
    obs = rng.normal(size=(max(v, m), t, d)) + np.arange(t)[:, None]
    if near_constant:
        obs[..., 1] = 3.0 + 1e-6 * rng.normal(size=obs.shape[:-1])
    if duplicate:
        obs[1:] = obs[0]
    p0 = hmm.init_paper(obs, m)
    new, ll = hmm.baum_welch(p0, obs, n_iter=6)
    _check_em_invariants(p0, new, ll, t)
    assert np.all(np.isfinite(np.asarray(hmm.log_likelihood(new, obs))))


def _exhaustive_cost(x, m):
    v = len(x)
    sizes = [len(c) for c in np.array_split(np.arange(v), m)]
    base = np.repeat(np.arange(m), sizes)
    best = np.inf
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    for perm in set(itertools.permutations(base)):
        lab = np.array(perm)
        best = min(best, 0.5 * d[lab[:, None] == lab[None]].sum())
    return best


@pytest.mark.slow
def test_equal_size_clustering_near_optimal(rng):
    ratios = []
    for trial in range(12):
        v, m = [(6, 2), (7, 2), (8, 2), (9, 3), (8, 3)][trial % 5]
        x = rng.normal(size=(v, 2)) + (rng.integers(0, 3, v)[:, None] * 3.0)
        lab = np.asarray(hmm.equal_size_clusters(jnp.asarray(x, jnp.float32), m))
        counts = np.bincount(lab, minlength=m)
        assert counts.max() - counts.min() <= 1
        got = float(hinit.cluster_cost(jnp.asarray(x), jnp.asarray(lab)))
        ratios.append(got / _exhaustive_cost(x, m))
    ratios = np.array(ratios)
    assert ratios.min() >= 1 - 1e-5  # can never beat the optimum
    assert ratios.max() <= 1.02, ratios
    assert np.mean(ratios <= 1 + 1e-5) >= 0.75, ratios


def test_init_paper_fig8_layout(rng):
    """Fig. 8: D=2, M=3, V=15: three well-separated groups are recovered at every segment."""
    centers = np.array([[0, 0], [10, 0], [0, 10]], float)
    obs = np.stack([centers[np.repeat(np.arange(3), 5)] + 0.1 * rng.normal(size=(15, 2)) for _ in range(4)], 1)
    p = hmm.init_paper(obs, 3)
    pi, a, w, mu, cov = [np.asarray(z) for z in hmm.to_probs(p)]
    np.testing.assert_allclose(pi, np.eye(4)[0])
    np.testing.assert_allclose(w, 1 / 3, rtol=1e-6)
    for t in range(4):
        found = sorted(map(tuple, np.round(mu[t])))
        assert found == sorted(map(tuple, centers))
    assert np.all(a[~hmm.band_mask(4, 2)] == 0)


@pytest.mark.slow
def test_init_left_to_right_ragged(rng):
    obs = rng.normal(size=(2, 10, 12, 3)) + np.linspace(0, 6, 12)[:, None]
    lengths = rng.integers(6, 13, size=(2, 10))
    p = hmm.init_left_to_right(obs, lengths, 4, 2, key=jax.random.key(0))
    assert p.batch_shape == (2,) and p.n_states == 4
    new, ll = hmm.baum_welch(p, obs, lengths, n_iter=8)
    _check_em_invariants(p, new, ll, 4)
    with pytest.raises(ValueError, match="at least N=8 frames"):
        hmm.init_left_to_right(obs, lengths, 8, 2, key=jax.random.key(0))


@pytest.mark.slow
def test_gradient_fit_reaches_baum_welch(rng):
    obs = rng.normal(size=(15, 6, 2)) + np.linspace(0, 4, 6)[:, None]
    p0 = hmm.init_paper(obs, 2)
    bw, ll_bw = hmm.baum_welch(p0, obs, n_iter=50)
    gd, ll_gd = hmm.fit_gradient(p0, obs, n_steps=600, learning_rate=0.03)
    final_bw = float(hmm.log_likelihood(bw, obs).sum())
    final_gd = float(hmm.log_likelihood(gd, obs).sum())
    assert final_gd > float(ll_gd[0])  # it learned something
    # Both are local optimisers of the same objective from the same start; allow 2 % of
    # the starting gap for the slower first-order method.
    gap = final_bw - float(ll_bw[0])
    assert final_gd >= final_bw - 0.02 * abs(gap) - 1.0, (final_gd, final_bw)
    assert np.all(np.asarray(hmm.to_probs(gd)[1])[~hmm.band_mask(6, 2)] == 0)


def test_baum_welch_no_recompile(rng):
    obs = rng.normal(size=(4, 6, 5, 2))
    p0 = hmm.init_paper(obs, 2)
    hmm.baum_welch(p0, obs, n_iter=3)
    hmm.baum_welch(p0, obs, n_iter=3, devices="local")
    before = learning._fit._cache_size(), parallel._chunks_on_mesh._cache_size()
    p1 = hmm.init_paper(obs + 1.0, 2)
    hmm.baum_welch(p1, obs + 1.0, n_iter=3, cov_floor=0.01)
    _, ll3 = hmm.baum_welch(p1, obs + 1.0, n_iter=3, cov_floor=0.01, devices="local")
    assert (learning._fit._cache_size(), parallel._chunks_on_mesh._cache_size()) == before
    # n_iter is data: 3 and 4 iterations run one program (a trace of iteration_rounds = 4 rows)
    assert learning.iteration_rounds(3) == learning.iteration_rounds(4) == 4 != learning.iteration_rounds(5)
    _, ll4 = hmm.baum_welch(p1, obs + 1.0, n_iter=4, cov_floor=0.01, devices="local")
    hmm.baum_welch(p1, obs + 1.0, n_iter=4, cov_floor=0.01)
    assert (learning._fit._cache_size(), parallel._chunks_on_mesh._cache_size()) == before
    assert ll3.shape == (4, 3) and ll4.shape == (4, 4)
    np.testing.assert_array_equal(np.asarray(ll4)[:, :3], np.asarray(ll3))  # the same first three iterations
    assert [learning.iteration_rounds(n) for n in (1, 2, 5, 8, 9, 20, 64, 65)] == [1, 2, 8, 8, 16, 32, 64, 128]


def test_tol_freezes_converged_models(rng):
    obs = rng.normal(size=(10, 5, 2))
    p0 = hmm.init_paper(obs, 2)
    _, ll = hmm.baum_welch(p0, obs, n_iter=40, tol=1e-2)
    ll = np.asarray(ll)
    assert ll[-1] == ll[-2]  # frozen once converged


@pytest.mark.usefixtures("user_errors")
def test_learning_bad_inputs(rng):
    obs = rng.normal(size=(4, 5, 2))
    p0 = hmm.init_paper(obs, 2)
    with pytest.raises(ValueError, match="at least M=5 training sequences"):
        hmm.init_paper(obs, 5)
    with pytest.raises(ValueError, match="n_mix"):
        hmm.init_paper(obs, 0)
    with pytest.raises(ValueError, match="rank"):
        hmm.baum_welch(p0, obs[0], n_iter=2)
    with pytest.raises(ValueError, match="n_iter"):
        hmm.baum_welch(p0, obs, n_iter=0)
    with pytest.raises(ValueError, match="cov_floor"):
        hmm.baum_welch(p0, obs, n_iter=2, cov_floor=0.0)
    bad = obs.copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="NaN/inf"):
        hmm.baum_welch(p0, bad, n_iter=2)
    with pytest.raises(ValueError, match="NaN/inf"):
        hmm.init_paper(bad, 2)


def _floor_reference(cov, xs, cov_floor):
    """The constrained covariance update in float64: eigenvalues of the channel-whitened
    covariance clipped at ``cov_floor`` (scale = per-channel std of the training frames)."""
    s = xs.reshape(-1, xs.shape[-1]).std(0)
    c = cov / np.outer(s, s)
    w, v = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
    c = np.einsum("...ij,...j,...kj->...ik", v, np.maximum(w, cov_floor), v)
    return c * np.outer(s, s)


def test_floored_m_step_matches_float64_reference(rng):
    """With the floor active, one EM step equals the exact constrained M-step in float64."""
    n, m, d = 3, 2, 2
    model = random_model(rng, n, m, d, spread=1.0)
    xs = _data(rng, v=6)  # few frames a component: sample covariances well below the floor
    cov_floor = 0.5
    pi, a, w, mu, cov = _reference_em_step(*model, xs)
    cov_ref = _floor_reference(cov, xs, cov_floor)
    s2 = xs.reshape(-1, d).var(0)
    white_eigs = np.linalg.eigvalsh(cov / np.sqrt(s2[:, None] * s2[None, :]))
    assert np.any(white_eigs < cov_floor), "the floor must bind somewhere for this test to mean anything"
    new, _ = hmm.baum_welch(hmm.from_probs(*model), xs, n_iter=1, cov_floor=cov_floor)
    got = hmm.to_probs(new)
    for name, r, g in zip(["pi", "A", "weights", "means", "covs"], [pi, a, w, mu, cov_ref], got):
        np.testing.assert_allclose(g, r, atol=PARAM_ATOL, err_msg=name)
    white_new = np.linalg.eigvalsh(np.asarray(got[4], np.float64) / np.sqrt(s2[:, None] * s2[None, :]))
    assert white_new.min() >= cov_floor * (1 - 1e-4)


def test_far_apart_components_take_the_exact_two_pass_covariances(rng):
    """The M-step's one-pass moments (one contraction over the frames) lose ~log2(E[y^2] /
    var) bits to cancellation; a batch where that exceeds CANCELLATION_BITS takes the exact
    two-pass covariances. Here the two components of every state sit at -+3000 in channel 0
    with unit spread (E[y^2] / var ~ 1e7, 23 bits): the one-pass covariances are off by ~1,
    one Baum-Welch step still equals the float64 reference."""
    n, m, d = 3, 2, 2
    pi, a, w, mu, cov = random_model(rng, n, m, d, spread=1.0)
    xs = _data(rng)
    side = np.where(np.arange(len(xs)) % 2 == 0, 3000.0, -3000.0)
    xs[..., 0] += side[:, None]
    mu = mu.copy()
    mu[:, 0, 0] += 3000.0
    mu[:, 1, 0] -= 3000.0
    ref = _reference_em_step(pi, a, w, mu, cov, xs)
    # The floor is relative to each channel's variance, here (3000)^2 in channel 0: 1e-9 of it
    # stays below every covariance (TINY_FLOOR would bind).
    floor = 1e-9
    new, _ = hmm.baum_welch(hmm.from_probs(pi, a, w, mu, cov), xs, n_iter=1, cov_floor=floor)
    got = hmm.to_probs(new)
    for name, r, g in zip(["pi", "A", "weights"], ref[:3], got[:3]):
        np.testing.assert_allclose(g, r, atol=PARAM_ATOL, err_msg=name)
    # Frames at |x| = 3000 whiten to ~3000-sized numbers, so the E-step's float32 emissions (and
    # with them the responsibilities) carry ~1e-4 relative error: means and covariances agree
    # to ~1e-3 (measured 1.1e-3 and 5e-4), not 2e-4.
    cov_atol = 2e-3
    np.testing.assert_allclose(got[3], ref[3], atol=cov_atol, err_msg="means")
    np.testing.assert_allclose(got[4], ref[4], atol=cov_atol, err_msg="covs")
    # the one-pass form alone is far off here, and says so (risk): the fallback is what the step took
    params = hmm.from_probs(pi, a, w, mu, cov)
    obs = jnp.asarray(xs, jnp.float32)
    lengths = jnp.full((len(xs),), xs.shape[1], jnp.int32)
    obs, lengths, mask, scale = _kernels.training_frames(obs, lengths)
    _, gamma, mixture, counts = jax.vmap(_kernels.estep, in_axes=(None, 0, 0))(params, obs, lengths)
    moved, one_pass, alive, risk = learning._m_step_moments(params, learning._centred_features(obs, mask), gamma,
                                                            mixture, counts, scale, jnp.float32(floor))
    assert bool(risk) and np.abs(np.asarray(one_pass) - ref[4]).max() > 100 * cov_atol
    two_pass = learning._two_pass_cov(obs, mask, mixture, moved.means, alive)
    np.testing.assert_allclose(np.asarray(two_pass), ref[4], atol=cov_atol)


@pytest.mark.slow
def test_padded_mixtures_are_the_same_model(rng):
    """pad_mixtures (the sweep trains M = 1, 2 padded to 3 together): the same likelihood
    before training; after Baum-Welch the padding weights stay exactly zero and the model
    equals the one trained unpadded (log-likelihoods within float32 round-off)."""
    obs = rng.normal(size=(4, 12, 6, 3)) + np.linspace(0, 4, 6)[:, None]
    windows = np.moveaxis(obs, 1, 0)  # [12, 4, T, D]: each of the 4 models scores its own 12
    for m in (1, 2):
        p0 = hmm.init_paper(obs, m)
        padded = hmm.pad_mixtures(p0, 3)
        assert padded.n_mix == 3
        np.testing.assert_allclose(hmm.log_likelihood(padded, windows), hmm.log_likelihood(p0, windows), rtol=1e-6)
        ref, ll_ref = hmm.baum_welch(p0, obs, n_iter=10)
        got, ll = hmm.baum_welch(padded, obs, n_iter=10)
        assert np.all(np.asarray(got.log_weights)[..., m:] == -np.inf)
        np.testing.assert_allclose(ll, ll_ref, rtol=1e-5)
        np.testing.assert_allclose(hmm.log_likelihood(got, windows), hmm.log_likelihood(ref, windows),
                                   rtol=1e-5, atol=1.5e-3)


def _alone(part, obs, n_iter):
    """A batch fitted alone through the host-level path on one device (one chunk when it is
    below FIT_SPLIT and at most FIT_CHUNK models, as the tests call it)."""
    return hmm.baum_welch(part, obs, n_iter=n_iter, devices=jax.devices()[:1])


def _chunk_problem(rng, b=10):
    obs = rng.normal(size=(b, 6, 5, 2)) + np.linspace(0, 3, 5)[:, None] + rng.normal(size=(b, 1, 1, 2))
    return hmm.init_paper(obs, 2), obs


def test_large_batches_run_in_fixed_chunks(rng, monkeypatch):
    """A batch above FIT_CHUNK runs as equal chunks (the last padded with copies): every
    model's result is bit for bit its chunk's program run alone, the padding is dropped, and it
    equals one program over the whole batch to float32 round-off."""
    p0, obs = _chunk_problem(rng)
    whole, ll_whole = hmm.baum_welch(p0, obs, n_iter=6)  # 10 <= FIT_CHUNK: one program
    monkeypatch.setattr(learning, "FIT_CHUNK", 4)  # 10 models -> 3 chunks of 4, 2 of them padding
    got, ll = hmm.baum_welch(p0, obs, n_iter=6, devices="local")
    assert ll.shape == (10, 6) and got.means.shape == whole.means.shape
    flat_obs = jnp.asarray(obs, jnp.float32)
    for lo in (0, 4, 8):
        idx = np.minimum(np.arange(lo, lo + 4), 9)  # the last chunk: models 8, 9, 9, 9
        part = jax.tree.map(lambda x: x[idx], p0)
        ref, ll_ref = _alone(part, flat_obs[idx], 6)
        keep = slice(0, min(4, 10 - lo))
        np.testing.assert_array_equal(np.asarray(ll[lo:lo + 4]), np.asarray(ll_ref[keep]))
        np.testing.assert_array_equal(np.asarray(got.chol[lo:lo + 4]), np.asarray(ref.chol[keep]))
    np.testing.assert_allclose(np.asarray(ll), np.asarray(ll_whole), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(got.means), np.asarray(whole.means), atol=1e-4)


def test_batches_from_fit_split_run_as_two_chunks(rng, monkeypatch):
    """A batch of at least FIT_SPLIT models (and at most FIT_CHUNK) runs as two equal chunks,
    each model bit for bit its chunk's program; below FIT_SPLIT, one program."""
    p0, obs = _chunk_problem(rng, b=5)
    monkeypatch.setattr(learning, "FIT_SPLIT", 5)  # 5 models -> 2 chunks of 3 (one padding copy)
    sizes = []
    jitted = parallel._chunks_on_mesh
    record = lambda b, *a, **k: sizes.append((b[0].means.shape[0], k["size"])) or jitted(b, *a, **k)  # noqa: E731
    monkeypatch.setattr(parallel, "_chunks_on_mesh", record)
    got, ll = hmm.baum_welch(p0, obs, n_iter=4, devices="local")
    assert sizes == [(6, 3)]  # one call: two chunks of 3 (ROUND_CHUNKS a device)
    monkeypatch.setattr(parallel, "_chunks_on_mesh", jitted)
    flat_obs = jnp.asarray(obs, jnp.float32)
    for lo, idx in ((0, [0, 1, 2]), (3, [3, 4, 4])):
        part = jax.tree.map(lambda x: x[np.asarray(idx)], p0)
        ref, ll_ref = _alone(part, flat_obs[np.asarray(idx)], 4)
        keep = slice(0, min(3, 5 - lo))
        np.testing.assert_array_equal(np.asarray(ll[lo:lo + 3]), np.asarray(ll_ref[keep]))
        np.testing.assert_array_equal(np.asarray(got.chol[lo:lo + 3]), np.asarray(ref.chol[keep]))
    monkeypatch.setattr(learning, "FIT_SPLIT", 6)  # below it: the whole batch is one chunk
    sizes.clear()
    monkeypatch.setattr(parallel, "_chunks_on_mesh", record)
    hmm.baum_welch(p0, obs, n_iter=4, devices="local")
    assert sizes == [(10, 5)]  # one chunk of 5 (and a free slot)


def test_split_batches_keep_float64(rng):
    """A float64 fit of a split batch stays float64 and equals the whole batch as one plain
    program (baum_welch under jit) to float64 round-off."""
    p0, obs = _chunk_problem(rng, b=learning.FIT_SPLIT)
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), p0)
        got, ll = hmm.baum_welch(p64, np.asarray(obs, np.float64), n_iter=3, devices="local")
        assert ll.dtype == jnp.float64 and got.means.dtype == jnp.float64 and got.chol.dtype == jnp.float64
        plain = jax.jit(hmm.baum_welch, static_argnames="n_iter")
        ref, ll_ref = plain(p64, jnp.asarray(obs, jnp.float64), n_iter=3)
        np.testing.assert_allclose(np.asarray(ll), np.asarray(ll_ref), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(got.means), np.asarray(ref.means), rtol=1e-10, atol=1e-10)


@pytest.mark.usefixtures("user_errors")
def test_devices_must_be_devices(rng):
    p0, obs = _chunk_problem(rng, b=2)
    for bad in ([], ["cpu:0"], [0]):
        with pytest.raises(TypeError, match="devices must be a non-empty sequence of jax.Device"):
            hmm.baum_welch(p0, obs, n_iter=2, devices=bad)

@pytest.mark.usefixtures("user_errors")
def test_devices_listed_twice_are_one_device(rng, monkeypatch):
    """An explicit device list lands the result on its first device; a device named twice is
    one device (the same numbers as the default placement's)."""
    p0, obs = _chunk_problem(rng, b=3)
    monkeypatch.setattr(learning, "FIT_CHUNK", 1)  # 3 chunks of 1 model
    listed, ll_listed = hmm.baum_welch(p0, obs, n_iter=2, devices=jax.devices()[:1] * 2)
    default, ll_default = hmm.baum_welch(p0, obs, n_iter=2, devices="local")
    assert listed.chol.sharding.device_set == {jax.devices()[0]}
    np.testing.assert_array_equal(np.asarray(ll_listed), np.asarray(ll_default))
    np.testing.assert_array_equal(np.asarray(listed.chol), np.asarray(default.chol))
