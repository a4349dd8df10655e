"""The experiments: CLI end to end on a tiny setting, sweep resume, notebook, bad arguments.

The end-to-end runs take 15-60 s each on 2 cores and are marked ``slow``
(``python -m pytest -m "not slow"`` leaves them out); ``test_bad_arguments`` is the quick CLI check."""

import csv
import json

import pytest
from helpers import assert_parquet_copies

from danceestim.experiments import cli


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


TINY = ["--set", "sim.subjects=A,C", "--set", "sim.train_trials=3", "--set", "hmm.n_mix=1", "--set", "hmm.n_iter=3",
        "--set", "nn.epochs=40", "--set", "nn.widths=8", "--set", "nn.learning_rates=0.01",
        "--set", "hmm_mmi_steps=3", "--no-progress"]


@pytest.mark.slow
def test_paper_cli_end_to_end(tmp_path, capsys):
    out = tmp_path / "paper"
    # --closed-loop in halt mode only here (recover: tests/test_sim_closed_loop.py; each mode
    # is one more compiled closed-loop program per method kind, ~20 s)
    assert cli.main(["paper", "--out", str(out), "--seed", "4", "--closed-loop", "--set", "closed_loop_modes=halt",
                     "--set", "sim.test_trials=5"] + TINY) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["version"] == 1 and set(res["results"]) == {"A", "C"}
    for _subj, by_method in res["results"].items():
        assert set(by_method) == {"hmm", "hmm_mmi", "nn", "rules"}
        for _m, r in by_method.items():
            # 5 trials x 8 transitions (sequence 1) + 5 x 4 (sequence 2); 10 dances
            assert r["transitions"] == 5 * 8 + 5 * 4 == 60
            assert r["success"] + r["stop"] + r["mistake"] == 60
            assert r["sequences"] == 10
            assert 0 <= r["rate_method1"] <= 100 and abs(r["rate_method1"] - 100 * r["success"] / 60) < 1e-9
    for f in ["table1.csv", "table1.md", "table2.csv", "table2.md", "config.json", "fig11_A.png", "fig11_C.png",
              "fig12_13_fy.png"]:
        assert (out / f).stat().st_size > 0, f
    assert len(_rows(out / "table1.csv")) == 8
    for subj in ("A", "C"):  # Sec. V-C as a file: Fy at the boundary over the test trials
        for t in ("CCR->CCL", "CCR->RT"):
            lf = res["lead_forces"][subj][t]
            assert lf["n"] > 0 and lf["fy_range"][0] <= lf["fy_median"] <= lf["fy_range"][1]
            assert len(lf["mean_curve"]) == len(lf["t"]) > 1
    assert_parquet_copies(out, ["table1", "table2", "closed_loop_halt"])  # the CSV results, also as Parquet
    assert sorted(res["parquet"]) == ["closed_loop_halt.parquet", "table1.parquet", "table2.parquet"]
    printed = capsys.readouterr().out
    assert "Table II" in printed
    config = json.loads((out / "config.json").read_text())  # one value of the fine-tuning's steps
    assert config["hmm_mmi_steps"] == 3 and config["hmm"]["discriminative_steps"] == 0
    assert res["compiles"]["compiled"] + res["compiles"]["loaded_from_cache"] > 0  # counted, not estimated
    # --closed-loop: the same test dances with consequences, both modes, every online method
    assert set(res["closed_loop"]) == {"halt"}
    for mode in ("halt",):
        by_subject = res["closed_loop"][mode]
        assert set(by_subject) == {"A", "C"}
        for _subj, by_m in by_subject.items():
            assert set(by_m) == {"hmm", "hmm_mmi", "nn"}
            for r in by_m.values():
                assert r["success"] + r["stop"] + r["mistake"] + r["not_reached"] == 60
                assert r["not_reached"] == 0 or mode == "halt"
                assert 0 <= r["rate_method2"] <= 100
        assert len(_rows(out / f"closed_loop_{mode}.csv")) == 6
    a_halt = res["closed_loop"]["halt"]["A"]["hmm"]
    # until its first error a closed-loop dance is its open-loop twin: the same completed dances
    assert a_halt["completed_sequences"] == res["results"]["A"]["hmm"]["successful_sequences"]


def test_bad_arguments(tmp_path, capsys):
    assert cli.main(["paper", "--out", str(tmp_path), "--set", "hmm.nope=1"]) == 2
    assert "unknown config key" in capsys.readouterr().err
    assert cli.main(["paper", "--out", str(tmp_path), "--set", "hmm.kappa=0.5"]) == 2
    assert "kappa must be >= 1" in capsys.readouterr().err
    assert cli.main(["paper", "--out", str(tmp_path), "--set", "hmm.n_mix"]) == 2
    assert "key=value" in capsys.readouterr().err
    assert cli.main(["sweep", "--out", str(tmp_path), "--set", "sim.subjects=Z", "--no-progress"]) == 2
    assert "unknown subject" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["dance"])


SWEEP = ["--set", "sim.subjects=A", "--set", "sim.train_trials=3", "--set", "sim.test_trials=2",
         "--set", "hmm.n_iter=3", "--set", "kappa=1,2", "--set", "n_last=1,2", "--set", "n_mix=1,2",
         "--set", "n_segments=4,5", "--set", "t_effective=0.3", "--no-progress"]


@pytest.mark.slow
def test_sweep_resumes_without_loss_or_duplicates(tmp_path):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "--out", str(out)] + SWEEP) == 0
    full = _rows(out / "cells.csv")
    assert len(full) == 2 * 2 * 2 * 2  # kappa x L x M x N, one subject, one T_effective
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cells"] == summary["cells_done"] == summary["cells_computed"] == 16
    assert summary["groups_trained"] == [[4, 4], [5, 5]]
    # interrupt: drop the N=5 group and leave a torn half-line behind
    lines = (out / "cells.csv").read_text().splitlines(keepends=True)
    kept = [lines[0]] + [l for l in lines[1:] if ",5,5," not in l]
    assert len(kept) == 1 + 8
    (out / "cells.csv").write_text("".join(kept) + "A,1.0,1,1,5,5,0.3,1")
    assert cli.main(["sweep", "--out", str(out)] + SWEEP) == 0
    again = _rows(out / "cells.csv")
    keys = [(r["kappa"], r["n_last"], r["n_mix"], r["n_states"], r["n_segments"]) for r in again]
    assert len(keys) == len(set(keys)) == 16
    assert sorted(map(str, again)) == sorted(map(str, full))  # same cells, same numbers
    summary = json.loads((out / "summary.json").read_text())
    assert summary["groups_trained"] == [[5, 5]]  # only the N=5 group was trained and scored again
    assert (summary["cells_reused"], summary["cells_computed"]) == (8, 8)
    for f in ["heat_kappa_L_A.png", "heat_M_N_A.png", "tradeoff_stop_mistake.png"]:
        assert (out / f).exists()
    assert_parquet_copies(out, ["cells", "nn_tradeoff"])  # rewritten from the final CSVs


@pytest.mark.slow
def test_sweep_fixed_t_general_init(tmp_path):
    """N != T: T fixed at hmm.n_segments, N varied, init_left_to_right."""
    out = tmp_path / "sweep_n"
    args = ["--set", "sim.subjects=A", "--set", "sim.train_trials=3", "--set", "sim.test_trials=2",
            "--set", "hmm.n_iter=3", "--set", "hmm.n_segments=6", "--set", "n_states=3,4", "--set", "kappa=1,2",
            "--set", "n_last=1,4", "--set", "n_mix=1", "--set", "t_effective=0.3", "--no-progress"]
    assert cli.main(["sweep", "--out", str(out)] + args) == 0
    rows = _rows(out / "cells.csv")
    # L = 4 only exists for N = 4: (2 kappa x 1 L for N=3) + (2 kappa x 2 L for N=4)
    assert len(rows) == 2 + 4
    assert {r["n_segments"] for r in rows} == {"6"} and {r["n_states"] for r in rows} == {"3", "4"}
    for r in rows:
        assert int(r["success"]) + int(r["stop"]) + int(r["mistake"]) == int(r["transitions"]) == 24


@pytest.mark.slow
def test_sweep_closed_loop_kappa_l(tmp_path):
    """``sweep --closed-loop``: one row per subject x kappa x L beside the offline decisions on
    the same dances; a rerun reuses every row; sharding it is refused."""
    out = tmp_path / "sweep"
    args = ["--set", "sim.subjects=A", "--set", "sim.train_trials=3", "--set", "sim.test_trials=1",
            "--set", "hmm.n_iter=3", "--set", "kappa=1,1000", "--set", "n_last=1,2", "--set", "n_mix=1",
            "--set", "n_segments=4", "--set", "t_effective=0.3", "--no-progress", "--closed-loop"]
    assert cli.main(["sweep", "--out", str(out)] + args) == 0
    rows = _rows(out / "closed_loop.csv")
    assert [(r["kappa"], r["n_last"]) for r in rows] == [("1.0", "1"), ("1000.0", "1"), ("1.0", "2"), ("1000.0", "2")]
    for r in rows:
        closed = sum(int(r[f"closed_{k}"]) for k in ("success", "stop", "mistake", "not_reached"))
        assert closed == int(r["transitions"]) == 12  # sequence 1 (8) + sequence 2 (4)
        # the closed loop halts at the first error: it completes exactly the dances offline gets right
        assert int(r["closed_completed"]) == int(r["offline_successful_sequences"])
    assert (out / "closed_loop.png").stat().st_size > 0
    assert json.loads((out / "summary.json").read_text())["closed_loop"]["computed"] == 4
    assert cli.main(["sweep", "--out", str(out)] + args) == 0
    assert json.loads((out / "summary.json").read_text())["closed_loop"]["computed"] == 0
    assert cli.main(["sweep", "--out", str(tmp_path / "s"), "--shard", "1/2"] + args) == 2
