"""metrics.lead_forces (the paper's Figs. 12/13 as data) against a direct computation."""

import json

import numpy as np
import pytest

from danceestim import Step
from danceestim.data import Dataset
from danceestim.metrics import LEAD_TRANSITIONS, lead_forces

RATE = 100.0


def _dataset(rng):
    """Three dances at 100 Hz: subject 0 leads CCR->CCL and CCR->RT, subject 1 only CCR->CCL;
    every dance starts after a lead-in (boundaries[0] > 0), as the simulator's do."""
    steps = np.array([[Step.CCR, Step.CCL, Step.NT], [Step.CCR, Step.RT, Step.RT], [Step.CCR, Step.CCL, -1]], np.int32)
    bounds = np.array([[40, 140, 240, 280], [20, 120, 220, 290], [60, 160, 260, -1]], np.int32)
    forces = rng.normal(size=(3, 320, 6)).astype(np.float32) * 10.0
    return Dataset(forces=forces, n_samples=np.array([300, 310, 290], np.int32), steps=steps, boundaries=bounds,
                   subject=np.array([0, 0, 1], np.int32), trial=np.array([0, 1, 0], np.int32), rate_hz=RATE,
                   subject_names=("A", "C"))


def test_lead_forces_equal_a_direct_computation(rng):
    ds = _dataset(rng)
    got = lead_forces(ds, before=1.5, after=0.5, values=True)
    assert set(got) == {"A", "C"} and set(got["A"]) == {"CCR->CCL", "CCR->RT"}
    assert set(got["C"]) == {"CCR->CCL"}  # subject C never leads CCR->RT here: no entry
    fy = ds.forces[..., 1].astype(np.float64)
    # subject A, CCR->CCL: dance 0, boundary 140; CCR->RT: dance 1, boundary 120
    cases = (("A", "CCR->CCL", [0], [140]), ("A", "CCR->RT", [1], [120]), ("C", "CCR->CCL", [2], [160]))
    for name, t, dances, b in cases:
        e = got[name][t]
        inst = np.array([fy[r, bb - 2: bb].mean() for r, bb in zip(dances, b)])  # 20 ms before the boundary
        np.testing.assert_allclose(e["fy"], inst, rtol=1e-12)
        np.testing.assert_allclose(e["fy_range"], np.percentile(inst, [5, 95]), rtol=1e-12)
        assert e["n"] == len(dances) and e["fy_median"] == pytest.approx(float(np.median(inst)))
        offsets = np.arange(-150, 50)
        want_t = offsets / RATE
        idx = b[0] + offsets
        ok = (idx >= 0) & (idx < ds.n_samples[dances[0]])
        np.testing.assert_allclose(e["t"], want_t[ok])
        np.testing.assert_allclose(e["mean_curve"], fy[dances[0], idx[ok]], rtol=1e-12)
    # 1.5 s before dance 0's boundary 140 is before its start: those times are left out
    assert got["A"]["CCR->CCL"]["t"][0] == pytest.approx(-1.4)
    json.dumps(got)  # plain floats: results.json takes it as is


def test_lead_forces_pool_trials_and_channels(rng):
    """Several trials of a transition: the percentiles over them, the mean curve their mean;
    another channel (Fx) reads that channel."""
    ds = _dataset(rng)
    two = Dataset(forces=np.concatenate([ds.forces, ds.forces[:1] + 1.0]), n_samples=np.r_[ds.n_samples, 300],
                  steps=np.concatenate([ds.steps, ds.steps[:1]]),
                  boundaries=np.concatenate([ds.boundaries, ds.boundaries[:1]]),
                  subject=np.r_[ds.subject, 0].astype(np.int32), trial=np.r_[ds.trial, 2].astype(np.int32),
                  rate_hz=RATE, subject_names=ds.subject_names)
    got = lead_forces(two, [("CCR", "CCL")], channel=0, before=0.3, after=0.2, percentiles=(0.0, 100.0), values=True)
    e = got["A"]["CCR->CCL"]
    fx = two.forces[..., 0].astype(np.float64)
    inst = np.array([fx[0, 138:140].mean(), fx[3, 138:140].mean()])
    np.testing.assert_allclose(e["fy"], inst, rtol=1e-12)
    np.testing.assert_allclose(e["fy_range"], [inst.min(), inst.max()], rtol=1e-12)
    np.testing.assert_allclose(e["mean_curve"], 0.5 * (fx[0, 110:160] + fx[3, 110:160]), rtol=1e-12)
    assert "fy" not in lead_forces(two)["A"]["CCR->CCL"]  # values only on request
    assert LEAD_TRANSITIONS == (("CCR", "CCL"), ("CCR", "RT"))


def test_lead_forces_bad_inputs(rng, user_errors):
    ds = _dataset(rng)
    with pytest.raises(TypeError, match="Dataset"):
        lead_forces(ds.forces)
    with pytest.raises(ValueError, match="breaks the waltz rules"):
        lead_forces(ds, [("CCL", "RT")])
    with pytest.raises(TypeError, match="pairs"):
        lead_forces(ds, [("CCR",)])
    with pytest.raises(ValueError, match="channel"):
        lead_forces(ds, channel=6)
    with pytest.raises(TypeError, match="channel"):
        lead_forces(ds, channel=1.0)
    with pytest.raises(ValueError, match="before"):
        lead_forces(ds, before=-1.0)
    with pytest.raises(ValueError, match="after"):
        lead_forces(ds, after=float("nan"))
    with pytest.raises(ValueError, match="percentiles"):
        lead_forces(ds, percentiles=(95.0, 5.0))
    with pytest.raises(ValueError, match="percentiles"):
        lead_forces(ds, percentiles=(5.0, 101.0))
    with pytest.raises(ValueError, match="shorter than one sample"):
        lead_forces(ds, t_instant=0.001)
    with pytest.raises(ValueError, match="t_instant"):
        lead_forces(ds, t_instant=0.0)
