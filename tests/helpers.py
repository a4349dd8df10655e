"""Tolerances (one place) and naive references shared by the tests."""

import itertools

import numpy as np
from scipy.stats import multivariate_normal

# float32 engine vs float64 references.
LL_RTOL = 1e-5  # log-likelihoods, relative (the bound)
POST_ATOL = 1e-4  # posteriors (probabilities), absolute
PARAM_ATOL = 2e-4  # re-estimated parameters after one EM step, float32 sums over ~100 frames
X64_ATOL = 1e-9  # the engine under jax_enable_x64 vs the float64 reference

# The suite's XLA:CPU code generation (set by tests/conftest.py, passed on to every process a
# test starts): the legacy elemental emitters instead of the fusion emitters. The programs (the
# HLO) are the same; LLVM gets simpler code to compile, which halves the compile time of the
# EM and scoring programs (benchmarks/hmm.py, paper scale: fit 3.6 -> 2.2 s, scoring 1.2 ->
# 0.6 s) while their steady time grows 10-160 %; compiling is most of the suite's time, running
# is most of a user's, so only the suite uses it (the simulator's programs always do, see
# sim.parallel.XLA_CPU_OPTIONS; the NN's training program never does, see
# baselines.TRAIN_XLA_CPU_OPTIONS). Float32 round-off differs from a default process by a few ulps.
TEST_XLA_CODEGEN = "--xla_cpu_use_fusion_emitters=false"


def random_model(rng, n, m, d, max_jump=2, spread=2.0):
    """Random left-to-right GMM-HMM as probability arrays (hmmlearn layout, float64)."""
    pi = np.zeros(n)
    pi[0] = 1.0
    a = np.zeros((n, n))
    for i in range(n):
        js = np.arange(i, min(n, i + max_jump + 1))
        a[i, js] = rng.dirichlet(np.ones(len(js)))
    w = rng.dirichlet(np.ones(m), size=n)
    mu = rng.normal(scale=spread, size=(n, m, d))
    q = rng.normal(size=(n, m, d, d))
    cov = q @ np.swapaxes(q, -1, -2) / d + 0.5 * np.eye(d)
    return pi, a, w, mu, cov


def emission_probs(w, mu, cov, x):
    """b_i(o_t) [T, N] and per-component w*N [T, N, M], float64."""
    n, m, _ = mu.shape
    comp = np.zeros((len(x), n, m))
    for i in range(n):
        for k in range(m):
            comp[:, i, k] = w[i, k] * multivariate_normal(mu[i, k], cov[i, k]).pdf(x)
    return comp.sum(-1), comp


def brute_force(pi, a, w, mu, cov, x):
    """Enumerate all N**T state paths: (log P(O), gamma [T, N], final posterior [N])."""
    b, _ = emission_probs(w, mu, cov, x)
    n = len(pi)
    t_max = len(x)
    total = 0.0
    gamma = np.zeros((t_max, n))
    for path in itertools.product(range(n), repeat=t_max):
        p = pi[path[0]] * b[0, path[0]]
        for t in range(1, t_max):
            p *= a[path[t - 1], path[t]] * b[t, path[t]]
        total += p
        for t, s in enumerate(path):
            gamma[t, s] += p
    return np.log(total), gamma / total, gamma[-1] / total


def brute_force_counts(pi, a, w, mu, cov, x):
    """Expected transition counts ``sum_t P(q_t = i, q_{t+1} = j | O)`` ``[N, N]`` by
    enumerating all N**T state paths."""
    b, _ = emission_probs(w, mu, cov, x)
    n = len(pi)
    counts = np.zeros((n, n))
    total = 0.0
    for path in itertools.product(range(n), repeat=len(x)):
        p = pi[path[0]] * b[0, path[0]]
        for t in range(1, len(x)):
            p *= a[path[t - 1], path[t]] * b[t, path[t]]
        total += p
        for t in range(len(x) - 1):
            counts[path[t], path[t + 1]] += p
    return counts / total


def assert_parquet_copies(folder, names):
    """Each ``<name>.csv`` in ``folder`` has a ``<name>.parquet`` beside it holding the same table:
    the same columns in the same order, one row a CSV row, numbers typed (not text)."""
    import csv
    import pathlib

    import pyarrow.parquet as pq

    folder = pathlib.Path(folder)
    for name in names:
        with open(folder / f"{name}.csv", newline="") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
        table = pq.read_table(folder / f"{name}.parquet")
        assert table.column_names == reader.fieldnames, name
        assert table.num_rows == len(rows), name
        cols = table.to_pydict()
        for f in reader.fieldnames:
            for got, text in zip(cols[f], (r[f] for r in rows)):
                if text == "":
                    assert got is None, (name, f)
                elif isinstance(got, str):
                    assert got == text, (name, f)
                else:  # typed: the number (or bool) the CSV text spells
                    assert not isinstance(got, str) and (str(got) == text or float(got) == float(text)), (
                        name, f, got, text)
        assert any(not isinstance(v, str) for f in cols for v in cols[f] if v is not None), f"{name}: no typed column"


# Settings shared by the test modules that fit estimators. Every distinct shape, EM iteration
# count or NN epoch count is a compiled program of its own; with the same settings (and the
# datasets of ``test_estimator.canonical_datasets``) a program compiled by one module loads from
# the test run's compilation cache in the others (tests/conftest.py).
HMM_OPTIONS = dict(n_segments=6, n_mix=2, t_effective=0.6, kappa=1.5, n_last=2)  # EstimatorConfig fields
NN_OPTIONS = dict(epochs=200, widths=(16,))  # NNConfig fields: one width, one training program per fit


# The minimal sweep of the end-to-end sweep tests (tests/test_runs.py, tests/test_sweep_shards.py):
# two subjects (so a shard may hold one subject's NN), two groups (T = 4, 5), two kappa and two L.
# Every such test runs these shapes, so the programs one of them compiles are loaded by the
# others from the test run's compilation cache (tests/conftest.py) instead of compiled again.
MINI_SWEEP = ["--set", "sim.subjects=A,C", "--set", "sim.train_trials=2", "--set", "sim.test_trials=1",
              "--set", "sim.chunk_size=2", "--set", "hmm.n_iter=2", "--set", "kappa=1,2", "--set", "n_last=1,2",
              "--set", "n_mix=1", "--set", "n_segments=4,5", "--set", "t_effective=0.3", "--set", "nn.epochs=40",
              "--set", "nn.widths=8", "--set", "nn.learning_rates=0.01", "--no-progress"]
MINI_SWEEP_GROUP = "mini_sweep"
"""The pytest-xdist group (``--dist loadgroup``, pyproject) of the tests that run :data:`MINI_SWEEP`:
one worker runs them one after another, so only the first compiles its programs."""
