"""The fit and the Calculator on several host devices (a subprocess with 3): one program for
all the devices, and the same numbers bit for bit on 1, 2 or 3 devices as in this one-device
process."""

import subprocess
import sys

import jax
import numpy as np
import pytest

from danceestim import calculator, hmm
from danceestim.hmm import learning

_CODE = """
import sys
from danceestim.runtime import configure_xla
configure_xla(host_devices=3)
import jax, numpy as np
from danceestim import calculator, hmm, parallel
from danceestim.hmm import learning
learning.FIT_CHUNK = 4
calculator.SCORE_SPLIT = 16
data = np.load(sys.argv[1])
obs, windows = data["obs"], data["windows"]
devs = jax.devices()
assert len(devs) == 3
out = {}
for k in (1, 2, 3):
    new, ll = hmm.baum_welch(hmm.init_paper(obs, 2), obs, n_iter=5, devices=devs[:k])
    assert new.chol.sharding.device_set == {devs[0]}, new.chol.sharding
    out[f"ll{k}"], out[f"chol{k}"], out[f"means{k}"] = np.asarray(ll), np.asarray(new.chol), np.asarray(new.means)
    tails = calculator.tails_for_windows(new, windows, devices=devs[:k])
    assert tails.sharding.device_set == {devs[0]}, tails.sharding
    out[f"tails{k}"] = np.asarray(tails)
# One compiled program a device count (the mesh), not one a device.
out["fit_programs"] = parallel._chunks_on_mesh._cache_size()
out["score_programs"] = parallel._slices_on_mesh._cache_size()
# Below SCORE_SPLIT padded windows a subject: one device, whichever devices are given.
few = [np.asarray(calculator.tails_for_windows(new, windows[:6], devices=devs[:k])) for k in (1, 3)]
assert parallel._slices_on_mesh._cache_size() == out["score_programs"] + 1
out["few1"], out["few3"] = few
np.savez(sys.argv[2], **out)
"""


@pytest.mark.slow
def test_fit_and_scores_on_three_devices_equal_one_device(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    obs = rng.normal(size=(12, 6, 5, 2)) + np.linspace(0, 3, 5)[:, None]  # 12 models: 3 chunks of 4
    windows = rng.normal(scale=2.0, size=(30, 5, 2)).astype(np.float32)  # a bucket of 32: slices of 32, 16, 11
    np.savez(tmp_path / "in.npz", obs=obs, windows=windows)
    res = subprocess.run([sys.executable, "-c", _CODE, str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    got = np.load(tmp_path / "out.npz")
    assert got["fit_programs"] == 3 and got["score_programs"] == 3
    assert len(jax.devices()) == 1
    monkeypatch.setattr(learning, "FIT_CHUNK", 4)
    monkeypatch.setattr(calculator, "SCORE_SPLIT", 16)
    new, ll = hmm.baum_welch(hmm.init_paper(obs, 2), obs, n_iter=5, devices="local")
    here = {"ll": ll, "chol": new.chol, "means": new.means,
            "tails": calculator.tails_for_windows(new, windows)}
    few = np.asarray(calculator.tails_for_windows(new, windows[:6]))
    np.testing.assert_array_equal(got["few1"], few)
    np.testing.assert_array_equal(got["few3"], few)
    for k in (1, 2, 3):
        for name, one in here.items():
            np.testing.assert_array_equal(got[f"{name}{k}"], np.asarray(one), err_msg=f"{name} on {k} devices")
