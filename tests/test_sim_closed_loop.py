"""The closed loop: the simulated robot dances on its own online estimates (sim.simulate(...,
estimator=...)): consistency with open loop, the halt protocol, recovery, the NN in the loop."""

import dataclasses

import jax
import numpy as np
import pytest
from helpers import NN_OPTIONS

from danceestim import PAPER_SEQUENCES, Step, sim
from danceestim.baselines import NeuralNetwork
from danceestim.data import Dataset
from danceestim.errors import FormatError
from danceestim.estimator import StepEstimator
from danceestim.knowledge import candidate_table, transition_index
from danceestim.sim import simulation
from danceestim.sim.closed_loop import DETECT_ARM_S
from danceestim.sim.simulation import closed_loop_summary

SEQS = list(PAPER_SEQUENCES.values())  # all 12 transitions: what the estimators train on
SUBJECTS = ["A", "C"]
FORCE_ATOL = 1e-2  # N: closed loop against open loop until the first error


@pytest.fixture(scope="module")
def setup():
    # the training dances run in calls of the width ``opened`` below is padded to
    # (sim.simulation.chunk_width): one compiled open-loop program serves both
    train = sim.simulate(SUBJECTS, SEQS, 4, key=jax.random.key(0), chunk_size=simulation.MIN_CHUNK_WIDTH,
                         progress=False)
    est = StepEstimator().fit(train)
    key = jax.random.key(1)
    opened = sim.simulate(SUBJECTS, SEQS, 1, key=key)
    closed = sim.simulate(SUBJECTS, SEQS, 1, key=key, estimator=est)
    return train, est, key, opened, closed


def _first_error(ds, r):
    n = int((ds.steps[r] >= 0).sum())
    wrong = [j for j in range(n - 1) if ds.decisions[r, j] != ds.steps[r, j + 1]]
    return (wrong[0] if wrong else None), n


def _check_consistent(opened, closed, offline):
    """Until its first error a closed-loop dance is the open-loop one, decision for decision;
    after it, every transition is never reached (-2)."""
    tab = opened.transitions()
    for r in range(opened.n_rollouts):
        err, n = _first_error(closed, r)
        mine = offline[tab.rollout == r]
        upto = n - 1 if err is None else err + 1  # the erring decision was made on the same data
        np.testing.assert_array_equal(closed.decisions[r, :upto], mine[:upto], err_msg=f"dance {r}")
        assert (closed.decisions[r, upto:] == -2).all()
        # the forces: the same until the robot acts on its error (its provisional step can
        # start up to half a sample before the boundary sample)
        end = int(closed.n_samples[r]) if err is None else int(closed.boundaries[r, err + 1]) - 1
        np.testing.assert_allclose(closed.forces[r, :end], opened.forces[r, :end], atol=FORCE_ATOL, rtol=0,
                                   err_msg=f"dance {r}")
        ex = closed.executed[r]
        np.testing.assert_array_equal(ex[:upto], closed.steps[r, :upto])


def test_closed_loop_equals_open_loop_until_the_first_error(setup):
    _, est, _, opened, closed = setup
    assert opened.decisions is None and not opened.closed_loop  # open loop stays as it was
    assert closed.decisions.shape == (4, 8) and closed.executed.shape == (4, 9) and closed.peak_force.shape == (4, 8)
    _check_consistent(opened, closed, est.predict(opened))
    np.testing.assert_array_equal(closed.boundaries, opened.boundaries)
    s = closed_loop_summary(closed)
    assert s["reached"] + s["never_reached"] == len(opened.transitions())
    assert s["success"] > 0 and closed.meta["closed_loop"]["on_error"] == "halt"


def _permuted(core):
    """The core with every step's candidate models rotated: each decision picks a wrong step."""
    model_idx, _, valid = candidate_table()
    perm = np.arange(12)
    for s in Step:
        c = model_idx[s][valid[s]]
        perm[c] = np.roll(c, 1)
    return dataclasses.replace(core, models=jax.tree.map(lambda x: x[perm], core.models))


def test_halt_protocol_stop_and_mistake(setup):
    """kappa = e^1e9: STOP at the first transition; permuted models: a mistake there, and a higher
    peak force in the step after it than the correct decision's. Everything after is -2."""
    _, est, key, opened, closed = setup
    rate = opened.rate_hz
    core = est.online_core(rate)
    never_sure = dataclasses.replace(core, log_kappa=jax.numpy.asarray(1e9, core.log_kappa.dtype))  # kappa = e^1e9
    stop = sim.simulate(SUBJECTS, SEQS, 1, key=key, estimator=never_sure)
    assert (stop.decisions[:, 0] == -1).all() and (stop.decisions[:, 1:] == -2).all()
    assert (stop.executed[:, 1:] == -1).all() and np.isnan(stop.peak_force[:, 1:]).all()
    wrong = sim.simulate(SUBJECTS, SEQS, 1, key=key, estimator=_permuted(est.online_core(rate)))
    first = wrong.decisions[:, 0]
    assert (first >= 0).all() and (first != wrong.steps[:, 1]).all() and (wrong.decisions[:, 1:] == -2).all()
    np.testing.assert_array_equal(wrong.executed[:, 1], first)
    right = closed.decisions[:, 0] == closed.steps[:, 1]
    assert right.any()
    assert wrong.peak_force[right, 0].min() > 2 * closed.peak_force[right, 0].max(), (wrong.peak_force[:, 0],
                                                                                     closed.peak_force[:, 0])
    s = closed_loop_summary(wrong)
    assert s["mistake"] == 4 and s["completed"] == 0 and s["never_reached"] == len(opened.transitions()) - 4


def test_recover_detects_a_forced_mistake_and_rejoins(setup):
    """Only RT's two candidate models swapped, in a dance where RT leads only the first
    transition: the robot takes RT for CCL, finds it wrong from the force, switches to its
    second guess (CCL) in phase and dances on from it."""
    _, est, key, opened, _ = setup
    core = est.online_core(opened.rate_hz)
    perm = np.arange(12)
    a, b = transition_index("RT", "CCL"), transition_index("RT", "RT")
    perm[[a, b]] = [b, a]
    swapped = dataclasses.replace(core, models=jax.tree.map(lambda x: x[perm], core.models))
    seq = [["RT", "CCL", "NT", "CCR", "CCL"]]
    ds = sim.simulate(["A"], seq, 2, key=key, estimator=swapped, on_error="recover")
    assert ds.meta["closed_loop"]["on_error"] == "recover"
    assert (ds.decisions[:, 0] == int(Step.RT)).all()  # the forced mistake
    delay = (ds.detected[:, 0] - ds.boundaries[:, 1]) / ds.rate_hz
    assert (ds.detected[:, 0] >= 0).all() and (delay >= DETECT_ARM_S).all() and (delay < 1.5).all(), delay
    assert (ds.executed[:, 1] == int(Step.RT)).all()
    # switched in phase: the window before the next boundary is recorded while it dances the
    # leader's step, so it decides right from there on (measured: every later step, both
    # dances)
    assert (ds.executed[:, 2:] == ds.steps[:, 2:]).all(), ds.executed
    s = closed_loop_summary(ds)
    assert s["detected"] == 2 and s["false_alarms"] == 0 and s["reached"] == 8 and s["never_reached"] == 0
    assert s["completed"] == 2 and s["peak_force_error"] > 1.5 * s["peak_force_correct"]


@pytest.mark.slow
def test_neural_network_in_the_loop(setup):
    train, _, key, opened, _ = setup
    nn = NeuralNetwork(**NN_OPTIONS).fit(train)
    closed = sim.simulate(SUBJECTS, SEQS, 1, key=key, estimator=nn)
    assert closed.meta["closed_loop"]["method"] == "nn"
    _check_consistent(opened, closed, nn.predict(opened))


def test_closed_loop_bad_inputs_and_files(setup, tmp_path):
    train, est, key, _, closed = setup
    with pytest.raises(ValueError, match="MJX only"):
        sim.simulate(["A"], [["CCL", "NT"]], 1, key=key, estimator=est, backend="native")
    with pytest.raises(ValueError, match="on_error"):
        sim.simulate(["A"], [["CCL", "NT"]], 1, key=key, estimator=est, on_error="retry")
    with pytest.raises(TypeError, match="online_core"):
        sim.simulate(["A"], [["CCL", "NT"]], 1, key=key, estimator=object())
    with pytest.raises(ValueError, match="Hz"):
        sim.simulate(["A"], [["CCL", "NT"]], 1, key=key, estimator=est.online_core(50.0))
    # a per-subject estimator with models for subject 0 only: the pooled models filed under it
    one = lambda x: None if x is None else x[None]  # noqa: E731
    per = StepEstimator.from_state(dataclasses.replace(
        est.state, params=jax.tree.map(one, est.state.params), train_loglik=one(est.state.train_loglik),
        subjects=jax.numpy.asarray([0], jax.numpy.int32)))
    assert per.subjects == (0,)
    with pytest.raises(ValueError, match="no models for subject"):
        sim.simulate(["A", "C"], [["CCL", "NT"]], 1, key=key, estimator=per)
    # files: a closed-loop dataset round-trips (format 2); a version-1 file still loads
    closed.save(tmp_path / "c.npz")
    back = Dataset.load(tmp_path / "c.npz")
    for f in ("decisions", "executed", "peak_force", "detected"):
        np.testing.assert_array_equal(getattr(back, f), getattr(closed, f))
    sub = closed.select([1, 2])
    np.testing.assert_array_equal(sub.decisions, closed.decisions[[1, 2]])
    from danceestim.data import save_npz

    old = dict(version=1, rate_hz=closed.rate_hz, subject_names=list(closed.subject_names), seed=0, meta={})
    arrays = {f: getattr(closed, f) for f in ("forces", "n_samples", "steps", "boundaries", "subject", "trial")}
    save_npz(tmp_path / "v1.npz", old, arrays, kind="dataset")
    assert Dataset.load(tmp_path / "v1.npz").decisions is None
    save_npz(tmp_path / "v1bad.npz", old, dict(arrays, decisions=closed.decisions), kind="dataset")
    with pytest.raises(FormatError, match="version-1"):
        Dataset.load(tmp_path / "v1bad.npz")
    with pytest.raises(ValueError, match="come together"):
        dataclasses.replace(closed, detected=None)
