"""``danceestim.setup()``: host devices, the scheduler flag, the compilation cache folder and its
rules, a second process that loads what the first compiled, and a call after JAX started."""

import json
import os
import pathlib
import stat
import subprocess
import sys

import jax.numpy as jnp
import pytest

import danceestim
from danceestim import runtime

# A fresh process: danceestim.setup() first, then a small fit; prints what setup returned, the
# device count, the compiles the fit needed and its result.
_SCRIPT = """
import json, sys
import danceestim
done = danceestim.setup(host_devices=2)
import jax, numpy as np
from danceestim import hmm
from danceestim.experiments.runs.compiles import CompileCount
count = CompileCount()
obs = np.random.default_rng(0).normal(size=(2, 4, 3, 2)).astype(np.float32)
params, trace = hmm.baum_welch(hmm.init_paper(obs, n_mix=1), obs, n_iter=2)
print(json.dumps({"setup": done.__dict__, "devices": len(jax.devices()), "compiles": count.so_far(),
                  "trace": np.asarray(trace).tolist()}))
"""


def _fresh_env(tmp_path: pathlib.Path) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "DANCEESTIM_TEST_JAX_CACHE")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    return env


def _run(env) -> dict:
    r = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_setup_in_a_fresh_process_and_a_second_process_compiles_nothing(tmp_path):
    env = _fresh_env(tmp_path)
    first, second = _run(env), _run(env)
    cache = tmp_path / "xdg" / "danceestim" / "jax"
    for got in (first, second):
        done = got["setup"]
        assert done["host_devices"] == 2 and got["devices"] == 2 and done["flags_in_effect"] is True
        assert "--xla_force_host_platform_device_count=2" in done["xla_flags"]
        assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in done["xla_flags"]
        assert done["compile_cache"] == str(cache)
    assert stat.S_IMODE(cache.stat().st_mode) == stat.S_IMODE(cache.parent.stat().st_mode) == 0o700
    assert first["compiles"]["compiled"] > 0
    assert second["compiles"]["compiled"] == 0 and second["compiles"]["loaded_from_cache"] > 0, second
    assert first["trace"] == second["trace"]


def test_a_users_own_flags_and_cache_folder_win(tmp_path):
    env = _fresh_env(tmp_path)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "mine")
    script = ("import json, danceestim; d = danceestim.setup(); import jax; "
              "print(json.dumps([d.__dict__, len(jax.devices()), jax.config.jax_compilation_cache_dir]))")
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    done, devices, folder = json.loads(r.stdout.strip().splitlines()[-1])
    assert devices == 3 and done["xla_flags"].count("device_count") == 1
    assert done["compile_cache"] == folder == str(tmp_path / "mine")
    assert not (tmp_path / "xdg" / "danceestim").exists()


def test_setup_after_jax_started_says_so_and_what_to_do(monkeypatch):
    jnp.ones(2).block_until_ready()  # JAX has started in this process
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
    with pytest.warns(RuntimeWarning, match=r"already started.*new processes only.*first cell of a notebook"):
        done = danceestim.setup(host_devices=5)
    assert done.flags_in_effect is False and done.host_devices == 5
    assert "--xla_force_host_platform_device_count=5" in os.environ["XLA_FLAGS"]  # for processes started from here
    assert done.compile_cache == os.environ["JAX_COMPILATION_CACHE_DIR"]  # the cache still turned on (the suite's)
    # nothing to change: no warning, the flags count as in effect
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
    done = danceestim.setup(host_devices=None)
    assert done.flags_in_effect is True and done.host_devices is None


def test_setup_refuses_bad_arguments(user_errors):
    for bad in (0, -1, "all", True, 2.0):
        with pytest.raises(ValueError, match="host_devices"):
            danceestim.setup(host_devices=bad)
    with pytest.raises(TypeError, match="compile_cache"):
        danceestim.setup(compile_cache="~/cache")


def test_auto_is_one_device_per_core_up_to_the_cap(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(3)), raising=False)
    assert runtime.default_host_devices() == 3
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)), raising=False)
    assert runtime.default_host_devices() == runtime.MAX_HOST_DEVICES
