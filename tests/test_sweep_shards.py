"""Sharded sweeps (``danceestim sweep --shard I/N``) and their merge (``--merge``).

The quick tests check the shard spec, the assignment of the work and every refusal of the
merge on shard folders made without any computation (``sweep.prepare`` records them as a
shard run does; their rows are made up but carry the right fingerprints and digests): shards
missing, overlapping, disagreeing, incomplete, edited, without digests or still being written,
and an output that is a shard's folder. The end-to-end tests run the minimal sweep of
tests/test_runs.py (``helpers.MINI_SWEEP``, in its pytest-xdist group: the programs it compiled
are loaded, not compiled again) unsharded and in 2 shards, and with a population in 3 shards,
and compare the merged files with the unsharded ones exactly.
"""

import csv
import json
import shutil

import pytest
from helpers import MINI_SWEEP, MINI_SWEEP_GROUP

from danceestim import files
from danceestim.experiments import cli, configs, runs, sweep

TINY = ["--set", "sim.subjects=A,C", "--set", "sim.train_trials=2", "--set", "sim.test_trials=1",
        "--set", "sim.chunk_size=2", "--set", "hmm.n_iter=2", "--set", "kappa=1,2", "--set", "n_last=1,2",
        "--set", "n_mix=1,2", "--set", "n_segments=4,5", "--set", "t_effective=0.3", "--set", "nn.epochs=40",
        "--set", "nn.widths=8", "--set", "nn.learning_rates=0.01", "--no-progress"]


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _config(args=TINY):
    return configs.apply_overrides(configs.default_sweep_config(),
                                   [args[i + 1] for i, a in enumerate(args) if a == "--set"])


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("danceestim sweep: error: ")
    return err[0]


# ---------------------------------------------------------------------------- the shard spec
@pytest.mark.parametrize("spec, message", [
    ("0/2", "bad --shard '0/2': shard I must be 1 to 2"),
    ("3/2", "bad --shard '3/2': shard I must be 1 to 2"),
    ("a/b", "bad --shard 'a/b': expected I/N"),
    ("2", "bad --shard '2': expected I/N"),
    ("1/0", "bad --shard '1/0': the number of shards N must be at least 1"),
    ("1/5", ("--shard 1/5: this sweep has only 4 units of work to share (2 groups (T, N), 2 NN trade-offs), "
             "fewer than 5")),
])
def test_bad_shard_spec(tmp_path, capsys, spec, message):
    out = tmp_path / "s"
    assert cli.main(["sweep", "--out", str(out), "--shard", spec] + TINY) == 2
    assert message in _error_line(capsys)
    assert not out.exists()  # refused before the folder is touched


def test_merge_bad_arguments(tmp_path, capsys):
    assert cli.main(["sweep", "--merge", "--shard", "1/2", "--out", str(tmp_path)]) == 2
    assert "--merge joins shards, --shard runs one" in _error_line(capsys)
    assert cli.main(["sweep", "--merge", "--set", "seed=2", "--out", str(tmp_path)]) == 2
    assert "--merge takes the config from the shards' config.json: drop --set and --seed" in _error_line(capsys)
    assert cli.main(["sweep", "--merge", "--out", str(tmp_path)]) == 2
    assert f"no shard folders given and none (shard-*-of-*) in {tmp_path}" in _error_line(capsys)
    assert cli.main(["sweep", "--merge", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "nope is not a folder" in _error_line(capsys)


def test_shares_are_disjoint_balanced_and_cover_the_grid():
    cfg = configs.default_sweep_config()  # 3 groups, 3 subjects
    units = sweep.work_units(cfg)
    assert units[:3] == [("group", (6, 6)), ("group", (8, 8)), ("group", (10, 10))]
    assert units[3:] == [("nn", "A"), ("nn", "B"), ("nn", "C")]
    for n in (1, 2, 4, 6):
        shares = [sweep.share_of(cfg, sweep.Shard(i, n)) for i in range(1, n + 1)]
        groups = [g for s in shares for g in s.groups]
        nn = [x for s in shares for x in s.nn_subjects]
        assert sorted(groups) == sorted(cfg.groups()) and sorted(nn) == ["A", "B", "C"]  # disjoint and covering
        sizes = [len(s.groups) + len(s.nn_subjects) for s in shares]
        assert max(sizes) - min(sizes) <= 1
        keys = [k for s in shares for k in sweep.grid_keys(cfg, groups=s.groups)]
        assert len(keys) == len(set(keys)) and set(keys) == set(sweep.grid_keys(cfg))
    assert sweep.share_of(cfg, sweep.Shard(2, 2)) == sweep.Share([(8, 8)], ["A", "C"], False)
    assert sweep.share_of(cfg, None) == sweep.Share(cfg.groups(), ["A", "B", "C"], False)
    assert sweep.Shard.parse(" 2 / 4 ") == (2, 4) and sweep.Shard(2, 4).folder_name == "shard-2-of-4"


# ---------------------------------------------------------------------------- merge refusals
def _fake_shard(root, cfg, shard, *, fingerprint_of=None):
    """A finished shard's folder as ``--shard`` leaves it (run.json, config.json, rows with the
    shard's fingerprints) with made-up numbers; no dances."""
    folder = root / shard.folder_name
    folder.mkdir(parents=True)
    arts = sweep.prepare(cfg, folder, str(folder), False, shard=shard)
    fp_arts = arts if fingerprint_of is None else sweep.artefacts(cfg, fingerprint_of)
    share = sweep.share_of(cfg, shard)
    counts = dict(success=2, stop=1, mistake=1, transitions=4, sequences=1, successful_sequences=0, rate_method1=50.0,
                  rate_method2=0.0)
    cells = []
    for k in sweep.grid_keys(cfg, groups=share.groups):
        row = dict(zip(sweep.KEY_FIELDS, k), **counts)
        cells.append({**row, "fingerprint": runs.row_fingerprint(fp_arts["cells.csv"].fingerprint, k)})
    files.write_csv(folder / "cells.csv", sweep.sealed(cells, sweep.CELL_FIELDS), sweep.CELL_FIELDS)
    if share.nn_subjects:
        nn = [{"subject": s, "method": "nn", "kappa": float(k), **counts,
               "fingerprint": runs.row_fingerprint(fp_arts["nn_tradeoff.csv"].fingerprint, (s, float(k)))}
              for s in share.nn_subjects for k in cfg.kappa]
        files.write_csv(folder / "nn_tradeoff.csv", sweep.sealed(nn, sweep.NN_FIELDS), sweep.NN_FIELDS)
    return folder


@pytest.fixture
def fake(tmp_path):
    cfg = _config()
    return cfg, [_fake_shard(tmp_path / "shards", cfg, sweep.Shard(i, 3)) for i in (1, 2, 3)]


def _merge(capsys, out, *folders):
    rc = cli.main(["sweep", "--merge", *map(str, folders), "--out", str(out), "--no-progress"])
    if rc == 0:
        capsys.readouterr()
        return None
    assert rc == 2
    assert not out.exists()  # every check runs before the merged folder is touched
    return _error_line(capsys)


def test_merge_of_made_up_shards(tmp_path, capsys, fake):
    cfg, folders = fake
    out = tmp_path / "merged"
    assert _merge(capsys, out, *folders) is None
    rows = _rows(out / "cells.csv")
    order = sweep.cell_order(cfg)
    assert [order[sweep.cell_key(r)] for r in rows] == list(range(len(order)))  # every cell, in the unsharded order
    fp = sweep.artefacts(cfg)["cells.csv"].fingerprint
    assert all(r["fingerprint"] == runs.row_fingerprint(fp, sweep.cell_key(r)) for r in rows)  # unsharded fingerprints
    assert [(r["subject"], r["kappa"]) for r in _rows(out / "nn_tradeoff.csv")] == [
        ("A", "1.0"), ("A", "2.0"), ("C", "1.0"), ("C", "2.0")]
    record = json.loads((out / "run.json").read_text())
    assert "shard" not in record and record["artefacts"]["cells.csv"]["fingerprint"] == fp
    assert json.loads((out / "config.json").read_text()) == configs.to_dict(cfg)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cells"] == summary["cells_done"] == len(order) == 2 * 2 * 2 * 2 * 2
    assert [m["shard"] for m in summary["merged_from"]] == ["1/3", "2/3", "3/3"]
    for f in ["heat_kappa_L_A.png", "heat_M_N_C.png", "tradeoff_stop_mistake.png"]:
        assert (out / f).exists()
    # the shards under --out are found by themselves (shard-*-of-*), the merge can be repeated
    for f in folders:
        shutil.copytree(f, out / f.name)
    assert cli.main(["sweep", "--merge", "--out", str(out), "--no-progress"]) == 0
    assert _rows(out / "cells.csv") == rows


def test_merge_refuses_missing_overlapping_disagreeing_or_incomplete_shards(tmp_path, capsys, fake):
    cfg, (s1, s2, s3) = fake
    out = tmp_path / "merged"
    # work units: groups (4, 4), (5, 5), NN of A, NN of C -> shard 1: (4, 4) + C, shard 2: (5, 5), shard 3: A
    assert "shard 2/3 missing (1 of 3 shards: 16 of 32 cells): pass every shard's folder" in _merge(capsys, out, s1, s3)
    assert ("shards 1/3, 3/3 missing (2 of 3 shards: 16 of 32 cells, the NN trade-off of C, A)"
            in _merge(capsys, out, s2))
    copy = shutil.copytree(s2, tmp_path / "copy")
    assert f"the shards overlap: shard 2/3 is given twice ({s2} and {copy})" in _merge(capsys, out, s1, s2, copy, s3)
    assert "the shards overlap" in _merge(capsys, out, s1, s2, s3, s1)
    other = _fake_shard(tmp_path / "seed7", _config(TINY + ["--set", "seed=7"]), sweep.Shard(2, 3))
    assert (f"the shards disagree on the config: {s1} (shard 1/3) has seed=1; {other} (shard 2/3) has seed=7"
            in _merge(capsys, out, s1, other, s3))
    two = _fake_shard(tmp_path / "two", cfg, sweep.Shard(2, 2))
    assert "the shards disagree on the number of shards" in _merge(capsys, out, s1, two, s3)
    wrong = _fake_shard(tmp_path / "wrong", cfg, sweep.Shard(2, 3), fingerprint_of=sweep.Shard(1, 3))
    assert (f"{wrong} (shard 2/3): cells.csv has rows without this shard's fingerprint"
            in _merge(capsys, out, s1, wrong, s3))
    lines = (s1 / "cells.csv").read_text().splitlines(keepends=True)
    (s1 / "cells.csv").write_text("".join(lines[:-1]))  # one cell lost
    assert (f"{s1} (shard 1/3) is incomplete: 1 of its 16 cells missing from cells.csv"
            in _merge(capsys, out, s1, s2, s3))
    (s1 / "cells.csv").write_text("".join(lines + lines[-1:]))  # one cell twice
    assert "holds cell ('C', 2.0, 2, 2, 4, 4, 0.3) twice" in _merge(capsys, out, s1, s2, s3)
    (s1 / "cells.csv").write_text("".join(lines))
    stray = dict(_rows(s1 / "cells.csv")[0], n_states=5, n_segments=5)  # a cell of shard 2, with shard 1's fingerprint
    stray["fingerprint"] = runs.row_fingerprint(sweep.artefacts(cfg, sweep.Shard(1, 3))["cells.csv"].fingerprint,
                                                sweep.cell_key(stray))
    files.write_csv(s1 / "cells.csv", _rows(s1 / "cells.csv") + sweep.sealed([stray], sweep.CELL_FIELDS),
                    sweep.CELL_FIELDS)
    assert "cells.csv holds cell ('A', 1.0, 1, 1, 5, 5, 0.3) outside the shard's share: the shards overlap" in _merge(
        capsys, out, s1, s2, s3)
    (s1 / "cells.csv").write_text("".join(lines))
    (s3 / "nn_tradeoff.csv").unlink()
    assert f"{s3} (shard 3/3) is incomplete: 2 of its 2 NN trade-off rows missing" in _merge(capsys, out, s1, s2, s3)
    unsharded = tmp_path / "unsharded"
    unsharded.mkdir()
    sweep.prepare(cfg, unsharded, str(unsharded), False)
    assert f"{unsharded} holds an unsharded sweep, not a shard" in _merge(capsys, out, s1, unsharded, s3)
    assert cli.main(["sweep", "--merge", str(s1), str(s2), str(s3), "--out", str(s1), "--no-progress"]) == 2
    assert f"--out {s1} is the folder of {s1} (shard 1/3): merge into another folder" in _error_line(capsys)


def _edit(path, line: int, field: str, value: str) -> dict:
    """Change one value of a result CSV in place (its fingerprint and digest kept); returns the row."""
    rows = _rows(path)
    rows[line - 2][field] = value
    with open(path, newline="") as fh:
        header = next(csv.reader(fh))
    files.write_csv(path, rows, header)
    return rows[line - 2]


def test_merge_refuses_an_edited_row_naming_the_shard_and_the_row(tmp_path, capsys, fake):
    _, (s1, s2, s3) = fake
    out = tmp_path / "merged"
    original = {f: (f / n).read_bytes() for f in (s1, s2, s3) for n in ("cells.csv",)}
    row = _edit(s2 / "cells.csv", 7, "success", "3")  # one count of one cell, its fingerprint still right
    key = sweep.cell_key(row)
    assert (f"{s2} (shard 2/3): cells.csv line 7 (cell {key}) was changed after the shard wrote it (its values do "
            f"not match its digest): rerun that shard with --fresh") in _merge(capsys, out, s1, s2, s3)
    (s2 / "cells.csv").write_bytes(original[s2])
    _edit(s1 / "nn_tradeoff.csv", 2, "rate_method1", "99.0")
    assert f"{s1} (shard 1/3): nn_tradeoff.csv line 2 (NN trade-off row ('C', 1.0)) was changed" in _merge(
        capsys, out, s1, s2, s3)


def test_merge_refuses_shards_without_row_digests(tmp_path, capsys, fake):
    """Shards of a version whose rows carry no digest are refused, with what to do."""
    _, (s1, s2, s3) = fake
    rows = _rows(s3 / "cells.csv")
    files.write_csv(s3 / "cells.csv", [{k: v for k, v in r.items() if k != runs.DIGEST_FIELD} for r in rows],
                    [f for f in sweep.CELL_FIELDS if f != runs.DIGEST_FIELD])
    assert (f"{s3} (shard 3/3): cells.csv has no digest column (written by an older version, whose rows cannot be "
            f"checked): rerun that shard with --fresh") in _merge(capsys, tmp_path / "merged", s1, s2, s3)


def _lock(folder, **info):
    import os
    import socket

    held = {"pid": os.getpid(), "host": socket.gethostname(), "start": runs.proc_stat(os.getpid())[1],
            "token": "t", "since": "2024-01-01T00:00:00", **info}
    (folder / runs.LOCK_NAME).write_text(json.dumps(held))


def test_merge_refuses_a_shard_still_being_written(tmp_path, capsys, fake):
    _, (s1, s2, s3) = fake
    out = tmp_path / "merged"
    _lock(s2)  # this very process: alive
    assert f"{s2} is in use by a run (pid " in (line := _merge(capsys, out, s1, s2, s3))
    assert "wait for it to finish before you merge it" in line and "delete" not in line
    _lock(s2, host="another-host")  # liveness unknown: refused, with how to clear a dead run's lock
    assert f"if that run is gone, delete {s2 / runs.LOCK_NAME}" in _merge(capsys, out, s1, s2, s3)
    _lock(s2, pid=999_999_999)  # its process is gone: a stale lock does not stop the merge (and stays)
    assert _merge(capsys, out, s1, s2, s3) is None
    assert (s2 / runs.LOCK_NAME).exists()


def test_merge_output_is_no_shard_folder_nor_inside_one(tmp_path, capsys, fake):
    _, (s1, s2, s3) = fake
    assert f"--out {s2 / 'merged'} is inside the folder of {s2} (shard 2/3): merge into another folder" in _merge(
        capsys, s2 / "merged", s1, s2, s3)
    link = tmp_path / "link"
    link.symlink_to(s3, target_is_directory=True)  # another name of shard 3's folder
    before = {p.name: p.read_bytes() for p in s3.iterdir()}
    assert cli.main(["sweep", "--merge", str(s1), str(s2), str(s3), "--out", str(link), "--no-progress"]) == 2
    assert f"--out {link} is the folder of {s3} (shard 3/3)" in _error_line(capsys)
    assert {p.name: p.read_bytes() for p in s3.iterdir()} == before


def test_resume_refuses_an_edited_cell(tmp_path, capsys):
    """An unsharded sweep's folder whose cells.csv was edited is refused before any work."""
    cfg = _config()
    folder = tmp_path / "sweep"
    folder.mkdir()
    arts = sweep.prepare(cfg, folder, str(folder), False)
    fp = arts["cells.csv"].fingerprint
    counts = dict(success=2, stop=1, mistake=1, transitions=4, sequences=1, successful_sequences=0, rate_method1=50.0,
                  rate_method2=0.0)
    cells = [{**dict(zip(sweep.KEY_FIELDS, k), **counts), "fingerprint": runs.row_fingerprint(fp, k)}
             for k in sweep.grid_keys(cfg)[:3]]
    files.write_csv(folder / "cells.csv", sweep.sealed(cells, sweep.CELL_FIELDS), sweep.CELL_FIELDS)
    assert sweep.rows_verify(folder / "cells.csv", sweep.CELL_FIELDS, fp, sweep.cell_key)
    _edit(folder / "cells.csv", 3, "rate_method1", "75.0")
    assert not sweep.rows_verify(folder / "cells.csv", sweep.CELL_FIELDS, fp, sweep.cell_key)
    before = (folder / "cells.csv").read_bytes()
    assert cli.main(["sweep", "--out", str(folder)] + TINY) == 2
    assert "holds results of another run or an older version (cells.csv" in _error_line(capsys)
    assert (folder / "cells.csv").read_bytes() == before


def test_rerun_with_another_shard_spec_is_refused(capsys, fake):
    _, (s1, _, _) = fake
    before = {p.name: p.read_bytes() for p in s1.iterdir()}
    assert cli.main(["sweep", "--out", str(s1), "--shard", "2/3"] + TINY) == 2
    assert f"{s1} holds a run with shard=1/3; this run has shard=2/3: use --fresh" in _error_line(capsys)
    assert cli.main(["sweep", "--out", str(s1)] + TINY) == 2  # unsharded into a shard's folder
    assert f"{s1} holds a run with shard=1/3; this run has shard=<unset>" in _error_line(capsys)
    assert {p.name: p.read_bytes() for p in s1.iterdir()} == before


# ---------------------------------------------------------------------------- end to end
def _same_outputs(merged, full):
    for name in ("cells.csv", "nn_tradeoff.csv", "population.csv"):
        if (full / name).exists():
            assert _rows(merged / name) == _rows(full / name), name  # same rows, columns, order, fingerprints
            assert (merged / name).read_bytes() == (full / name).read_bytes(), name
    assert json.loads((merged / "run.json").read_text()) == json.loads((full / "run.json").read_text())
    assert json.loads((merged / "config.json").read_text()) == json.loads((full / "config.json").read_text())
    for name in ("train.npz", "test.npz"):
        assert runs.dataset_fingerprint(merged / name) == runs.dataset_fingerprint(full / name)
    figs = lambda folder: sorted(p.name for p in folder.iterdir() if p.suffix == ".png")  # noqa: E731
    assert figs(merged) == figs(full) and figs(merged)


def _sharded_equals_unsharded(tmp_path, monkeypatch, args, n):
    monkeypatch.chdir(tmp_path)  # the default folders: results/sweep/shard-I-of-N, merged into results/sweep
    assert cli.main(["sweep", "--out", "full"] + args) == 0
    full = tmp_path / "full"
    for i in range(1, n + 1):
        assert cli.main(["sweep", "--shard", f"{i}/{n}"] + args) == 0
        shard = tmp_path / "results" / "sweep" / f"shard-{i}-of-{n}"
        assert json.loads((shard / "run.json").read_text())["shard"] == f"{i}/{n}"
        assert not list(shard.glob("heat_*.png"))  # the merge draws the figures
    assert cli.main(["sweep", "--merge", "--no-progress"]) == 0
    merged = tmp_path / "results" / "sweep"
    _same_outputs(merged, full)
    summary = json.loads((merged / "summary.json").read_text())
    assert summary["cells"] == summary["cells_done"] == len(_rows(full / "cells.csv"))
    # the merged folder is an unsharded sweep's: a rerun there reuses every cell
    assert cli.main(["sweep"] + args) == 0
    summary = json.loads((merged / "summary.json").read_text())
    assert (summary["cells_reused"], summary["cells_computed"], summary["groups_trained"]) == (summary["cells"], 0, [])
    _same_outputs(merged, full)


@pytest.mark.xdist_group(MINI_SWEEP_GROUP)
@pytest.mark.slow
def test_two_shards_merged_equal_one_unsharded_run(tmp_path, monkeypatch):
    _sharded_equals_unsharded(tmp_path, monkeypatch, MINI_SWEEP, 2)


@pytest.mark.xdist_group(MINI_SWEEP_GROUP)
@pytest.mark.slow
def test_three_shards_with_population_merged_equal_one_unsharded_run(tmp_path, monkeypatch):
    args = MINI_SWEEP + ["--set", "population=2", "--set", "population_trials=1", "--set", "hmm.n_mix=1"]
    _sharded_equals_unsharded(tmp_path, monkeypatch, args, 3)  # shard 2/3: group (5, 5) and the population
    # the population's phases, timed where it was computed (the merge reuses its rows)
    phases = json.loads((tmp_path / "full" / "summary.json").read_text())["population"]["phases"]
    assert list(phases) == ["sample", "simulate_train", "simulate_test", "fit", "predict", "summarize"]
    assert all(p["s"] >= 0.0 and p["compiled"] >= 0 and 0.0 <= p["compile_s"] <= p["s"] + 1e-3 for p in phases.values())
    assert phases["fit"]["s"] > 0.0 and phases["simulate_train"]["s"] > 0.0
