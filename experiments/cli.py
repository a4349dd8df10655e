"""Command line: ``danceestim paper`` (the paper's experiment) and ``danceestim sweep``.

Both accept ``--set key=value`` overrides of the frozen configs (``experiments.configs``),
e.g. ``--set hmm.n_mix=3 --set sim.test_trials=5``; ``--show-config`` prints the resolved
config and exits. The CLI gives JAX one host device per CPU core (set before JAX starts) so
the simulator can split rollouts over the cores.

Compile once: run as a program, the CLI keeps JAX's persistent compilation cache in the user's
cache folder (``$XDG_CACHE_HOME/danceestim/jax``, default ``~/.cache/danceestim/jax``, mode
0700; a folder that others could write to is refused with a one-line warning), every program
stored however small or quick to compile, so a second run loads what the first compiled. An
explicit ``JAX_COMPILATION_CACHE_DIR`` is used instead; ``--no-compile-cache`` turns it off.

Sharding (cluster job arrays): ``danceestim sweep --shard I/N`` runs only shard I of N of the
sweep (into ``results/sweep/shard-I-of-N`` unless ``--out`` is given); ``danceestim sweep
--merge [SHARD_FOLDER ...]`` joins finished shards (default: every ``<out>/shard-*-of-*``) into
``--out`` (default ``results/sweep``): the files of one unsharded run.

Every failure is one line on stderr, never a traceback: a bad setting or combination, an
``--out`` that cannot be written, a folder in use by another run or holding another run's
results (``--fresh`` starts over there) exit with status 2 before any work; Ctrl-C (or
SIGTERM) says what was saved and the command that resumes, with status 130 (143); a file
system error during the run (disk full ...) exits with status 1.
"""

from __future__ import annotations

import _thread
import contextlib
import os
import signal
import sys
import threading


class _Terminated(BaseException):
    """SIGTERM, turned into an exception so the run releases its lock and says what it saved."""


class _Interrupts:
    """Ctrl-C (SIGINT) and SIGTERM during a run: raised as exceptions (KeyboardInterrupt,
    :class:`_Terminated`) that unwind the run (lock released, files whole) to a one-line report.

    Python can lose such an exception: raised inside a garbage-collector callback (JAX has one,
    run often while modules import) it is printed and ignored, and some imports swallow it. So
    the signal is also remembered: a lost one is delivered again from a helper thread; while
    heavy modules import it is only remembered (:meth:`deferred`) and raised afterwards. A
    signal ignored by the parent process (``nohup``, ``&`` without job control) stays ignored.
    """

    def __init__(self):
        self.pending: int | None = None
        self.saved = None
        self.deferring = False

    @staticmethod
    def _exc(signum: int) -> BaseException:
        return _Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()

    def _on_signal(self, signum, frame):
        self.pending = signum
        if not self.deferring:
            raise self._exc(signum)

    @contextlib.contextmanager
    def deferred(self):
        """Only remember a signal while heavy modules import (an exception raised inside a C
        extension's initialisation can abort the process), then raise it."""
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False
        self.check()

    def _unraisable(self, previous):
        def hook(hook_args) -> None:
            if hook_args.exc_type is not None and issubclass(hook_args.exc_type, (KeyboardInterrupt, _Terminated)):
                signum = self.pending if self.pending is not None else signal.SIGINT
                threading.Timer(0.01, _thread.interrupt_main, (signum,)).start()
                return
            previous(hook_args)

        return hook

    def install(self) -> bool:
        if self.saved is not None or threading.current_thread() is not threading.main_thread():
            return False
        self.saved = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM), sys.unraisablehook)
        if self.saved[0] is signal.default_int_handler:
            signal.signal(signal.SIGINT, self._on_signal)
        if self.saved[1] in (signal.SIG_DFL, None):
            signal.signal(signal.SIGTERM, self._on_signal)
        sys.unraisablehook = self._unraisable(sys.unraisablehook)
        return True

    def restore(self) -> None:
        if self.saved is None:
            return
        old_int, old_term, old_hook = self.saved
        sys.unraisablehook = old_hook
        signal.signal(signal.SIGINT, old_int if old_int is not None else signal.default_int_handler)
        signal.signal(signal.SIGTERM, old_term if old_term is not None else signal.SIG_DFL)
        self.saved, self.pending = None, None

    def check(self) -> None:
        """Raise a signal that arrived but was lost on the way."""
        if self.pending is not None:
            raise self._exc(self.pending)


_INTERRUPTS = _Interrupts()

# Run as a program (``python -m danceestim.experiments.cli`` or the ``danceestim`` script): the handlers are
# in place before the heavy modules below import (a Ctrl-C then is one line too), and JAX gets
# one host device per core before it starts. Imported by other code (the tests), the process's
# own JAX set-up is left alone (it may have started already).
_PROGRAM = __name__ == "__main__" or os.path.basename(sys.argv[0] if sys.argv else "").startswith("danceestim")
if _PROGRAM:
    _INTERRUPTS.install()
try:
    with _INTERRUPTS.deferred() if _PROGRAM else contextlib.nullcontext():
        from danceestim.runtime import configure_xla  # noqa: E402  (before JAX computes anything)

        if _PROGRAM:
            configure_xla(host_devices=min(os.cpu_count() or 1, 8))
except (KeyboardInterrupt, _Terminated):
    if not _PROGRAM:
        raise
    import shlex

    print("interrupted while starting: nothing saved yet; resume with: danceestim " + shlex.join(sys.argv[1:]),
          file=sys.stderr, flush=True)
    sys.exit(143 if _INTERRUPTS.pending == signal.SIGTERM else 130)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import shlex  # noqa: E402
import stat  # noqa: E402

CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
SWEEP_OUT = "results/sweep"


def cache_folder() -> pathlib.Path:
    """The default compilation cache: ``<user cache>/danceestim/jax``, where the user cache is
    ``$XDG_CACHE_HOME`` when set to an absolute path (the XDG rule), else ``~/.cache``."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    root = pathlib.Path(base) if os.path.isabs(base) else pathlib.Path.home() / ".cache"
    return root / "danceestim" / "jax"


def _private_folder(path: pathlib.Path) -> str | None:
    """Create ``path``, its ``danceestim`` parent and the user cache folder above (mode 0700)
    as needed; None if ``path`` and its parent are folders of this user that nobody else can
    write to, else why not."""
    try:
        path.parent.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create {path.parent.parent}: {exc.strerror or exc}"
    for folder in (path.parent, path):
        try:
            folder.mkdir(mode=0o700, exist_ok=True)
            st = folder.stat()
        except OSError as exc:
            return f"cannot create {folder}: {exc.strerror or exc}"
        if not stat.S_ISDIR(st.st_mode):
            return f"{folder} is not a folder"
        if st.st_uid != os.getuid():
            return f"{folder} belongs to another user"
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            return f"{folder} can be written by others (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def use_compile_cache(*, enabled: bool = True) -> str | None:
    """Turn JAX's persistent compilation cache on (before the first compile), storing every
    program; returns its folder, or None where it stays off (``enabled`` False, or a default
    folder that is not private: one warning line on stderr)."""
    import jax

    if not enabled:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = os.environ.get(CACHE_ENV)  # the user's choice, read by JAX itself
    if not path:
        folder = cache_folder()
        why = _private_folder(folder)
        if why is not None:
            print(f"danceestim: warning: compilation cache off: {why}", file=sys.stderr, flush=True)
            return None
        path = str(folder)
        jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES" not in os.environ:
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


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
    p.add_argument("--closed-loop", action="store_true",
                   help="also dance the test closed loop: the robot executes each method's online decisions "
                        "(halt and recover modes; the same as --set closed_loop=true)")
    s = sub.add_parser("sweep", help="grid over kappa, L, M, N, T_effective (and a population)")
    s.add_argument("--out", default=None,
                   help=f"output folder (default {SWEEP_OUT}; with --shard I/N: {SWEEP_OUT}/shard-I-of-N)")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--show-config", action="store_true")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--fresh", action="store_true", help="delete the outputs of an earlier sweep in --out first")
    s.add_argument("--closed-loop", action="store_true",
                   help="also kappa x L in closed loop: the simulated robot executes the estimator's decisions "
                        "(the paper's halt protocol; closed_loop.csv, closed_loop.png; same as --set closed_loop=true)")
    s.add_argument("--shard", default=None, metavar="I/N",
                   help="run only shard I of N (1 <= I <= N) of the sweep, for a cluster job array: the work units "
                        "(the groups (T, N) sorted, then each subject's NN trade-off, then the population) are dealt "
                        "round-robin, unit k (from 0) to shard (k mod N) + 1; results go to --out, by default "
                        f"{SWEEP_OUT}/shard-I-of-N; join the finished shards with --merge")
    s.add_argument("--merge", nargs="*", default=None, metavar="SHARD_FOLDER",
                   help="join the finished shards in these folders (none given: every shard-*-of-* folder in --out) "
                        "into --out: the same cells.csv, nn_tradeoff.csv, population.csv, figures and summary.json "
                        "as one unsharded run; the config is the shards' (no --set or --seed); shards that disagree, "
                        "overlap or miss cells are refused")
    d = sub.add_parser("demo", help="a small demo of the HMM engine on generated data")
    d.add_argument("--out", default="results/demo")
    for cmd in (p, s, d):
        cmd.add_argument("--no-compile-cache", action="store_true",
                         help="do not keep compiled programs between runs (by default in ~/.cache/danceestim/jax)")
    return ap


def _close_progress_bars() -> None:
    """Finish any progress bar a stopped run left open, so the last line is ours."""
    try:
        from tqdm import tqdm

        for bar in list(getattr(tqdm, "_instances", ())):
            bar.close()
    except Exception:  # noqa: BLE001 -- cosmetic only
        pass


def _error(command: str, msg) -> None:
    text = " ".join(str(msg).split()) or type(msg).__name__
    print(f"danceestim {command}: error: {text}", file=sys.stderr, flush=True)


def _saved_note(command: str, cfg, out, shard=None) -> str:
    try:
        if command == "paper":
            from danceestim.experiments import paper

            return paper.saved_note(cfg, out)
        from danceestim.experiments import sweep

        return sweep.saved_note(cfg, out, shard)
    except Exception:  # never let the report of an interrupt fail
        return f"see {out}"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    args = _parser().parse_args(argv)
    if args.command == "sweep":
        args.out_given, args.shard_spec = args.out is not None, None
        args.out = SWEEP_OUT if args.out is None else args.out  # with --shard: see _main
    if args.command == "demo":
        _compile_cache(args)
        from danceestim.experiments import demo

        demo.main(["--out", args.out])
        return 0
    resume = "danceestim " + shlex.join([a for a in argv if a != "--fresh"])
    installed = _INTERRUPTS.install()  # in-process callers (tests) get the handlers for the run only
    cfg = None
    try:
        return _main(args, resume)
    except (KeyboardInterrupt, _Terminated) as exc:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C while reporting: no traceback
        _close_progress_bars()
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        cfg = getattr(exc, "config", cfg)
        note = (_saved_note(args.command, cfg, args.out, getattr(args, "shard_spec", None)) if cfg is not None
                else f"nothing saved yet in {args.out}")
        print(f"{what}: {note}; resume with: {resume}", file=sys.stderr, flush=True)
        return 143 if isinstance(exc, _Terminated) else 130
    finally:
        if installed:
            _INTERRUPTS.restore()
        _INTERRUPTS.pending = None


def _compile_cache(args) -> None:
    if _PROGRAM:  # the process is ours and JAX has compiled nothing yet (else left alone)
        use_compile_cache(enabled=not args.no_compile_cache)


def _main(args, resume: str) -> int:
    with _INTERRUPTS.deferred():
        _compile_cache(args)
        from danceestim.experiments import configs

    if args.command == "sweep" and args.merge is not None:
        return _merge(args)
    base = configs.default_config() if args.command == "paper" else configs.default_sweep_config()
    overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
    if getattr(args, "closed_loop", False):
        overrides.append("closed_loop=true")
    try:
        cfg = configs.apply_overrides(base, overrides)  # validated: types, ranges, combinations
    except ValueError as exc:
        _error(args.command, exc)
        return 2
    if args.command == "sweep" and args.shard is not None:
        with _INTERRUPTS.deferred():
            from danceestim.experiments import sweep
        try:
            args.shard_spec = sweep.Shard.parse(args.shard)
            sweep.share_of(cfg, args.shard_spec)  # no more shards than units of work
        except ValueError as exc:
            _error(args.command, exc)
            return 2
        if not args.out_given:
            args.out = os.path.join(args.out, args.shard_spec.folder_name)
    if args.show_config:
        print(json.dumps(configs.to_dict(cfg), indent=2))
        return 0
    progress = not args.no_progress
    try:
        if args.command == "paper":
            with _INTERRUPTS.deferred():
                from danceestim.experiments import paper
            res = paper.run_paper(cfg, args.out, progress=progress, fresh=args.fresh)
            paper.print_summary(res)
        else:
            with _INTERRUPTS.deferred():
                from danceestim.experiments import sweep
            summary = sweep.run_sweep(cfg, args.out, progress=progress, fresh=args.fresh, shard=args.shard_spec)
            print(json.dumps(summary, indent=2))
    except (KeyboardInterrupt, _Terminated) as exc:
        exc.config = cfg  # for the report of what was saved
        raise
    except ValueError as exc:  # bad input, or the folder is in use / holds another run (RunError)
        _error(args.command, exc)
        return 2
    except OSError as exc:  # the file system failed during the run; what was saved stays valid
        _error(args.command, f"{exc}; what was saved is kept, resume with: {resume}")
        return 1
    print(f"results in {args.out}")
    return 0


def _merge(args) -> int:
    """``danceestim sweep --merge [SHARD_FOLDER ...] --out OUT``: the config is the shards'."""
    if args.shard is not None:
        _error("sweep", "--merge joins shards, --shard runs one: give one of them")
        return 2
    if args.overrides or args.seed is not None:
        _error("sweep", "--merge takes the config from the shards' config.json: drop --set and --seed")
        return 2
    with _INTERRUPTS.deferred():
        from danceestim.experiments import configs, sweep
    folders = args.merge or sweep.find_shards(args.out)
    if not folders:
        _error("sweep", f"--merge: no shard folders given and none ({sweep.SHARD_FOLDERS}) in {args.out}")
        return 2
    cfg = None
    try:
        cfg, _ = sweep.load_shards(folders)  # the shards' config (merge_shards checks them all again)
        if args.show_config:
            print(json.dumps(configs.to_dict(cfg), indent=2))
            return 0
        summary = sweep.merge_shards(folders, args.out, progress=not args.no_progress, fresh=args.fresh)
        print(json.dumps(summary, indent=2))
    except (KeyboardInterrupt, _Terminated) as exc:
        exc.config = cfg
        raise
    except ValueError as exc:
        _error("sweep", exc)
        return 2
    except OSError as exc:
        _error("sweep", f"{exc}; rerun the merge")
        return 1
    print(f"results in {args.out} (merged from {len(folders)} shards)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
