"""Online CAST latency: ``OnlineEstimator.push`` and ``.decide`` as the robot calls them.

One sample pushed a control period (1 kHz stream by default), one decision at a step boundary.
The estimator is the default configuration (T = 8, M = 2, T_effective = 0.3 s) fitted on a
small synthetic training set; the latency does not depend on what the models learned. Reports
p50/p99/max over ``--calls`` calls of each (after a warm-up), for the HMM and the NN baseline,
plus the one-off construction cost (ahead-of-time compile). Goals on this CPU: decide p99 <
100 us, push p99 < 20 us.

JAX's CPU client hands every call to a worker thread by default (asynchronous dispatch); for
a control loop that waits for each result, the hand-off and wake-up are most of a decision
(measured here: NN decide p50 91 us async vs 33 us sync). The benchmark therefore runs with
``jax_cpu_enable_async_dispatch = False`` (set before JAX starts, as a robot's controller
process would); ``--async-dispatch`` measures JAX's default instead.

``python benchmarks/online.py [--rate 1000] [--calls 10000] [--async-dispatch]``; writes
``results/bench_online.json``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _common  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

ASYNC = "--async-dispatch" in sys.argv
jax.config.update("jax_cpu_enable_async_dispatch", ASYNC)  # before the CPU client exists

from danceestim import PAPER_SEQUENCES, WALTZ, transition_index  # noqa: E402
from danceestim.baselines import NeuralNetwork  # noqa: E402
from danceestim.data import Dataset  # noqa: E402
from danceestim.estimator import StepEstimator  # noqa: E402


def _training_data(rate_hz: float, n_trials: int = 6) -> Dataset:
    """Dances of the paper's sequences with a transition-specific ramp before each boundary."""
    rng = np.random.default_rng(0)
    step = int(1.5 * rate_hz)
    amps = rng.normal(scale=15.0, size=(len(WALTZ), 6))
    seqs = [s for s in PAPER_SEQUENCES.values() for _ in range(n_trials)]
    k_max = max(len(s) for s in seqs)
    forces = rng.normal(size=(len(seqs), (k_max + 1) * step, 6)).astype(np.float32)
    steps = -np.ones((len(seqs), k_max), np.int32)
    bounds = -np.ones((len(seqs), k_max + 1), np.int32)
    ramp = np.clip((np.arange(step) - 0.4 * step) / (0.6 * step), 0, 1)[:, None]
    for r, seq in enumerate(seqs):
        steps[r, : len(seq)] = [int(s) for s in seq]
        bounds[r, : len(seq) + 1] = np.arange(len(seq) + 1) * step
        for k in range(len(seq) - 1):
            forces[r, k * step:(k + 1) * step] += ramp * amps[transition_index(seq[k], seq[k + 1])]
    return Dataset(forces=forces, n_samples=np.array([len(s) * step for s in seqs], np.int32), steps=steps,
                   boundaries=bounds, subject=np.zeros(len(seqs), np.int32), trial=np.arange(len(seqs), dtype=np.int32),
                   rate_hz=rate_hz, subject_names=("S0",), seed=0)


def _percentiles(ts) -> dict:
    us = 1e6 * np.asarray(ts)
    return dict(p50_us=float(np.percentile(us, 50)), p99_us=float(np.percentile(us, 99)), max_us=float(us.max()))


def bench(method, data: Dataset, calls: int) -> dict:
    t0 = time.perf_counter()
    on = method.online(data.rate_hz)
    build = time.perf_counter() - t0
    samples = data.forces[0]
    on.push(samples[: on.spec.length])
    for i in range(200):  # warm-up
        on.push(samples[i])
        on.decide(int(data.steps[0, 0]))
    push, decide = [], []
    for i in range(calls):
        x = samples[i % len(samples)]
        t0 = time.perf_counter()
        on.push(x)
        push.append(time.perf_counter() - t0)
    prev = int(data.steps[0, 0])
    for _ in range(calls):
        t0 = time.perf_counter()
        on.decide(prev)
        decide.append(time.perf_counter() - t0)
    return dict(build_s=build, window_samples=on.spec.window, push=_percentiles(push), decide=_percentiles(decide))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1000.0, help="stream rate, Hz (MS DanceR's loop: 1 kHz)")
    ap.add_argument("--calls", type=int, default=10_000)
    ap.add_argument("--async-dispatch", action="store_true",
                    help="JAX's default CPU dispatch (a worker thread per call)")
    ap.add_argument("--out", default="results/bench_online.json")
    args = ap.parse_args(argv)
    data = _training_data(args.rate)
    rows = {}
    for name, method in [("hmm", StepEstimator().fit(data)), ("nn", NeuralNetwork(epochs=300).fit(data))]:
        rows[name] = r = bench(method, data, args.calls)
        print(f"{name:3s}: build {r['build_s']:.2f} s (window {r['window_samples']} samples at {args.rate:g} Hz)  "
              f"push p50 {r['push']['p50_us']:.1f} p99 {r['push']['p99_us']:.1f} max {r['push']['max_us']:.0f} us  "
              f"decide p50 {r['decide']['p50_us']:.1f} p99 {r['decide']['p99_us']:.1f} "
              f"max {r['decide']['max_us']:.0f} us")
    _common.write_json(args.out, dict(rate_hz=args.rate, calls=args.calls, async_dispatch=ASYNC, rows=rows,
                                      goals=dict(decide_p99_us=100, push_p99_us=20),
                                      machine=dict(platform=platform.platform(), jax=jax.__version__,
                                                   cpus=os.cpu_count())))


if __name__ == "__main__":
    main()
