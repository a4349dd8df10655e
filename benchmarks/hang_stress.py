"""Can danceestim's own programs hang in a process that never called ``danceestim.setup()``?

With jax 0.10 on a 2-core host, XLA:CPU's concurrency-optimised scheduler (on by default) hung
dynamax's vmapped EM with every thread idle; ``setup()`` (and ``runtime.configure_xla``) turn
it off. This script runs the engine's programs in child processes that set *no* XLA flag of
the project's, for ``--minutes`` each:

* ``plain``: no XLA flags at all (one host device), as ``import danceestim`` in a fresh
  interpreter;
* ``two-devices``: two host devices (``--xla_force_host_platform_device_count=2``) and the
  scheduler left at its default, as a user who set the devices by hand.

Each child loops over random shapes (models S x 12, N = T in 4..10, M in 1..3, V in 5..15,
D = 6) and tasks: the pure ``hmm.baum_welch``, the host-level ``baum_welch(devices="local")``
(``shard_map`` over the devices), the Calculator's ``tails_for_windows`` and the pure
``hmm.final_state_log_posterior``; every compiled program then runs ``--runs`` more times. A
watchdog (``faulthandler.dump_traceback_later``) prints every thread's stack and ends the child
when one task takes longer than ``--watchdog`` seconds: that counts as a hang. The compile
cache is off (every shape a real compile).

Prints a table and writes JSON (``--out``, default ``results/bench_hang_stress.json``).

Run: ``python benchmarks/hang_stress.py [--minutes 3] [--watchdog 120]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

CONFIGS = {"plain": "", "two-devices": "--xla_force_host_platform_device_count=2"}
TASKS = ("fit_pure", "fit_local", "tails_for_windows", "final_state_log_posterior")


def child(minutes: float, runs: int, watchdog: float, seed: int) -> None:
    """The stress loop; one JSON line per task on stdout. Imports JAX only here (no set-up)."""
    import faulthandler

    import jax
    import numpy as np

    from danceestim import hmm

    jax.config.update("jax_enable_compilation_cache", False)
    rng = np.random.default_rng(seed)
    end = time.monotonic() + 60 * minutes
    i = 0
    while time.monotonic() < end:
        s, n, m, v = int(rng.choice([1, 2, 4, 8])), int(rng.integers(4, 11)), int(rng.integers(1, 4)), int(
            rng.integers(5, 16))
        task = TASKS[i % len(TASKS)]
        curve = 5 * np.sin(np.linspace(0, np.pi, n)[None, None, :, None] + rng.uniform(0, 6, (s * 12, 1, 1, 6)))
        obs = (curve + rng.normal(size=(s * 12, v, n, 6))).astype(np.float32)
        faulthandler.dump_traceback_later(watchdog, exit=True)
        t0 = time.perf_counter()
        call = _task(task, hmm.init_paper(obs, m), obs, curve, rng)
        jax.block_until_ready(call())
        first = time.perf_counter() - t0
        t1 = time.perf_counter()
        for _ in range(runs):
            jax.block_until_ready(call())
        faulthandler.cancel_dump_traceback_later()
        print(json.dumps(dict(i=i, task=task, S=s, N=n, M=m, V=v, first_s=round(first, 3),
                              runs_s=round(time.perf_counter() - t1, 3))), flush=True)
        i += 1


def _task(task, p0, obs, curve, rng):
    """The call to stress: one of :data:`TASKS` on this shape."""
    import functools

    import jax
    import numpy as np

    from danceestim import hmm
    from danceestim.calculator import tails_for_windows

    if task == "fit_pure":
        return functools.partial(hmm.baum_welch, p0, obs, n_iter=10)
    if task == "fit_local":
        return functools.partial(hmm.baum_welch, p0, obs, n_iter=10, devices="local")
    fitted = hmm.baum_welch(jax.tree.map(lambda x: x[:12], p0), obs[:12], n_iter=5)[0]
    n = obs.shape[-2]
    windows = (curve[rng.integers(0, 12, 2000), 0] + rng.normal(size=(2000, n, 6))).astype(np.float32)
    if task == "tails_for_windows":
        return functools.partial(tails_for_windows, fitted, windows)
    return functools.partial(hmm.final_state_log_posterior, fitted, windows[:, None])


def run_config(name: str, args) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    env.update(XLA_FLAGS=CONFIGS[name], JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    cmd = [sys.executable, os.path.abspath(__file__), "--child", "--minutes", str(args.minutes), "--runs",
           str(args.runs), "--watchdog", str(args.watchdog), "--seed", str(args.seed)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60 * args.minutes + 4 * args.watchdog)
    rows = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    hung = r.returncode != 0 and "Timeout (" in r.stderr  # faulthandler's header
    out = dict(xla_flags=CONFIGS[name], tasks=len(rows), program_runs=len(rows) * (1 + args.runs),
               wall_s=round(time.perf_counter() - t0, 1), returncode=r.returncode, hang=hung,
               slowest_task_s=max((x["first_s"] + x["runs_s"] for x in rows), default=None),
               by_task={t: sum(x["task"] == t for x in rows) for t in TASKS})
    if r.returncode:
        out["stderr_tail"] = r.stderr[-6000:]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=3.0, help="stress time per configuration")
    ap.add_argument("--runs", type=int, default=5, help="extra runs of each compiled program")
    ap.add_argument("--watchdog", type=float, default=120.0, help="seconds one task may take before it counts as hung")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated, of {', '.join(CONFIGS)}")
    ap.add_argument("--out", default="results/bench_hang_stress.json")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args.minutes, args.runs, args.watchdog, args.seed)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _common import write_json

    res = {"machine": dict(platform=platform.platform(), cpus=os.cpu_count()), "minutes": args.minutes,
           "watchdog_s": args.watchdog, "configs": {}}
    print(f"{'config':14s} {'tasks':>6s} {'program runs':>13s} {'slowest task s':>15s} {'hang':>5s}")
    for name in args.configs.split(","):
        c = res["configs"][name] = run_config(name, args)
        print(f"{name:14s} {c['tasks']:6d} {c['program_runs']:13d} {c['slowest_task_s'] or 0:15.1f} "
              f"{'yes' if c['hang'] else 'no':>5s}" + ("" if c["returncode"] == 0 else f"  (exit {c['returncode']})"))
    write_json(args.out, res)


if __name__ == "__main__":
    main()
