"""The data commands of the CLI: ``danceestim simulate``, ``fit`` and ``evaluate``, and the help text.

One tiny simulation (subject C, one trial of each paper sequence) is exported in every format;
``fit`` and ``evaluate`` run on each export in-process, and their numbers are checked against
the in-memory path (``StepEstimator.fit`` on the same Dataset, ``predict``,
``metrics.summarize``), exactly.

The refusals of inputs taken as outputs, of bad output paths, seeds and suffixes, and of a
model whose sidecar is corrupted or whose file names no leaders run on synthetic dances of two
leaders (no simulator) and one small per-subject model fitted on them.
"""

import argparse
import csv
import dataclasses
import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap
import types

import jax
import numpy as np
import pytest
from test_estimator import synthetic_dataset

from danceestim import io
from danceestim.data import Dataset
from danceestim.estimator import EstimatorConfig, StepEstimator
from danceestim.experiments import cli, configs, parser, runs, settings, userdata
from danceestim.experiments.calibrate_config import CalibrationConfig
from danceestim.knowledge import PAPER_SEQUENCES
from danceestim.metrics import summarize

SIM = ["--set", "sim.subjects=C", "--set", "sim.train_trials=1", "--set", "sim.test_trials=1", "--no-progress"]
HMM = {"n_mix": 1, "n_iter": 3}
FIT = ["--set", "hmm.n_mix=1", "--set", "hmm.n_iter=3", "--no-progress"]
BY_SUBJECT = {"npz": False, "csv": True, "parquet": False, "rosbag": True}  # both kinds of model, spread over formats


def _one_error(capsys, command: str) -> str:
    """The CLI's stderr: exactly one line, ``danceestim COMMAND: error: ...``; returns it."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"danceestim {command}: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """``danceestim simulate`` in every format (training split), plus the test split as npz."""
    root = tmp_path_factory.mktemp("dances")
    paths = {}
    for fmt in io.FORMATS:
        out = root / ("train.npz" if fmt == "npz" else f"train_{fmt}")
        assert cli.main(["simulate", "--out", out, "--format", fmt] + SIM) == 0
        paths[fmt] = out
    paths["test"] = root / "test.npz"
    assert cli.main(["simulate", "--out", paths["test"], "--split", "test"] + SIM) == 0  # npz from the suffix
    return paths


@pytest.mark.slow  # the module's one simulation compiles MJX: ~40 s on 2 busy cores
def test_simulate_writes_the_paper_runs_dances(exports):
    """Every export reads back as the paper run's training dances for the seed (same key,
    subjects, sequences, trials), forces bit for bit; the test split uses the test key."""
    from danceestim import sim

    k_train, k_test = jax.random.split(jax.random.key(configs.PaperConfig().seed))
    for split, key in (("train", k_train), ("test", k_test)):
        want = sim.simulate(["C"], PAPER_SEQUENCES, 1, key=key, decimate=configs.SimConfig().decimate,
                            chunk_size=configs.SimConfig().chunk_size, progress=False)
        fmts = io.FORMATS if split == "train" else ("test",)
        for fmt in fmts:
            got = io.read_dataset(exports[fmt])
            assert got.subject_names == ("C",)
            np.testing.assert_array_equal(got.steps, want.steps)
            np.testing.assert_array_equal(got.boundaries, want.boundaries)
            np.testing.assert_array_equal(got.n_samples, want.n_samples)
            for r, n in enumerate(want.n_samples):  # the samples of each dance (exports keep no padding)
                np.testing.assert_array_equal(got.forces[r, :n], want.forces[r, :n], err_msg=f"{fmt} dance {r}")
            assert got.rate_hz == want.rate_hz
    assert io.read_dataset(exports["npz"]).meta["split"] == "train"
    assert io.read_dataset(exports["test"]).meta["split"] == "test"


def _in_memory(path, *, by_subject: bool, kappa=None, n_last=None):
    ds = io.read_dataset(path)
    est = StepEstimator(EstimatorConfig(**HMM)).fit(ds, by_subject=by_subject)
    return ds, est


@pytest.mark.slow
@pytest.mark.parametrize("fmt", io.FORMATS)
def test_fit_and_evaluate_every_format_match_the_library(exports, tmp_path, capsys, fmt):
    data = exports[fmt]
    model = tmp_path / "model.npz"
    by_subject = BY_SUBJECT[fmt]
    assert cli.main(["fit", "--data", data, "--out", model] + FIT + (["--by-subject"] if by_subject else [])) == 0
    line = capsys.readouterr().out.strip().splitlines()
    assert len(line) == 1, line
    ds, est = _in_memory(data, by_subject=by_subject)
    ll = float(np.asarray(est.train_loglik)[..., -1].sum())
    assert f"train log-likelihood {ll:.1f}" in line[0]
    assert f"{ds.n_rollouts} dances, {len(ds.transitions())} transitions" in line[0]
    assert "(C)" in line[0]
    assert model.is_file() and userdata.sidecar_path(model).is_file()
    assert StepEstimator.load(model).subjects == est.subjects

    out = tmp_path / "eval"
    kappa, n_last = (1000.0, 2) if fmt == "parquet" else (None, None)  # one case off the model's defaults
    extra = ["--kappa", str(kappa), "--n-last", str(n_last)] if kappa else []
    assert cli.main(["evaluate", "--model", model, "--data", exports["test"], "--out", out, "--no-progress"]
                    + extra) == 0
    printed = capsys.readouterr().out
    assert "Table I" in printed and "Table II" in printed
    for name in ("table1.csv", "table1.md", "table2.csv", "table2.md", "results.json", "fig11_C.png", "run.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    res = json.loads((out / "results.json").read_text())
    assert set(res["results"]) == {"C"}
    assert set(res["results"]["C"]) == {"sequence1", "sequence2", "all"}
    for row in res["results"]["C"].values():
        for k in ("rate_method1", "rate_method2", "stop_rate", "mistake_rate"):
            assert isinstance(row[k], float) and 0.0 <= row[k] <= 100.0, (k, row[k])
        assert row["success"] + row["stop"] + row["mistake"] == row["transitions"] > 0

    test = io.read_dataset(exports["test"])
    table = test.transitions()
    dec = est.predict(test, table, **({"kappa": kappa, "n_last": n_last} if kappa else {}))
    seq_of = np.asarray(test.meta["sequence"])[table.rollout]
    for j, name in enumerate(PAPER_SEQUENCES):
        sel = seq_of == j
        want = summarize(dec[sel], table.select(sel))
        assert res["results"]["C"][name]["rate_method1"] == want["rate_method1"]
        assert {k: res["results"]["C"][name][k] for k in want} == want
    assert {k: res["results"]["C"]["all"][k] for k in summarize(dec, table)} == summarize(dec, table)
    with open(out / "table2.csv", newline="") as fh:
        rows = {(r["subject"], r["sequence"]): r for r in csv.DictReader(fh)}
    assert float(rows[("C", "all")]["rate_method1"]) == res["results"]["C"]["all"]["rate_method1"]
    assert res["kappa"] == (kappa or est.config.kappa) and res["n_last"] == (n_last or est.config.n_last)


def _variant(ds: Dataset, **changes) -> Dataset:
    return dataclasses.replace(ds, **changes)


@pytest.mark.slow
def test_evaluate_other_sequences_subjects_and_a_rerun(exports, tmp_path, capsys):
    """Sequences that are not the paper's are grouped and named by their steps; a pooled model
    takes any subject; a rerun in the same folder replaces the evaluation (no stale figure)."""
    model = tmp_path / "pooled.npz"
    assert cli.main(["fit", "--data", exports["npz"], "--out", model] + FIT) == 0
    out = tmp_path / "eval"
    assert cli.main(["evaluate", "--model", model, "--data", exports["test"], "--out", out, "--no-progress"]) == 0
    assert (out / "fig11_C.png").is_file()

    test = io.read_dataset(exports["test"])
    first = [int(s) for s in test.steps[0] if s >= 0][:4]  # dance 0 cut to its first four steps
    steps = test.steps.copy()
    steps[0, 4:] = -1
    bounds = test.boundaries.copy()
    bounds[0, 5:] = -1
    other = _variant(test, steps=steps, boundaries=bounds, subject_names=("Z",))
    path = tmp_path / "other.npz"
    other.save(path)
    assert cli.main(["evaluate", "--model", model, "--data", path, "--out", out, "--no-progress"]) == 0
    res = json.loads((out / "results.json").read_text())
    name = "-".join(PAPER_SEQUENCES["sequence1"][i].name for i in range(4))
    assert res["sequences"] == {name: [PAPER_SEQUENCES["sequence1"][i].name for i in range(4)],
                                "sequence2": [s.name for s in PAPER_SEQUENCES["sequence2"]]}
    assert set(res["results"]["Z"]) == {name, "sequence2", "all"}
    assert res["results"]["Z"][name]["transitions"] == len(first) - 1
    assert (out / "fig11_Z.png").is_file() and not (out / "fig11_C.png").exists()

    est = StepEstimator.load(model)
    table = other.transitions()
    dec = est.predict(other, table)
    sel = table.rollout == 0
    assert res["results"]["Z"][name]["rate_method1"] == summarize(dec[sel], table.select(sel))["rate_method1"]
    capsys.readouterr()


@pytest.mark.slow
def test_errors_are_one_line_with_status_2(exports, tmp_path, capsys, user_errors):
    missing = tmp_path / "nope.npz"
    assert cli.main(["fit", "--data", missing, "--out", tmp_path / "m.npz"] + FIT) == 2
    assert "no such data file or folder" in _one_error(capsys, "fit")
    assert cli.main(["evaluate", "--model", missing, "--data", exports["npz"], "--out", tmp_path / "e"]) == 2
    assert "no such model file" in _one_error(capsys, "evaluate")
    assert cli.main(["simulate", "--out", tmp_path / "x", "--format", "xls"] + SIM) == 2
    assert "unknown format 'xls'" in _one_error(capsys, "simulate")
    assert cli.main(["simulate", "--out", tmp_path / "x"] + SIM) == 2
    assert "give --format" in _one_error(capsys, "simulate")
    assert cli.main(["fit", "--out", tmp_path / "m.npz"]) == 2
    assert "required: --data" in _one_error(capsys, "fit")
    assert cli.main(["fit", "--data", exports["npz"], "--out", tmp_path / "m.npz", "--set", "sim.subjects=A"]) == 2
    assert "unknown config key 'sim.subjects'" in _one_error(capsys, "fit")
    assert cli.main(["fit", "--data", exports["npz"], "--out", tmp_path / "m.npz", "--wrench-topic", "/w"] + FIT) == 2
    assert "--wrench-topic do(es) not apply" in _one_error(capsys, "fit")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert cli.main(["simulate", "--out", busy, "--format", "csv"] + SIM) == 2
    assert "notes.txt" in _one_error(capsys, "simulate")
    assert (busy / "notes.txt").read_text() == "mine"

    model = tmp_path / "per_subject.npz"
    assert cli.main(["fit", "--data", exports["npz"], "--out", model, "--by-subject"] + FIT) == 0
    capsys.readouterr()
    test = io.read_dataset(exports["test"])
    cases = {
        "stranger.npz": (_variant(test, subject_names=("Z",)), "has no models for subject(s) Z"),
        "slow.npz": (_variant(test, rate_hz=10.0), "recorded at 10 Hz"),
        "empty.npz": (_variant(test.select(np.zeros(test.n_rollouts, bool))), "holds no dances"),
    }
    for fname, (ds, msg) in cases.items():
        ds.save(tmp_path / fname)
        assert cli.main(["evaluate", "--model", model, "--data", tmp_path / fname, "--out", tmp_path / "e",
                         "--no-progress"]) == 2
        assert msg in _one_error(capsys, "evaluate"), fname
    assert cli.main(["evaluate", "--model", model, "--data", exports["test"], "--out", tmp_path / "e",
                     "--n-last", "99"]) == 2
    assert "L must be an integer in 1..N=8" in _one_error(capsys, "evaluate")
    assert cli.main(["evaluate", "--model", exports["npz"], "--data", exports["test"], "--out", tmp_path / "e"]) == 2
    assert "not a estimator file" in _one_error(capsys, "evaluate")
    paper_folder = tmp_path / "paper"
    paper_folder.mkdir()
    (paper_folder / runs.RECORD_NAME).write_text(json.dumps({"kind": "paper"}))
    assert cli.main(["evaluate", "--model", model, "--data", exports["test"], "--out", paper_folder,
                     "--no-progress"]) == 2
    assert "holds a danceestim paper run" in _one_error(capsys, "evaluate")
    assert not (paper_folder / "results.json").exists()


def _subparsers(parser: argparse.ArgumentParser) -> tuple[dict, dict]:
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices), {a.dest: a.help for a in sub._choices_actions}


def test_every_option_of_every_command_has_help():
    commands, summaries = _subparsers(parser.build_parser())
    assert set(commands) == {"paper", "sweep", "simulate", "fit", "evaluate", "demo", "calibrate"}
    for name, sub in commands.items():
        assert summaries[name] and summaries[name].strip(), name
        assert sub.description and sub.description.strip(), name
        assert f"danceestim {name}" in (sub.epilog or ""), name  # examples
        for action in sub._actions:
            where = (name, action.option_strings)
            assert action.help and action.help.strip() and action.help != argparse.SUPPRESS, where
    assert "danceestim sweep --set kappa=1,2 --set n_last=1,4 --set sim.train_trials=5" in commands["sweep"].epilog
    # python -m danceestim.experiments.calibrate: the same options as danceestim calibrate
    assert parser.calibrate_parser().format_help() == commands["calibrate"].format_help()
    for name in ("paper", "sweep", "simulate", "fit", "calibrate"):  # every command that runs a config
        options = {o for a in commands[name]._actions for o in a.option_strings}
        assert {"--set", "--show-config", "--list-keys"} <= options, name
    # --format lists danceestim.io's formats (read when the help shows them)
    assert "--format {" + ",".join(io.FORMATS) + "}" in commands["simulate"].format_help()
    assert userdata.FORMATS is io.FORMATS


@pytest.mark.parametrize("command, base, key, value", [
    ("paper", configs.default_config, "hmm.n_mix", "3"), ("sweep", configs.default_sweep_config, "kappa", "1.5,2.0"),
    ("simulate", userdata.default_simulate_config, "sim.decimate", "5"),
    ("fit", userdata.default_fit_config, "hmm.n_mix", "3")])
def test_list_keys_names_every_key_with_its_value(capsys, command, base, key, value):
    assert cli.main([command, "--list-keys", "--set", f"{key}={value}"]) == 0
    out = capsys.readouterr().out.splitlines()
    listed = {line.split(" = ")[0]: line for line in out[1:]}
    assert set(listed) == set(runs.flatten(configs.to_dict(base())))
    assert listed[key].startswith(f"{key} = {value}")
    if command == "simulate":
        assert "# V: each paper sequence" in listed["sim.train_trials"] and "#" in listed["split"]
    else:
        assert "# T" in listed["hmm.n_segments"]  # a library config's field: its source comment


COMMAND_CONFIGS = {"paper": configs.PaperConfig, "sweep": configs.SweepConfig, "simulate": userdata.SimulateConfig,
                   "fit": userdata.FitConfig, "calibrate": CalibrationConfig}


def _setting_fields(cls):
    """Every field of an experiment config and of its experiment sections (not the library's)."""
    for f in dataclasses.fields(cls):
        yield cls, f
        if dataclasses.is_dataclass(f.default) and any(settings.is_setting(g) for g in dataclasses.fields(f.default)):
            yield from _setting_fields(type(f.default))


@pytest.mark.parametrize("command", sorted(COMMAND_CONFIGS))
def test_every_key_has_its_whole_meaning(capsys, command):
    """Each experiment config's field carries its help (field metadata); every key of every
    command, library sections included, has a meaning, and --list-keys prints it whole."""
    cls = COMMAND_CONFIGS[command]
    for owner, f in _setting_fields(cls):
        assert settings.is_setting(f) and f.metadata["help"].strip(), (owner.__name__, f.name)
    rows = settings.config_keys(cls())
    assert all(meaning.strip() for _, _, meaning in rows), [k for k, _, m in rows if not m.strip()]
    assert cli.main([command, "--list-keys"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"# danceestim {command}: the keys of --set") and len(lines) == len(rows) + 1
    for line, (key, value, meaning) in zip(lines[1:], rows):
        assert line.startswith(f"{key} = {value} ") and line.endswith(f"   # {meaning}"), line
        assert not meaning.endswith("...") and "\n" not in meaning


def test_list_keys_prints_the_metadata_help_whole():
    """A field's help (several sentences, longer than a line) is its listed meaning, word for word."""
    by_name = {f.name: f for f in dataclasses.fields(configs.PaperConfig)}
    meaning = by_name["hmm_mmi_steps"].metadata["help"]
    assert ". " in meaning and len(meaning) > 200 and by_name["hmm_mmi_steps"].metadata["lo"] == 0
    listed = {k: m for k, _, m in settings.config_keys(configs.PaperConfig())}
    assert listed["hmm_mmi_steps"] == meaning
    assert listed["hmm.kappa"] == settings.LIBRARY_HELP[("EstimatorConfig", "kappa")]  # no comment in the source


def test_importing_the_cli_sets_nothing_up_and_help_loads_no_jax():
    """``import danceestim.experiments.cli`` changes no signal handler and no XLA flag, even in
    the ``danceestim`` program; ``--help`` answers before JAX (or NumPy) loads; a command run
    as the program sets both up."""
    script = textwrap.dedent("""
        import os, signal, sys
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a shell's background job starts with SIGINT
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # ignored, which the CLI respects: start from the defaults
        sys.argv[0] = os.path.join(os.path.dirname(sys.executable), "danceestim")
        state = lambda: (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM), sys.unraisablehook,
                         os.environ.get("XLA_FLAGS"))
        before = state()
        import danceestim.experiments.cli as cli
        assert state() == before, (state(), before)
        assert "jax" not in sys.modules and "numpy" not in sys.modules
        try:
            cli.main(["paper", "--help"])
        except SystemExit as exc:
            assert exc.code == 0
        assert "jax" not in sys.modules and "numpy" not in sys.modules and "XLA_FLAGS" not in os.environ
        assert cli.main(["fit", "--show-config"]) == 0
        assert "--xla_force_host_platform_device_count=" in os.environ["XLA_FLAGS"]
        assert signal.getsignal(signal.SIGINT) != before[0]
        print("OK")
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr
    for module, args in (("cli", ["--help"]), ("cli", ["paper", "--help"]), ("calibrate", ["--help"])):
        args = ["-m", f"danceestim.experiments.{module}", *args]
        r = subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and r.stdout.startswith("usage: danceestim"), (args, r.stderr)


# ---------------------------------------------------------------------------- inputs, outputs, sidecars
@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """Synthetic dances of two leaders (S0, S1 leading with opposite forces; no simulator) as npz
    and as a CSV tables folder, and a per-subject model ``danceestim fit`` made of them (~20 s,
    mostly compiling)."""
    root = tmp_path_factory.mktemp("synthetic")
    ds = synthetic_dataset(np.random.default_rng(0), n_trials=2, n_subjects=2)
    forces = ds.forces.copy()
    forces[ds.subject == 1] *= -1  # scored with the other leader's models, about half the transitions fail
    ds = dataclasses.replace(ds, forces=forces)
    ds.save(root / "data.npz")
    io.write_dataset(ds, root / "tables", "csv")
    model = root / "model.npz"
    assert cli.main(["fit", "--data", root / "data.npz", "--out", model, "--by-subject"] + FIT) == 0
    return types.SimpleNamespace(root=root, ds=ds, data=root / "data.npz", tables=root / "tables", model=model)


def _model_copy(synthetic, folder: pathlib.Path, *, sidecar: bool = True) -> pathlib.Path:
    folder.mkdir(parents=True, exist_ok=True)
    model = folder / "model.npz"
    shutil.copy(synthetic.model, model)
    if sidecar:
        shutil.copy(userdata.sidecar_path(synthetic.model), userdata.sidecar_path(model))
    return model


def _snapshot(*paths) -> dict:
    return {str(f): f.read_bytes() for p in paths for f in ([p] if p.is_file() else sorted(p.rglob("*")))
            if f.is_file()}


def test_fit_stores_the_leaders_names_in_the_model_and_a_self_checking_sidecar(synthetic):
    est = StepEstimator.load(synthetic.model)
    assert est.subject_names == ("S0", "S1") and est.subjects == (0, 1)
    side = userdata.read_sidecar(synthetic.model)
    assert side["version"] == userdata.SIDECAR_VERSION and side["subject_names"] == ["S0", "S1"]
    assert side[userdata.SIDECAR_DIGEST] == userdata._sidecar_digest(side)


def test_evaluate_matches_leaders_by_the_models_names(synthetic, tmp_path, capsys):
    """The same dances with the leaders' ids swapped score the same per leader; a missing
    sidecar is fine (the model file names the leaders); an --out inside a data folder is accepted
    and leaves the recordings readable."""
    model = _model_copy(synthetic, tmp_path / "m", sidecar=False)
    tables = shutil.copytree(synthetic.tables, tmp_path / "tables")
    assert cli.main(["evaluate", "--model", model, "--data", tables, "--out", tables / "eval", "--no-progress"]) == 0
    ds = synthetic.ds
    swapped = dataclasses.replace(ds, subject_names=("S1", "S0"), subject=(1 - ds.subject).astype(ds.subject.dtype))
    swapped.save(tmp_path / "swapped.npz")
    assert cli.main(["evaluate", "--model", synthetic.model, "--data", tmp_path / "swapped.npz", "--out",
                     tmp_path / "e", "--no-progress"]) == 0
    capsys.readouterr()
    first = json.loads((tables / "eval" / "results.json").read_text())
    again = json.loads((tmp_path / "e" / "results.json").read_text())
    assert not first["model_sidecar"] and again["model_sidecar"]
    assert first["subjects"] == ["S0", "S1"] and again["subjects"] == ["S1", "S0"]
    assert set(first["results"]) == {"S0", "S1", "all"} and again["results"] == first["results"]
    assert all(first["results"][s]["all"]["rate_method1"] > 90.0 for s in ("S0", "S1"))  # each with its own models
    back = io.read_dataset(tables)  # still the recordings, beside the results
    assert back.subject_names == ds.subject_names and back.n_rollouts == ds.n_rollouts


@pytest.mark.parametrize("case, message", [
    ("not json", "is corrupted (not JSON: "),
    ("a list", "is corrupted (a JSON list, not an object)"),
    ("version 1", "has version 1, not 2 (another version of danceestim fit wrote it)"),
    ("names edited", "was changed after danceestim fit wrote it (its content does not match its sidecar_sha256)"),
    ("digest dropped", "was changed after danceestim fit wrote it"),
    ("another model", "belongs to another model (its model_sha256 is not that of "),
    ("a folder", "cannot read the model's sidecar "),
])
def test_evaluate_refuses_a_corrupted_sidecar(synthetic, tmp_path, capsys, user_errors, case, message):
    model = _model_copy(synthetic, tmp_path / "m")
    side_path = userdata.sidecar_path(model)
    side = json.loads(side_path.read_text())
    if case == "not json":
        side_path.write_text(side_path.read_text()[:-20])
    elif case == "a list":
        side_path.write_text("[1, 2]")
    elif case == "version 1":
        side["version"] = 1
        side[userdata.SIDECAR_DIGEST] = userdata._sidecar_digest(side)
        side_path.write_text(json.dumps(side))
    elif case == "names edited":
        side_path.write_text(json.dumps({**side, "subject_names": ["S1", "S0"]}))
    elif case == "digest dropped":
        side_path.write_text(json.dumps({k: v for k, v in side.items() if k != userdata.SIDECAR_DIGEST}))
    elif case == "another model":
        side["model_sha256"] = "0" * 64
        side[userdata.SIDECAR_DIGEST] = userdata._sidecar_digest(side)
        side_path.write_text(json.dumps(side))
    else:
        side_path.unlink()
        side_path.mkdir()
    out = tmp_path / "e"
    assert cli.main(["evaluate", "--model", model, "--data", synthetic.data, "--out", out, "--no-progress"]) == 2
    line = _one_error(capsys, "evaluate")
    assert f"the model's sidecar {side_path}" in line and message in line, line
    assert f"refit the model with danceestim fit, or delete {side_path}" in line
    assert not out.exists()  # refused before any output


def test_evaluate_refuses_a_per_subject_model_without_names_or_an_unknown_leader(synthetic, tmp_path, capsys,
                                                                                  user_errors):
    est = StepEstimator.load(synthetic.model)
    est.subject_names = None  # as library code may save it
    nameless = tmp_path / "nameless.npz"
    est.save(nameless)
    assert cli.main(["evaluate", "--model", nameless, "--data", synthetic.data, "--out", tmp_path / "e",
                     "--no-progress"]) == 2
    line = _one_error(capsys, "evaluate")
    assert f"the model {nameless} was fitted per subject but its file names no leaders (only subject ids [0, 1])" \
        in line
    assert "refit it with danceestim fit --by-subject" in line
    stranger = dataclasses.replace(synthetic.ds, subject_names=("S0", "Z"))
    stranger.save(tmp_path / "stranger.npz")
    assert cli.main(["evaluate", "--model", synthetic.model, "--data", tmp_path / "stranger.npz", "--out",
                     tmp_path / "e", "--no-progress"]) == 2
    assert "was fitted per subject (S0, S1) and has no models for subject(s) Z of the data" in _one_error(
        capsys, "evaluate")


def test_no_command_takes_an_input_for_an_output(synthetic, tmp_path, capsys, user_errors):
    data = shutil.copy(synthetic.data, tmp_path / "data.npz")
    tables = shutil.copytree(synthetic.tables, tmp_path / "tables")
    model = _model_copy(synthetic, tmp_path / "m")
    link = tmp_path / "link.npz"
    link.symlink_to(data)
    before = _snapshot(tmp_path)
    cases = [
        (["fit", "--data", data, "--out", data],
         f"--out {data} is the --data file {data}: fit would replace the recordings it reads"),
        (["fit", "--data", link, "--out", data], f"--out {data} is the --data file {link}"),  # a link to it
        (["fit", "--data", tables, "--out", tables / "model.npz"],
         f"--out {tables / 'model.npz'} is inside the --data folder {tables}: the model would be written among "
         f"the recordings"),
        (["fit", "--data", tables, "--out", tables / "bags" / "model.mcap"], "is inside the --data folder"),
        (["fit", "--data", synthetic.data, "--out", data],
         f"--out {data} exists and holds recordings (a dataset file), not a fitted model: danceestim fit replaces "
         f"only its own earlier output"),
        (["simulate", "--out", model, "--format", "npz"] + SIM,
         f"--out {model} exists and holds a fitted model, not recordings (a dataset file)"),
        (["evaluate", "--model", model, "--data", tables, "--out", tables],
         f"--out {tables} is the --data folder {tables}: evaluate writes its results into a folder of their own"),
        (["evaluate", "--model", model, "--data", data, "--out", model], f"--out {model} is the --model file"),
    ]
    extra = {"fit": FIT, "simulate": [], "evaluate": ["--no-progress"]}
    for args, message in cases:
        assert cli.main(args + extra[args[0]]) == 2, args
        assert message in _one_error(capsys, args[0]), args
    # the sidecar of --out is an output too
    side_named = tmp_path / "model.npz.json"
    shutil.copytree(synthetic.tables, side_named)
    assert cli.main(["fit", "--data", side_named, "--out", tmp_path / "model.npz"] + FIT) == 2
    assert (f"--out {tmp_path / 'model.npz'}: its sidecar {side_named} is the --data folder {side_named}"
            in _one_error(capsys, "fit"))
    # an input named as a file evaluate writes in --out
    out = tmp_path / "eval"
    out.mkdir()
    shutil.copy(synthetic.model, out / "results.json")
    assert cli.main(["evaluate", "--model", out / "results.json", "--data", data, "--out", out, "--no-progress"]) == 2
    assert (f"--model {out / 'results.json'} is results.json in --out {out}, a file evaluate writes there"
            in _one_error(capsys, "evaluate"))
    shutil.rmtree(side_named)
    shutil.rmtree(out)
    assert _snapshot(tmp_path) == before  # nothing written, nothing replaced


def test_bad_output_paths_seeds_and_suffixes_are_one_line(synthetic, tmp_path, capsys, user_errors):
    file = tmp_path / "notes.txt"
    file.write_text("mine")
    folder = tmp_path / "folder"
    folder.mkdir()
    folder_npz = tmp_path / "folder.npz"
    folder_npz.mkdir()
    big = str(2**70)
    cases = [
        (["fit", "--data", synthetic.data, "--out", folder] + FIT, f"--out {folder} is a folder; give a file name"),
        (["fit", "--data", synthetic.data, "--out", file / "m.npz"] + FIT,
         f"cannot write results to {file}: it exists and is not a folder"),
        (["evaluate", "--model", synthetic.model, "--data", synthetic.data, "--out", file / "e"],
         f"cannot create the output folder {file / 'e'}"),
        (["evaluate", "--model", synthetic.model, "--data", synthetic.data, "--out", file],
         f"cannot write results to {file}: it exists and is not a folder"),
        (["simulate", "--out", file / "y.npz"] + SIM, f"cannot write results to {file}: it exists and is not a folder"),
        (["simulate", "--out", folder_npz] + SIM, f"--out {folder_npz} is a folder; give a file name (e.g. "
                                                  f"{folder_npz / 'dances.npz'})"),
        (["simulate", "--out", file / "csv", "--format", "csv"] + SIM,
         f"cannot write results to {file}: it exists and is not a folder"),
        (["simulate", "--out", tmp_path / "x.csv", "--format", "npz"] + SIM,
         f"--out {tmp_path / 'x.csv'} does not end in .npz: the npz format writes one .npz file"),
        (["simulate", "--out", tmp_path / "x.npz", "--format", "csv"] + SIM,
         f"--out {tmp_path / 'x.npz'} ends in .npz, the npz format's file: the csv format writes a folder"),
        (["simulate", "--out", tmp_path / "s.npz", "--seed", big] + SIM, "seed must be <= 4294967295 (2**32 - 1"),
        (["paper", "--seed", big, "--out", tmp_path / "p"], "seed must be <= 4294967295"),
        (["sweep", "--seed", str(2**32), "--out", tmp_path / "s"], "seed must be <= 4294967295"),
        (["demo", "--out", file / "demo"], f"cannot create the output folder {file / 'demo'}"),
        (["demo", "--seed", "-3", "--out", tmp_path / "demo"], "--seed must be >= 0"),
    ]
    if pathlib.Path("/proc/self").is_dir():  # a folder nobody can create files in (root included)
        cases += [
            (["fit", "--data", synthetic.data, "--out", "/proc/danceestim/m.npz"] + FIT, "/proc/danceestim"),
            (["evaluate", "--model", synthetic.model, "--data", synthetic.data, "--out", "/proc/danceestim"],
             "cannot create the output folder /proc/danceestim"),
            (["simulate", "--out", "/proc/danceestim", "--format", "rosbag"] + SIM, "cannot write results to /proc"),
        ]
    before = _snapshot(tmp_path)
    for args, message in cases:
        assert cli.main(args) == 2, args
        assert message in _one_error(capsys, args[0]), args
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder", "folder.npz", "notes.txt"]
