"""The MJX simulation against native MuJoCo, physics sanity, subjects and bad inputs."""

import dataclasses

import jax
import mujoco
import numpy as np
import pytest

import sim
from danceestim import Step
from danceestim.data import Dataset
from danceestim.features import extract_windows
from sim.model import ids, mj_model

# MJX runs in float32, native MuJoCo in float64: on a ~300 N signal (the upper body's weight
# in Fz) float32 round-off accumulated over thousands of steps gave ~1e-3 N here; 2e-2 leaves
# margin while still catching any modelling difference (those are >= 1 N).
PARITY_ATOL = 2e-2

SHORT = [["CCL", "NT"]]


def test_mjx_matches_native_mj_step():
    key = jax.random.key(3)
    a = sim.simulate(["B"], SHORT, 1, key=key, decimate=1)
    b = sim.simulate(["B"], SHORT, 1, key=key, decimate=1, backend="native")
    assert a.forces.shape == b.forces.shape and a.rate_hz == 1000.0
    n = int(a.n_samples[0])
    np.testing.assert_allclose(a.forces[0, :n], b.forces[0, :n], atol=PARITY_ATOL)
    assert np.abs(a.forces[0, :n, :2]).max() > 5.0  # the lead is really there


def test_determinism_per_seed():
    a = sim.simulate(["A", "C"], SHORT, 2, key=jax.random.key(7))
    b = sim.simulate(["A", "C"], SHORT, 2, key=jax.random.key(7))
    c = sim.simulate(["A", "C"], SHORT, 2, key=jax.random.key(8))
    np.testing.assert_array_equal(a.forces, b.forces)
    assert not np.allclose(a.forces, c.forces)
    assert list(a.subject) == [0, 0, 1, 1] and list(a.trial) == [0, 1, 0, 1]


def test_sensor_reads_a_static_push():
    """A constant 20 N push on the upper body of a robot held still: F/T reads the push
    (opposite sign: the wrench the base exerts on the upper body) plus its weight."""
    m = mj_model()
    d = mujoco.MjData(m)
    upper = ids(m)["upper"]
    push = np.array([20.0, -5.0, 0.0, 0.0, 0.0, 3.0])
    d.xfrc_applied[upper] = push
    for _ in range(500):
        d.ctrl[:] = 0.0
        mujoco.mj_step(m, d)
    weight = m.body_subtreemass[upper] * 9.81
    yaw = d.qpos[2]  # the servo yields slowly to the twist: compare in the world frame
    c, s = np.cos(yaw), np.sin(yaw)
    f = d.sensordata[:3]
    world = np.array([c * f[0] - s * f[1], s * f[0] + c * f[1], f[2]])
    np.testing.assert_allclose(world, [-20.0, 5.0, weight], atol=0.05)
    np.testing.assert_allclose(d.sensordata[5], -3.0, atol=0.05)


def _windows(ds, prev, nxt, t_effective=0.4, n_segments=4):
    tab = ds.transitions()
    sel = tab.select((tab.prev == prev) & (tab.next == nxt))
    return extract_windows(ds.forces, ds.n_samples, sel.rollout, sel.boundary, t_effective=t_effective,
                           n_segments=n_segments, rate_hz=ds.rate_hz)


def test_leads_differ_and_novice_varies_more():
    seqs = [["CCL", "CCR", "CCL"], ["CCL", "CCR", "RT"]]
    ds = sim.simulate(["A", "C"], seqs, 8, key=jax.random.key(11))
    spread = {}
    for s, name in enumerate(ds.subject_names):
        sub = ds.select(ds.subject == s)
        w_ccl = _windows(sub, Step.CCR, Step.CCL)
        w_rt = _windows(sub, Step.CCR, Step.RT)
        assert len(w_ccl) == len(w_rt) == 8
        gap = np.linalg.norm(w_ccl.mean(0) - w_rt.mean(0))
        within = 0.5 * (np.linalg.norm(w_ccl.std(0)) + np.linalg.norm(w_rt.std(0)))
        if name == "A":
            assert gap > 2 * within, (gap, within)  # experienced leads are clearly distinct
        # trial-to-trial spread of the instantaneous lead at the boundary (20 ms mean)
        inst = [_windows(sub, Step.CCR, n, t_effective=0.02, n_segments=1)[:, 0] for n in (Step.CCL, Step.RT)]
        spread[name] = 0.5 * sum(np.linalg.norm(x.std(0)) for x in inst)
    # The admittance yields to the push, which compresses amplitude differences, and A's own
    # 10 % variation of a 32 N lead already spreads ~3 N: measured ratio ~1.7 (seed 11).
    assert spread["C"] > 1.3 * spread["A"], spread


def test_sample_subjects():
    pop = sim.sample_subjects(jax.random.key(0), 5, skill=np.linspace(0, 1, 5))
    assert len(pop) == 5
    assert pop[0].amp_std > pop[-1].amp_std and pop[0].lead_gain < pop[-1].lead_gain
    again = sim.sample_subjects(jax.random.key(0), 5, skill=np.linspace(0, 1, 5))
    assert pop == again
    with pytest.raises(ValueError, match="skill"):
        sim.sample_subjects(jax.random.key(0), 2, skill=2.0)


def test_bad_inputs():
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="unknown subject"):
        sim.simulate(["Z"], SHORT, 1, key=key)
    with pytest.raises(ValueError, match="must be >= 0"):
        sim.simulate([dataclasses.replace(sim.SUBJECTS["A"], amp_std=-0.1)], SHORT, 1, key=key)
    with pytest.raises(ValueError, match="not finite"):
        sim.simulate([dataclasses.replace(sim.SUBJECTS["A"], lead_gain=float("nan"))], SHORT, 1, key=key)
    with pytest.raises(ValueError, match="breaks the waltz rules"):
        sim.simulate(["A"], [["CCL", "RT"]], 1, key=key)
    with pytest.raises(ValueError, match="n_trials"):
        sim.simulate(["A"], SHORT, 0, key=key)
    with pytest.raises(ValueError, match="backend"):
        sim.simulate(["A"], SHORT, 1, key=key, backend="gpu")


def test_dataset_save_load_round_trip(tmp_path):
    ds = sim.simulate(["A"], SHORT, 2, key=jax.random.key(5))
    ds.save(tmp_path / "d.npz")
    back = Dataset.load(tmp_path / "d.npz")
    np.testing.assert_array_equal(back.forces, ds.forces)
    np.testing.assert_array_equal(back.boundaries, ds.boundaries)
    assert back.subject_names == ds.subject_names and back.rate_hz == ds.rate_hz and back.meta == ds.meta
    assert len(back.transitions()) == 2
