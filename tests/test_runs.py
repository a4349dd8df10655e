"""Runs that never mix old and new work, reject bad input before working, survive faults.

The end-to-end tests run a minimal sweep (``helpers.MINI_SWEEP``) and compare every result
with one uninterrupted reference run (module fixture, in this process). The CLI runs in a
subprocess (``python -m danceestim.experiments.cli``) where the process is the point: a SIGKILL,
a Ctrl-C, a lock held by another process, a fresh process's compilation cache; everything else
(resuming, refusals, ``--fresh``, a changed grid) calls ``cli.main`` in this process. The
subprocesses share this process's compilation cache and its one host device
(tests/conftest.py), so they load the programs the reference run compiled.
"""

import csv
import dataclasses
import json
import os
import pathlib
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from helpers import MINI_SWEEP, MINI_SWEEP_GROUP, TEST_XLA_CODEGEN, assert_parquet_copies

from danceestim.data import Dataset
from danceestim.experiments import cli, configs, paper, runs, sweep

REPO = pathlib.Path(__file__).resolve().parent.parent

MINI = MINI_SWEEP
TIMEOUT = 600
# The tests of the module-scoped reference run and the sharded sweeps of
# tests/test_sweep_shards.py are one pytest-xdist group (``--dist loadgroup``, pyproject): one
# worker runs the reference once, and the shards load the programs it compiled.
SHARES_REFERENCE = pytest.mark.xdist_group(MINI_SWEEP_GROUP)
ONE_DEVICE = ("--xla_force_host_platform_device_count=1 --xla_cpu_enable_concurrency_optimized_scheduler=false "
              + TEST_XLA_CODEGEN)


@pytest.fixture(scope="module")
def env():
    """The environment of the CLI processes: this process's (the test run's compilation cache)
    with its one host device, so they build the programs this process built and load them."""
    return dict(os.environ, XLA_FLAGS=ONE_DEVICE, PYTHONUNBUFFERED="1")


def _cmd(args):
    return [sys.executable, "-m", "danceestim.experiments.cli", *map(str, args)]


def _run(env, args) -> subprocess.CompletedProcess:
    return subprocess.run(_cmd(args), env=env, cwd=REPO, capture_output=True, text=True, timeout=TIMEOUT)


def _start(env, args) -> subprocess.Popen:
    """The CLI started as from a terminal's shell: SIGINT and SIGTERM at their defaults. A child
    inherits an ignored SIGINT (this process ignores it when pytest itself was started in the
    background, ``cmd &`` in a script), and the CLI keeps a signal its parent ignored ignored,
    as under ``nohup``; so the dispositions are reset around the spawn (not in a
    ``preexec_fn``: that forces ``fork`` in a process running JAX)."""
    saved = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        return subprocess.Popen(_cmd(args), env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    finally:
        signal.signal(signal.SIGINT, saved[0] if saved[0] is not None else signal.default_int_handler)
        signal.signal(signal.SIGTERM, saved[1] if saved[1] is not None else signal.SIG_DFL)


def _wait_for(path: pathlib.Path, proc: subprocess.Popen, timeout=TIMEOUT) -> None:
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, f"the run ended before {path.name} appeared: {proc.communicate()}"
        assert time.monotonic() - t0 < timeout, f"{path} never appeared"
        time.sleep(0.05)


def _lines(path: pathlib.Path) -> list[str]:
    return path.read_text().splitlines()[1:]


def _snapshot(folder: pathlib.Path) -> dict:
    """Every file's bytes, except the lock (a refused run may clear a dead run's lock)."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.name != runs.LOCK_NAME}


def _one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("reference") / "sweep"
    assert cli.main(["sweep", "--out", str(out)] + MINI) == 0
    assert len(_lines(out / "cells.csv")) == 2 * 2 * 2 * 2  # subject x kappa x L x T, one M, one T_eff
    return out


def _copy_dances(ref: pathlib.Path, out: pathlib.Path) -> None:
    """The reference's dances copied into ``out`` (recognised by the fingerprint they carry):
    a run there starts at the grid."""
    out.mkdir(parents=True)
    for name in ("train.npz", "test.npz"):
        shutil.copy(ref / name, out / name)


def _assert_same_results(out: pathlib.Path, ref: pathlib.Path) -> None:
    cells = _lines(out / "cells.csv")
    assert len(cells) == len(set(cells))  # no cell written twice
    assert set(cells) == set(_lines(ref / "cells.csv"))  # no cell lost, same numbers
    assert (out / "nn_tradeoff.csv").read_text() == (ref / "nn_tradeoff.csv").read_text()
    for name in ("train.npz", "test.npz"):
        assert runs.dataset_fingerprint(out / name) == runs.dataset_fingerprint(ref / name)
    assert json.loads((out / "config.json").read_text()) == json.loads((ref / "config.json").read_text())
    assert not (out / runs.LOCK_NAME).exists()
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
    assert_parquet_copies(out, ["cells", "nn_tradeoff"])  # written again from the resumed run's final CSVs


# ---------------------------------------------------------------------------- faults
def _n_cells(out: pathlib.Path) -> int:
    try:
        return (out / "cells.csv").read_text().count("\n")
    except FileNotFoundError:
        return 0


@SHARES_REFERENCE
@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_equals_uninterrupted(env, reference, tmp_path):
    """Three SIGKILLs (no cleanup at all: a power cut for the files), each a seeded random delay
    after the run reached a later stage, so they land in different stages whatever the machine's
    speed: simulating the dances, fitting the first group, and once a group's rows are written
    (the next group, the NN trade-off, the figures). A run in this process resumes."""
    out = tmp_path / "sweep"
    rng = np.random.default_rng(20240611)
    stages = (lambda n0: (out / "run.json").exists(), lambda n0: (out / "cells.csv").exists(),
              lambda n0: _n_cells(out) > max(n0, 1))
    for reached in stages:
        n0 = _n_cells(out)
        proc = _start(env, ["sweep", "--out", out] + MINI)
        while not reached(n0) and proc.poll() is None:
            time.sleep(0.02)
        assert proc.poll() is None, f"the run ended before the stage: {proc.communicate()}"
        time.sleep(rng.uniform(0.0, 1.5))
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=TIMEOUT)
    assert cli.main(["sweep", "--out", str(out)] + MINI) == 0  # resumes: takes over the dead run's lock
    _assert_same_results(out, reference)


@SHARES_REFERENCE
@pytest.mark.slow
def test_ctrl_c_one_line_exit_130_and_resume(env, reference, tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["sweep", "--out", out] + MINI
    _copy_dances(reference, out)  # the run starts at the grid
    proc = _start(env, args)
    try:
        _wait_for(out / "run.json", proc)  # written once the run holds the folder's lock
        # a second run into the folder in use is refused, before any work
        assert cli.main(["sweep", "--out", str(out)] + MINI) == 2
        err = _one_line(capsys.readouterr().err)
        assert "in use by another run" in err and f"pid {proc.pid}" in err
        _wait_for(out / "cells.csv", proc)  # fitting the first group
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    line = _one_line(stderr)
    assert line.startswith("interrupted: ") and f"saved in {out}" in line
    assert line.endswith("resume with: danceestim " + " ".join(map(str, args)))
    assert not (out / runs.LOCK_NAME).exists()  # released on Ctrl-C
    assert cli.main([str(a) for a in args]) == 0
    _assert_same_results(out, reference)


@pytest.mark.slow
def test_interrupt_while_starting_is_one_line_too(env, tmp_path):
    """Ctrl-C (or SIGTERM) while the modules still import: one line, status 130 (143), no traceback,
    and never lost (a KeyboardInterrupt raised in a gc callback or a C extension's import)."""
    out = tmp_path / "sweep"
    for delay, sig, status in ((0.3, signal.SIGINT, 130), (1.0, signal.SIGINT, 130), (0.6, signal.SIGTERM, 143)):
        proc = _start(env, ["sweep", "--out", out] + MINI)
        time.sleep(delay)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode == status, stderr
        assert "nothing saved yet" in _one_line(stderr) and "resume with: danceestim sweep" in stderr
    assert not (out / "train.npz").exists()


@SHARES_REFERENCE
@pytest.mark.slow
def test_stale_run_refused_then_fresh(reference, tmp_path, capsys):
    # the reported case: a run that died half-way (seed 7, 3 trials) left a dance cache behind:
    # its run record (as its start writes it), its training dances (carrying its fingerprint)
    # and its lock (a dead pid)
    out = tmp_path / "sweep"
    out.mkdir()
    other = configs.apply_overrides(configs.default_sweep_config(),
                                    [MINI[i + 1] for i, a in enumerate(MINI) if a == "--set"]
                                    + ["seed=7", "sim.train_trials=3"])
    arts = sweep.prepare(other, out, str(out), fresh=False)
    ds = Dataset.load(reference / "train.npz")
    dataclasses.replace(ds, meta={**ds.meta, "fingerprint": arts["train.npz"].fingerprint}).save(out / "train.npz")
    (out / runs.LOCK_NAME).write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname(), "start": None,
                                                  "token": "dead", "since": "2024-01-01T00:00:00"}))
    before = _snapshot(out)
    assert cli.main(["sweep", "--out", str(out)] + MINI) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"{out} holds a run with seed=7, sim.train_trials=3; this run has seed=1, sim.train_trials=2" in err
    assert "--fresh" in err
    assert _snapshot(out) == before  # nothing changed on disk
    # a complete run with other settings: refused too, untouched
    done = tmp_path / "done"
    shutil.copytree(reference, done)
    before = _snapshot(done)
    for extra, differs in ((["--seed", "7"], "seed=1; this run has seed=7"),
                           (["--set", "sim.train_trials=3"], "sim.train_trials=2; this run has sim.train_trials=3"),
                           (["--set", "hmm.n_iter=3"], "hmm.n_iter=2; this run has hmm.n_iter=3")):
        assert cli.main(["sweep", "--out", str(done)] + MINI + extra) == 2
        assert differs in _one_line(capsys.readouterr().err)
        assert _snapshot(done) == before
    # --fresh starts over (the dead run's dances would be refused: their fingerprint differs);
    # the result is the same as in a fresh folder
    assert cli.main(["sweep", "--out", str(out), "--fresh"] + MINI) == 0
    _assert_same_results(out, reference)


@SHARES_REFERENCE
@pytest.mark.slow
def test_changed_grid_keeps_shared_cells(reference, tmp_path):
    out = tmp_path / "sweep"
    shutil.copytree(reference, out)
    grid = MINI + ["--set", "kappa=1,3", "--set", "n_segments=4"]  # kappa 2 and T = 5 gone, kappa 3 new
    assert cli.main(["sweep", "--out", str(out)] + grid) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cells"] == summary["cells_done"] == 8 and summary["cells_reused"] == 4
    rows = list(csv.DictReader((out / "cells.csv").read_text().splitlines()))
    assert sorted((r["subject"], r["kappa"], r["n_last"], r["n_segments"]) for r in rows) == sorted(
        (s, k, l_, "4") for s in "AC" for k in ("1.0", "3.0") for l_ in "12")
    shared = {line for line in _lines(reference / "cells.csv")
              if line.split(",")[1] == "1.0" and ",4,4,0.3," in line}
    assert len(shared) == 4 and shared <= set(_lines(out / "cells.csv"))  # kept as they were
    nn = list(csv.DictReader((out / "nn_tradeoff.csv").read_text().splitlines()))
    assert [(r["subject"], r["kappa"]) for r in nn] == [("A", "1.0"), ("A", "3.0"), ("C", "1.0"), ("C", "3.0")]
    assert json.loads((out / "config.json").read_text())["kappa"] == [1.0, 3.0]
    for f in ("heat_kappa_L_A.png", "heat_M_N_A.png", "tradeoff_stop_mistake.png"):
        assert (out / f).stat().st_size > 0
    # dances copied into a new folder (as benchmarks/sweep.py does) are recognised by the
    # fingerprint they carry and reused, with no run record beside them
    copied = tmp_path / "copied"
    copied.mkdir()
    for name in ("train.npz", "test.npz"):
        shutil.copy(reference / name, copied / name)
    cfg = configs.apply_overrides(configs.default_sweep_config(),
                                  [grid[i + 1] for i, a in enumerate(grid) if a == "--set"])
    arts = sweep.prepare(cfg, copied, str(copied), fresh=False)
    ds = runs.cached_dataset(copied, arts["train.npz"], lambda: pytest.fail("simulated again"))
    assert ds.meta["fingerprint"] == runs.dataset_fingerprint(reference / "train.npz")


# ---------------------------------------------------------------------------- the compilation cache
def _cache_env(xdg: pathlib.Path, **extra) -> dict:
    """The CLI's own environment: no explicit JAX cache settings, the user cache in ``xdg``."""
    e = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE"))}
    e.update(XDG_CACHE_HOME=str(xdg), PYTHONUNBUFFERED="1", **extra)
    e["XLA_FLAGS"] = ("--xla_force_host_platform_device_count=2 --xla_cpu_enable_concurrency_optimized_scheduler=false "
                      + TEST_XLA_CODEGEN)
    return e


def _compiles(out: pathlib.Path) -> dict:
    return json.loads((out / "summary.json").read_text())["compiles"]


@SHARES_REFERENCE
@pytest.mark.slow
def test_cli_compile_cache_is_private_reused_and_optional(reference, tmp_path):
    args = MINI + ["--set", "n_segments=4"]
    xdg = tmp_path / "xdg"
    for name in ("first", "second"):  # the same work (the grid, the NN, the figures) in a new process and folder
        _copy_dances(reference, tmp_path / name)
        r = _run(_cache_env(xdg), ["sweep", "--out", tmp_path / name] + args)
        assert r.returncode == 0, r.stderr
    cache = xdg / "danceestim" / "jax"
    assert stat.S_IMODE(cache.stat().st_mode) == stat.S_IMODE(cache.parent.stat().st_mode) == 0o700
    assert any(cache.iterdir())
    first, second = _compiles(tmp_path / "first"), _compiles(tmp_path / "second")
    assert first["compiled"] > 0 and second["loaded_from_cache"] > 0
    assert second["compiled"] == 0, (first, second)  # compiled once: the second process loads every program
    assert (tmp_path / "first" / "cells.csv").read_text() == (tmp_path / "second" / "cells.csv").read_text()
    # --no-compile-cache: our cache folder is never created (a resumed run: little work; the
    # user cache itself may appear: matplotlib keeps its font list there)
    off = tmp_path / "off"
    r = _run(_cache_env(off), ["sweep", "--out", tmp_path / "second", "--no-compile-cache"] + args)
    assert r.returncode == 0, r.stderr
    assert not (off / "danceestim").exists() and _compiles(tmp_path / "second")["loaded_from_cache"] == 0


@pytest.fixture
def jax_settings(monkeypatch):
    """The JAX settings ``use_compile_cache`` makes, recorded instead of applied (this test
    process keeps its own cache)."""
    made = {}
    monkeypatch.setattr(jax.config, "update", lambda name, value: made.__setitem__(name, value))
    for name in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                 "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"):
        monkeypatch.delenv(name, raising=False)
    return made


def test_compile_cache_rules(jax_settings, monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    folder = tmp_path / "xdg" / "danceestim" / "jax"
    # the default: the user's cache folder, every program stored
    assert cli.use_compile_cache() == str(folder) and folder.is_dir()
    assert jax_settings == {"jax_compilation_cache_dir": str(folder), "jax_persistent_cache_min_compile_time_secs": 0.0,
                            "jax_persistent_cache_min_entry_size_bytes": -1}
    # off: JAX's cache disabled, no folder made
    jax_settings.clear()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "off"))
    assert cli.use_compile_cache(enabled=False) is None
    assert jax_settings == {"jax_enable_compilation_cache": False} and not (tmp_path / "off").exists()
    # an explicit JAX_COMPILATION_CACHE_DIR wins over the default folder (JAX reads it itself)
    jax_settings.clear()
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "explicit"))
    assert cli.use_compile_cache() == str(tmp_path / "explicit")
    assert "jax_compilation_cache_dir" not in jax_settings and not (tmp_path / "off").exists()
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    # a cache folder others can write to is refused: one warning line, the cache stays off
    jax_settings.clear()
    shared = tmp_path / "shared"
    (shared / "danceestim").mkdir(parents=True)
    (shared / "danceestim").chmod(0o777)
    monkeypatch.setenv("XDG_CACHE_HOME", str(shared))
    with pytest.warns(RuntimeWarning) as caught:
        assert cli.use_compile_cache() is None and jax_settings == {}
    assert [str(w.message) for w in caught] == [
        f"compilation cache off: {shared / 'danceestim'} can be written by others (mode 777)"]
    assert not (shared / "danceestim" / "jax").exists()


def test_cache_folder_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.cache_folder() == tmp_path / "xdg" / "danceestim" / "jax"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    for unset in ("", "relative/cache"):  # unset or not absolute: ~/.cache (the XDG rule)
        monkeypatch.setenv("XDG_CACHE_HOME", unset)
        assert cli.cache_folder() == tmp_path / "home" / ".cache" / "danceestim" / "jax"


def test_cache_folder_must_be_private(tmp_path):
    folder = tmp_path / "user-cache" / "danceestim" / "jax"
    assert cli._private_folder(folder) is None  # created: user cache, danceestim and jax, mode 0700
    for f in (folder, folder.parent, folder.parent.parent):
        assert stat.S_IMODE(f.stat().st_mode) == 0o700
    for f, mode in ((folder, 0o770), (folder.parent, 0o702)):
        f.chmod(mode)
        assert cli._private_folder(folder) == f"{f} can be written by others (mode {mode:o})"
        f.chmod(0o700)
    assert cli._private_folder(folder) is None
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert cli._private_folder(a_file / "danceestim" / "jax").startswith("cannot create")


# ---------------------------------------------------------------------------- the lock
_HOLDER = ("import sys, time\n"
           "from experiments.runs import RunLock, FolderBusy\n"
           "while not __import__('os').path.exists(sys.argv[2]): time.sleep(0.01)\n"
           "try:\n"
           "    RunLock(sys.argv[1]).acquire()\n"
           "except FolderBusy:\n"
           "    print('busy', flush=True); sys.exit(0)\n"
           "print('locked', flush=True)\n"
           "time.sleep(float(sys.argv[3]))\n")


def _holders(env, folder, go, n, hold_s):
    return [subprocess.Popen([sys.executable, "-c", _HOLDER, str(folder), str(go), str(hold_s)], env=env, cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(n)]


@pytest.mark.slow
def test_lock_one_run_per_folder(env, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    go = tmp_path / "go"
    procs = _holders(env, out, go, 4, 60)
    try:
        time.sleep(0.5)
        go.touch()  # all four try at once: exactly one gets the lock
        first = [p.stdout.readline().strip() for p in procs]
        assert sorted(first) == ["busy", "busy", "busy", "locked"], [p.stderr.read() for p in procs]
        holder = procs[first.index("locked")]
        for args in (["sweep", "--out", str(out)] + MINI, ["paper", "--out", str(out), "--no-progress"]):
            assert cli.main(args) == 2
            err = _one_line(capsys.readouterr().err)
            assert f"{out} is in use by another run (pid {holder.pid} on {socket.gethostname()}" in err
        assert sorted(p.name for p in out.iterdir()) == [runs.LOCK_NAME]  # nothing else written
    finally:
        for p in procs:
            p.kill()
            p.communicate()
    # the holder was killed: its lock is stale and is taken over
    assert (out / runs.LOCK_NAME).exists()
    with runs.RunLock(out) as lock:
        assert json.loads((out / runs.LOCK_NAME).read_text())["pid"] == os.getpid()
        with pytest.raises(runs.FolderBusy, match="in use by another run"):
            runs.RunLock(out).acquire()
        assert lock.token
    assert not (out / runs.LOCK_NAME).exists()


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_lock_stale_foreign_and_garbled(tmp_path):
    path = tmp_path / runs.LOCK_NAME
    host = socket.gethostname()
    path.write_text(json.dumps({"pid": _dead_pid(), "host": host, "token": "x"}))
    with runs.RunLock(tmp_path):  # dead pid: taken over
        assert json.loads(path.read_text())["token"] != "x"
    assert not path.exists()
    # a live pid that now belongs to a younger process (pid reuse) is stale too
    stat = runs.proc_stat(os.getpid())
    if stat is not None:
        path.write_text(json.dumps({"pid": os.getpid(), "host": host, "start": stat[1] - 1, "token": "x"}))
        with runs.RunLock(tmp_path):
            pass
        assert not path.exists()
    # another host: cannot tell, refused with a hint
    path.write_text(json.dumps({"pid": 1, "host": host + "-elsewhere", "token": "x"}))
    with pytest.raises(runs.FolderBusy, match=f"if that run is gone, delete {path}"):
        runs.RunLock(tmp_path).acquire()
    # a lock being written right now (empty) is respected; an old empty one is not
    path.write_text("")
    with pytest.raises(runs.FolderBusy):
        runs.RunLock(tmp_path).acquire()
    old = time.time() - 60
    os.utime(path, (old, old))
    with runs.RunLock(tmp_path):
        pass
    assert not path.exists()


def test_exception_releases_lock(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with runs.RunLock(tmp_path):
            raise KeyboardInterrupt
    assert not (tmp_path / runs.LOCK_NAME).exists()


# ---------------------------------------------------------------------------- bad input, before any work
@pytest.mark.parametrize("args, message", [
    (["sweep", "--set", "sim.test_trials=0"], "sim.test_trials must be >= 1, got 0"),
    (["paper", "--set", "sim.test_trials=0"], "sim.test_trials must be >= 1, got 0"),
    (["sweep", "--set", "kappa=0.5,2"], "kappa must be >= 1, got 0.5"),
    (["sweep", "--set", "sim.train_trials=2", "--set", "n_mix=1,3"],
     "sim.train_trials = 2 is fewer than the largest n_mix = 3"),
    (["paper", "--set", "sim.train_trials=1", "--set", "hmm.n_mix=1"], "the NN baseline needs at least 2"),
    (["sweep", "--set", "n_last=0"], "n_last must be >= 1, got 0"),
    (["sweep", "--set", "n_last=1,11"], "n_last = 11 is larger than every N in the grid (the largest is 10)"),
    (["paper", "--set", "hmm.n_last=9"], "hmm.n_last must be in 1..8, got 9"),
    (["sweep", "--set", "hmm.n_segments=2.5"], "bad value for 'hmm.n_segments': expected an integer, got '2.5'"),
    (["sweep", "--set", "n_mix='2'"], "bad value for 'n_mix': expected an integer, got \"'2'\""),
    (["paper", "--set", "hmm_mmi_steps=maybe"], "bad value for 'hmm_mmi_steps': expected an integer, got 'maybe'"),
    (["paper", "--set", "hmm.discriminative_steps=5"], "the fine-tuned variant \"hmm_mmi\" takes hmm_mmi_steps"),
    (["paper", "--set", "hmm.kappa=inf"], "bad value for 'hmm.kappa': expected a finite number, got 'inf'"),
    (["sweep", "--set", "t_effective=0.3,1.5"], "t_effective = 1.5 s is longer than 1 s"),
    (["paper", "--set", "hmm.t_effective=0.8", "--set", "hmm.offset=-0.3"], "the windows would not fit the steps"),
    (["sweep", "--set", "sim.decimate=200"], "every segment needs a sample"),
    (["sweep", "--set", "t_effective=0"], "t_effective must be > 0, got 0"),
    (["sweep", "--set", "kappa=1,2,1"], "kappa has 1.0 twice"),
    (["sweep", "--set", "sim.subjects=A,A"], "sim.subjects has 'A' twice"),
    (["sweep", "--set", "sim.subjects="], "sim.subjects must not be empty"),
    (["sweep", "--set", "sim.subjects=Z"], "sim.subjects: unknown subject 'Z'; known: A, B, C"),
    (["sweep", "--set", "sim.decimate=0"], "sim.decimate must be >= 1"),
    (["sweep", "--set", "sim.chunk_size=0"], "sim.chunk_size must be >= 1"),
    (["sweep", "--set", "population=-1"], "population must be >= 0"),
    (["sweep", "--seed", "-1"], "seed must be >= 0"),
    (["paper", "--set", "nn.val_fraction=1"], "nn.val_fraction must be < 1"),
    (["paper", "--set", "hmm_mmi_steps=-1"], "hmm_mmi_steps must be >= 0"),
    (["sweep", "--show-config", "--set", "sim.train_trials=2", "--set", "n_mix=3"], "fewer than the largest n_mix = 3"),
    (["paper", "--show-config", "--set", "hmm.n_segments=3"], "hmm.n_last must be in 1..3, got 4"),
])
def test_bad_settings_one_line_exit_2_before_any_work(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert cli.main(args[:1] + ["--out", str(out)] + args[1:]) == 2
    captured = capsys.readouterr()
    assert message in _one_line(captured.err) and captured.out == ""
    assert not out.exists()  # nothing simulated, nothing written


def test_combination_of_several_overrides_is_valid():
    # each override alone would break L <= N; together they are fine (validated once, at the end)
    cfg = configs.apply_overrides(configs.default_config(), ["hmm.n_segments=3", "hmm.n_last=2"])
    assert (cfg.hmm.n_segments, cfg.hmm.n_last) == (3, 2)
    cfg = configs.apply_overrides(configs.default_sweep_config(), ["n_states=3,4", "hmm.n_states=none"])
    assert cfg.n_states == (3, 4) and cfg.hmm.n_states is None


def test_run_functions_validate_first(tmp_path, user_errors):
    # wrong types on purpose: our own checks, not the type checker
    bad = dataclasses.replace(configs.default_sweep_config(), n_mix=("2",))
    with pytest.raises(ValueError, match=r"n_mix must be an integer, got str '2'"):
        sweep.run_sweep(bad, tmp_path / "s", progress=False)
    bad = dataclasses.replace(configs.default_config(), sim=configs.SimConfig(test_trials=0))
    with pytest.raises(ValueError, match="sim.test_trials must be >= 1"):
        paper.run_paper(bad, tmp_path / "p", progress=False)
    bad = dataclasses.replace(configs.default_config(), hmm_mmi_steps=True)
    with pytest.raises(ValueError, match="hmm_mmi_steps must be an integer, got bool True"):
        bad.validate()
    assert not (tmp_path / "s").exists() and not (tmp_path / "p").exists()


def test_unwritable_out_one_line_exit_2(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    for out, reason in ((a_file, "it exists and is not a folder"), (a_file / "sub", "Not a directory"),
                        (a_file / "sub" / "deeper", "Not a directory")):
        for command in ("sweep", "paper"):
            assert cli.main([command, "--out", str(out), "--no-progress"]) == 2
            err = _one_line(capsys.readouterr().err)
            assert str(out) in err and reason in err
    assert a_file.read_text() == "not a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


# ---------------------------------------------------------------------------- fingerprints (no heavy work)
def test_paper_folder_refuses_other_config_and_fresh_clears_it(tmp_path, capsys, monkeypatch):
    out = tmp_path / "paper"
    cfg = configs.apply_overrides(configs.default_config(), ["seed=3"])
    out.mkdir()
    arts = paper._prepare(cfg, out, str(out), fresh=False)  # as a run does before working
    (out / "results.json").write_text(json.dumps({"fingerprint": arts["results"].fingerprint}))
    (out / "fig11_A.png").write_bytes(b"png")
    (out / "notes.txt").write_text("mine")
    before = _snapshot(out)
    assert cli.main(["paper", "--out", str(out), "--seed", "4", "--no-progress"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"{out} holds a run with seed=3; this run has seed=4" in err and "--fresh" in err
    for fresh in ([], ["--fresh"]):  # --fresh clears only a sweep's outputs: refused as well
        assert cli.main(["sweep", "--out", str(out), "--no-progress"] + fresh) == 2
        assert "holds a danceestim paper run; this is a sweep run" in _one_line(capsys.readouterr().err)
    assert _snapshot(out) == before
    # the same config resumes (runs again); --fresh with another one starts over
    seen = []
    monkeypatch.setattr(paper, "_run",
                        lambda c, folder, a, progress: seen.append(sorted(p.name for p in folder.iterdir())) or {})
    monkeypatch.setattr(paper, "print_summary", lambda res: None)
    assert cli.main(["paper", "--out", str(out), "--seed", "3", "--no-progress"]) == 0
    assert "results.json" in seen[-1]
    assert cli.main(["paper", "--out", str(out), "--seed", "4", "--fresh", "--no-progress"]) == 0
    assert seen[-1] == sorted(["config.json", "notes.txt", runs.LOCK_NAME, "run.json"])  # only our files went
    assert json.loads((out / "config.json").read_text())["seed"] == 4
    assert not (out / runs.LOCK_NAME).exists()


def test_folder_without_record_or_fingerprint_is_refused(tmp_path, capsys):
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "cells.csv").write_text(",".join(sweep.FIELDS) + "\nA,1.0,1,1,4,4,0.3,12,0,0,12,2,2,100.0,100.0\n")
    before = _snapshot(out)
    assert cli.main(["sweep", "--out", str(out)] + MINI) == 2
    err = _one_line(capsys.readouterr().err)
    assert "holds results of another run or an older version (cells.csv" in err and "--fresh" in err
    assert _snapshot(out) == before
