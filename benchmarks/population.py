"""Population scale: S subjects x 12 transition models trained and scored in one program each,
and thousands of dances planned and simulated.

* fit: ``hmm.baum_welch`` on ``[S, 12]`` models (N = T = 8, M = 2, D = 6, V = 15, 20 EM
  iterations: the estimator's defaults) for S in ``--subjects``, host-level on every host
  device (``devices="local"``, as the estimator calls it) and on one; dynamax
  ``jax.jit(jax.vmap(fit_em))`` on the same S = 16 models in the same process;
* score: ``calculator.tails_for_windows`` for B windows, each against its own subject's 12
  models (S in ``--subjects``), and 10,000 windows x 12 models with dynamax's
  ``marginal_log_prob`` as the peer;
* plan + simulate: ``sim.plan_worlds`` for ``--dances`` worlds (cold: first call; warm:
  second), then ``sim.rollout.run_worlds`` for ``--physics-s`` seconds of every dance (compile timed
  separately), in physics steps per second.

Public functions are timed as a user would call them, medians over ``--repeats`` runs with
``block_until_ready``: the fit as a host-level call (its compile: the first call minus the warm
median), the peers as ``jax.jit(f).lower(...).compile()`` then calls.

``--profile`` adds the share of one 48-model fit program's XLA time per EM phase (the named
scopes of ``hmm.learning``; ``jax.profiler``).

Run: ``python benchmarks/population.py [--subjects 1 16 64 256] [--dances 1000 10000] [--profile]``;
writes ``results/bench_population.json``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from functools import partial

import danceestim  # noqa: E402  (set up before JAX computes anything)

# As a script calls it (one host device per core, the scheduler flag), with the persistent
# compilation cache off: the compile times measured are real compiles.
danceestim.setup(compile_cache=False)

import _common  # noqa: E402  (from this folder)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from danceestim import PAPER_SEQUENCES, hmm, sim  # noqa: E402
from danceestim.calculator import tails_for_windows  # noqa: E402
from danceestim.sim import rollout  # noqa: E402

K, N, M, D, T, V, ITERS = 12, 8, 2, 6, 8, 15, 20


def _data(rng, s):
    curve = 5 * np.sin(np.linspace(0, np.pi, T)[None, None, None, :, None] + rng.uniform(0, 6, (s, K, 1, 1, D)))
    return (curve + rng.normal(size=(s, K, V, T, D))).astype(np.float32), curve


def _compile(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def fit_rows(args, rng):
    """``hmm.baum_welch`` called as a user calls it (host-level: chunks of ``FIT_CHUNK`` models
    spread over the devices); compile = first call - warm median. Each S on every device and,
    for the ratio against dynamax's one-device program, on the first device only."""
    rows = {}
    placements = {"all_devices": "local", "one_device": [jax.devices()[0]]}
    for s in args.subjects:
        train, _ = _data(rng, s)
        p0 = hmm.init_paper(train, M)
        obs = jnp.asarray(train)
        row = {}
        for name, devices in placements.items():
            if name == "one_device" and len(jax.devices()) == 1:
                continue
            fit = partial(hmm.baum_welch, n_iter=ITERS, devices=devices)
            t0 = time.perf_counter()
            jax.block_until_ready(fit(p0, obs))
            first = time.perf_counter() - t0
            run = _common.median_seconds(lambda: fit(p0, obs), args.repeats)  # noqa: B023  (median_seconds runs it now)
            row[name] = dict(compile_s=max(0.0, first - run), run_s=run, per_subject_ms=1e3 * run / s)
            print(f"fit    S={s:4d} {name:11s}: compile {first - run:6.2f} s  run {run:8.4f} s  "
                  f"({1e3 * run / s:6.1f} ms a subject)")
        rows[s] = dict(row["all_devices"], devices=len(jax.devices()), **row)
    return rows


def dynamax_fit(args, rng, s=16):
    from dynamax.hidden_markov_model import GaussianMixtureHMM

    train, _ = _data(rng, s)
    p0 = hmm.init_paper(train, M)
    start = [np.asarray(z, np.float32).reshape((s * K,) + z.shape[2:]) for z in hmm.to_probs(p0)]
    model = GaussianMixtureHMM(N, M, D)
    params, props = [], None
    for k in range(s * K):
        p, props = model.initialize(initial_probs=jnp.asarray(start[0][k]), transition_matrix=jnp.asarray(start[1][k]),
                                    emission_weights=jnp.asarray(start[2][k]), emission_means=jnp.asarray(start[3][k]),
                                    emission_covariances=jnp.asarray(start[4][k]))
        params.append(p)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *params)
    obs = jnp.asarray(train.reshape((s * K, V, T, D)))
    dfit = jax.vmap(lambda p, e: model.fit_em(p, props, e, num_iters=ITERS, verbose=False))
    c, comp = _compile(dfit, stacked, obs)
    run = _common.median_seconds(lambda: c(stacked, obs), args.repeats)
    fitted, _ = c(stacked, obs)
    print(f"dynamax S={s:3d}: compile {comp:6.2f} s  run {run:8.4f} s")
    return dict(compile_s=comp, run_s=run), model, fitted


def score_rows(args, rng, model=None, dparams=None):
    rows = {}
    b = args.windows
    for s in args.subjects:
        train, curve = _data(rng, s)
        params, _ = hmm.baum_welch(hmm.init_paper(train, M), train, n_iter=5)
        subj = rng.integers(0, s, b)
        windows = (curve[subj, rng.integers(0, K, b), 0] + rng.normal(size=(b, T, D))).astype(np.float32)
        tails_for_windows(params, windows, subj)  # compile (one program per bucket)
        run = _common.median_seconds(
            lambda: tails_for_windows(params, windows, subj), args.repeats)  # noqa: B023  (median_seconds runs it now)
        rows[s] = dict(run_s=run, windows=b)
        print(f"score  S={s:4d}: {b} windows, each vs its own subject's 12 models: {run:8.4f} s")
    out = dict(own_subject=rows)
    if model is not None:
        p12 = jax.tree.map(lambda x: x[:K], dparams)
        windows = jnp.asarray(rng.normal(size=(b, T, D)).astype(np.float32))
        ds = jax.vmap(lambda e: jax.vmap(lambda p: model.marginal_log_prob(p, e))(p12))
        c, _ = _compile(ds, windows)
        d_run = _common.median_seconds(lambda: c(windows), args.repeats)
        train, _ = _data(rng, 1)
        ours, _ = hmm.baum_welch(hmm.init_paper(train[0], M), train[0], n_iter=5)
        one = [jax.devices()[0]]
        tails_for_windows(ours, windows)
        tails_for_windows(ours, windows, devices=one)
        o_run = _common.median_seconds(lambda: tails_for_windows(ours, windows), args.repeats)
        o_one = _common.median_seconds(lambda: tails_for_windows(ours, windows, devices=one), args.repeats)
        out["twelve_models"] = dict(windows=b, danceestim_s=o_run, danceestim_one_device_s=o_one, dynamax_s=d_run,
                                    ratio=d_run / o_run, ratio_one_device=d_run / o_one)
        print(f"score  {b} windows x 12 models: danceestim {o_run:.4f} s ({o_one:.4f} s on one device), "
              f"dynamax {d_run:.4f} s ({d_run / o_run:.1f}x; {d_run / o_one:.1f}x on one device)")
    return out


PHASES = ("emissions", "forward", "backward", "estep", "moments", "two_pass", "floor")


def profile_fit(models=48):
    """Share of one fit program's XLA thunk time (``models`` models, one device, 20 EM
    iterations) per phase: the named scopes of ``hmm.learning`` (``estep`` is the E-step less
    its emissions, forward and backward scans: the posteriors and expected counts; ``floor``
    includes the Cholesky factors). Tracing adds a cost per thunk, most where the thunks are
    many and small (the floor's Jacobi loop): read the shares, not the times."""
    from danceestim.hmm import learning

    rng = np.random.default_rng(0)
    train, _ = _data(rng, 1)
    train = np.concatenate([train[0]] * (-(-models // K)))[:models]
    p0 = hmm.init_paper(train, M)
    p, frames = learning.training_batch(p0, jnp.asarray(train), None, (models,))
    compiled = jax.jit(lambda p, frames: learning.em_steps(p, *frames, ITERS, None, 1e-2)).lower(p, frames).compile()
    jax.block_until_ready(compiled(p, frames))

    def phase(op_name):
        found = [x for x in PHASES if x in op_name]
        return found[0] if found else "rest (loop carries, convergence)"

    return _common.thunk_shares(compiled, lambda: compiled(p, frames), phase)


def sim_rows(args):
    rows = {}
    seqs = [PAPER_SEQUENCES["sequence1"]]
    for n in args.dances:
        subjects = ["A", "B", "C"]
        trials = max(1, n // len(subjects))
        t0 = time.perf_counter()
        plan = sim.plan_worlds(subjects, seqs, trials, key=jax.random.key(1))
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        plan = sim.plan_worlds(subjects, seqs, trials, key=jax.random.key(2))
        warm = time.perf_counter() - t0
        batch, keys = plan.trials, plan.noise_keys
        w = jax.tree.leaves(batch)[0].shape[0]
        n_blocks = int(round(args.physics_s * 100))  # 100 Hz records, 10 physics steps each
        t0 = time.perf_counter()
        jax.block_until_ready(rollout.run_worlds(batch, keys, n_blocks, 10))
        first = time.perf_counter() - t0
        run = _common.median_seconds(
            lambda: rollout.run_worlds(batch, keys, n_blocks, 10),  # noqa: B023  (median_seconds runs it now)
            max(1, args.repeats // 2))
        steps = w * n_blocks * 10
        rows[n] = dict(worlds=w, plan_cold_s=cold, plan_warm_s=warm, compile_s=max(0.0, first - run), physics_s=run,
                       steps_per_s=steps / run)
        print(f"sim    {w:6d} dances: plan cold {cold:6.2f} s warm {warm:6.2f} s, "
              f"compile {max(0.0, first - run):5.1f} s, "
              f"{args.physics_s:g} s of physics {run:6.2f} s = {steps / run / 1e6:.2f} M steps/s")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subjects", type=int, nargs="+", default=[1, 16, 64, 256])
    ap.add_argument("--windows", type=int, default=10_000)
    ap.add_argument("--dances", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--physics-s", type=float, default=1.0, help="seconds of each dance simulated for the physics rate")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-dynamax", action="store_true")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--profile", action="store_true", help="trace one 48-model fit program: time share per EM phase")
    ap.add_argument("--out", default="results/bench_population.json")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    res = {"workload": dict(K=K, N=N, M=M, D=D, T=T, V=V, iters=ITERS, windows=args.windows),
           "machine": dict(platform=platform.platform(), jax=jax.__version__, devices=str(jax.devices()),
                           cpus=os.cpu_count())}
    res["fit"] = fit_rows(args, rng)
    model = dparams = None
    if not args.skip_dynamax:
        res["dynamax_fit_s16"], model, dparams = dynamax_fit(args, rng)
        if 16 in res["fit"]:
            ratio = res["dynamax_fit_s16"]["run_s"] / res["fit"][16]["run_s"]
            res["fit_ratio_vs_dynamax_s16"] = ratio
            msg = f"fit S=16: {ratio:.2f}x dynamax ({len(jax.devices())} devices)"
            if "one_device" in res["fit"][16]:
                one = res["dynamax_fit_s16"]["run_s"] / res["fit"][16]["one_device"]["run_s"]
                res["fit_ratio_vs_dynamax_s16_one_device"] = one
                msg += f", {one:.2f}x on one device"
            print(msg)
    if args.profile:
        res["fit_profile_48_models"] = profile_fit()
        print("fit, one 48-model program, one device: share of XLA time per phase")
        for k, v in res["fit_profile_48_models"].items():
            print(f"  {k:34s} {100 * v:5.1f} %")
    res["score"] = score_rows(args, rng, model, dparams)
    if not args.skip_sim:
        res["sim"] = sim_rows(args)
    _common.write_json(args.out, res)


if __name__ == "__main__":
    main()
