"""One population over two processes with ``jax.distributed`` (gloo on CPU, localhost): the
same dances as one process."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import TEST_XLA_CODEGEN

from danceestim import sim
from danceestim.data import Dataset

REPO = Path(__file__).resolve().parents[1]
SUBJECTS, SEQUENCES, TRIALS, SEED = ["A", "C"], [["CCL", "NT"]], 3, 7  # 6 short dances
CHUNK = 4  # two chunks: 4 worlds, then 2 padded to 4 (2 a device either way)
TIMEOUT = 240

# One process on one device compiles another program than the split runs (one jit(vmap); those
# are shard_map + lax.map groups), so XLA fuses and rounds differently, by an amount that depends
# on the CPU's vector units. The bound is derived, not measured elsewhere: native MuJoCo runs the
# same dances in float64, so max|one - native| is the one-device program's float32 error E; the
# split program's error is of the same kind and size, so the two differ by at most ~2 E (the
# triangle inequality). Any modelling difference (>= 1e-2 N in the simulator tests) exceeds it.
FLOAT32_ERROR_MAX = 2e-2  # N: test_sim's MJX-against-native parity bound


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(devices: int) -> dict:
    # JAX and XLA settings are the test's own; the run's compilation cache (conftest) is kept
    e = {k: v for k, v in os.environ.items()
         if not k.startswith(("JAX_", "XLA_")) or k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE"))}
    e.update(JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1",
             XLA_FLAGS=f"--xla_force_host_platform_device_count={devices} "
                       f"--xla_cpu_enable_concurrency_optimized_scheduler=false {TEST_XLA_CODEGEN}")
    return e


def _cli(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "danceestim.sim.distributed", "--subjects", ",".join(SUBJECTS),
            "--sequences", ";".join(",".join(s) for s in SEQUENCES), "--trials", str(TRIALS), "--seed", str(SEED),
            "--chunk-size", str(CHUNK), "--out", str(out), *extra]


def _same_dances(a: Dataset, b: Dataset, *, meta: bool = True) -> None:
    """Everything but the forces identical (``meta``: the simulator's record too)."""
    for f in ("n_samples", "steps", "boundaries", "subject", "trial"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.rate_hz == b.rate_hz and a.subject_names == b.subject_names and (a.meta == b.meta or not meta)


@pytest.mark.slow
def test_two_processes_simulate_what_one_does(tmp_path):
    port = _free_port()
    group = [subprocess.Popen(_cli(tmp_path / "d.npz", "--coordinator", f"localhost:{port}", "--num-processes", "2",
                                   "--process-id", str(i), "--all-write"),
                              env=_env(1), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    # the reference with the same global mesh: one process, two host devices (no jax.distributed)
    group.append(subprocess.Popen(_cli(tmp_path / "ref.npz"), env=_env(2), cwd=REPO, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True))
    try:
        one = sim.simulate(SUBJECTS, SEQUENCES, TRIALS, key=jax.random.key(SEED), chunk_size=CHUNK)  # 1 device
        native = sim.simulate(SUBJECTS, SEQUENCES, TRIALS, key=jax.random.key(SEED), backend="native")  # float64
        logs = [p.communicate(timeout=TIMEOUT)[0] for p in group]
    finally:
        for p in group:
            if p.poll() is None:
                p.kill()
                p.wait()
    for p, log in zip(group, logs):
        assert p.returncode == 0, log[-3000:]
    assert "process 0/2: 6 dances on 2 devices (1 here)" in logs[0], logs[0][-3000:]
    assert "process 1/2: 6 dances on 2 devices (1 here)" in logs[1], logs[1][-3000:]
    ranks = [Dataset.load(tmp_path / f"d.{i}.npz") for i in range(2)]
    ref = Dataset.load(tmp_path / "ref.npz")
    assert jax.device_count() == 1 and one.n_rollouts == 6
    _same_dances(native, one, meta=False)  # the record names the backend
    float32_error = np.abs(one.forces - native.forces).max()
    assert 0.0 < float32_error <= FLOAT32_ERROR_MAX
    for ds in ranks:
        _same_dances(ds, one)
        _same_dances(ds, ref)
        np.testing.assert_array_equal(ds.forces, ref.forces)  # the same per-device program: bit for bit
        np.testing.assert_allclose(ds.forces, one.forces, rtol=0.0, atol=2.0 * float32_error)
    assert np.abs(one.forces[:, :, :2]).max() > 5.0  # real leads, not zeros
