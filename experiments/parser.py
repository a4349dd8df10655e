"""The command line's parser: every command's options, help and examples (``danceestim --help``,
``danceestim COMMAND --help``), built by :func:`build_parser`; :func:`calibrate_parser` is the
same ``calibrate`` command alone (``python -m danceestim.experiments.calibrate``).

Every command that runs a config takes ``--set KEY=VALUE``, ``--show-config`` and
``--list-keys`` (:func:`config_options`).

Imports: the standard library and ``experiments.calibrate_config`` (the calibration's defaults)
only, so that ``--help`` answers without loading NumPy or JAX; the formats of ``--format``
(``danceestim.io.FORMATS``) are read when a help or usage text shows them.
"""

from __future__ import annotations

import argparse
import textwrap

__all__ = ["build_parser", "calibrate_parser", "config_options", "SWEEP_OUT"]

SWEEP_OUT = "results/sweep"
"""The sweep's output folder unless ``--out`` is given (with ``--shard I/N``: a shard folder in it)."""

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
    return sub.add_parser(name, help=help, description=textwrap.fill(description, 100),
                          epilog="examples:\n" + examples, formatter_class=argparse.RawDescriptionHelpFormatter)


def config_options(p, *, seed: bool = True, show_help: str = _SHOW_HELP) -> None:
    """``--set``, ``--show-config``, ``--list-keys`` (and ``--seed`` unless ``seed`` is False):
    the options of every command that runs a config."""
    if seed:
        p.add_argument("--seed", type=int, default=None, help=_SEED_HELP)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=_SET_HELP)
    p.add_argument("--show-config", action="store_true", help=show_help)
    p.add_argument("--list-keys", action="store_true", help=_KEYS_HELP)


class _Formats:
    """The ``--format`` metavar, ``{npz,rosbag,parquet,csv}``: ``danceestim.io.FORMATS``, imported
    (with JAX) only when a help or usage text shows it."""

    def __str__(self) -> str:
        from danceestim.io import FORMATS

        return "{" + ",".join(FORMATS) + "}"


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


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command (``danceestim COMMAND ...``)."""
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
    config_options(p)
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
    config_options(s)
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
    fmt = m.add_argument("--format", dest="fmt", default=None, metavar="FORMAT",
                         help="the file format (default: npz when --out ends with .npz)")
    fmt.metavar = _Formats()  # after add_argument, which formats the metavar once to check it
    m.add_argument("--split", choices=("train", "test"), default=None,
                   help="the paper run's training dances (default) or its test dances (same as --set split=...)")
    config_options(m)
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
    config_options(f, seed=False)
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
    c = sub.add_parser("calibrate", help="fit subject C's leader to the paper's evidence (Fy ranges, rates); "
                       "see danceestim calibrate --help", **_CALIBRATE)
    _calibrate_options(c)
    return ap


_CALIBRATE_EPILOG = """\
examples:
  danceestim calibrate                          the recorded calibration (~12 min on 2 cores), results/calibration/
  danceestim calibrate --out /tmp/cal           elsewhere; rerun the same command to resume after an interrupt
  danceestim calibrate --coarse 8 --refine 4 --refine-sigma 0.1 --final 2 --final-seeds 1 --final-replicates 2
                                                a small search (minutes)
  danceestim calibrate --set coarse=8 --show-config
                                                the settings a run would use, as JSON (nothing runs)
  danceestim calibrate --list-keys              every setting with its value and meaning
  danceestim calibrate --fresh                  start over in a folder holding another calibration

Prints the residual table (C: paper vs simulated on --report-seed) and the calibrated
sim.Subject literal (calibration.json "subject_literal"): paste it into sim/human.py's
SUBJECTS to make it the default C.
"""

_CALIBRATE = dict(description="Calibrate the simulated novice C (simulator and estimators in the loop) against the "
                  "paper's Fy ranges and rates.", epilog=_CALIBRATE_EPILOG,
                  formatter_class=argparse.RawDescriptionHelpFormatter)


def _calibrate_options(p) -> None:
    """The options of ``danceestim calibrate``: each option that names a setting of
    :class:`~experiments.calibrate_config.CalibrationConfig` is that setting (None unless given;
    ``--set`` takes any of them)."""
    from danceestim.experiments.calibrate_config import CalibrationConfig

    d = CalibrationConfig()
    p.add_argument("--out", default="results/calibration", help="output folder (default: %(default)s)")
    p.add_argument("--seed", type=int, help=f"calibration seed (default: {d.seed})")
    p.add_argument("--report-seed", type=int, help=f"seed of the report (default: {d.report_seed})")
    p.add_argument("--coarse", type=int, help=f"Latin-hypercube candidates (default: {d.coarse})")
    p.add_argument("--refine", type=int, nargs="*", help=f"candidates per refinement round (default: {list(d.refine)})")
    p.add_argument("--refine-sigma", type=float, nargs="*",
                   help=f"their perturbation in the unit cube, per round (default: {list(d.refine_sigma)})")
    p.add_argument("--parents", type=int, help=f"best candidates refined (default: {d.parents})")
    p.add_argument("--loop-test-trials", type=int,
                   help=f"test trials per sequence in the loop (default: {d.loop_test_trials})")
    p.add_argument("--loop-train-trials", type=int,
                   help=f"training trials per sequence in the loop (default: {d.loop_train_trials})")
    p.add_argument("--loop-replicates", type=int,
                   help=f"paper runs per candidate in the loop (default: {d.loop_replicates})")
    p.add_argument("--final", type=int, help=f"finalists (default: {d.final})")
    p.add_argument("--final-seeds", type=int, help=f"keys per finalist (default: {d.final_seeds})")
    p.add_argument("--final-replicates", type=int,
                   help=f"paper runs per finalist and key (default: {d.final_replicates})")
    p.add_argument("--train-trials", type=int, help=f"paper's training trials (default: {d.train_trials})")
    p.add_argument("--test-trials", type=int, help=f"paper's test trials (default: {d.test_trials})")
    p.add_argument("--chunk-size", type=int, help=f"worlds per compiled call (default: {d.chunk_size})")
    config_options(p, seed=False, show_help="print the resolved settings (defaults, then --set, then the options "
                   "above) as JSON and exit")
    p.add_argument("--fresh", action="store_true", help="start over in --out")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--no-compile-cache", action="store_true", help=_CACHE_HELP)


def calibrate_parser() -> argparse.ArgumentParser:
    """``danceestim calibrate`` alone: the options of the CLI's ``calibrate`` command."""
    p = argparse.ArgumentParser(prog="danceestim calibrate", **_CALIBRATE)
    _calibrate_options(p)
    return p
