"""Command line: ``danceestim paper`` (the paper's experiment) and ``danceestim sweep``.

Both accept ``--set key=value`` overrides of the frozen configs (``experiments.configs``),
e.g. ``--set hmm.n_mix=3 --set sim.test_trials=5``; ``--show-config`` prints the resolved
config and exits. The CLI gives JAX one host device per CPU core (set before JAX starts) so
the simulator can split rollouts over the cores.
"""

from __future__ import annotations

import os
import sys

if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={min(os.cpu_count() or 1, 8)}"
    ).strip()

import argparse  # noqa: E402
import json  # noqa: E402


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="danceestim", description="HMM dance step estimation: experiments")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paper", help="the paper's experiment on the default subjects (Tables I-II, Figs. 11-13)")
    p.add_argument("--out", default="results/paper")
    p.add_argument("--seed", type=int, default=None, help="overrides seed (bit-for-bit reproducible)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--show-config", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    s = sub.add_parser("sweep", help="grid over kappa, L, M, N, T_effective (and a population)")
    s.add_argument("--out", default="results/sweep")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--show-config", action="store_true")
    s.add_argument("--no-progress", action="store_true")
    d = sub.add_parser("demo", help="a small demo of the HMM engine on generated data")
    d.add_argument("--out", default="results/demo")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "demo":
        from experiments import demo

        demo.main(["--out", args.out])
        return 0
    import dataclasses

    from experiments import configs

    base = configs.default_config() if args.command == "paper" else configs.default_sweep_config()
    try:
        cfg = configs.apply_overrides(base, args.overrides)
        if args.seed is not None:
            if args.seed < 0:
                raise ValueError("--seed must be >= 0")
            cfg = dataclasses.replace(cfg, seed=args.seed)
    except ValueError as exc:
        print(f"danceestim {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if args.show_config:
        print(json.dumps(configs.to_dict(cfg), indent=2))
        return 0
    progress = not args.no_progress
    try:
        if args.command == "paper":
            from experiments import paper

            res = paper.run_paper(cfg, args.out, progress=progress)
            paper.print_summary(res)
        else:
            from experiments import sweep

            summary = sweep.run_sweep(cfg, args.out, progress=progress)
            print(json.dumps(summary, indent=2))
    except ValueError as exc:
        print(f"danceestim {args.command}: error: {exc}", file=sys.stderr)
        return 2
    print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
