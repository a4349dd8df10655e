"""Rollout throughput of the dance model: MJX vs mujoco.rollout (2 threads) vs a native loop.

Physics steps per second (compile timed separately; MJX and mujoco.rollout timed in
interleaved rounds, medians over them; the ratio is the median of the per-round ratios) at
several batch sizes, in one process. MJX runs the full closed loop (leader, coupling, Motion Generator,
F/T recording decimated 10x). ``mujoco.rollout`` gets the same model with open-loop controls
and ``xfrc_applied`` (the closed loop cannot be expressed as an open-loop control sequence),
on 2 threads; the native loop is ``mj_step`` plus the same controller in Python, 1 thread.

Planning (``sim.plan_worlds``: every world's trial parameters) is timed for 1,000 and 10,000
worlds: the first call of each size in the process (cold; the backend-compile seconds in it
counted by JAX's monitoring events and reported apart) and the median of later calls (warm).

``--profile`` adds the share of the closed loop's XLA time per MJX stage (``jax.profiler``
trace of one ``jit(vmap)`` call on one device; the stages are named scopes in
``sim.physics``), the profile behind the step's design.

Run: ``python benchmarks/sim.py [--batches 1 256 1024 4096] [--steps 1000] [--plan-worlds 1000
10000] [--profile]``; writes ``results/bench_sim.json``.
"""

from __future__ import annotations

import argparse
import os
import re
import time

# Two host devices (one per core) so the MJX rollout can shard_map over them; must be set
# before JAX starts.
import danceestim  # noqa: E402  (set up before JAX computes anything)

# As a script calls it (one host device per core, the scheduler flag), with the persistent
# compilation cache off: the compile times measured are real compiles.
danceestim.setup(compile_cache=False)

import _common  # noqa: E402  (from this folder)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import rollout as mj_rollout  # noqa: E402

from danceestim import PAPER_SEQUENCES, sim  # noqa: E402
from danceestim.estimator import StepEstimator  # noqa: E402
from danceestim.sim.closed_loop import ClosedLoop, closed_batch_runner  # noqa: E402
from danceestim.sim.model import geometry, mj_model, mjx_model  # noqa: E402
from danceestim.sim.physics import batch_runner, rollout_native, run_worlds  # noqa: E402
from danceestim.sim.plan import boundary_samples  # noqa: E402


def _one_world():
    plan = sim.plan_worlds(["A"], [PAPER_SEQUENCES["sequence1"]], 1, key=jax.random.key(0))
    return jax.tree.map(lambda x: x[0], plan.trials), plan.noise_keys[0]


def bench_plan(n_worlds, repeats):
    """``sim.plan_worlds`` for ``n_worlds`` worlds (sampled subjects x both paper sequences x 50
    trials): (cold s, compile s within it, warm s)."""
    n_trials = 50
    seqs = list(PAPER_SEQUENCES.values())
    subjects = sim.sample_subjects(jax.random.key(1), max(1, n_worlds // (n_trials * len(seqs))))
    compile_s = []

    def listen(event, seconds, **_):
        if "backend_compile" in event:
            compile_s.append(seconds)

    jax.monitoring.register_event_duration_secs_listener(listen)
    t0 = time.perf_counter()
    jax.block_until_ready(sim.plan_worlds(subjects, seqs, n_trials, key=jax.random.key(2)))
    cold = time.perf_counter() - t0
    compiled = sum(compile_s)
    jax.monitoring.unregister_event_duration_listener(listen)
    warm = _common.median_seconds(lambda: sim.plan_worlds(subjects, seqs, n_trials, key=jax.random.key(3)), repeats)
    return cold, compiled, warm


STAGES = ("leader", "controller", "fwd_position", "fwd_velocity", "fwd_actuation", "fwd_acceleration", "sensor_acc",
          "euler")


def profile_stages(batch, steps, decimate=10):
    """Share of the closed loop's XLA thunk time per stage (one traced call, one device): the
    named scopes of ``sim.physics`` (leader, controller, the MJX stages); the rest is the loop
    itself and the recording. Tracing adds a cost per thunk: read the shares, not the times."""
    tp0, key0 = _one_world()
    tp = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), tp0)
    ks = jax.random.split(key0, batch)
    m = mjx_model()
    compiled = batch_runner().lower(m, tp, ks, n_blocks=steps // decimate, decimate=decimate,
                                    geom=geometry()).compile()
    jax.block_until_ready(compiled(m, tp, ks))

    def stage(op_name):
        found = re.search(r"\b(" + "|".join(STAGES) + r")\b", op_name)
        return found.group(1) if found else "loop, recording"

    return _common.thunk_shares(compiled, lambda: compiled(m, tp, ks), stage)


def _interleaved(fns: dict, repeats: int) -> tuple[dict, dict]:
    """Time every function once per round, ``repeats`` rounds (load from other work hits them
    alike): ``(times per round, medians)`` by name."""
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            times[k].append(_common.median_seconds(fn, 1))
    return times, {k: float(np.median(v)) for k, v in times.items()}


def bench_batch(batch, steps, repeats, decimate=10, nthread=2):
    """MJX (one device; all host devices as ``sim.simulate`` runs it) and ``mujoco.rollout``
    (``nthread`` threads) at one batch size: compiled and warmed first, then timed in
    interleaved rounds (one call of each per round), so that load from other work on a shared
    machine hits all three alike. Returns compile times, median run times and the median over
    rounds of the rollout/MJX time ratio."""
    tp0, key0 = _one_world()
    tp = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), tp0)
    ks = jax.random.split(key0, batch)
    m = mjx_model()
    n_blocks = steps // decimate
    t0 = time.perf_counter()  # single device, one jit(vmap) (compile timed by lower().compile())
    compiled = batch_runner().lower(m, tp, ks, n_blocks=n_blocks, decimate=decimate, geom=geometry()).compile()
    compile_1 = time.perf_counter() - t0
    t0 = time.perf_counter()  # all host devices (shard_map + lax.map groups): first call minus a later one
    jax.block_until_ready(run_worlds(tp, ks, n_blocks, decimate))
    first = time.perf_counter() - t0

    mm = mj_model()
    datas = [mujoco.MjData(mm) for _ in range(nthread)]
    spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
    control = np.random.default_rng(0).normal(scale=0.1, size=(batch, steps, mujoco.mj_stateSize(mm, spec)))
    state0 = np.zeros((batch, mujoco.mj_stateSize(mm, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    with mj_rollout.Rollout(nthread=nthread) as r:
        fns = {"mjx_1dev": lambda: compiled(m, tp, ks), "mjx": lambda: run_worlds(tp, ks, n_blocks, decimate),
               "rollout": lambda: r.rollout(mm, datas, state0, control, control_spec=spec)}
        fns["rollout"]()  # warm-up
        times, med = _interleaved(fns, repeats)
    ratio = float(np.median(np.array(times["rollout"]) / np.array(times["mjx"])))
    return dict(mjx_1dev_compile_s=compile_1, mjx_1dev_run_s=med["mjx_1dev"],
                mjx_compile_s=max(first - med["mjx"], 0.0),
                mjx_run_s=med["mjx"], rollout2_run_s=med["rollout"], ratio_mjx_vs_rollout2=ratio)


def bench_closed_loop(batch, steps, repeats, decimate=10, train_trials=3):
    """The closed loop against open loop on the same worlds (one device): physics steps/s
    with the online estimator inside the scan (halt mode, a StepEstimator fitted on a small
    simulated set of subjects A and C) and without; the ratio is the median of the per-round
    ratios (interleaved rounds). Steps should span boundaries (a paper step is ~2 s)."""
    train = sim.simulate(["A", "C"], list(PAPER_SEQUENCES.values()), train_trials, key=jax.random.key(9))
    est = StepEstimator().fit(train)
    plan = sim.plan_worlds(["A", "C"], list(PAPER_SEQUENCES.values()), max(1, batch // 4), key=jax.random.key(4))
    idx = np.resize(np.arange(plan.subject.shape[0]), batch)
    tp = jax.tree.map(lambda x: x[idx], plan.trials)
    ks = plan.noise_keys[idx]
    rate = 1.0 / (float(mj_model().opt.timestep) * decimate)
    core = est.online_core(rate)
    loop = ClosedLoop(jnp.asarray(boundary_samples(plan, rate)[idx]), jnp.asarray(plan.subject[idx]))
    m, n_blocks = mjx_model(), steps // decimate
    t0 = time.perf_counter()
    closed = closed_batch_runner().lower(m, core, tp, ks, loop, n_blocks=n_blocks, decimate=decimate,
                                         geom=geometry(), on_error="halt").compile()
    compile_closed = time.perf_counter() - t0
    opened = batch_runner().lower(m, tp, ks, n_blocks=n_blocks, decimate=decimate, geom=geometry()).compile()
    fns = {"open": lambda: opened(m, tp, ks), "closed": lambda: closed(m, core, tp, ks, loop)}
    for fn in fns.values():
        jax.block_until_ready(fn())
    times, med = _interleaved(fns, repeats)
    ratio = float(np.median(np.array(times["open"]) / np.array(times["closed"])))
    sps = lambda sec: batch * steps / sec  # noqa: E731
    return dict(batch=batch, steps=steps, closed_compile_s=compile_closed, open_steps_per_s=sps(med["open"]),
                closed_steps_per_s=sps(med["closed"]), ratio_closed_vs_open=ratio)


def bench_native(steps, repeats):
    tp, key = _one_world()
    return _common.median_seconds(lambda: rollout_native(tp, key, n_blocks=steps // 10, decimate=10), repeats)


def bench_native_physics(steps, repeats):
    """A bare ``mj_step`` loop (open loop, no controller): the native physics cost alone."""
    m = mj_model()
    d = mujoco.MjData(m)

    def loop():
        for _ in range(steps):
            d.ctrl[:] = 0.01
            mujoco.mj_step(m, d)

    return _common.median_seconds(loop, repeats)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 256, 1024, 4096])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--plan-worlds", type=int, nargs="*", default=[1000, 10000])
    ap.add_argument("--profile", action="store_true", help="trace the closed loop: time share per MJX stage")
    ap.add_argument("--profile-batch", type=int, default=256)
    ap.add_argument("--closed-batch", type=int, default=256, help="closed loop vs open loop: worlds (0: skip)")
    ap.add_argument("--closed-steps", type=int, default=6000, help="closed loop vs open loop: physics steps")
    ap.add_argument("--out", default="results/bench_sim.json")
    args = ap.parse_args(argv)
    closed_row = None
    if args.closed_batch:
        closed_row = bench_closed_loop(args.closed_batch, args.closed_steps, args.repeats)
        print(f"closed loop (estimator in the scan, {closed_row['batch']} worlds, {closed_row['steps']} steps, "
              "one device): "
              f"{closed_row['closed_steps_per_s']:.3g} steps/s vs open loop {closed_row['open_steps_per_s']:.3g}: "
              f"ratio {closed_row['ratio_closed_vs_open']:.2f}x (goal >= 0.75x)", flush=True)
    plan_rows = []
    for n in args.plan_worlds:
        cold, compiled, warm = bench_plan(n, args.repeats)
        plan_rows.append(dict(worlds=n, cold_s=cold, cold_compile_s=compiled, cold_run_s=cold - compiled, warm_s=warm))
    print(f"{'plan worlds':>11s} {'cold s':>8s} {'(compile s)':>11s} {'warm s':>8s} {'warm ms/world':>13s}")
    for r in plan_rows:
        print(f"{r['worlds']:11d} {r['cold_s']:8.3f} {r['cold_compile_s']:11.3f} {r['warm_s']:8.3f} "
              f"{1e3 * r['warm_s'] / r['worlds']:13.4f}")
    profile = None
    if args.profile:
        profile = profile_stages(args.profile_batch, args.steps)
        print(f"closed loop, {args.profile_batch} worlds, one device: share of XLA time per stage")
        for k, v in profile.items():
            print(f"  {k:18s} {100 * v:5.1f} %")
    rows = []
    native = bench_native(args.steps, args.repeats)
    native_sps = args.steps / native
    native_phys_sps = args.steps / bench_native_physics(args.steps, args.repeats)
    for b in args.batches:
        t = bench_batch(b, args.steps, args.repeats)
        sps = lambda sec, b=b: b * args.steps / sec  # noqa: E731
        rows.append(dict(batch=b, **t, mjx_steps_per_s=sps(t["mjx_run_s"]),
                         mjx_1dev_steps_per_s=sps(t["mjx_1dev_run_s"]),
                         devices=jax.local_device_count(), rollout2_steps_per_s=sps(t["rollout2_run_s"]),
                         native_steps_per_s=native_sps, native_physics_steps_per_s=native_phys_sps))
        print(rows[-1], flush=True)
    print(f"{'batch':>6s} {'MJX compile s':>13s} {'MJX steps/s':>12s} {'MJX 1-dev steps/s':>17s} "
          f"{'rollout(2) steps/s':>18s} {'native steps/s':>14s} {'mj_step loop':>12s} {'MJX/rollout':>11s}")
    for r in rows:
        print(f"{r['batch']:6d} {r['mjx_compile_s']:13.2f} {r['mjx_steps_per_s']:12.3g} "
              f"{r['mjx_1dev_steps_per_s']:17.3g} {r['rollout2_steps_per_s']:18.3g} {r['native_steps_per_s']:14.3g} "
              f"{r['native_physics_steps_per_s']:12.3g} {r['ratio_mjx_vs_rollout2']:11.2f}")
    _common.write_json(args.out, dict(steps=args.steps, rows=rows, plan=plan_rows, profile=profile,
                                      closed_loop=closed_row,
                                      cpu_count=os.cpu_count(), jax=jax.__version__,
                                      mujoco=mujoco.__version__))


if __name__ == "__main__":
    main()
