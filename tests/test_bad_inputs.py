"""Property-based bad input for the engine (``danceestim.hmm``) and the Step Estimator.

Every generated bad input must end in a ``ValueError`` or ``TypeError`` raised by our own
checks, whose message names the argument -- never a NaN result, a silently wrong number, or an
error from inside numpy/JAX/LAPACK. (Files, datasets, features and the baselines have their
own module, ``test_bad_inputs_data.py``.)
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import HMM_OPTIONS, random_model
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_estimator import canonical_datasets, synthetic_dataset

from danceestim import Step, hmm
from danceestim.data import FormatError, save_npz
from danceestim.estimator import EstimatorConfig, StepEstimator, decide, evaluate

pytestmark = pytest.mark.usefixtures("user_errors")  # the errors users see (conftest)

N, M, D, T = 3, 2, 2, 4
SETTINGS = dict(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _params(seed=0):
    return hmm.from_probs(*random_model(np.random.default_rng(seed), N, M, D))


PARAMS = _params()
OBS = np.random.default_rng(1).normal(size=(5, T, D))  # [S, T, D]
TRAIN = np.random.default_rng(2).normal(size=(6, T, D))  # [V, T, D]

# Every public entry point of the engine that takes (params, obs), with how to call it.
ENTRY_POINTS = {
    "log_likelihood": lambda p, x, **kw: hmm.log_likelihood(p, x, **kw),
    "final_state_log_posterior": lambda p, x, **kw: hmm.final_state_log_posterior(p, x, **kw),
    "final_state_posterior": lambda p, x, **kw: hmm.final_state_posterior(p, x, **kw),
    "posteriors": lambda p, x, **kw: hmm.posteriors(p, x, **kw),
    "baum_welch": lambda p, x, **kw: hmm.baum_welch(p, x[None] if x.ndim == 2 else x, n_iter=2, **kw),
    "fit_gradient": lambda p, x, **kw: hmm.fit_gradient(p, x[None] if x.ndim == 2 else x, n_steps=2, **kw),
}


def _raises_naming(fn, names, types=(ValueError, TypeError)):
    with pytest.raises(types) as info:
        fn()
    msg = str(info.value)
    assert any(n in msg for n in names), f"message does not name {names}: {msg!r}"
    # our own check raised it, not numpy/JAX internals
    tb = info.traceback[-1]
    assert any(part in str(tb.path) for part in ("danceestim", "/sim/")), f"raised from {tb.path}: {msg}"
    return msg


# ----------------------------------------------------------------------------- parameters

def _edit_param(kind, i, j, value):
    """A bad HMMParams built from a valid one; returns (params, leaf name the message must name)."""
    p = PARAMS
    if kind == "nan":
        leaf = ["log_init", "log_trans", "log_weights", "means", "chol"][j % 5]
        arr = getattr(p, leaf)
        flat = arr.reshape(-1).at[i % arr.size].set(jnp.nan)
        return p.replace(**{leaf: flat.reshape(arr.shape)}), leaf
    if kind == "unnormalised":
        leaf = ["log_init", "log_trans", "log_weights"][j % 3]
        shift = 0.01 + abs(value)  # far beyond the 1e-4 tolerance
        return p.replace(**{leaf: getattr(p, leaf) + shift}), leaf
    if kind == "outside_band":
        a = np.asarray(p.log_trans).copy()
        r = 2 + i % (N - 2) if N > 2 else N - 1
        a[r, 0] = -1.0  # a backward jump
        return p.replace(log_trans=jnp.asarray(a)), "log_trans"
    if kind == "upper_chol":
        c = np.asarray(p.chol).copy()
        c[i % N, j % M, 0, D - 1] = 0.1 + abs(value)
        return p.replace(chol=jnp.asarray(c)), "chol"
    if kind == "bad_diag":
        c = np.asarray(p.chol).copy()
        c[i % N, j % M, 1, 1] = -abs(value)
        return p.replace(chol=jnp.asarray(c)), "chol"
    if kind == "max_jump":
        return p.replace(max_jump=-1 - (i % 3)), "max_jump"
    if kind == "dtype":
        dt = [jnp.float16, jnp.int32, jnp.complex64][i % 3]
        leaf = ["means", "chol", "log_weights"][j % 3]
        return p.replace(**{leaf: getattr(p, leaf).astype(dt)}), leaf
    if kind == "shape":
        return p.replace(means=p.means[:, :1]), "params"
    raise AssertionError(kind)


PARAM_KINDS = ["nan", "unnormalised", "outside_band", "upper_chol", "bad_diag", "max_jump", "dtype", "shape"]


@settings(**SETTINGS)
@given(kind=st.sampled_from(PARAM_KINDS), i=st.integers(0, 50), j=st.integers(0, 50),
       value=st.floats(0.01, 10.0), entry=st.sampled_from(sorted(ENTRY_POINTS) + ["to_probs"]))
def test_bad_params_everywhere(kind, i, j, value, entry):
    bad, leaf = _edit_param(kind, i, j, value)
    # NumPy leaves, as a user loads them: values on the host are checked. A jax.Array is not
    # copied back to be checked (tests/test_hmm_boundary.py).
    bad = jax.tree.map(np.asarray, bad)
    if entry == "to_probs":
        _raises_naming(lambda: hmm.to_probs(bad), [leaf, "params"])
    else:
        _raises_naming(lambda: ENTRY_POINTS[entry](bad, OBS[0]), [leaf, "params"])


# ----------------------------------------------------------------------------- observations

def _bad_obs(kind, i, value):
    x = OBS.copy()
    if kind == "nan":
        x.reshape(-1)[i % x.size] = [np.nan, np.inf, -np.inf][i % 3]
        return x
    if kind == "float16":
        return x.astype(np.float16)
    if kind == "complex":
        return x + 1j
    if kind == "int":
        return np.round(x).astype(np.int64)
    if kind == "bool":
        return x > 0
    if kind == "wrong_d":
        return x[..., :1]
    if kind == "rank":
        return x[0, 0]
    if kind == "no_time":
        return x[:, :0]
    if kind == "huge":
        return (x * 10.0 ** (10 + value)).astype(np.float64)  # beyond what float32 scores
    raise AssertionError(kind)


@settings(**SETTINGS)
@given(kind=st.sampled_from(["nan", "float16", "complex", "int", "bool", "wrong_d", "rank", "no_time", "huge"]),
       i=st.integers(0, 100), value=st.floats(0.0, 20.0), entry=st.sampled_from(sorted(ENTRY_POINTS)))
def test_bad_obs_everywhere(kind, i, value, entry):
    x = _bad_obs(kind, i, value)
    _raises_naming(lambda: ENTRY_POINTS[entry](PARAMS, x), ["obs"])


@settings(**SETTINGS)
@given(kind=st.sampled_from(["bool", "float", "zero", "too_long", "shape"]), i=st.integers(0, 20),
       entry=st.sampled_from(sorted(ENTRY_POINTS)))
def test_bad_lengths_everywhere(kind, i, entry):
    n = OBS.shape[0]
    lengths = {
        "bool": np.ones(n, bool),
        "float": np.full(n, 2.0 + (i % 2) * 0.5),
        "zero": np.arange(n) % 2,
        "too_long": np.full(n, T + 1 + i),
        "shape": np.full(n + 1, 2),
    }[kind]
    _raises_naming(lambda: ENTRY_POINTS[entry](PARAMS, OBS, lengths=lengths), ["lengths"])


def test_float32_data_far_out_is_an_error_not_nan():
    """1e20 fits float32 but its squared distance does not: a clear error, never NaN."""
    x = (OBS * 1e20).astype(np.float32)
    for entry in ENTRY_POINTS:
        _raises_naming(lambda: ENTRY_POINTS[entry](PARAMS, x), ["obs"])
    # Far, but scoreable: a finite answer (the model is centred near 0 with unit scale).
    ll = np.asarray(hmm.log_likelihood(PARAMS, OBS * 1e4))
    assert np.all(np.isfinite(ll))


def test_empty_batches():
    """B = 0 sequences is an empty result; V = 0 training sequences is an error."""
    empty = np.zeros((0, T, D))
    assert hmm.log_likelihood(PARAMS, empty).shape == (0,)
    ll, lp = hmm.final_state_log_posterior(PARAMS, empty)
    assert ll.shape == (0,) and lp.shape == (0, N)
    post = hmm.posteriors(PARAMS, empty)
    assert post.state.shape == (0, T, N)
    for entry in ("baum_welch", "fit_gradient"):
        _raises_naming(lambda: ENTRY_POINTS[entry](PARAMS, empty), ["V=0", "obs"])
    no_models = jax.tree.map(lambda x: x[None][:0], PARAMS)  # a batch of 0 models: empty results
    new, ll = hmm.baum_welch(no_models, np.zeros((0, 4, T, D)), n_iter=2)
    assert ll.shape == (0, 2) and new.means.shape == (0,) + PARAMS.means.shape
    _raises_naming(lambda: hmm.init_paper(np.zeros((0, T, D)), 1), ["obs"])


# ----------------------------------------------------------------------------- hyperparameters

BAD_HYPER = {
    "n_iter": [0, -1, 2.5, "3", True, None],
    "cov_floor": [0.0, -1.0, np.inf, np.nan, "1e-3", True],
    "tol": [-1.0, np.nan, "0"],
    "n_steps": [0, 1.5, "2"],
    "learning_rate": [0.0, -1e-3, np.inf, np.nan, "0.1"],
    "n_mix": [0, 2.5, "2", True],
    "max_jump": [-1, 1.5, "2"],
    "n_states": [0, 2.5, "3"],
}


@pytest.mark.parametrize("name,value", [(k, v) for k, vs in BAD_HYPER.items() for v in vs])
def test_bad_hyperparameters(name, value):
    key = jax.random.key(0)
    calls = {
        "n_iter": lambda: hmm.baum_welch(PARAMS, TRAIN, n_iter=value),
        "cov_floor": lambda: hmm.baum_welch(PARAMS, TRAIN, n_iter=2, cov_floor=value),
        "tol": lambda: hmm.baum_welch(PARAMS, TRAIN, n_iter=2, tol=value),
        "n_steps": lambda: hmm.fit_gradient(PARAMS, TRAIN, n_steps=value),
        "learning_rate": lambda: hmm.fit_gradient(PARAMS, TRAIN, n_steps=2, learning_rate=value),
        "n_mix": lambda: hmm.init_paper(TRAIN, value),
        "max_jump": lambda: hmm.init_paper(TRAIN, 1, max_jump=value),
        "n_states": lambda: hmm.init_left_to_right(TRAIN, None, value, 1, key=key),
    }
    _raises_naming(calls[name], [name])
    if name == "cov_floor":  # the initialisers take it too
        _raises_naming(lambda: hmm.init_paper(TRAIN, 1, cov_floor=value), [name])
        _raises_naming(lambda: hmm.fit_gradient(PARAMS, TRAIN, n_steps=2, cov_floor=value), [name])


def test_inside_a_users_jit_shapes_are_still_checked():
    f = jax.jit(hmm.log_likelihood)
    assert np.isfinite(float(f(PARAMS, OBS[0])))
    with pytest.raises(ValueError, match="D=1 features"):
        f(PARAMS, OBS[0][:, :1])


# ----------------------------------------------------------------------------- estimator

@pytest.fixture(scope="module")
def dataset():
    return canonical_datasets(5)[0]


@pytest.fixture(scope="module")
def fitted(dataset):
    est = StepEstimator(**HMM_OPTIONS).fit(dataset, by_subject=True)
    table = dataset.transitions()
    return est, est.windows(dataset, table), table


BAD_CONFIG = {
    "n_segments": [0, 2.5, "8", True],
    "n_states": [0, 1.5, "4"],
    "n_mix": [0, "2", 1.0],
    "t_effective": [0.0, -0.1, np.nan, np.inf, "0.3"],
    "offset": [np.nan, np.inf, "0"],
    "kappa": [0.5, np.nan, np.inf, "2"],
    "n_last": [0, 9, 2.5, "4"],
    "cov_floor": [0.0, np.inf, np.nan],
    "n_iter": [0, 3.5],
    "seed": [-1, 0.5, "0"],
    "discriminative_steps": [-1, 2.5],
    "discriminative_lr": [0.0, np.nan, np.inf],
    "discriminative_gen_weight": [-1.0, np.nan],
}


@pytest.mark.parametrize("name,value", [(k, v) for k, vs in BAD_CONFIG.items() for v in vs])
def test_bad_estimator_config(name, value):
    _raises_naming(lambda: EstimatorConfig(**{name: value}).validate(), [name, "L must"])
    _raises_naming(lambda: StepEstimator(**{name: value}), [name, "L must"])


@settings(**SETTINGS)
@given(kind=st.sampled_from(["prev_float", "prev_range", "prev_name", "prev_bool", "subject_float", "subject_unknown",
                             "subject_missing", "win_nan", "win_complex", "win_f16", "win_shape_t", "win_shape_d",
                             "win_rank", "win_huge", "kappa_low", "kappa_nan", "kappa_str", "kappa_empty",
                             "l_zero", "l_big", "l_float"]),
       i=st.integers(0, 30))
def test_bad_estimate_inputs(fitted, kind, i):
    est, w, table = fitted
    prev, subject, win, kw = table.prev, table.subject, w, {}
    name = kind.split("_")[0]
    if kind == "prev_float":
        prev = table.prev + 0.5
    elif kind == "prev_range":
        prev = np.full(len(w), 5 + i)
    elif kind == "prev_name":
        prev = ["FOX"] * len(w)
    elif kind == "prev_bool":
        prev = np.ones(len(w), bool)
    elif kind == "subject_float":
        subject = table.subject + 0.5
    elif kind == "subject_unknown":
        subject = np.full(len(w), 7 + i)
    elif kind == "subject_missing":
        subject = None
    elif kind.startswith("win_"):
        name = "windows"
        win = w.copy()
        if kind == "win_nan":
            win.reshape(-1)[i % win.size] = np.nan
        elif kind == "win_complex":
            win = win + 0j
        elif kind == "win_f16":
            win = win.astype(np.float16)
        elif kind == "win_shape_t":
            win = win[:, :4]
        elif kind == "win_shape_d":
            win = win[..., :5]
        elif kind == "win_rank":
            win = win[0]
        elif kind == "win_huge":
            win = win.astype(np.float64) * 1e45
    elif kind.startswith("kappa"):
        kw["kappa"] = {"kappa_low": 0.5, "kappa_nan": np.nan, "kappa_str": "2", "kappa_empty": []}[kind]
    else:
        name = "L"
        kw["n_last"] = {"l_zero": 0, "l_big": est.config.states + 1 + i, "l_float": 1.5}[kind]
    _raises_naming(lambda: est.estimate(prev, win, subject=subject, **kw), [name, "step" if name == "prev" else name])


@pytest.mark.parametrize("kind", ["nan_means", "weights_shift", "eleven", "pooled_shape", "wrong_n", "not_params"])
def test_replaced_params_are_checked(fitted, kind):
    est, w, table = fitted
    good = est.params
    bad = {
        "nan_means": lambda: good.replace(means=good.means.at[0, 3, 1, 0, 0].set(jnp.nan)),
        "weights_shift": lambda: good.replace(log_weights=good.log_weights + 5.0),
        "eleven": lambda: good[:, :11],
        "pooled_shape": lambda: good[0],
        "wrong_n": lambda: good.replace(**{k: getattr(good, k)[:, :, :4]
                                           for k in ("log_init", "log_weights", "means", "chol")},
                                        log_trans=good.log_trans[:, :, :4, :4]),
        "not_params": lambda: {"means": good.means},
    }[kind]()
    est2 = StepEstimator(est.config)
    est2.params, est2.subjects = bad, est.subjects
    _raises_naming(lambda: est2.estimate(table.prev, w, subject=table.subject), ["params"])
    with pytest.raises((ValueError, TypeError)):
        est2.save("never-written.npz")


def test_loaded_estimator_with_bad_models_is_a_format_error(fitted, tmp_path):
    est, w, table = fitted
    path = tmp_path / "est.npz"
    est.save(path)
    import dataclasses

    header = dict(version=1, config=dataclasses.asdict(est.config), subjects=list(est.subjects), max_jump=2)
    leaves = {k: np.asarray(getattr(est.params, k)) for k in ("log_init", "log_trans", "log_weights", "means", "chol")}
    cases = {
        "nan means": dict(leaves, means=np.full_like(leaves["means"], np.nan)),
        "eleven models": {k: v[:, :11] for k, v in leaves.items()},
        "unnormalised": dict(leaves, log_weights=leaves["log_weights"] + 5.0),
    }
    for _what, arrays in cases.items():
        save_npz(path, header, arrays, kind="estimator")
        with pytest.raises(FormatError, match=str(path)):
            StepEstimator.load(path)
    for bad_header in (dict(header, subjects=[0.5, 1]), dict(header, config=dict(header["config"], n_mix="2")),
                       dict(header, config=dict(header["config"], bogus=1)), dict(header, max_jump=-1)):
        save_npz(path, bad_header, leaves, kind="estimator")
        with pytest.raises(FormatError, match=str(path)):
            StepEstimator.load(path)


def test_estimator_empty_batch_and_integer_ids(fitted):
    est, w, table = fitted
    out = est.estimate(table.prev[:0], w[:0], subject=table.subject[:0])
    assert out.shape == (0,)
    grid = est.estimate(table.prev[:0], w[:0], subject=table.subject[:0], kappa=[1.0, 2.0], n_last=[1, 2])
    assert grid.shape == (2, 2, 0)
    # a Step value, a name and a plain int are all the same previous step
    b = 3
    one = est.estimate(table.prev[b], w[b:b + 1], subject=int(table.subject[b]))
    by_name = est.estimate([Step(int(table.prev[b])).name], w[b:b + 1], subject=int(table.subject[b]))
    np.testing.assert_array_equal(one, by_name)


def test_evaluator_rejects_nan_scores():
    with pytest.raises(ValueError, match="log_p"):
        evaluate(np.array([[np.nan, 0.0]]), np.array([[True, True]]), 0.0)
    with pytest.raises(ValueError, match="log_p"):
        decide(np.array([[np.nan, 0.0, 0.0]]), np.array([0]), 0.0)


# ----------------------------------------------------------------------------- the library's other doors

def test_library_entry_points_name_their_bad_arguments(fitted):
    from danceestim.data import Dataset
    from danceestim.methods import METHODS

    est, windows, table = fitted
    pooled = StepEstimator(**HMM_OPTIONS)
    pooled.state, pooled.subject_names = est.state, None
    _raises_naming(lambda: StepEstimator(bogus=1), ["unknown EstimatorConfig field(s) bogus"])
    _raises_naming(lambda: StepEstimator(config="hmm"), ["config must be an EstimatorConfig"])
    _raises_naming(lambda: StepEstimator().fit(None), ["dataset must be a danceestim Dataset"])
    _raises_naming(lambda: est.predict(None), ["dataset must be a danceestim Dataset"])
    with pytest.raises(KeyError, match="unknown method 'foo'; the methods are hmm, nn, rules"):
        METHODS["foo"]
    ragged = [[[0.0] * D] * T, [[0.0] * D] * (T - 1)]
    _raises_naming(lambda: hmm.log_likelihood(PARAMS, ragged), ["obs must be an array"])
    _raises_naming(lambda: est.estimate([0, 0], ragged, subject=0), ["windows must be an array"])
    ds = synthetic_dataset(np.random.default_rng(0), n_trials=1)
    assert isinstance(ds, Dataset)
    n = ds.n_rollouts
    for bad, names in [([10**6], ["out of range", f"0..{n - 1}"]), ([-n - 1], ["out of range"]), ([0.5], ["integers"]),
                       (np.ones(n + 1, bool), [f"mask must have shape [{n}]"]), ([[0, 1]], ["1-d"]),
                       ([[0], [1, 2]], ["rollouts must be an array"])]:
        _raises_naming(lambda: ds.select(bad), names)
    assert ds.select([]).n_rollouts == 0 and ds.select([-1]).n_rollouts == 1


def test_subject_on_a_pooled_estimator_is_an_error(dataset):
    ds = dataset
    pooled = StepEstimator(**HMM_OPTIONS).fit(ds)
    table = ds.transitions()
    w = pooled.windows(ds, table)
    _raises_naming(lambda: pooled.estimate(table.prev, w, subject=5), ["pooled", "subject="])
    _raises_naming(lambda: pooled.online(ds.rate_hz, subject=5), ["pooled", "subject="])
    on = pooled.online(ds.rate_hz)
    for big in (1e30, 1e39):  # what the batch API refuses, the stream refuses too (1e39: past float32's max)
        _raises_naming(lambda: on.push(np.full(6, big)), ["samples holds values up to", "float32 scores reliably"])
    assert on.count == 0


def test_simulator_entry_points_name_their_bad_arguments():
    from danceestim import sim

    _raises_naming(lambda: sim.simulate(["A"], [["CCL", "NT"]], 1, key=None), ["key must be a JAX PRNG key"])
    _raises_naming(lambda: sim.simulate(["A"], [["CCL", "NT"]], 1, key=7), ["key must be a JAX PRNG key"])
    _raises_naming(lambda: sim.plan_worlds(["A"], [["CCL", "NT"]], 1, key=jax.random.split(jax.random.key(0))),
                   ["one PRNG key"])
    key = jax.random.key(0)
    _raises_naming(lambda: sim.sample_subjects(key, 3, skill=np.array([0.1, 0.2])), ["skill", "[3]"])
    _raises_naming(lambda: sim.sample_subjects(key, 3, skill=np.ones((3, 1))), ["skill", "[3]"])
    _raises_naming(lambda: sim.sample_subjects(key, 3, skill="high"), ["skill"])
    _raises_naming(lambda: sim.sample_subjects(None, 3), ["key must be a JAX PRNG key"])
    assert len(sim.sample_subjects(key, 3, skill=np.array([0.0, 0.5, 1.0]))) == 3
