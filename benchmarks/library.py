"""A library user's workloads, as a script or a notebook runs them after ``danceestim.setup()``.

Three measurements, each against the peer a user would otherwise reach for, in the same run:

* ``fit``: 16 subjects x 12 models (N = T = 8, M = 2, V = 15, D = 6, full covariance, 20 EM
  iterations) with the host-level ``hmm.baum_welch(..., devices="local")``, the call the
  estimator makes, against dynamax's ``jax.jit(jax.vmap(fit_em))`` over the 192 models from the
  same start (``hmm.init_paper``'s, timed apart). First call (compile included) and steady state
  (median over ``--repeats``). This
  process calls ``danceestim.setup(compile_cache=False)``: every core a host device, and the
  first calls are real compiles.
* ``second process``: the same fit's first call in two new processes sharing a fresh compile
  cache folder (``setup()`` with its cache on): the first fills the cache, the second should
  compile nothing (backend compiles counted with ``jax.monitoring``).
* ``small study``: a BasicMotions-sized classification (4 classes, 40 training sequences of 100
  frames each, 40 test sequences, D = 6, N = 3, M = 1, full covariance, 10 EM iterations): train
  one model a class and classify every test sequence by its log-likelihood, each engine in a
  fresh process, timed from its import of the engine to the last result. danceestim cold (an
  empty cache folder) and warm (the folder the cold run filled); hmmlearn's ``GMMHMM`` with
  BLAS on one thread (``OMP_NUM_THREADS=1``), from the same left-to-right start.

* ``notebook``: the parameter-study notebook in small mode run twice, each in a fresh kernel,
  sharing a fresh cache folder.

Prints a table and writes JSON (``--out``, default ``results/bench_library.json``).

Run: ``python benchmarks/library.py [--repeats 5] [--skip-dynamax] [--skip-processes] [--skip-notebook]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import danceestim  # noqa: E402  (set up before JAX computes anything)

if __name__ == "__main__":
    SETUP = danceestim.setup(compile_cache=False)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import median_seconds, write_json  # noqa: E402  (from this folder)

from danceestim import hmm  # noqa: E402

S, K, N, M, D, T, V, ITERS = 16, 12, 8, 2, 6, 8, 15, 20


def fit_data(seed: int = 0) -> np.ndarray:
    """``[S, K, V, T, D]`` training windows: one smooth curve a model plus noise."""
    rng = np.random.default_rng(seed)
    curve = 5 * np.sin(np.linspace(0, np.pi, T)[None, None, None, :, None] + rng.uniform(0, 6, (S, K, 1, 1, D)))
    return (curve + rng.normal(size=(S, K, V, T, D))).astype(np.float32)


# The child processes: each prints one JSON line. ``{here}`` is this folder (for ``import library``).
_FIT_CHILD = """
import json, sys, time
t0 = time.perf_counter()
import danceestim
danceestim.setup()  # the cache folder is JAX_COMPILATION_CACHE_DIR, set by the parent
import jax
from danceestim.experiments.runs import CompileCount
count = CompileCount()  # programs compiled and loaded from the cache, as the CLI counts them
sys.path.insert(0, {here!r})
from library import fit_data, ITERS, M
from danceestim import hmm
x = fit_data()
t1 = time.perf_counter()
p0 = jax.block_until_ready(hmm.init_paper(x, M))
t2 = time.perf_counter()
jax.block_until_ready(hmm.baum_welch(p0, x, n_iter=ITERS, devices="local"))
t3 = time.perf_counter()
c = count.so_far()
print(json.dumps(dict(first_call_s=t3 - t2, init_s=t2 - t1, import_s=t1 - t0,
                      backend_compiles=c["compiled"], loaded_from_cache=c["loaded_from_cache"])))
"""

_SMALL_DATA = """
import numpy as np
C, N_TRAIN, N_TEST, F, D, NS, NM, IT = 4, 40, 40, 100, 6, 3, 1, 10
rng = np.random.default_rng(1)
shape = rng.normal(size=(C, NS, D)) * 2.0           # per class: one mean a phase
def draw(n):
    y = np.arange(n) % C
    phase = np.minimum((np.arange(F) * NS) // F, NS - 1)
    x = shape[y][:, phase] + rng.normal(size=(n, F, D))
    return x.astype(np.float32), y
xtr, ytr = draw(N_TRAIN)
xte, yte = draw(N_TEST)
"""

_SMALL_OURS = _SMALL_DATA + """
import json, time
t0 = time.perf_counter()
import danceestim
danceestim.setup()
import jax
from danceestim.experiments.runs import CompileCount
count = CompileCount()  # programs compiled and loaded from the cache, as the CLI counts them
from danceestim import hmm
t1 = time.perf_counter()
train = np.stack([xtr[ytr == c] for c in range(C)])   # [C, 10, F, D]: one model a class
p0 = hmm.init_paper(train, NM, max_jump=1)
fitted, _ = hmm.baum_welch(p0, train, n_iter=IT)
ll = np.asarray(hmm.log_likelihood(fitted, xte[:, None]))  # [N_TEST, C]
acc = float((ll.argmax(-1) == yte).mean())
t2 = time.perf_counter()
c = count.so_far()
print(json.dumps(dict(task_s=t2 - t1, import_s=t1 - t0, accuracy=acc, backend_compiles=c["compiled"],
                      loaded_from_cache=c["loaded_from_cache"])))
"""

_SMALL_HMMLEARN = _SMALL_DATA + """
import json, time, warnings
t0 = time.perf_counter()
from hmmlearn.hmm import GMMHMM
warnings.filterwarnings("ignore")
t1 = time.perf_counter()
ll = np.zeros((N_TEST, C))
for c in range(C):
    xs = xtr[ytr == c].astype(np.float64)
    g = GMMHMM(NS, NM, covariance_type="full", init_params="", params="stmcw", n_iter=IT, tol=-np.inf)
    # the same left-to-right start as init_paper: equal segments, their means and covariances
    seg = np.minimum((np.arange(F) * NS) // F, NS - 1)
    g.startprob_ = np.eye(NS)[0]
    g.transmat_ = np.triu(np.tril(np.full((NS, NS), 0.5), 1))
    g.transmat_[-1, -1] = 1.0
    g.weights_ = np.ones((NS, NM))
    g.means_ = np.stack([xs[:, seg == i].reshape(-1, D).mean(0) for i in range(NS)])[:, None]
    g.covars_ = np.stack([np.cov(xs[:, seg == i].reshape(-1, D).T) + 1e-2 * np.eye(D) for i in range(NS)])[:, None]
    g.fit(xs.reshape(-1, D), lengths=[F] * len(xs))
    ll[:, c] = [g.score(x) for x in xte.astype(np.float64)]
acc = float((ll.argmax(-1) == yte).mean())
t2 = time.perf_counter()
print(json.dumps(dict(task_s=t2 - t1, import_s=t1 - t0, accuracy=acc)))
"""


def _child(code: str, env_extra: dict) -> dict:
    env = dict(os.environ, **env_extra)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900,
                       cwd=os.path.dirname(os.path.abspath(__file__)))
    wall = time.perf_counter() - t0
    if r.returncode:
        raise RuntimeError(f"child failed ({r.returncode}): {r.stderr[-2000:]}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = wall
    return out


def bench_fit(repeats: int, skip_dynamax: bool) -> dict:
    x = fit_data()
    xj = jnp.asarray(x)
    t0 = time.perf_counter()
    p0 = jax.block_until_ready(hmm.init_paper(xj, M))  # the start both engines fit from
    init = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(hmm.baum_welch(p0, xj, n_iter=ITERS, devices="local"))
    first = time.perf_counter() - t0
    steady = median_seconds(lambda: hmm.baum_welch(p0, xj, n_iter=ITERS, devices="local"), repeats)
    res = {"danceestim": dict(first_call_s=first, steady_s=steady, init_paper_first_call_s=init)}
    if skip_dynamax:
        return res
    from dynamax.hidden_markov_model import GaussianMixtureHMM

    start = [np.asarray(z, np.float32).reshape(S * K, *np.shape(z)[2:]) for z in hmm.to_probs(p0)]
    model = GaussianMixtureHMM(N, M, D)
    _, props = model.initialize(initial_probs=jnp.asarray(start[0][0]), transition_matrix=jnp.asarray(start[1][0]),
                                emission_weights=jnp.asarray(start[2][0]), emission_means=jnp.asarray(start[3][0]),
                                emission_covariances=jnp.asarray(start[4][0]))

    def one(p0_, w_, mu_, cov_, a_, e):
        p, _ = model.initialize(initial_probs=p0_, transition_matrix=a_, emission_weights=w_, emission_means=mu_,
                                emission_covariances=cov_)
        return model.fit_em(p, props, e, num_iters=ITERS, verbose=False)[1]

    dfit = jax.jit(jax.vmap(one))
    args = (jnp.asarray(start[0]), jnp.asarray(start[2]), jnp.asarray(start[3]), jnp.asarray(start[4]),
            jnp.asarray(start[1]), xj.reshape(S * K, V, T, D))
    t0 = time.perf_counter()
    jax.block_until_ready(dfit(*args))
    d_first = time.perf_counter() - t0
    d_steady = median_seconds(lambda: dfit(*args), repeats)
    res["dynamax"] = dict(first_call_s=d_first, steady_s=d_steady)
    res["ratio_vs_dynamax"] = dict(first_call=d_first / first, steady=d_steady / steady)
    return res


def bench_processes() -> dict:
    here = os.path.dirname(os.path.abspath(__file__))
    res = {}
    with tempfile.TemporaryDirectory(prefix="bench-library-cache-") as cache:
        env = {"JAX_COMPILATION_CACHE_DIR": cache, "XLA_FLAGS": ""}
        code = _FIT_CHILD.format(here=here)
        res["fit_cold_process"] = _child(code, env)
        res["fit_second_process"] = _child(code, env)
    with tempfile.TemporaryDirectory(prefix="bench-library-cache-") as cache:
        env = {"JAX_COMPILATION_CACHE_DIR": cache, "XLA_FLAGS": ""}
        res["small_danceestim_cold"] = _child(_SMALL_OURS, env)
        res["small_danceestim_warm"] = _child(_SMALL_OURS, env)
    res["small_hmmlearn"] = _child(_SMALL_HMMLEARN, {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                                                     "MKL_NUM_THREADS": "1"})
    return res


def bench_notebook() -> dict:
    """The parameter-study notebook (small mode) run twice, each in a fresh kernel, sharing a
    fresh cache folder: the second run loads what the first compiled."""
    import nbformat
    from nbclient import NotebookClient

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "experiments", "notebooks",
                        "parameter_study.ipynb")
    res, saved = {}, os.environ.get("JAX_COMPILATION_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="bench-library-cache-") as cache:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = cache  # the kernels inherit it; setup() lets it win
        try:
            for run in ("notebook_first_run", "notebook_second_run"):
                nb = nbformat.read(path, as_version=4)
                t0 = time.perf_counter()
                NotebookClient(nb, timeout=900, kernel_name="python3").execute()
                res[run] = dict(wall_s=time.perf_counter() - t0)
        finally:
            if saved is None:
                os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
            else:
                os.environ["JAX_COMPILATION_CACHE_DIR"] = saved
    res["second_over_first"] = res["notebook_second_run"]["wall_s"] / res["notebook_first_run"]["wall_s"]
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-dynamax", action="store_true")
    ap.add_argument("--skip-processes", action="store_true")
    ap.add_argument("--skip-notebook", action="store_true")
    ap.add_argument("--out", default="results/bench_library.json")
    args = ap.parse_args(argv)
    res = {"workload": dict(S=S, K=K, N=N, M=M, D=D, T=T, V=V, iters=ITERS),
           "machine": dict(platform=platform.platform(), jax=jax.__version__, devices=str(jax.devices()),
                           cpus=os.cpu_count()),
           "setup": dataclasses.asdict(SETUP)}
    res["fit"] = bench_fit(args.repeats, args.skip_dynamax)
    f = res["fit"]
    print(f"fit {S} x {K} models (N=T={N}, M={M}, V={V}, {ITERS} iterations), {len(jax.devices())} host devices")
    print(f"{'engine':28s} {'first call s':>12s} {'steady ms':>10s}")
    for name in ("danceestim", "dynamax"):
        if name in f:
            print(f"{name:28s} {f[name]['first_call_s']:12.2f} {1e3 * f[name]['steady_s']:10.1f}")
    init = f["danceestim"]["init_paper_first_call_s"]
    print(f"(danceestim's init_paper, the start of both: first call {init:.2f} s)")
    if "ratio_vs_dynamax" in f:
        r = f["ratio_vs_dynamax"]
        print(f"speed-up vs dynamax: first call {r['first_call']:.2f}x, steady {r['steady']:.1f}x")
    if not args.skip_processes:
        res["processes"] = p = bench_processes()
        print(f"\n{'new process':28s} {'init s':>7s} {'first call s':>12s} {'compiled':>9s} {'loaded':>7s} "
              f"{'process s':>10s}")
        for k in ("fit_cold_process", "fit_second_process"):
            q = p[k]
            print(f"{k:28s} {q['init_s']:7.2f} {q['first_call_s']:12.2f} {q['backend_compiles']:9d} "
                  f"{q['loaded_from_cache']:7d} {q['process_wall_s']:10.1f}")
        print("\nsmall study (4 classes, 40 x 100 frames, N=3, M=1, full covariance)")
        print(f"{'engine':28s} {'task s':>8s} {'import s':>9s} {'process s':>10s} {'accuracy':>9s} {'compiled':>9s}")
        for k in ("small_danceestim_cold", "small_danceestim_warm", "small_hmmlearn"):
            q = p[k]
            print(f"{k:28s} {q['task_s']:8.2f} {q['import_s']:9.2f} {q['process_wall_s']:10.1f} {q['accuracy']:9.3f} "
                  f"{q.get('backend_compiles', '-'):>9}")
        peer = p["small_hmmlearn"]["task_s"]
        res["ratios"] = dict(small_cold_vs_hmmlearn=p["small_danceestim_cold"]["task_s"] / peer,
                             small_warm_vs_hmmlearn=p["small_danceestim_warm"]["task_s"] / peer)
    if not args.skip_notebook:
        res["notebook"] = nb = bench_notebook()
        first, second = nb["notebook_first_run"]["wall_s"], nb["notebook_second_run"]["wall_s"]
        print(f"\nparameter-study notebook (small mode), fresh kernels: first run {first:.1f} s, "
              f"second {second:.1f} s ({nb['second_over_first']:.2f} of the first)")
    write_json(args.out, res)


if __name__ == "__main__":
    main()
