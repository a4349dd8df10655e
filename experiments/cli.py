"""Command line: ``danceestim paper`` (the paper's experiment), ``danceestim sweep``, the data
commands ``danceestim simulate | fit | evaluate`` (:mod:`experiments.userdata`: simulated dances
in any format of ``danceestim.io``, the Step Estimator fitted on recordings, a fitted model
evaluated on recordings), ``danceestim demo`` (a smoke test of the HMM engine) and
``danceestim calibrate`` (:mod:`experiments.calibrate`).

Every command that runs a config (``paper``, ``sweep``, ``simulate``, ``fit``, ``calibrate``)
accepts ``--set key=value`` overrides of its frozen config (``experiments.configs``,
``experiments.userdata``, ``experiments.calibrate_config``), e.g. ``--set hmm.n_mix=3 --set
sim.test_trials=5``; ``--show-config`` prints the resolved config and exits, ``--list-keys``
lists every key with its value and meaning. ``danceestim COMMAND --help`` documents every
option, with examples (:mod:`experiments.parser`).

Run as a program (the ``danceestim`` script, ``python -m danceestim.experiments.cli``),
:func:`main` sets the process up: the signal handlers first (:mod:`experiments.signals`), then,
once the command line is parsed and for every command, :func:`experiments.startup.set_up_process`
(:func:`danceestim.setup`, the call a script or notebook makes: one host device per CPU core and
the scheduler flag, set before JAX starts, and the compiled programs kept between runs in the
user's cache folder unless ``--no-compile-cache``).
Importing this module changes nothing;
called in-process (the tests), ``main`` leaves the process's JAX set-up alone and installs the
signal handlers for the run only.

Sharding (cluster job arrays): ``danceestim sweep --shard I/N`` runs only shard I of N of the
sweep (into ``results/sweep/shard-I-of-N`` unless ``--out`` is given); ``danceestim sweep
--merge [SHARD_FOLDER ...]`` joins finished shards (default: every ``<out>/shard-*-of-*``) into
``--out`` (default ``results/sweep``): the files of one unsharded run.

Every failure is one line on stderr, never a traceback: a bad setting or combination, an
``--out`` that cannot be written, a folder in use by another run or holding another run's
results (``--fresh`` starts over there) exit with status 2 before any work; Ctrl-C (or
SIGTERM) says what was saved and the command that resumes, with status 130 (143); a file
system error during the run (disk full ...) exits with status 1. The data commands follow the
same rules (a missing file, a model that does not fit the data or whose sidecar is corrupted,
empty data, an output that is one of the command's inputs or would replace another kind of
file, an output name that does not fit its format: status 2) and start over when run again
(their outputs are written whole at the end; Ctrl-C says so). A seed is an integer in
0..2**32 - 1 (the random key keeps its low 32 bits).

Imports: the standard library and the light rooms of the command line (``experiments.parser``,
``experiments.signals``, ``experiments.startup``, ``danceestim.runtime``); the commands
and JAX inside ``main``.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import sys
import threading

from danceestim.experiments.parser import SWEEP_OUT, build_parser
from danceestim.experiments.signals import INTERRUPTS, Terminated
from danceestim.experiments.startup import set_up_process
from danceestim.runtime import CACHE_ENV, cache_folder, private_folder, use_compile_cache

__all__ = ["main", "started_as_program", "DATA_COMMANDS", "SWEEP_OUT", "CACHE_ENV", "cache_folder", "private_folder",
           "use_compile_cache"]

DATA_COMMANDS = ("simulate", "fit", "evaluate")
_private_folder = private_folder  # the name tests/test_runs.py checks


def started_as_program() -> bool:
    """Whether this process is the ``danceestim`` script (its name starts with ``danceestim``)."""
    return os.path.basename(sys.argv[0] if sys.argv else "").startswith("danceestim")


def _start(argv: list[str], program: bool):
    """Parse the command line; as a program, with the signal handlers in place and the process
    set up (``set_up_process``, before JAX starts). Returns the parsed options, or the exit
    status of a Ctrl-C (SIGTERM) that came while starting."""
    if not program:
        return build_parser().parse_args(argv)
    INTERRUPTS.install()  # before anything slow imports: a Ctrl-C from here on is one line too
    try:
        with INTERRUPTS.deferred():
            args = build_parser().parse_args(argv)
            set_up_process(compile_cache=not args.no_compile_cache)
        return args
    except (KeyboardInterrupt, Terminated):
        print("interrupted while starting: nothing saved yet; resume with: danceestim " + shlex.join(argv),
              file=sys.stderr, flush=True)
        return 143 if INTERRUPTS.pending == signal.SIGTERM else 130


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
        if command in DATA_COMMANDS:
            from danceestim.experiments import userdata

            return userdata.saved_note(command, out)
        if command == "paper":
            from danceestim.experiments import paper

            return paper.saved_note(cfg, out)
        from danceestim.experiments import sweep

        return sweep.saved_note(cfg, out, shard)
    except Exception:  # never let the report of an interrupt fail
        return f"see {out}"


def main(argv=None, *, program: bool | None = None) -> int:
    """Run ``danceestim ARGV`` (default: ``sys.argv[1:]``); returns the exit status.

    ``program``: whether this call owns the process (sets it up: see the module docstring);
    default: :func:`started_as_program`.
    """
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    program = started_as_program() if program is None else program
    args = _start(argv, program)
    if isinstance(args, int):
        return args
    if args.command == "calibrate":  # its output and errors are its own (experiments/calibrate.py)
        from danceestim.experiments import calibrate

        return calibrate.command(args)
    if args.command == "sweep":
        args.out_given, args.shard_spec = args.out is not None, None
        args.out = SWEEP_OUT if args.out is None else args.out  # with --shard: see _main
    if args.command == "demo":
        from danceestim.experiments import runs

        try:
            if args.seed < 0:
                raise ValueError(f"--seed must be >= 0 (the generator of the demo's data takes no negative seed), "
                                 f"got {args.seed}")
            runs.check_writable(args.out)  # before JAX starts: a one-line error, not a traceback at the end
        except ValueError as exc:
            _error("demo", exc)
            return 2
        from danceestim.experiments import demo

        demo.main(["--out", args.out, "--seed", str(args.seed)])
        return 0
    resume = "danceestim " + shlex.join([a for a in argv if a != "--fresh"])
    again = "rerun with" if args.command in DATA_COMMANDS else "resume with"  # the data commands start over
    installed = INTERRUPTS.install()  # in-process callers (tests) get the handlers for the run only
    cfg = None
    try:
        return _main(args, resume)
    except (KeyboardInterrupt, Terminated) as exc:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C while reporting: no traceback
        _close_progress_bars()
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        cfg = getattr(exc, "config", cfg)
        note = (_saved_note(args.command, cfg, args.out, getattr(args, "shard_spec", None))
                if cfg is not None or (args.command in DATA_COMMANDS and getattr(exc, "started", False))
                else f"nothing saved yet in {args.out}")
        print(f"{what}: {note}; {again}: {resume}", file=sys.stderr, flush=True)
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        if installed:
            INTERRUPTS.restore()
        INTERRUPTS.pending = None


def _main(args, resume: str) -> int:
    with INTERRUPTS.deferred():
        from danceestim.experiments import configs, settings

    if args.command in DATA_COMMANDS:
        return _data_command(args, configs)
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
        with INTERRUPTS.deferred():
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
        return settings.print_config(cfg)
    if args.list_keys:
        return settings.print_keys(args.command, cfg)
    progress = not args.no_progress
    try:
        if args.command == "paper":
            with INTERRUPTS.deferred():
                from danceestim.experiments import paper
            res = paper.run_paper(cfg, args.out, progress=progress, fresh=args.fresh)
            paper.print_summary(res)
        else:
            with INTERRUPTS.deferred():
                from danceestim.experiments import sweep
            summary = sweep.run_sweep(cfg, args.out, progress=progress, fresh=args.fresh, shard=args.shard_spec)
            print(json.dumps(summary, indent=2))
    except (KeyboardInterrupt, Terminated) as exc:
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


def _data_command(args, configs) -> int:
    """``danceestim simulate | fit | evaluate`` (:mod:`experiments.userdata`)."""
    with INTERRUPTS.deferred():
        from danceestim.experiments import settings, userdata
    cfg = None
    if args.command in ("simulate", "fit"):
        base = userdata.default_simulate_config() if args.command == "simulate" else userdata.default_fit_config()
        overrides = list(args.overrides)
        if getattr(args, "seed", None) is not None:
            overrides.append(f"seed={args.seed}")
        if getattr(args, "split", None) is not None:
            overrides.append(f"split={args.split}")
        try:
            cfg = configs.apply_overrides(base, overrides)
        except ValueError as exc:
            _error(args.command, exc)
            return 2
        if args.show_config:
            return settings.print_config(cfg)
        if args.list_keys:
            return settings.print_keys(args.command, cfg)
    need = {"simulate": ("out",), "fit": ("data", "out"), "evaluate": ("model", "data", "out")}[args.command]
    missing = [f"--{n}" for n in need if getattr(args, n) is None]
    if missing:
        _error(args.command, f"the following arguments are required: {', '.join(missing)}")
        return 2
    progress = not args.no_progress
    read_kw = {k: getattr(args, k) for k in ("wrench_topic", "step_topic", "rate_hz", "subject") if hasattr(args, k)}
    try:
        if args.command == "simulate":
            s = userdata.simulate(cfg, args.out, args.fmt, progress=progress)
            print(f"simulated {s['dances']} dances ({s['split']} split; subjects {', '.join(s['subjects'])}; "
                  f"{s['transitions']} transitions at {s['rate_hz']:g} Hz) -> {s['out']} ({s['format']})")
        elif args.command == "fit":
            s = userdata.fit(cfg, args.data, args.out, by_subject=args.by_subject, progress=progress, **read_kw)
            print(userdata.fit_line(s))
        else:
            res = userdata.evaluate(args.model, args.data, args.out, kappa=args.kappa, n_last=args.n_last,
                                    progress=progress, **read_kw)
            userdata.print_evaluation(res)
            print(f"results in {args.out}")
    except (KeyboardInterrupt, Terminated) as exc:
        exc.started = True  # for the report of what was written
        raise
    except ValueError as exc:  # bad input: a setting, a missing or unreadable file, a model that does not fit
        _error(args.command, exc)
        return 2
    except OSError as exc:  # the file system failed during the run
        _error(args.command, exc)
        return 1
    return 0


def _merge(args) -> int:
    """``danceestim sweep --merge [SHARD_FOLDER ...] --out OUT``: the config is the shards'."""
    if args.shard is not None:
        _error("sweep", "--merge joins shards, --shard runs one: give one of them")
        return 2
    if args.overrides or args.seed is not None:
        _error("sweep", "--merge takes the config from the shards' config.json: drop --set and --seed")
        return 2
    with INTERRUPTS.deferred():
        from danceestim.experiments import settings, sweep
    folders = args.merge or sweep.find_shards(args.out)
    if not folders:
        _error("sweep", f"--merge: no shard folders given and none ({sweep.SHARD_FOLDERS}) in {args.out}")
        return 2
    cfg = None
    try:
        cfg, _ = sweep.load_shards(folders)  # the shards' config (merge_shards checks them all again)
        if args.show_config:
            return settings.print_config(cfg)
        summary = sweep.merge_shards(folders, args.out, progress=not args.no_progress, fresh=args.fresh)
        print(json.dumps(summary, indent=2))
    except (KeyboardInterrupt, Terminated) as exc:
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
    sys.exit(main(program=True))
