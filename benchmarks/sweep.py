"""Sweep cost: grid size vs wall time and number of XLA compiles, and what dominates.

Runs ``experiments.sweep.run_sweep`` on grids of growing size over the same simulated data
(simulated once, cached in the output folder, timed separately), with the XLA flags the CLI
sets (one host device per core, at most 8) and no persistent compilation cache, so every
program is compiled: the run's own count of XLA compiles and their duration
(``summary.json``'s ``compiles``, from ``jax.monitoring``). Prints a table and writes
``results/bench_sweep.json``.

Run: ``python benchmarks/sweep.py``; a quick check: ``python benchmarks/sweep.py --grids tiny
--set sim.subjects=A --set sim.train_trials=3 --set sim.test_trials=2``.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shutil
import tempfile
import time

import danceestim  # noqa: E402  (set up before JAX computes anything)

# As a script calls it (one host device per core, the scheduler flag), with the persistent
# compilation cache off: the compile times measured are real compiles.
danceestim.setup(compile_cache=False)

import _common  # noqa: E402  (from this folder, before it leaves the path)

from danceestim.experiments import sweep  # noqa: E402
from danceestim.experiments.configs import apply_overrides, default_sweep_config  # noqa: E402

GRIDS = {
    "tiny": dict(kappa=(1.5, 2.0), n_last=(1, 2), n_mix=(2,), n_segments=(8,), t_effective=(0.3,)),
    "small": dict(kappa=(1.0, 1.5, 2.0, 3.0, 10.0), n_last=(1, 2, 3, 4), n_mix=(1, 2), n_segments=(8,),
                  t_effective=(0.3, 0.6)),
    "default": {},
    "large": dict(n_segments=(4, 6, 8, 10, 12), t_effective=(0.3, 0.45, 0.6)),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results/bench_sweep.json")
    ap.add_argument("--grids", nargs="+", default=["tiny", "small", "default", "large"])
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override the base sweep config (as danceestim sweep --set)")
    args = ap.parse_args(argv)
    work = pathlib.Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    base = apply_overrides(default_sweep_config(), args.overrides)
    # simulate once (cached), so each grid below is timed on the same data
    t0 = time.perf_counter()
    sweep.run_sweep(dataclasses.replace(base, **GRIDS["tiny"]), work / "data", progress=False)
    sim_s = time.perf_counter() - t0
    rows = []
    for name in args.grids:
        cfg = dataclasses.replace(base, **GRIDS[name])
        out = work / name
        out.mkdir()
        for f in ("train.npz", "test.npz"):
            shutil.copy(work / "data" / f, out / f)
        t0 = time.perf_counter()
        summary = sweep.run_sweep(cfg, out, progress=False)
        wall = time.perf_counter() - t0
        compiles = summary["compiles"]
        rows.append(dict(grid=name, cells=summary["cells"], groups=summary["groups"], wall_s=wall,
                         compiles=compiles["compiled"], compile_s=compiles["compile_s"],
                         cells_per_s=summary["cells"] / wall,
                         dominant="compile" if compiles["compile_s"] > wall / 2 else "run"))
        print(rows[-1], flush=True)
    print(f"\nsimulation (train + test, {len(base.sim.subjects)} subjects, compile included): {sim_s:.1f} s "
          "(first run; cached after)")
    print(f"{'grid':>8s} {'cells':>6s} {'T groups':>8s} {'wall s':>7s} {'compiles':>8s} {'compile s':>9s} "
          f"{'cells/s':>8s} dominant")
    for r in rows:
        print(f"{r['grid']:>8s} {r['cells']:6d} {r['groups']:8d} {r['wall_s']:7.1f} {r['compiles']:8d} "
              f"{r['compile_s']:9.1f} {r['cells_per_s']:8.0f} {r['dominant']}")
    _common.write_json(args.out, dict(simulate_s=sim_s, rows=rows))
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
