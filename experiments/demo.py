"""A small demo of the HMM engine on generated data: train 12 models at once, score windows.

Run: ``python -m danceestim.experiments.demo [--out results/demo] [--no-compile-cache]`` (or
``danceestim demo``). Writes ``demo.json``.

Imports: JAX, NumPy and the library (``danceestim``); ``experiments.startup`` in :func:`main`
when run as a program.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import jax
import numpy as np

from danceestim import WALTZ, files, hmm


def make_data(rng, *, n_models=12, v=15, t=10, d=6):
    """Each model: a distinct smooth mean curve over T segments plus noise."""
    phase = rng.uniform(0, 2 * np.pi, size=(n_models, 1, 1, d))
    curve = 10 * np.sin(np.linspace(0, np.pi, t)[None, None, :, None] + phase)
    return curve + rng.normal(size=(n_models, v, t, d)), curve


def main(argv=None, *, program: bool = False):
    """``python -m danceestim.experiments.demo ARGS``; ``program``: this call owns the process,
    which it sets up once the options are parsed (``experiments.startup.set_up_process``, as the
    ``danceestim`` script does)."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results/demo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-compile-cache", action="store_true", help="do not keep compiled programs between runs")
    args = ap.parse_args(argv)
    if program:
        from danceestim.experiments.startup import set_up_process

        set_up_process(compile_cache=not args.no_compile_cache)
    rng = np.random.default_rng(args.seed)
    train, curve = make_data(rng)
    t0 = time.perf_counter()
    params = hmm.init_paper(train, n_mix=3)
    params, ll = hmm.baum_welch(params, train, n_iter=20)
    jax.block_until_ready(ll)
    fit_s = time.perf_counter() - t0
    # Test: 50 fresh windows per model, scored against all 12 models; accuracy of argmax.
    test = curve + rng.normal(size=(12, 50) + train.shape[2:])
    scores = hmm.log_likelihood(params, test[..., None, :, :])  # [12, 50, 12]
    acc = float(np.mean(np.argmax(np.asarray(scores), -1) == np.arange(12)[:, None]))
    out = pathlib.Path(args.out)
    res = {
        "models": [str(t) for t in WALTZ],
        "fit_seconds_including_compile": fit_s,
        "final_train_loglik": np.asarray(ll[:, -1]).tolist(),
        "test_argmax_accuracy": acc,
        "seed": args.seed,
    }
    files.write_json(out / "demo.json", res)  # whole or not at all; creates the folder
    print(f"trained 12 GMM-HMMs in {fit_s:.2f} s (compile included); argmax accuracy {acc:.3f}")
    print(f"wrote {out / 'demo.json'}")


if __name__ == "__main__":
    main(program=True)
