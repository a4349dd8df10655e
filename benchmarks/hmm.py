"""Paper-scale HMM workload: danceestim vs dynamax vs hmmlearn, in one process.

Workload: fit 12 left-to-right GMM-HMMs (N = 10, M = 3, full covariance, D = 6, T = 10,
V = 15, 20 EM iterations) and score 10,000 windows against all 12 models.

Prints a table and writes JSON (``--out``, default ``results/bench_hmm.json``): compile and run
times (medians over ``--repeats``), ratios to each peer, and GFLOP/s against a measured
float32 matmul peak. danceestim is timed through its public functions as a user calls them:
``jax.jit(partial(hmm.baum_welch, n_iter=...))`` and ``jax.jit(hmm.final_state_log_posterior)``
(compiled with ``.lower(...).compile()``, so compile and run are timed apart), and the
estimator's host-level scoring ``calculator.tails_for_windows`` (eq. 13 tails of every window),
and the host-level ``hmm.baum_welch(devices="local")`` call the estimator makes (the process has
one host device per core, as the CLI sets up; ``FIT_SPLIT`` runs the 12 models as two chunks, one a device; the
jitted programs run on the first device). Each peer gets its strongest honest setup: dynamax as
``jax.jit(jax.vmap(fit_em))`` over the 12 models; hmmlearn fitted with ``lengths``; hmmlearn's
scoring is timed on a subset of windows (one ``score`` call per window and model) and scaled.

Run: ``python benchmarks/hmm.py [--repeats 5] [--hmmlearn-windows 200]``; ``--windows`` and
``--skip-hmmlearn`` make a quick check.
"""

from __future__ import annotations

import argparse
import functools
import platform
import time
import warnings

import danceestim  # noqa: E402  (set up before JAX computes anything)

# As a script calls it (one host device per core, the scheduler flag), with the persistent
# compilation cache off: the compile times measured are real compiles.
danceestim.setup(compile_cache=False)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import median_seconds, write_json  # noqa: E402  (from this folder)

from danceestim import hmm  # noqa: E402
from danceestim.calculator import tails_for_windows  # noqa: E402

K, N, M, D, T, V, ITERS = 12, 10, 3, 6, 10, 15, 20


def _compile(jitted, *args, **kw):
    t0 = time.perf_counter()
    compiled = jitted.lower(*args, **kw).compile()
    return compiled, time.perf_counter() - t0


def matmul_peak(repeats):
    a = jnp.ones((2048, 2048), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    t = median_seconds(lambda: f(a), repeats)
    return 2 * 2048**3 / t / 1e9


def flops(W):
    tri = D * (D + 1) + 2 * D  # whitening FMAs (lower-triangular) + squared norm
    score = W * K * T * N * M * tri + W * K * T * N * 3 * 4
    e_step = V * T * N * M * tri + V * T * N * 3 * 8
    m_step = V * T * N * M * (2 * D * D + 2 * D)
    fit = K * ITERS * (e_step + m_step)
    return fit, score


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--windows", type=int, default=10_000, help="windows scored against all 12 models")
    ap.add_argument("--hmmlearn-windows", type=int, default=200)
    ap.add_argument("--skip-hmmlearn", action="store_true")
    ap.add_argument("--out", default="results/bench_hmm.json")
    args = ap.parse_args(argv)
    W = args.windows
    rng = np.random.default_rng(0)
    curve = 5 * np.sin(np.linspace(0, np.pi, T)[None, None, :, None] + rng.uniform(0, 6, (K, 1, 1, D)))
    train = (curve + rng.normal(size=(K, V, T, D))).astype(np.float32)
    windows = (curve[rng.integers(0, K, W), 0] + rng.normal(size=(W, T, D))).astype(np.float32)
    p0 = hmm.init_paper(train, M)
    start = [np.asarray(z, np.float64) for z in hmm.to_probs(p0)]
    res = {"workload": dict(K=K, N=N, M=M, D=D, T=T, V=V, iters=ITERS, windows=W),
           "machine": dict(platform=platform.platform(), jax=jax.__version__, devices=str(jax.devices()))}
    rows = []

    # ---------------------------------------------------------------- danceestim
    trj = jnp.asarray(train)
    fit_c, fit_compile = _compile(jax.jit(functools.partial(hmm.baum_welch, n_iter=ITERS)), p0, trj)
    fit_run = median_seconds(lambda: fit_c(p0, trj), args.repeats)
    fitted, _ = fit_c(p0, trj)
    # host-level, as the estimator calls it: FIT_SPLIT cuts the 12 models into two chunks, one a device
    t0 = time.perf_counter()
    jax.block_until_ready(hmm.baum_welch(p0, trj, n_iter=ITERS, devices="local"))
    host_first = time.perf_counter() - t0
    host_run = median_seconds(lambda: hmm.baum_welch(p0, trj, n_iter=ITERS, devices="local"), args.repeats)
    wj = jnp.asarray(windows)[:, None]  # [W, 1, T, D] against the 12 models
    sc_c, sc_compile = _compile(jax.jit(hmm.final_state_log_posterior), fitted, wj)
    sc_run = median_seconds(lambda: sc_c(fitted, wj), args.repeats)
    t0 = time.perf_counter()
    jax.block_until_ready(tails_for_windows(fitted, windows))  # host-level: compiles on its first call
    tails_first = time.perf_counter() - t0
    tails_run = median_seconds(lambda: tails_for_windows(fitted, windows), args.repeats)
    res["danceestim"] = dict(fit_compile_s=fit_compile, fit_run_s=fit_run, score_compile_s=sc_compile,
                             score_run_s=sc_run, tails_for_windows_first_call_s=tails_first,
                             tails_for_windows_run_s=tails_run,
                             fit_host_level_first_call_s=host_first, fit_host_level_run_s=host_run,
                             devices=len(jax.devices()))
    rows.append(("danceestim", fit_compile, fit_run, sc_compile, sc_run))
    rows.append((f"  baum_welch, {len(jax.devices())} devices", max(host_first - host_run, 0.0), host_run, 0.0, 0.0))
    rows.append(("  tails_for_windows", 0.0, 0.0, max(tails_first - tails_run, 0.0), tails_run))

    # ---------------------------------------------------------------- dynamax
    try:
        from dynamax.hidden_markov_model import GaussianMixtureHMM

        model = GaussianMixtureHMM(N, M, D)
        plist = []
        props = None
        for k in range(K):
            p, props = model.initialize(
                initial_probs=jnp.asarray(start[0][k], jnp.float32),
                transition_matrix=jnp.asarray(start[1][k], jnp.float32),
                emission_weights=jnp.asarray(start[2][k], jnp.float32),
                emission_means=jnp.asarray(start[3][k], jnp.float32),
                emission_covariances=jnp.asarray(start[4][k], jnp.float32),
            )
            plist.append(p)
        pstack = jax.tree.map(lambda *x: jnp.stack(x), *plist)
        dfit = jax.jit(jax.vmap(lambda p, e: model.fit_em(p, props, e, num_iters=ITERS, verbose=False)))
        dfit_c, d_compile = _compile(dfit, pstack, trj)
        d_run = median_seconds(lambda: dfit_c(pstack, trj), args.repeats)
        dparams, _ = dfit_c(pstack, trj)
        dscore = jax.jit(jax.vmap(lambda e: jax.vmap(lambda p: model.marginal_log_prob(p, e))(dparams)))
        wj2 = jnp.asarray(windows)
        ds_c, ds_compile = _compile(dscore, wj2)
        ds_run = median_seconds(lambda: ds_c(wj2), args.repeats)
        res["dynamax"] = dict(fit_compile_s=d_compile, fit_run_s=d_run, score_compile_s=ds_compile, score_run_s=ds_run)
        rows.append(("dynamax (jit(vmap))", d_compile, d_run, ds_compile, ds_run))
    except Exception as exc:  # a peer failing must not hide our numbers
        res["dynamax"] = {"error": repr(exc)}

    # ---------------------------------------------------------------- hmmlearn
    if not args.skip_hmmlearn:
        from hmmlearn.hmm import GMMHMM

        warnings.filterwarnings("ignore")
        models = []
        t0 = time.perf_counter()
        for k in range(K):
            g = GMMHMM(N, M, covariance_type="full", init_params="", params="stmcw", n_iter=ITERS, tol=-np.inf)
            g.startprob_, g.transmat_, g.weights_, g.means_, g.covars_ = (z[k] for z in start)
            g.fit(train[k].reshape(-1, D).astype(np.float64), lengths=[T] * V)
            models.append(g)
        h_fit = time.perf_counter() - t0
        # hmmlearn's own fit leaves singular covariances (about 5 frames a component) and an
        # all-zero final transition row, and then refuses to score; so its scoring is timed
        # on our fitted parameters, which are valid for it.
        ours = [np.asarray(z, np.float64) for z in hmm.to_probs(fitted)]
        for k, g in enumerate(models):
            g.startprob_, g.transmat_, g.weights_, g.means_, g.covars_ = (z[k] for z in ours)
        nw = args.hmmlearn_windows
        t0 = time.perf_counter()
        for w in windows[:nw].astype(np.float64):
            for g in models:
                g.score(w)
        h_score = (time.perf_counter() - t0) * W / nw
        res["hmmlearn"] = dict(fit_run_s=h_fit, score_run_s=h_score, score_note=f"timed on {nw} windows, scaled to {W}")
        rows.append(("hmmlearn", 0.0, h_fit, 0.0, h_score))

    fit_f, score_f = flops(W)
    peak = matmul_peak(args.repeats)
    res["roofline"] = dict(fit_gflop=fit_f / 1e9, score_gflop=score_f / 1e9, matmul_peak_gflops=peak,
                           fit_gflops=fit_f / fit_run / 1e9, score_gflops=score_f / sc_run / 1e9)
    for name in ("dynamax", "hmmlearn"):
        if name in res and "fit_run_s" in res[name]:
            res[f"ratio_vs_{name}"] = dict(fit=res[name]["fit_run_s"] / fit_run,
                                           score=res[name]["score_run_s"] / sc_run)

    print(f"{'engine':22s} {'fit compile s':>13s} {'fit run s':>10s} {'score compile s':>15s} {'score run s':>11s}")
    for r in rows:
        print(f"{r[0]:22s} {r[1]:13.3f} {r[2]:10.4f} {r[3]:15.3f} {r[4]:11.4f}")
    for name in ("dynamax", "hmmlearn"):
        if f"ratio_vs_{name}" in res:
            rr = res[f"ratio_vs_{name}"]
            print(f"speed-up vs {name}: fit {rr['fit']:.1f}x, score {rr['score']:.1f}x")
    rf = res["roofline"]
    print(f"roofline: fit {rf['fit_gflop']:.3f} GFLOP at {rf['fit_gflops']:.1f} GFLOP/s, "
          f"score {rf['score_gflop']:.2f} GFLOP "
          f"at {rf['score_gflops']:.1f} GFLOP/s; float32 matmul peak {peak:.0f} GFLOP/s")
    write_json(args.out, res)


if __name__ == "__main__":
    main()
