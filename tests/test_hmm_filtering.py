"""The engine's recursions over per-frame log-likelihoods (``danceestim.hmm.filtering``):
brute-force path enumeration, dynamax, user ``jit``/``vmap``, no host transfer, and the one
kernel behind the offline Calculator and the online decision."""

import itertools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_estimator import synthetic_dataset

from danceestim import hmm, online
from danceestim.estimator import StepEstimator
from danceestim.hmm import _kernels, filtering


def _chain(rng, n, max_jump):
    """A random left-to-right chain (float64): ``log pi [N]``, ``log A [N, N]`` (band only)."""
    a = np.zeros((n, n))
    for i in range(n):
        js = np.arange(i, min(n, i + (n if max_jump is None else max_jump) + 1))
        a[i, js] = rng.dirichlet(np.ones(len(js)))
    if max_jump is None:  # a full matrix: every transition allowed
        a = rng.dirichlet(np.ones(n), size=n)
    pi = rng.dirichlet(np.ones(n))
    with np.errstate(divide="ignore"):
        return np.log(pi), np.log(a)


def _brute(log_pi, log_a, log_lik, mask):
    """log P(O) and log P(q_T = i | O) by summing over every state path (skipped frames: no step)."""
    t_used = [t for t in range(len(log_lik)) if t == 0 or mask[t]]
    n = len(log_pi)
    final = np.full(n, -np.inf)
    for path in itertools.product(range(n), repeat=len(t_used)):
        lp = log_pi[path[0]] + log_lik[t_used[0], path[0]]
        for k in range(1, len(t_used)):
            lp += log_a[path[k - 1], path[k]] + log_lik[t_used[k], path[k]]
        final[path[-1]] = np.logaddexp(final[path[-1]], lp)
    ll = np.logaddexp.reduce(final)
    return ll, final - ll


@pytest.mark.parametrize("n,t,max_jump", [(3, 4, 1), (3, 5, 2), (4, 4, None), (2, 6, 1)])
def test_filter_against_brute_force(n, t, max_jump):
    rng = np.random.default_rng(n * 10 + t)
    log_pi, log_a = _chain(rng, n, max_jump)
    log_lik = rng.normal(scale=3.0, size=(t, n))
    for mask in (None, np.arange(t) < t - 1, np.array([True] + [bool(b) for b in rng.integers(0, 2, t - 1)])):
        ll_ref, post_ref = _brute(log_pi, log_a, log_lik, np.ones(t, bool) if mask is None else mask)
        with jax.enable_x64(True):
            ll, post = hmm.filter(jnp.asarray(log_pi), jnp.asarray(log_a), jnp.asarray(log_lik),
                                  None if mask is None else jnp.asarray(mask), max_jump=max_jump)
        np.testing.assert_allclose(ll, ll_ref, rtol=1e-12)
        np.testing.assert_allclose(np.exp(post), np.exp(post_ref), atol=1e-12)


def test_filter_against_dynamax():
    with warnings.catch_warnings():  # dynamax's tensorflow_probability backend uses deprecated jax.core names
        warnings.simplefilter("ignore", DeprecationWarning)
        from dynamax.hidden_markov_model.inference import hmm_filter

    rng = np.random.default_rng(3)
    log_pi, log_a = _chain(rng, 4, None)
    log_lik = rng.normal(scale=2.0, size=(7, 4))
    with jax.enable_x64(True):
        ll, post = hmm.filter(jnp.asarray(log_pi), jnp.asarray(log_a), jnp.asarray(log_lik))
        ref = hmm_filter(jnp.exp(jnp.asarray(log_pi)), jnp.exp(jnp.asarray(log_a)), jnp.asarray(log_lik))
    np.testing.assert_allclose(ll, ref.marginal_loglik, rtol=1e-12)
    np.testing.assert_allclose(np.exp(post), ref.filtered_probs[-1], atol=1e-12)


def test_the_recursions_under_a_users_jit_and_vmap_without_host_transfers():
    rng = np.random.default_rng(5)
    log_pi, log_a = (jnp.asarray(x, jnp.float32) for x in _chain(rng, 4, 2))
    log_lik = jnp.asarray(rng.normal(size=(6, 9, 4)), jnp.float32)  # [B, T, N]
    mask = jnp.asarray(np.arange(9)[None] < np.array([[9], [4], [1], [7], [9], [2]]))
    direct = [hmm.filter(log_pi, log_a, log_lik[b], mask[b], max_jump=2) for b in range(6)]
    scaled_direct = [hmm.scaled_forward_backward(log_pi, log_a, log_lik[b], mask[b]) for b in range(6)]
    filt = jax.jit(jax.vmap(lambda x, m: hmm.filter(log_pi, log_a, x, m, max_jump=2)))
    scaled = jax.jit(jax.vmap(lambda x, m: hmm.scaled_forward_backward(log_pi, log_a, x, m)))
    filt(log_lik, mask), scaled(log_lik, mask)  # compiled first: the guard then sees only the calls
    with jax.transfer_guard("disallow"):
        ll, post = filt(log_lik, mask)
        sp = scaled(log_lik, mask)
    for b in range(6):
        np.testing.assert_allclose(ll[b], direct[b][0], rtol=1e-6)
        np.testing.assert_allclose(post[b], direct[b][1], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(sp.log_likelihood[b], scaled_direct[b].log_likelihood, rtol=1e-6)
        np.testing.assert_allclose(sp.state[b], scaled_direct[b].state, atol=1e-6)
        np.testing.assert_allclose(sp.log_likelihood[b], ll[b], rtol=1e-5)  # the two recursions agree
    # the batch-minor layout (state leading, batch trailing) is the same recursion
    into = filtering.band_into(filtering.band_of(log_a, 2))
    final = hmm.banded_forward(log_pi[:, None], into[..., None], jnp.moveaxis(log_lik, 0, -1), mask.T)
    np.testing.assert_allclose(jax.nn.logsumexp(final, axis=0), ll, rtol=1e-6)


def test_online_and_offline_decisions_run_through_the_same_recursion(monkeypatch):
    ds = synthetic_dataset(np.random.default_rng(2), n_trials=3)
    est = StepEstimator(n_segments=4, n_mix=1, t_effective=0.4, n_iter=2).fit(ds)
    table = ds.transitions()
    windows = est.windows(ds, table)
    layouts = []
    real = filtering.banded_forward

    def counted(log_init, into, log_lik, mask=None, **kw):
        layouts.append((log_lik.shape, kw.get("unroll", False)))
        return real(log_init, into, log_lik, mask, **kw)

    monkeypatch.setattr(filtering, "banded_forward", counted)
    # traced, not compiled (make_jaxpr runs the Python every time): the Calculator's kernel over
    # all windows at once, and the online core's scores of one decision
    grouped = jax.tree.map(lambda x: x[None], est.params)  # [G = 1, 12]
    jax.make_jaxpr(_kernels.filter_many)(grouped, jnp.asarray(windows)[None])
    assert layouts and all(len(shape) > 2 for shape, _ in layouts)  # batch-minor [T, N, *B]
    layouts.clear()
    core = est.online_core(ds.rate_hz)
    r, b, p = int(table.rollout[0]), int(table.boundary[0]), int(table.prev[0])
    stream = core.init_stream()
    for x in ds.forces[r, b - core.spec.length: b]:
        stream = online.push(core.spec, stream, jnp.asarray(x))
    jax.make_jaxpr(lambda c, s: online.core_scores(c, s, p))(core, stream)
    assert layouts and all(unroll for _, unroll in layouts)  # per candidate, unrolled over T
    monkeypatch.undo()
    scores = np.asarray(online.core_scores(core, stream, p))
    ok = np.isfinite(scores)
    ref = est.reference_log_probs(table.prev[:1], windows[:1])[0]
    np.testing.assert_allclose(scores[ok], ref[ok], rtol=1e-5)
    assert int(online.core_decide(core, stream, p)) == est.estimate(table.prev[:1], windows[:1])[0]
