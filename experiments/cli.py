"""Command line: ``danceestim paper`` (the paper's experiment) and ``danceestim sweep``.

Both accept ``--set key=value`` overrides of the frozen configs (``experiments.configs``),
e.g. ``--set hmm.n_mix=3 --set sim.test_trials=5``; ``--show-config`` prints the resolved
config and exits. The CLI gives JAX one host device per CPU core (set before JAX starts) so
the simulator can split rollouts over the cores.

Every failure is one line on stderr, never a traceback: a bad setting or combination, an
``--out`` that cannot be written, a folder in use by another run or holding another run's
results (``--fresh`` starts over there) exit with status 2 before any work; Ctrl-C (or
SIGTERM) says what was saved and the command that resumes, with status 130 (143); a file
system error during the run (disk full ...) exits with status 1.
"""

from __future__ import annotations

import os
import sys

from danceestim.runtime import configure_xla  # noqa: E402  (before JAX computes anything)

configure_xla(host_devices=min(os.cpu_count() or 1, 8))

import argparse  # noqa: E402
import json  # noqa: E402
import shlex  # noqa: E402
import signal  # noqa: E402
import threading  # noqa: E402


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="danceestim", description="HMM dance step estimation: experiments")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paper", help="the paper's experiment on the default subjects (Tables I-II, Figs. 11-13)")
    p.add_argument("--out", default="results/paper")
    p.add_argument("--seed", type=int, default=None, help="overrides seed (bit-for-bit reproducible)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--show-config", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--fresh", action="store_true", help="delete the outputs of an earlier paper run in --out first")
    s = sub.add_parser("sweep", help="grid over kappa, L, M, N, T_effective (and a population)")
    s.add_argument("--out", default="results/sweep")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--show-config", action="store_true")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--fresh", action="store_true", help="delete the outputs of an earlier sweep in --out first")
    d = sub.add_parser("demo", help="a small demo of the HMM engine on generated data")
    d.add_argument("--out", default="results/demo")
    return ap


class _Terminated(BaseException):
    """SIGTERM, turned into an exception so the run releases its lock and says what it saved."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def _redeliver_swallowed_interrupts(previous):
    """A ``sys.unraisablehook`` for the run: a Ctrl-C (or SIGTERM) that lands inside a garbage
    collector callback (JAX has one) is printed and ignored by Python, and the run would go on.
    This delivers it again instead, so it raises in the run's own code."""

    def hook(hook_args) -> None:
        if hook_args.exc_type is not None and issubclass(hook_args.exc_type, (KeyboardInterrupt, _Terminated)):
            signal.raise_signal(signal.SIGTERM if issubclass(hook_args.exc_type, _Terminated) else signal.SIGINT)
            return
        previous(hook_args)

    return hook


def _error(command: str, msg) -> None:
    text = " ".join(str(msg).split()) or type(msg).__name__
    print(f"danceestim {command}: error: {text}", file=sys.stderr, flush=True)


def _saved_note(command: str, cfg, out) -> str:
    try:
        if command == "paper":
            from experiments import paper

            return paper.saved_note(cfg, out)
        from experiments import sweep

        return sweep.saved_note(cfg, out)
    except Exception:  # never let the report of an interrupt fail
        return f"see {out}"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    args = _parser().parse_args(argv)
    if args.command == "demo":
        from experiments import demo

        demo.main(["--out", args.out])
        return 0

    from experiments import configs

    base = configs.default_config() if args.command == "paper" else configs.default_sweep_config()
    overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
    try:
        cfg = configs.apply_overrides(base, overrides)  # validated: types, ranges, combinations
    except ValueError as exc:
        _error(args.command, exc)
        return 2
    if args.show_config:
        print(json.dumps(configs.to_dict(cfg), indent=2))
        return 0
    resume = "danceestim " + shlex.join([a for a in argv if a != "--fresh"])
    in_main = threading.current_thread() is threading.main_thread()
    old_int = signal.getsignal(signal.SIGINT)
    old_term = signal.signal(signal.SIGTERM, _on_sigterm) if in_main else None
    old_hook = sys.unraisablehook
    sys.unraisablehook = _redeliver_swallowed_interrupts(old_hook)
    progress = not args.no_progress
    try:
        if args.command == "paper":
            from experiments import paper

            res = paper.run_paper(cfg, args.out, progress=progress, fresh=args.fresh)
            paper.print_summary(res)
        else:
            from experiments import sweep

            summary = sweep.run_sweep(cfg, args.out, progress=progress, fresh=args.fresh)
            print(json.dumps(summary, indent=2))
    except (KeyboardInterrupt, _Terminated) as exc:
        if in_main:  # a second Ctrl-C while reporting must not print a traceback
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(f"{what}: {_saved_note(args.command, cfg, args.out)}; resume with: {resume}", file=sys.stderr, flush=True)
        return 143 if isinstance(exc, _Terminated) else 130
    except ValueError as exc:  # bad input, or the folder is in use / holds another run (RunError)
        _error(args.command, exc)
        return 2
    except OSError as exc:  # the file system failed during the run; what was saved stays valid
        _error(args.command, f"{exc}; what was saved is kept, resume with: {resume}")
        return 1
    finally:
        sys.unraisablehook = old_hook
        if in_main:
            signal.signal(signal.SIGTERM, old_term if old_term is not None else signal.SIG_DFL)
            signal.signal(signal.SIGINT, old_int if old_int is not None else signal.default_int_handler)
    print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
