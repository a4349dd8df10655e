"""experiments.calibrate: the score, the search's sampling, and a whole calibration on a tiny
budget (files, resume, refusal of another calibration's folder)."""

import csv
import json

import numpy as np
import pytest

from danceestim.experiments import calibrate as cal

TINY = cal.CalibrationConfig(coarse=3, refine=(2,), refine_sigma=(0.1,), parents=2, loop_train_trials=2,
                             loop_test_trials=1, final=1, final_seeds=1, train_trials=2, test_trials=1, chunk_size=8)


def test_score_is_the_scaled_squared_residuals():
    row = dict(cal.PAPER_TARGETS)
    assert cal.score(row) == 0.0
    row["hmm_rate_method1"] += 2 * cal.SCALES["hmm_rate_method1"]
    row["fy_rt_p5"] -= cal.SCALES["fy_rt_p5"]
    assert cal.score(row) == pytest.approx(5.0)
    row["nn_rate_method2"] = float("nan")
    assert cal.score(row) == float("inf")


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
    assert cal.main(["--report-seed", "0"]) == 2  # one line on stderr, no traceback
    with pytest.raises(SystemExit) as exc:
        cal.main(["--help"])
    assert exc.value.code == 0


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
    # the finalist is the best candidate of the loop; the chosen C is a valid subject
    best = min(rows, key=lambda r: float(r["score"]))
    for name, _, _ in cal.SPACE:
        assert res["chosen"]["params"][name] == pytest.approx(float(best[name]))
        assert res["subject_c"][name] == pytest.approx(float(best[name]))
    assert res["subject_literal"].startswith("Subject('C', ")
    # the residual table: every target, simulated on the report seed
    assert [r["target"] for r in res["residuals"]] == list(cal.PAPER_TARGETS)
    c = {r["subject"]: r for r in res["report"]}["C"]
    for r in res["residuals"]:
        assert r["simulated"] == c[r["target"]] and r["residual"] == pytest.approx(c[r["target"]] - r["paper"])
    assert set(res["checks"]) == {"A", "B"} and res["features_md5"]
    assert json.loads((out / "calibration.json").read_text())["residuals"] == res["residuals"]
    assert "| fy_ccl_p5 |" in (out / "calibration.md").read_text()

    # a rerun with the same settings resumes after the last stage: nothing is simulated again
    again = cal.run_calibration(out, TINY, progress=False)
    assert again["chosen"] == res["chosen"] and again["timings_s"]["this_call"] < 5.0
    # another calibration's folder is refused (one line, status 2), unless fresh
    other = cal.CalibrationConfig(**{**TINY.__dict__, "coarse": 4})
    with pytest.raises(cal.CalibrationError, match="other settings"):
        cal.run_calibration(out, other, progress=False)
    assert cal.main(["--out", str(out), "--coarse", "5", "--quiet"]) == 2
    assert "other settings" in capsys.readouterr().err
