"""Step Estimator, baselines and metrics on synthetic windows (no mujoco)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import HMM_OPTIONS, NN_OPTIONS

from danceestim import PAPER_SEQUENCES, STOP, WALTZ, Step, hmm, transition_index
from danceestim.baselines import NeuralNetwork, ThresholdRules
from danceestim.data import Dataset
from danceestim.estimator import EstimatorConfig, StepEstimator, decide, evaluate
from danceestim.features import extract_windows
from danceestim.metrics import confusion, outcomes, summarize

RATE = 100.0
STEP_SAMPLES = 150


def synthetic_dataset(rng, n_trials=6, noise=1.0, n_subjects=1):
    """Dances of the paper sequences; before each boundary a transition-specific ramp."""
    amps = np.random.default_rng(123).normal(scale=15.0, size=(len(WALTZ), 6))
    seqs = list(PAPER_SEQUENCES.values())
    dances = [(s, sub, tr) for sub in range(n_subjects) for s in seqs for tr in range(n_trials)]
    k_max = max(len(s) for s in seqs)
    s_max = (k_max + 1) * STEP_SAMPLES
    forces = np.zeros((len(dances), s_max, 6), np.float32)
    steps = -np.ones((len(dances), k_max), np.int32)
    bounds = -np.ones((len(dances), k_max + 1), np.int32)
    ramp = np.clip((np.arange(STEP_SAMPLES) - 60) / 90.0, 0, 1)
    for r, (seq, _sub, _tr) in enumerate(dances):
        steps[r, : len(seq)] = [int(s) for s in seq]
        bounds[r, : len(seq) + 1] = np.arange(len(seq) + 1) * STEP_SAMPLES
        for k in range(len(seq) - 1):
            j = transition_index(seq[k], seq[k + 1])
            a = amps[j] * (1 + 0.05 * rng.normal())
            forces[r, k * STEP_SAMPLES:(k + 1) * STEP_SAMPLES] += ramp[:, None] * a
        forces[r] += noise * rng.normal(size=forces[r].shape)
    n_samples = np.array([(len(s) + 0) * STEP_SAMPLES for s, _, _ in dances], np.int32)
    return Dataset(
        forces=forces, n_samples=n_samples, steps=steps, boundaries=bounds,
        subject=np.array([d[1] for d in dances], np.int32), trial=np.array([d[2] for d in dances], np.int32),
        rate_hz=RATE, subject_names=tuple(f"S{i}" for i in range(n_subjects)), seed=0,
    )


def canonical_datasets(seed, noise=1.0, test_noise=None):
    """``(train, test)``: the shapes every estimator test module fits and scores (2 leaders; 8
    and 4 trials of each sequence per leader), so that with ``helpers.HMM_OPTIONS`` and
    ``helpers.NN_OPTIONS`` their compiled programs are the same ones (pooled windows
    ``[12, 16, T, D]``, per leader ``[2, 12, 8, T, D]``, 96 test transitions)."""
    rng = np.random.default_rng(seed)
    train = synthetic_dataset(rng, n_trials=8, noise=noise, n_subjects=2)
    test = synthetic_dataset(rng, n_trials=4, noise=noise if test_noise is None else test_noise, n_subjects=2)
    return train, test


def test_evaluator_known_answers():
    lk = np.log(2.0)
    valid = np.array([[True, True, True]])
    # ratio exactly kappa -> STOP (the rule is strict ">")
    assert int(evaluate(np.array([[np.log(2.0), 0.0, -5.0]]), valid, lk)[0]) == -1
    assert int(evaluate(np.array([[np.log(2.01), 0.0, -5.0]]), valid, lk)[0]) == 0
    # ties -> STOP, even at kappa = 1
    assert int(evaluate(np.array([[1.0, 1.0, 0.0]]), valid, 0.0)[0]) == -1
    # a single valid candidate is decided by the rules alone
    assert int(evaluate(np.array([[-50.0, 9.0, 9.0]]), np.array([[True, False, False]]), lk)[0]) == 0
    # everything impossible -> STOP, never NaN
    assert int(evaluate(np.full((1, 3), -np.inf), valid, lk)[0]) == -1
    # one impossible runner-up -> decided
    assert int(evaluate(np.array([[-np.inf, -3.0, -np.inf]]), valid, lk)[0]) == 1
    # decide maps candidate order to steps: after CCL the candidates are NT, ST, CCR
    out = decide(np.array([[0.0, 5.0, 0.0]]), np.array([int(Step.CCL)]), lk)
    assert int(out[0]) == int(Step.ST)


def test_feature_extractor_against_loop(rng):
    forces = rng.normal(size=(3, 500, 6)).astype(np.float32)
    rollout = np.array([0, 2, 1, 2])
    boundary = np.array([200, 480, 333, 100])
    got = extract_windows(forces, np.array([500, 500, 500]), rollout, boundary,
                          t_effective=0.37, n_segments=7, rate_hz=RATE, offset=0.02)
    for b, (r, e) in enumerate(zip(rollout, boundary)):
        end = e + 2
        start = end - 37
        for t in range(7):  # equal time segments of 37/7 samples; sample i covers [i, i + 1)
            lo, hi = start + 37 * t / 7, start + 37 * (t + 1) / 7
            i = np.arange(int(np.floor(lo)), int(np.ceil(hi)))
            part = np.minimum(i + 1, hi) - np.maximum(i, lo)  # the part of each sample in the segment
            want = (part[:, None] * forces[r, i]).sum(0) / (hi - lo)
            np.testing.assert_allclose(got[b, t], want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="does not fit"):
        extract_windows(forces, np.array([500] * 3), np.array([0]), np.array([10]), t_effective=0.37, n_segments=7,
                        rate_hz=RATE)
    with pytest.raises(ValueError, match="window too short"):
        extract_windows(forces, np.array([500] * 3), np.array([0]), np.array([400]), t_effective=0.03, n_segments=7,
                        rate_hz=RATE)


@pytest.fixture(scope="module")
def trained():
    train, test = canonical_datasets(1)
    est = StepEstimator(EstimatorConfig(**HMM_OPTIONS)).fit(train)
    return est, train, test


@pytest.fixture(scope="module")
def per_subject(trained):
    """The estimator fitted per leader on ``trained``'s training set."""
    return StepEstimator(EstimatorConfig(**HMM_OPTIONS)).fit(trained[1], by_subject=True)


@pytest.fixture(scope="module")
def network(trained):
    """The NN baseline (its default K-fold committee) fitted on ``trained``'s training set."""
    return NeuralNetwork(**NN_OPTIONS).fit(trained[1])


def test_reference_probability_matches_direct(trained):
    est, _, test = trained
    table = test.transitions()
    w = est.windows(test, table)
    lp = est.reference_log_probs(table.prev, w)
    for b in range(0, len(table), 7):
        for k, nxt in enumerate(__import__("danceestim").successors(int(table.prev[b]))):
            p = est.params[transition_index(int(table.prev[b]), nxt)]
            ll, log_post = hmm.final_state_log_posterior(p, w[b])  # in logs: the posterior can underflow
            direct = float(ll) + np.logaddexp.reduce(np.asarray(log_post, np.float64)[-2:])
            np.testing.assert_allclose(lp[b, k], direct, rtol=1e-5, atol=1e-4)
    # many L at once equals one at a time
    many = est.reference_log_probs(table.prev, w, n_last=[1, 2, 3])
    np.testing.assert_allclose(many[1], lp, rtol=1e-6)


@pytest.mark.slow
def test_end_to_end_all_methods_succeed(trained, network):
    est, train, test = trained
    table = test.transitions()
    methods = [est, ThresholdRules().fit(train), network]
    for m in methods:
        s = summarize(m.predict(test), table)
        assert s["transitions"] == len(table) == 8 * (8 + 4)  # 8 dances (2 leaders x 4 trials) of each sequence
        assert s["success"] + s["stop"] + s["mistake"] == s["transitions"]
        assert s["rate_method1"] >= 90.0, (m.name, s)
    w = est.windows(test, table)
    kappas = [1.0, 2.0, 1e30]
    grid = est.estimate(table.prev, w, kappa=kappas, n_last=[1, 2])
    assert grid.shape == (2, 3, len(table))
    for i, l_ in enumerate([1, 2]):
        for j, k in enumerate(kappas):
            np.testing.assert_array_equal(grid[i, j], est.estimate(table.prev, w, kappa=k, n_last=l_))
    stops = (grid == int(STOP)).sum(-1)
    assert np.all(np.diff(stops, axis=1) >= 0)  # a larger kappa never stops less


def test_nn_committee_is_the_mean_of_its_members(trained, network):
    """The NN's K-fold committee: K networks, each early-stopped on its own fold; its
    log-probabilities are the log of the mean of the members' probabilities (each member's a
    softmax over the candidates), and one member is the plain network (folds=1)."""
    from danceestim.baselines import _mlp, nn_log_probs
    from danceestim.features import extract_instant
    from danceestim.knowledge import candidate_table

    _, train, test = trained
    table = test.transitions()
    nn = network
    k = nn.config.folds
    assert k > 1 and jax.tree.leaves(nn.params)[0].shape[0] == k
    inst = np.asarray(extract_instant(test, table, t_instant=nn.config.t_instant))
    x = np.concatenate([inst, np.eye(5, dtype=np.float32)[table.prev]], -1)
    xs = (x - np.asarray(nn.state.mean)) / np.asarray(nn.state.std)
    _, next_step, valid = candidate_table()
    probs = []
    for f in range(k):
        logits = np.asarray(_mlp(jax.tree.map(lambda a: a[f], nn.params), jnp.asarray(xs)), np.float64)
        cand = np.take_along_axis(logits, next_step[table.prev], -1)
        cand = np.where(valid[table.prev], cand, -np.inf)
        e = np.exp(cand - cand.max(-1, keepdims=True))
        probs.append(e / e.sum(-1, keepdims=True))
    with np.errstate(divide="ignore"):  # the padding columns: probability 0, log -inf
        want = np.log(np.mean(probs, axis=0))
    got = nn.log_probs(test, table)
    fin = np.isfinite(want)
    assert np.array_equal(fin, np.isfinite(got))
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-5, atol=1e-5)
    # the members differ (each saw other samples), so the committee is not one network K times
    assert not np.allclose(probs[0], probs[1])
    # folds=1: one member, and nn_log_probs is that network's log-softmax
    one = NeuralNetwork(**NN_OPTIONS, folds=1).fit(train)
    assert jax.tree.leaves(one.params)[0].shape[0] == 1
    lp = np.asarray(nn_log_probs(one.state, inst, table.prev))
    np.testing.assert_array_equal(lp, one.log_probs(test, table))
    assert np.all(np.abs(np.exp(lp).sum(-1) - 1) < 1e-5)


@pytest.mark.slow
@pytest.mark.usefixtures("user_errors")
def test_per_subject_fit_and_save_load(trained, per_subject, tmp_path):
    data, est = trained[1], per_subject
    assert est.params.batch_shape == (2, 12)
    table = data.transitions()
    dec = est.predict(data)
    est.save(tmp_path / "est.npz")
    back = StepEstimator.load(tmp_path / "est.npz")
    np.testing.assert_array_equal(back.predict(data), dec)
    assert back.config == est.config
    # the whole fitted state round-trips, leaf by leaf (models, subject ids, training trace)
    import jax

    assert jax.tree.structure(back.state) == jax.tree.structure(est.state)
    for a, b in zip(jax.tree.leaves(back.state), jax.tree.leaves(est.state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="pass subject"):
        est.estimate(table.prev, est.windows(data, table))
    with pytest.raises(ValueError, match="no models for subject"):
        est.estimate(table.prev, est.windows(data, table), subject=7)


@pytest.mark.usefixtures("user_errors")
def test_metrics_and_bad_inputs(trained):
    est, _, test = trained
    table = test.transitions()
    truth = table.next
    dec = truth.copy()
    dec[0] = -1
    first_seq = table.rollout == table.rollout[0]
    s = summarize(dec, table)
    assert s["stop"] == 1 and s["success"] == len(truth) - 1
    assert s["successful_sequences"] == s["sequences"] - 1
    assert confusion(dec, truth).sum() == len(truth) and confusion(dec, truth)[truth[0], -1] == 1
    assert list(outcomes([1, -1, 2], [1, 1, 1])) == [0, 1, 2]
    assert first_seq.sum() >= 4
    w = est.windows(test, table)
    with pytest.raises(ValueError, match="kappa must be >= 1"):
        est.estimate(table.prev, w, kappa=0.5)
    with pytest.raises(ValueError, match="L must be an integer"):
        est.estimate(table.prev, w, n_last=99)
    with pytest.raises(ValueError, match="windows must have shape"):
        est.estimate(table.prev, w[:, :3])
    bad = w.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        est.estimate(table.prev, bad)
    with pytest.raises(ValueError, match="unknown previous step"):
        est.estimate(np.full(len(w), 9), w)
    with pytest.raises(ValueError, match="unknown step"):
        est.estimate(["FOX"] * len(w), w)
    with pytest.raises(ValueError, match="not fitted"):
        StepEstimator().estimate(table.prev, w)
    with pytest.raises(ValueError, match="kappa must be >= 1"):
        StepEstimator(kappa=0.9)


@pytest.mark.slow
def test_discriminative_fine_tuning_improves_its_objective(tmp_path):
    train, _ = canonical_datasets(3, noise=6.0)  # overlapping leads
    est = StepEstimator(**HMM_OPTIONS, discriminative_steps=60).fit(train)
    loss = est.discriminative_loss
    assert loss.shape == (60,) and np.all(np.isfinite(loss))
    est.save(tmp_path / "mmi.npz")  # the MMI trace is part of the state and survives a round trip
    np.testing.assert_array_equal(StepEstimator.load(tmp_path / "mmi.npz").discriminative_loss, loss)
    assert loss[-1] < loss[0]
    a = np.asarray(hmm.to_probs(est.params)[1])
    assert np.all(a[:, ~hmm.band_mask(HMM_OPTIONS["n_segments"], 2)] == 0)
    assert np.all(np.isfinite(
        est.reference_log_probs(train.transitions().prev, est.windows(train, train.transitions()))[:, :2]))


@pytest.mark.slow
def test_methods_by_name_share_the_interface(trained):
    from danceestim.methods import METHODS

    _, train, test = trained
    table = test.transitions()
    for name, cls in METHODS.items():
        kw = HMM_OPTIONS if name == "hmm" else (NN_OPTIONS if name == "nn" else {})
        m = cls(**kw).fit(train)
        assert m.name == name
        dec = m.predict(test, table)
        assert dec.shape == (len(table),) and set(np.unique(dec)) <= set(range(-1, 5))


def test_no_recompile_when_b_changes_within_a_bucket(trained):
    """B is padded to a power-of-two bucket: 9 and 14 windows share one compiled program."""
    from danceestim import calculator, estimator

    est, _, test = trained
    table = test.transitions()
    w = est.windows(test, table)
    est.estimate(table.prev[:9], w[:9], kappa=[1.0, 2.0], n_last=[1, 2])
    before = (calculator._tails_grouped._cache_size(), estimator.decide_grid._cache_size())
    out = est.estimate(table.prev[:14], w[:14], kappa=[1.0, 3.0], n_last=[2, 1])
    assert (calculator._tails_grouped._cache_size(), estimator.decide_grid._cache_size()) == before
    assert out.shape == (2, 2, 14)
    # padding never changes a decision: the same windows one at a time
    one = np.stack([est.estimate(table.prev[b], w[b:b + 1], kappa=3.0, n_last=2)[0] for b in range(14)])
    np.testing.assert_array_equal(out[0, 1], one)


def test_summarize_closed_loop_counts_never_reached():
    """A halted dance: its later transitions are never reached (-2); method 1 counts the
    reached ones (and, strictly, all), method 2 counts the dance failed."""
    from danceestim.data import Transitions
    from danceestim.metrics import summarize_closed_loop

    table = Transitions(rollout=np.array([0, 0, 0, 1, 1, 1]), index=np.array([0, 1, 2, 0, 1, 2]),
                        prev=np.array([0, 2, 1, 0, 2, 1]), next=np.array([2, 1, 3, 2, 1, 3]),
                        boundary=np.array([10, 20, 30, 10, 20, 30]), subject=np.zeros(6, int),
                        trial=np.array([0, 0, 0, 1, 1, 1]))
    decisions = np.array([[2, 1, 3], [2, -1, -2]])  # dance 1 stops at its second transition
    peak = np.array([[10.0, 12.0, 11.0], [10.0, 30.0, 0.0]])
    r = summarize_closed_loop(decisions, table, peak)
    assert (r["success"], r["stop"], r["mistake"], r["not_reached"]) == (4, 1, 0, 1)
    assert r["rate_method1"] == pytest.approx(80.0) and r["rate_method1_all"] == pytest.approx(100 * 4 / 6)
    assert r["rate_method2"] == pytest.approx(50.0) and r["completed_sequences"] == 1
    assert r["peak_force_stop_n"] == pytest.approx(30.0) and np.isnan(r["peak_force_mistake_n"])
    with pytest.raises(ValueError, match="cover"):
        summarize_closed_loop(decisions[:1], table)


def test_per_subject_models_are_matched_to_leaders_by_name(trained, per_subject, tmp_path):
    ds, est = trained[1], per_subject  # leaders S0, S1
    assert est.subject_names == ("S0", "S1")
    est.save(tmp_path / "m.npz")
    back = StepEstimator.load(tmp_path / "m.npz")
    assert back.subject_names == ("S0", "S1") and back.subjects == (0, 1)
    want = est.predict(ds)
    # the same dances with the leaders listed the other way round: each still meets its own models
    swapped = dataclasses.replace(ds, subject=(1 - ds.subject).astype(ds.subject.dtype), subject_names=("S1", "S0"))
    np.testing.assert_array_equal(back.predict(swapped), want)
    with pytest.raises(ValueError, match=r"no models for leader\(s\) X of the data"):
        back.predict(dataclasses.replace(ds, subject_names=("S0", "X")))
    assert np.array_equal(back.model_subjects(dataclasses.replace(ds, subject_names=("X", "S0"))), [-1, 0])
    with pytest.raises(ValueError, match="subject_names"):
        StepEstimator(**HMM_OPTIONS).fit_windows(
            back.training_set(ds)[None].repeat(2, 0), subjects=(0, 1), subject_names=["S0"])
