"""experiments.calibrate: the score, the search's sampling, and a whole calibration on a tiny
budget (files, resume, refusal of another calibration's folder)."""

import csv
import dataclasses
import json
import pathlib
import re

import numpy as np
import pytest

from danceestim.experiments import calibrate as cal

# Every simulation of the tiny calibration has 3 leaders (3 candidates a round, 2 finalists and
# the incumbent, the report's A, B, C; the replicates test: 3 copies) and 2 + 2 trials: its
# programs compile once (the HMMs' shapes follow the leaders, the simulation's width the worlds,
# 3 x 2 sequences x 2 trials = 12 in chunks of 8).
TINY = cal.CalibrationConfig(coarse=3, refine=(3,), refine_sigma=(0.1,), parents=2, loop_train_trials=2,
                             loop_test_trials=2, final=2, final_seeds=2, final_replicates=1, train_trials=2,
                             test_trials=2, chunk_size=8)


def test_score_is_the_scaled_squared_residuals():
    row = dict(cal.PAPER_TARGETS)
    assert cal.score(row) == 0.0
    row["hmm_rate_method1"] += 2 * cal.SCALES["hmm_rate_method1"]
    row["fy_rt_p5"] -= cal.SCALES["fy_rt_p5"]
    assert cal.score(row) == pytest.approx(5.0)
    row["fy_gap_median"] += 0.5 * cal.SCALES["fy_gap_median"]  # CCL's median above RT's
    assert cal.score(row) == pytest.approx(5.25)
    row["nn_rate_method2"] = float("nan")
    assert cal.score(row) == float("inf")


def test_targets_are_the_papers():
    """Sec. V-C and Table II for subject C; every target has a scale."""
    t = cal.PAPER_TARGETS
    assert (t["fy_ccl_p5"], t["fy_ccl_p95"], t["fy_rt_p5"], t["fy_rt_p95"]) == (40.0, 60.0, 30.0, 50.0)
    assert t["fy_gap_median"] == pytest.approx(
        0.5 * (t["fy_ccl_p5"] + t["fy_ccl_p95"] - t["fy_rt_p5"] - t["fy_rt_p95"]))
    assert (t["hmm_rate_method1"], t["hmm_rate_method2"], t["nn_rate_method1"], t["nn_rate_method2"]) == (
        89.29, 50.0, 71.28, 10.0)
    assert set(cal.SCALES) == set(t) and all(v > 0 for v in cal.SCALES.values())
    bounds = {n: (lo, hi) for n, lo, hi in cal.SPACE}
    assert bounds["jitter_std"][0] >= 0.02 and bounds["lag_std"][0] >= 0.02  # a novice times no better than A


def test_latin_hypercube_fills_every_stratum():
    u = cal._latin_hypercube(np.random.default_rng(0), 16, len(cal.SPACE))
    assert u.shape == (16, len(cal.SPACE)) and (u >= 0).all() and (u < 1).all()
    for j in range(u.shape[1]):  # one point per 1/16 of every axis
        assert sorted(np.floor(u[:, j] * 16).astype(int).tolist()) == list(range(16))
    params = cal._to_params(u)
    for p, row in zip(params, u):
        np.testing.assert_allclose(cal._to_unit(p), row, atol=1e-12)
        for name, lo, hi in cal.SPACE:
            assert lo <= p[name] <= hi


def test_config_is_checked():
    with pytest.raises(ValueError, match="report_seed"):
        cal.CalibrationConfig(seed=3, report_seed=3).validate()
    with pytest.raises(ValueError, match="one entry per round"):
        cal.CalibrationConfig(refine=(4, 4), refine_sigma=(0.1,)).validate()
    with pytest.raises(ValueError, match="train_trials"):
        cal.CalibrationConfig(train_trials=1).validate()
    with pytest.raises(ValueError, match="final_replicates"):
        cal.CalibrationConfig(final_replicates=0).validate()
    assert cal.main(["--report-seed", "0"]) == 2  # one line on stderr, no traceback
    with pytest.raises(SystemExit) as exc:
        cal.main(["--help"])
    assert exc.value.code == 0


@pytest.mark.parametrize("changes, message", [
    (dict(seed=2**70), "seed must be <= 4294967295 (2**32 - 1"),
    (dict(report_seed=2**32), "report_seed must be <= 4294967295"),
    (dict(seed=-1), "seed must be >= 0, got -1"),
    (dict(refine=(4,), refine_sigma=(5.0,)), "refine_sigma = 5 is wider than 0.5"),
    (dict(refine=(4,), refine_sigma=(0.0,)), "refine_sigma must be > 0"),
    (dict(parents=111), "parents = 111 is more than the coarse round's 110 candidates"),
    (dict(final=246), "final = 246 is more than the loop's 245 candidates"),
    (dict(parents=0), "parents must be >= 1"),
])
def test_config_bounds(changes, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        cal.CalibrationConfig(**changes).validate()


def test_tiny_bounds_are_met():
    """The bounds admit the smallest search (one coarse candidate, no refinement)."""
    assert TINY.validate() is TINY
    cal.CalibrationConfig(coarse=1, refine=(), refine_sigma=(), parents=5, final=1).validate()
    cal.CalibrationConfig(refine=(4,), refine_sigma=(cal.SIGMA_MAX,), final=114, parents=110).validate()


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("danceestim calibrate: error: "), err
    return err[0]


def test_command_line_errors_are_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    from danceestim.experiments import cli

    monkeypatch.chdir(tmp_path)  # the default --out, results/calibration, must not appear
    for args, message in [
        (["--seed", str(2**70)], "seed must be <= 4294967295"),
        (["--refine", "4", "--refine-sigma", "5", "--parents", "100", "--final", "50"], "refine_sigma = 5 is wider"),
        (["--refine-sigma", "5"], "one entry per round"),
        (["--parents", "200"], "parents = 200 is more than"),
        (["--final", "500"], "final = 500 is more than"),
    ]:
        assert cli.main(["calibrate"] + args) == 2, args
        assert message in _error_line(capsys), args
    assert not (tmp_path / "results").exists()
    file = tmp_path / "notes.txt"
    file.write_text("mine")
    assert cal.main(["--out", str(file), "--quiet"]) == 2
    assert f"--out {file} is a file: the calibration writes a folder" in _error_line(capsys)
    assert file.read_text() == "mine"
    assert cal.main(["--out", str(file / "cal"), "--quiet"]) == 2  # under a file: cannot be created
    assert f"cannot create the output folder {file / 'cal'}" in _error_line(capsys)
    if pathlib.Path("/proc/self").is_dir():  # a folder nobody can create files in (root included)
        assert cal.main(["--out", "/proc/danceestim-cal", "--quiet"]) == 2
        assert "cannot create the output folder /proc/danceestim-cal" in _error_line(capsys)
    with pytest.raises(ValueError, match="is a file"):  # the library call checks it too, before any work
        cal.run_calibration(file, TINY, progress=False)


def test_set_show_config_and_list_keys(tmp_path, capsys, monkeypatch):
    """``danceestim calibrate`` takes --set, --show-config and --list-keys like every command: the
    settings are the defaults, then --set, then the options that name a setting; nothing runs
    and no folder is made."""
    from danceestim.experiments import cli, settings

    monkeypatch.chdir(tmp_path)
    assert cli.main(["calibrate", "--set", "coarse=8", "--set", "refine=4,4", "--set", "refine_sigma=0.1,0.05",
                     "--final-seeds", "3", "--show-config"]) == 0
    shown = json.loads(capsys.readouterr().out)
    want = settings.to_dict(cal.CalibrationConfig(coarse=8, refine=(4, 4), refine_sigma=(0.1, 0.05), final_seeds=3))
    assert shown == want
    # an option wins over --set (as --seed does for the other commands); the module's own parser agrees
    for run in (lambda a: cli.main(["calibrate", *a]), cal.main):
        assert run(["--set", "seed=5", "--seed", "7", "--refine", "--refine-sigma", "--show-config"]) == 0
        shown = json.loads(capsys.readouterr().out)
        assert (shown["seed"], shown["refine"], shown["refine_sigma"]) == (7, [], [])
    assert cli.main(["calibrate", "--set", "final=3", "--list-keys"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# danceestim calibrate: the keys of --set KEY=VALUE")
    listed = {line.split(" = ")[0]: line for line in lines[1:]}
    assert list(listed) == [f.name for f in dataclasses.fields(cal.CalibrationConfig)]
    assert listed["final"].startswith("final = 3 ") and "# finalists: the loop's best candidates" in listed["final"]
    assert listed["refine"].startswith("refine = 45,45,45 ")
    for name, line in listed.items():
        meaning = {f.name: f for f in dataclasses.fields(cal.CalibrationConfig)}[name].metadata["help"]
        assert line.endswith(f"   # {meaning}"), line
    for args, message in [
        (["--set", "coarse=0"], "coarse must be >= 1, got 0"),
        (["--set", "nope=1"], "unknown config key 'nope': CalibrationConfig has"),
        (["--set", "refine_sigma=0.1,x"], "bad value for 'refine_sigma': expected a number, got 'x'"),
        (["--set", "seed=1"], "report_seed must differ from seed"),
        (["--set", "final_replicates", "--show-config"], "override 'final_replicates' is not of the form key=value"),
    ]:
        assert cli.main(["calibrate", *args, "--list-keys"]) == 2, args
        assert message in _error_line(capsys), args
    assert not any(tmp_path.iterdir())


def cal_c(res):
    from danceestim import sim
    return sim.Subject(**res["subject_c"]).check()


@pytest.mark.slow
def test_replicates_are_independent_paper_runs():
    """A candidate's replicates are copies with their own draws (and NN seeds): the row is
    their mean, the counts their sum. (One replicate, the plain run, is the loop's default:
    the end-to-end test below; three copies here are three leaders, as in every simulation of
    that test, so both run one set of programs.)"""
    import jax

    from danceestim import sim

    c = sim.SUBJECTS["C"]
    key = jax.random.key(5)
    three = cal.evaluate_candidates([c], key, train_trials=TINY.train_trials, test_trials=TINY.test_trials,
                                    chunk_size=TINY.chunk_size, progress=False, replicates=3)
    assert len(three) == 1 and three[0]["subject"] == "C" and three[0]["replicates"] == 3
    # 2 trials x (8 + 4) transitions per run
    assert three[0]["hmm_success"] + three[0]["hmm_stop"] + three[0]["hmm_mistake"] == 3 * 2 * 12
    assert three[0]["nn_rate_method1_sd"] >= 0.0
    assert three[0]["fy_gap_median"] == pytest.approx(three[0]["fy_ccl_median"] - three[0]["fy_rt_median"])


@pytest.mark.slow
def test_calibration_end_to_end_on_a_tiny_budget(tmp_path, capsys):
    out = tmp_path / "cal"
    res = cal.run_calibration(out, TINY, progress=False)
    for name in ("state.json", "candidates.csv", "calibration.json", "residuals.csv", "calibration.md"):
        assert (out / name).is_file(), name
    with open(out / "candidates.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == TINY.coarse + sum(TINY.refine) == res["candidates"]
    assert {int(r["round"]) for r in rows} == {0, 1}
    scores = [float(r["score"]) for r in rows]
    assert all(np.isfinite(scores))
    # the finalists: the best candidate of the loop and the incumbent (today's C), judged on
    # the same runs; the chosen C is the better of them and a valid subject
    from danceestim import sim

    finals = res["finalists"]
    assert len(finals) == TINY.final + 1 and [f["incumbent"] for f in finals].count(True) == 1
    incumbent = next(f for f in finals if f["incumbent"])
    # the winner has the lowest score of its mean metrics, recomputed here from those metrics
    assert all(f["score"] == pytest.approx(cal.score(f["metrics"])) for f in finals)
    assert res["chosen"]["score"] == pytest.approx(min(cal.score(f["metrics"]) for f in finals))
    best = min(rows, key=lambda r: float(r["score"]))
    for name, _, _ in cal.SPACE:
        assert incumbent["params"][name] == getattr(sim.SUBJECTS["C"], name)
        want = getattr(sim.SUBJECTS["C"], name) if res["chosen"]["incumbent"] else float(best[name])
        assert res["chosen"]["params"][name] == pytest.approx(want)
        # the calibrated C (the literal, the report's C): rounded to the literal's decimals
        assert res["subject_c"][name] == round(res["chosen"]["params"][name], cal.LITERAL_DIGITS)
        assert res["subject_c"][name] == pytest.approx(want, abs=0.5 * 10 ** -cal.LITERAL_DIGITS)
    assert res["subject_literal"].startswith("Subject('C', ")
    # the residual table: every target, simulated on the report seed
    assert [r["target"] for r in res["residuals"]] == list(cal.PAPER_TARGETS)
    c = {r["subject"]: r for r in res["report"]}["C"]
    for r in res["residuals"]:
        assert r["simulated"] == c[r["target"]] and r["residual"] == pytest.approx(c[r["target"]] - r["paper"])
    assert set(res["checks"]) == {"A", "B"} and res["features_md5"]
    # the finalist's expected values: the mean over its final runs (keys x replicates)
    assert res["chosen"]["runs"] == TINY.final_seeds * TINY.final_replicates
    for r in res["residuals"]:
        assert r["expected"] == res["chosen"]["metrics"][r["target"]] and r["expected_sd"] >= 0
    assert json.loads((out / "calibration.json").read_text())["residuals"] == res["residuals"]
    assert "| fy_ccl_p5 |" in (out / "calibration.md").read_text()

    # the report is the paper run's protocol: the same rows as evaluate_candidates of A, B, C
    import jax
    again_rows = cal.evaluate_candidates([sim.SUBJECTS["A"], sim.SUBJECTS["B"], cal_c(res)],
                                         jax.random.key(TINY.report_seed),
                                         train_trials=TINY.train_trials, test_trials=TINY.test_trials,
                                         chunk_size=TINY.chunk_size, progress=False)
    assert [r["nn_success"] for r in again_rows] == [r["nn_success"] for r in res["report"]]

    # a rerun with the same settings resumes after the last stage: nothing is simulated again
    again = cal.run_calibration(out, TINY, progress=False)
    assert again["chosen"] == res["chosen"] and again["timings_s"]["this_call"] < 5.0
    # another calibration's folder is refused (one line, status 2), unless fresh
    other = cal.CalibrationConfig(**{**TINY.__dict__, "coarse": 4})
    with pytest.raises(cal.CalibrationError, match="other settings"):
        cal.run_calibration(out, other, progress=False)
    assert cal.main(["--out", str(out), "--coarse", "9", "--quiet"]) == 2  # (9: at least the 8 default parents)
    assert "other settings" in capsys.readouterr().err
