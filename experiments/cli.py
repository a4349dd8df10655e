"""Command line: ``danceestim paper`` (the paper's experiment), ``danceestim sweep``, the data
commands ``danceestim simulate | fit | evaluate`` (:mod:`experiments.userdata`: simulated dances
in any format of ``danceestim.io``, the Step Estimator fitted on recordings, a fitted model
evaluated on recordings) and ``danceestim demo`` (a smoke test of the HMM engine).

``paper``, ``sweep``, ``simulate`` and ``fit`` accept ``--set key=value`` overrides of their
frozen configs (``experiments.configs``, ``experiments.userdata``), e.g. ``--set hmm.n_mix=3
--set sim.test_trials=5``; ``--show-config`` prints the resolved config and exits,
``--list-keys`` lists every key with its value and meaning. ``danceestim COMMAND --help``
documents every option, with examples. The CLI gives JAX one host device per CPU core (set
before JAX starts) so the simulator can split rollouts over the cores.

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
system error during the run (disk full ...) exits with status 1. The data commands follow the
same rules (a missing file, a model that does not fit the data or whose sidecar is corrupted,
empty data, an output that is one of the command's inputs or would replace another kind of
file, an output name that does not fit its format: status 2) and start over when run again
(their outputs are written whole at the end; Ctrl-C says so). A seed is an integer in
0..2**32 - 1 (the random key keeps its low 32 bits).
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


_FORMATS = ("npz", "rosbag", "parquet", "csv")  # danceestim.io.FORMATS (checked by the tests; io is imported lazily)
DATA_COMMANDS = ("simulate", "fit", "evaluate")

_EPILOG = """\
commands:
  paper      the paper's experiment (simulate, train every method, Tables I-II, Figs. 11-13), ~1 min
  sweep      the hyperparameter grid (kappa, L, M, N, T_effective, ...), ~1 min at the defaults
  simulate   simulated dances for other tools (npz, ROS bags, Parquet or CSV)
  fit        train the HMM step estimator on recordings (any format simulate writes, or a robot's ROS bags)
  evaluate   a fitted model on recordings: Tables I-II per subject and sequence, Fig. 11
  demo       a smoke test of the HMM engine alone (no simulator), 10-30 s
  calibrate  search subject C's leader parameters with the simulator and the estimator in the loop

examples:
  danceestim paper --set sim.subjects=A,C --set sim.test_trials=5
  danceestim paper --list-keys            every --set key with its default and meaning
  danceestim sweep --set kappa=1,2 --set n_last=1,4 --set sim.train_trials=5
  danceestim simulate --out dances --format csv --set sim.subjects=A --set sim.train_trials=3
  danceestim fit --data dances --out model.npz --by-subject
  danceestim evaluate --model model.npz --data test.npz --out results/eval

Run 'danceestim COMMAND --help' for a command's options. Every error is one line on stderr, exit status 2
(a file system failure during a run: 1; Ctrl-C / SIGTERM: what was saved, status 130 / 143).
"""

_SET_HELP = ("override one config key (repeatable): dotted keys reach into sections (hmm.n_mix=3), tuples take "
             "comma lists (sim.subjects=A,C), booleans true/false; checked before anything runs. "
             "--list-keys lists every key")
_SHOW_HELP = "print the resolved config (defaults, then --set and --seed) as JSON and exit"
_KEYS_HELP = "list every key --set takes, with its value (the default unless --set changes it) and meaning, and exit"
_PROGRESS_HELP = "no progress bars (for logs and batch jobs)"
_SEED_HELP = "the seed (the same as --set seed=N); the same seed and config give the same results bit for bit"
_CACHE_HELP = ("do not keep compiled programs between runs (by default in $XDG_CACHE_HOME/danceestim/jax or "
               "~/.cache/danceestim/jax; JAX_COMPILATION_CACHE_DIR picks another folder)")


def _command(sub, name: str, help: str, description: str, examples: str):
    """A subcommand whose description is wrapped and whose epilog (the examples) is kept as written."""
    import textwrap

    return sub.add_parser(name, help=help, description=textwrap.fill(description, 100),
                          epilog="examples:\n" + examples, formatter_class=argparse.RawDescriptionHelpFormatter)


def _config_options(p, *, seed: bool = True) -> None:
    if seed:
        p.add_argument("--seed", type=int, default=None, help=_SEED_HELP)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=_SET_HELP)
    p.add_argument("--show-config", action="store_true", help=_SHOW_HELP)
    p.add_argument("--list-keys", action="store_true", help=_KEYS_HELP)


def _ros_options(p) -> None:
    g = p.add_argument_group("reading the data (ROS bags: one dance per bag; --data a .bag/.mcap/.db3 file, a "
                             "rosbag2 folder or a folder of bags)")
    g.add_argument("--wrench-topic", default=None, metavar="TOPIC",
                   help="the F/T topic, geometry_msgs/msg/WrenchStamped timed by its header stamps "
                        "(ROS bags; default /ft_sensor/wrench)")
    g.add_argument("--step-topic", default=None, metavar="TOPIC",
                   help="the step-label topic, std_msgs/msg/String: a step name (CCL, CCR, NT, RT, ST) at each "
                        "step's start, END after the last (ROS bags; default /dance/step)")
    g.add_argument("--rate", dest="rate_hz", type=float, default=None, metavar="HZ",
                   help="the sample rate: ROS bags block-average the wrench stream to it (the sensor rate must be "
                        "an integer multiple; default 100); CSV/Parquet tables check their t column against it "
                        "(default: inferred from t); not for .npz")
    g.add_argument("--subject", default=None, metavar="NAME",
                   help="the leader's name for every bag (ROS bags; default: the name the bag's /dance/info "
                        "carries, as danceestim simulate writes it, else 'subject')")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="danceestim", description="HMM dance step estimation from robot F/T data "
                                 "(Takeda, Hirata and Kosuge 2007): experiments, simulated data, fitting and "
                                 "evaluating on recordings", epilog=_EPILOG,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = _command(sub, "paper", "the paper's experiment on the default subjects (Tables I-II, Figs. 11-13)",
                 "The paper's experiment: simulate training and test dances of each subject, train every method "
                 "(HMM, HMM + MMI fine-tuning, NN and threshold-rule baselines), estimate every test transition; "
                 "Tables I and II (CSV, Markdown, printed), results.json and figures in --out. About 50 s on 2 "
                 "CPU cores at the defaults. A rerun or resumed run of the same config reuses the simulated dances.",
                 "  danceestim paper\n"
                 "  danceestim paper --seed 3 --set hmm.n_mix=3 --set sim.test_trials=5 --out results/m3\n"
                 "  danceestim paper --closed-loop --set sim.subjects=A,C\n"
                 "  danceestim paper --list-keys      (every --set key: seed, sim.*, hmm.*, nn.*, rules.*, ...)\n")
    p.add_argument("--out", default="results/paper", help="output folder (default results/paper)")
    _config_options(p)
    p.add_argument("--no-progress", action="store_true", help=_PROGRESS_HELP)
    p.add_argument("--fresh", action="store_true", help="delete the outputs of an earlier paper run in --out first "
                   "(a folder holding a run with other settings is refused otherwise)")
    p.add_argument("--closed-loop", action="store_true",
                   help="also dance the test closed loop: the robot executes each method's online decisions "
                        "(halt and recover modes; the same as --set closed_loop=true)")
    s = _command(sub, "sweep", "grid over kappa, L, M, N, T_effective (and a population)",
                 "A hyperparameter grid on validation dances (seed 1): every combination of the grid keys kappa, "
                 "n_last, n_mix, n_segments (or n_states) and t_effective per subject, plus the NN's STOP/mistake "
                 "trade-off; cells.csv, heat maps, summary.json. About a minute at the defaults (720 cells per "
                 "subject); an interrupted sweep resumes, a changed grid keeps the cells both grids share.",
                 "  danceestim sweep\n"
                 "  danceestim sweep --set kappa=1,2 --set n_last=1,4 --set sim.train_trials=5     (a small grid)\n"
                 "  danceestim sweep --set n_states=4,6,8 --set population=12\n"
                 "  danceestim sweep --shard 2/4 ...   then   danceestim sweep --merge\n"
                 "  danceestim sweep --list-keys\n")
    s.add_argument("--out", default=None,
                   help=f"output folder (default {SWEEP_OUT}; with --shard I/N: {SWEEP_OUT}/shard-I-of-N)")
    _config_options(s)
    s.add_argument("--no-progress", action="store_true", help=_PROGRESS_HELP)
    s.add_argument("--fresh", action="store_true", help="delete the outputs of an earlier sweep in --out first "
                   "(otherwise a sweep of the same settings resumes there and one of other settings is refused)")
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
    m = _command(sub, "simulate", "simulated dances for other tools (npz, ROS bags, Parquet, CSV)",
                 "Simulate the dances danceestim paper trains (--split train: each paper sequence sim.train_trials "
                 "times) or tests on (--split test: sim.test_trials times) for the seed, bit for bit, and write them "
                 "with danceestim.io: npz (one file), rosbag (a folder of bags: WrenchStamped on /ft_sensor/wrench, "
                 "step labels on /dance/step), parquet or csv (a folder with samples and steps tables). "
                 "danceestim fit / evaluate read every format back. 20-60 s on 2 CPU cores for a few trials, under "
                 "a minute and a half at the defaults, most of it compiling MJX once (a rerun loads it from the "
                 "compilation cache).",
                 "  danceestim simulate --out train.npz --format npz\n"
                 "  danceestim simulate --out test.npz --format npz --split test\n"
                 "  danceestim simulate --out dances --format csv --set sim.subjects=A,C --set sim.train_trials=5\n"
                 "  danceestim simulate --out bags --format rosbag --set sim.subjects=C --seed 7\n"
                 "  danceestim simulate --list-keys\n")
    m.add_argument("--out", default=None,
                   help="where to write (required): a file ending in .npz for npz (e.g. train.npz; an existing "
                        "one only if it holds dances), a folder otherwise")
    m.add_argument("--format", dest="fmt", default=None, metavar="{" + ",".join(_FORMATS) + "}",
                   help="the file format (default: npz when --out ends with .npz)")
    m.add_argument("--split", choices=("train", "test"), default=None,
                   help="the paper run's training dances (default) or its test dances (same as --set split=...)")
    _config_options(m)
    m.add_argument("--no-progress", action="store_true", help=_PROGRESS_HELP)
    f = _command(sub, "fit", "train the HMM step estimator on recordings",
                 "Train the paper's HMM step estimator (12 left-to-right GMM-HMMs, one per waltz transition) on "
                 "recorded dances in any format danceestim.io reads (an .npz dataset, ROS bag(s), a folder with "
                 "samples.{csv,parquet} and steps.{csv,parquet}), pooled over the leaders or one model set per "
                 "leader (--by-subject). Saves the model atomically (StepEstimator.save; load it with "
                 "StepEstimator.load) and MODEL.json beside it, e.g. model.npz.json (the leaders' names, the "
                 "recording rate); prints one line: subjects, dances, transitions, train log-likelihood. Every "
                 "transition needs at least hmm.n_mix dances.",
                 "  danceestim fit --data train.npz --out model.npz\n"
                 "  danceestim fit --data dances --out model.npz --by-subject --set hmm.n_mix=3\n"
                 "  danceestim fit --data robot.bag --out model.npz --subject alice --rate 100\n"
                 "  danceestim fit --list-keys        (the hmm.* keys)\n")
    f.add_argument("--data", default=None,
                   help="the recordings (required): an .npz dataset, ROS bag(s) or a folder of tables")
    f.add_argument("--out", default=None,
                   help="the model file to write (required; e.g. model.npz), replaced atomically; neither the "
                        "--data nor inside its folder, and an existing file only if it is a model")
    f.add_argument("--by-subject", action="store_true",
                   help="one model set per leader (the paper's protocol); evaluate then needs the same leaders. "
                        "Default: one pooled set for everyone")
    _config_options(f, seed=False)
    f.add_argument("--no-progress", action="store_true", help=_PROGRESS_HELP)
    _ros_options(f)
    e = _command(sub, "evaluate", "a fitted model on recordings: Tables I-II, Fig. 11",
                 "Estimate every step transition of the recordings with a model from danceestim fit and write "
                 "Tables I and II per subject and step sequence (success / STOP / mistake counts and rates, "
                 "method 1 = transitions, method 2 = whole dances; CSV + Markdown), results.json and the Fig. 11 "
                 "outcome grid per subject (fig11_<subject>.png) to --out, and print the tables. The sequences "
                 "are the distinct step sequences of the data (the paper's by name, others by their steps). A "
                 "per-subject model needs models for every leader of the data (an unknown leader is an error: "
                 "fit a pooled model for new leaders). A rerun into the same folder replaces the evaluation.",
                 "  danceestim evaluate --model model.npz --data test.npz --out results/eval\n"
                 "  danceestim evaluate --model model.npz --data dances --out results/k5 --kappa 5 --n-last 2\n"
                 "  danceestim evaluate --model model.npz --data robot.bag --out results/robot --subject alice\n")
    e.add_argument("--model", default=None,
                   help="the model (required): a file written by danceestim fit (or StepEstimator.save)")
    e.add_argument("--data", default=None,
                   help="the recordings (required): an .npz dataset, ROS bag(s) or a folder of tables")
    e.add_argument("--out", default=None,
                   help="output folder (required; created; an earlier evaluation there is replaced)")
    e.add_argument("--kappa", type=float, default=None, metavar="K",
                   help="the Evaluator's threshold kappa >= 1: STOP unless the best step is K times as likely as "
                        "the second (default: the model's hmm.kappa)")
    e.add_argument("--n-last", type=int, default=None, metavar="L",
                   help="L, the last states of each model whose probability counts, 1..N (default: the model's "
                        "hmm.n_last)")
    e.add_argument("--no-progress", action="store_true", help=_PROGRESS_HELP)
    _ros_options(e)
    d = _command(sub, "demo", "a smoke test of the HMM engine alone (no simulator), 10-30 s",
                 "Train 12 GMM-HMMs (3 mixture components, 20 Baum-Welch iterations, one compiled call) on "
                 "generated noisy curves, score 50 fresh windows per model against all 12 and report the argmax "
                 "accuracy (close to 1); writes OUT/demo.json. A quick check that JAX and the engine work on this "
                 "machine, without MuJoCo: 10-30 s on 2 CPU cores, mostly compiling (a rerun loads the compiled "
                 "programs from the compilation cache: under 10 s).",
                 "  danceestim demo\n  danceestim demo --out /tmp/demo --seed 3\n")
    d.add_argument("--out", default="results/demo", help="output folder for demo.json (default results/demo)")
    d.add_argument("--seed", type=int, default=0, help="seed of the generated data (default 0)")
    for cmd in (p, s, m, f, e, d):
        cmd.add_argument("--no-compile-cache", action="store_true", help=_CACHE_HELP)
    # listed here for the help; `danceestim calibrate ARGS` runs experiments.calibrate.main(ARGS)
    # before this parser sees them (its options are its own: danceestim calibrate --help)
    sub.add_parser("calibrate", help="fit subject C's leader to the paper's evidence (Fy ranges, rates); "
                   "see danceestim calibrate --help", add_help=False)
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


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    if argv[:1] == ["calibrate"]:  # its own options and output (experiments/calibrate.py)
        from danceestim.experiments import calibrate

        return calibrate.main(argv[1:])
    args = _parser().parse_args(argv)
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
        _compile_cache(args)
        from danceestim.experiments import demo

        demo.main(["--out", args.out, "--seed", str(args.seed)])
        return 0
    resume = "danceestim " + shlex.join([a for a in argv if a != "--fresh"])
    again = "rerun with" if args.command in DATA_COMMANDS else "resume with"  # the data commands start over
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
        note = (_saved_note(args.command, cfg, args.out, getattr(args, "shard_spec", None))
                if cfg is not None or (args.command in DATA_COMMANDS and getattr(exc, "started", False))
                else f"nothing saved yet in {args.out}")
        print(f"{what}: {note}; {again}: {resume}", file=sys.stderr, flush=True)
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
    if args.list_keys:
        return _list_keys(args.command, cfg)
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


def _list_keys(command: str, cfg) -> int:
    from danceestim.experiments import userdata

    try:
        print(f"# danceestim {command}: the keys of --set KEY=VALUE, each with its value (the default unless --set "
              f"changed it) and meaning")
        print(userdata.format_keys(cfg), flush=True)
    except BrokenPipeError:  # piped into head: not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def _data_command(args, configs) -> int:
    """``danceestim simulate | fit | evaluate`` (:mod:`experiments.userdata`)."""
    with _INTERRUPTS.deferred():
        from danceestim.experiments import userdata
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
            print(json.dumps(configs.to_dict(cfg), indent=2))
            return 0
        if args.list_keys:
            return _list_keys(args.command, cfg)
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
    except (KeyboardInterrupt, _Terminated) as exc:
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
