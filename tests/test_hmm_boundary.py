"""Checks at the boundary, pure functions inside (``danceestim.hmm``'s rule).

Given ``jax.Array`` inputs the engine's public pure functions copy nothing to the host and
wait for nothing (the value checks run on host data only); ``baum_welch`` without ``devices``
is one program, the same called directly, under a user's ``jit`` and (to float32 round-off)
under ``vmap``; the boundary classes still check what they are given.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_model
from test_estimator import synthetic_dataset

from danceestim import hmm
from danceestim.estimator import StepEstimator
from danceestim.hmm import filtering

N, M, D, T = 3, 2, 2, 5


def _problem(seed=0, b=4, v=6):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(b, v, T, D)) + np.linspace(0, 3, T)[:, None] + rng.normal(size=(b, 1, 1, D))
    return hmm.init_paper(obs, M), obs


def _same(a, b):
    """Bit for bit, pytree against pytree (-inf entries included)."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _pure_calls():
    """Every public pure function of the engine, called on inputs already on the device."""
    params = jax.device_put(hmm.from_probs(*random_model(np.random.default_rng(1), N, M, D)))
    rng = np.random.default_rng(2)
    obs = jax.device_put(jnp.asarray(rng.normal(size=(4, T, D)), jnp.float32))  # [S, T, D]
    lengths = jax.device_put(jnp.asarray([T, 3, 1, 4], jnp.int32))
    p0, train = _problem()
    p0, train = jax.device_put(p0), jax.device_put(jnp.asarray(train, jnp.float32))
    log_pi, log_a = params.log_init, params.log_trans
    log_lik = jax.device_put(jnp.asarray(rng.normal(size=(T, N)), jnp.float32))
    mask = jax.device_put(jnp.arange(T) < 4)
    into = filtering.band_into(filtering.band_of(log_a, params.max_jump))
    grouped = jax.tree.map(lambda x: x[None, None], params)  # [G=1, P=1]
    return {
        "log_likelihood": lambda: hmm.log_likelihood(params, obs, lengths),
        "final_state_log_posterior": lambda: hmm.final_state_log_posterior(params, obs),
        "final_state_posterior": lambda: hmm.final_state_posterior(params, obs, lengths),
        "posteriors": lambda: hmm.posteriors(params, obs, lengths),
        "score_final_states": lambda: hmm.score_final_states(params, obs[0]),
        "score_final_states_many": lambda: hmm.score_final_states_many(grouped, obs[None]),
        "filter": lambda: hmm.filter(log_pi, log_a, log_lik, mask, max_jump=params.max_jump),
        "banded_forward": lambda: hmm.banded_forward(log_pi, into, log_lik, mask),
        "scaled_forward_backward": lambda: hmm.scaled_forward_backward(log_pi, log_a, log_lik, mask),
        "baum_welch": lambda: hmm.baum_welch(p0, train, n_iter=3),
        "baum_welch_tol": lambda: hmm.baum_welch(p0, train, n_iter=3, tol=1e-3),
        "fit_gradient": lambda: hmm.fit_gradient(p0, train, n_steps=2),
    }


# Which calls also hold under the guard both ways (transfer_guard("disallow")): the jitted
# entry points whose arguments are all arrays. The Python numbers of a call (baum_welch's tol
# and cov_floor, fit_gradient's learning_rate and cov_floor) are sent to the device as data, 4
# bytes each, and the kernels called eagerly (op by op, not under a jit) send the indices of
# their slices the same way: host-to-device transfers that guard refuses, with no wait for a
# result (what transfer_guard_device_to_host is about).
SENDS_NUMBERS = {"baum_welch", "baum_welch_tol", "fit_gradient", "score_final_states", "score_final_states_many",
                 "filter", "banded_forward", "scaled_forward_backward"}

READS_NOTHING = {"shape", "ndim", "broadcast_shapes", "dtype", "prod", "arange", "errstate", "finfo", "iinfo"}


class _NumpyRefusingDeviceArrays:
    """numpy, except that a function given a jax.Array raises (a read of its values)."""

    def __getattr__(self, name):
        f = getattr(np, name)
        if name in READS_NOTHING or not callable(f) or isinstance(f, type):
            return f

        def checked(*args, **kwargs):
            if any(isinstance(x, jax.Array) for x in jax.tree.leaves((args, kwargs))):
                raise AssertionError(f"np.{name} read a jax.Array on the host")
            return f(*args, **kwargs)

        return checked


@pytest.fixture
def no_reads(monkeypatch):
    """Any read of a jax.Array's values on the host fails the test. On an accelerator
    transfer_guard_device_to_host("disallow") catches every copy; on the CPU an array shares
    host memory and that guard sees nothing, so here also the value behind float(), bool(),
    .tolist() and device_get (jax's ArrayImpl._value, a private name) raises, and so does
    numpy in the engine's check modules (np.asarray reads a CPU array through the buffer
    protocol, which no Python hook sees)."""
    from jax._src.array import ArrayImpl

    from danceestim import validation
    from danceestim.hmm import _checks

    def read(self):
        raise AssertionError("a jax.Array was read on the host")

    monkeypatch.setattr(ArrayImpl, "_value", property(read))
    monkeypatch.setattr(_checks, "np", _NumpyRefusingDeviceArrays())
    monkeypatch.setattr(validation, "np", _NumpyRefusingDeviceArrays())


@pytest.mark.parametrize("name", sorted(_pure_calls()))
def test_pure_functions_copy_nothing_back(name, request):
    """With device inputs no public pure function copies data to the host (a NaN check, a
    finite-scores check) or waits for its result: transfer_guard_device_to_host("disallow")
    holds for each (and no read at all, see no_reads); the guard both ways holds for the
    jitted entry points that take arrays only."""
    call = _pure_calls()[name]
    jax.block_until_ready(call())  # compiled first: the guards then see only the calls
    request.getfixturevalue("no_reads")
    with jax.transfer_guard_device_to_host("disallow"):
        jax.block_until_ready(call())
    if name not in SENDS_NUMBERS:
        with jax.transfer_guard("disallow"):
            jax.block_until_ready(call())


def test_the_detector_sees_a_copy_back(no_reads):
    """no_reads is what these tests rely on: the explicit checks read device data, and it refuses them."""
    params, obs = _pure_inputs()
    ll = hmm.log_likelihood(params, obs)
    with pytest.raises(AssertionError, match="read a jax.Array"):
        hmm.check_scores_finite(ll)
    with pytest.raises(AssertionError, match="read a jax.Array"):
        hmm.check_obs_values(obs, None, np.float32)
    with pytest.raises(AssertionError, match="read a jax.Array"):
        hmm.check_params(params)
    with pytest.raises(AssertionError, match="read on the host"):
        float(ll[0])


def _pure_inputs():
    params = jax.device_put(hmm.from_probs(*random_model(np.random.default_rng(1), N, M, D)))
    obs = jax.device_put(jnp.asarray(np.random.default_rng(2).normal(size=(4, T, D)), jnp.float32))
    return params, obs


def test_bad_device_data_is_not_copied_back():
    """A NaN in device params or device obs is not looked for (that would copy it back): the
    call runs under the guard and the NaN comes out. The same data as NumPy arrays, on the
    host, is refused with a clear error (tests/test_bad_inputs.py covers every kind)."""
    params, obs = _pure_inputs()
    bad_obs = obs.at[0, 1, 0].set(jnp.nan)
    bad_params = params.replace(means=params.means.at[0, 0, 0].set(jnp.nan))
    hmm.log_likelihood(params, bad_obs), hmm.log_likelihood(bad_params, obs)  # compiled
    with jax.transfer_guard_device_to_host("disallow"):
        ll_obs = hmm.log_likelihood(params, bad_obs)
        ll_params = hmm.log_likelihood(bad_params, obs)
    assert np.isnan(np.asarray(ll_obs)[0]) and np.all(np.isnan(np.asarray(ll_params)))
    with pytest.raises(ValueError, match="obs contains NaN/inf"):
        hmm.log_likelihood(params, np.asarray(bad_obs))
    with pytest.raises(ValueError, match="params.means"):
        hmm.log_likelihood(jax.tree.map(np.asarray, bad_params), obs)
    with pytest.raises(ValueError, match="obs contains NaN/inf"):  # the explicit check: for device data
        hmm.check_obs_values(bad_obs, None, np.float32)


def test_baum_welch_is_one_program_under_jit_and_vmap():
    """baum_welch without devices: the same numbers bit for bit called directly and under a
    user's jit; under vmap the same to float32 round-off."""
    p0, obs = _problem(b=6)
    obs = jnp.asarray(obs, jnp.float32)
    direct = hmm.baum_welch(p0, obs, n_iter=5)
    jitted = jax.jit(hmm.baum_welch, static_argnames=("n_iter", "tol", "cov_floor"))
    _same(jitted(p0, obs, n_iter=5), direct)
    _same(jitted(p0, obs, n_iter=5, tol=1e-3), hmm.baum_welch(p0, obs, n_iter=5, tol=1e-3))
    # vmap over the models, one each: the same EM, one model at a time. Not bit for bit: vmap
    # moves the model axis, so XLA lays out and fuses the program differently (the batch-minor
    # Jacobi sweeps of the covariance floor, the sums over the V x T = 30 frames reduce in
    # another order; and the two-pass fallback's cond over the batch becomes a select per
    # model). A float32 sum of n terms rounds within n eps = 30 x 1.2e-7 = 3.6e-6 of their
    # magnitude; over 5 iterations (EM contracts: round-off does not grow) ~2e-5 of the data's
    # scale (|x| < 6): atol 1e-4 on the parameters (measured 2.4e-6), and for the total
    # log-likelihoods (|ll| ~ 60, 30 frames) rtol 1e-5 (measured 1.2e-7).
    mapped, ll_mapped = jax.vmap(lambda p, x: hmm.baum_welch(p, x, n_iter=5))(p0, obs)
    got, ll = direct
    np.testing.assert_allclose(np.asarray(ll_mapped), np.asarray(ll), rtol=1e-5)
    for name in ("log_init", "log_trans", "log_weights", "means", "chol"):
        a, b = np.asarray(getattr(mapped, name)), np.asarray(getattr(got, name))
        np.testing.assert_array_equal(np.isneginf(a), np.isneginf(b))  # the band: exactly -inf
        np.testing.assert_allclose(np.where(np.isneginf(a), 0, a), np.where(np.isneginf(b), 0, b), atol=1e-4,
                                   err_msg=name)
    with pytest.raises(ValueError, match="host-level"):
        jax.jit(lambda p, x: hmm.baum_welch(p, x, n_iter=2, devices="local"))(p0, obs)


def test_host_level_baum_welch_checks_its_scores():
    """devices= is a host-level call: it waits for its result anyway and checks that the
    log-likelihoods are finite, even for device inputs (the pure call leaves that to the
    caller)."""
    p0, obs = _problem(b=2)
    far = jnp.asarray(obs * 1e20, jnp.float32)  # representable, but the likelihood is not
    _, ll = hmm.baum_welch(p0, far, n_iter=2)
    assert not np.all(np.isfinite(np.asarray(ll)))
    with pytest.raises(ValueError, match="not representable"):
        hmm.baum_welch(p0, far, n_iter=2, devices="local")


@pytest.mark.usefixtures("user_errors")
def test_the_boundary_classes_still_check():
    """The estimator checks what it is given (NumPy windows and device models alike)."""
    ds = synthetic_dataset(np.random.default_rng(5), n_trials=2)
    est = StepEstimator(n_segments=5, n_mix=1, t_effective=0.5, n_iter=2).fit(ds)
    table = ds.transitions()
    w = est.windows(ds, table)
    bad = w.copy()
    bad[0, 1, 2] = np.nan
    with pytest.raises(ValueError, match="windows contains NaN/inf"):
        est.estimate(table.prev, bad)
    with pytest.raises(ValueError, match="windows contains NaN/inf"):
        est.estimate(table.prev, jnp.asarray(bad))
    est.params = est.params.replace(means=est.params.means.at[0, 0, 0, 0].set(jnp.nan))  # device models
    with pytest.raises(ValueError, match="StepEstimator.params.means"):
        est.estimate(table.prev, w)
