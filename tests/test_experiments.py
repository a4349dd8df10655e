"""The experiments: CLI end to end on a tiny setting, sweep resume, notebook, bad arguments.

The end-to-end runs (the paper run, and one sweep module fixture shared by the sweep tests) are marked ``slow``
(``python -m pytest -m "not slow"`` leaves them out); ``test_bad_arguments`` is the quick CLI check."""

import csv
import json
import shutil

import pytest
from helpers import assert_parquet_copies

from danceestim.experiments import cli


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


TINY = ["--set", "sim.subjects=A,C", "--set", "sim.train_trials=2", "--set", "hmm.n_mix=1", "--set", "hmm.n_iter=3",
        "--set", "nn.epochs=40", "--set", "nn.widths=8", "--set", "nn.learning_rates=0.01",
        "--set", "hmm_mmi_steps=3", "--no-progress"]


@pytest.mark.slow
def test_paper_cli_end_to_end(tmp_path, capsys):
    out = tmp_path / "paper"
    # --closed-loop in halt mode only here (recover: tests/test_sim_closed_loop.py; each mode
    # is one more compiled closed-loop program per method kind, ~20 s)
    assert cli.main(["paper", "--out", str(out), "--seed", "4", "--closed-loop", "--set", "closed_loop_modes=halt",
                     "--set", "sim.test_trials=2"] + TINY) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["version"] == 1 and set(res["results"]) == {"A", "C"}
    for _subj, by_method in res["results"].items():
        assert set(by_method) == {"hmm", "hmm_mmi", "nn", "rules"}
        for _m, r in by_method.items():
            # 2 trials x 8 transitions (sequence 1) + 2 x 4 (sequence 2); 4 dances
            assert r["transitions"] == 2 * 8 + 2 * 4 == 24
            assert r["success"] + r["stop"] + r["mistake"] == 24
            assert r["sequences"] == 4
            assert 0 <= r["rate_method1"] <= 100 and abs(r["rate_method1"] - 100 * r["success"] / 24) < 1e-9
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
                assert r["success"] + r["stop"] + r["mistake"] + r["not_reached"] == 24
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


# One sweep for the sweep tests (module fixture), on the paper test's subjects, trial counts,
# HMM and NN settings (the same shapes: the sweep reuses the programs the paper test compiled,
# simulation and closed loop included): kappa x L x M x N at T = hmm.n_segments = 8 with N = 7
# (N != T: init_left_to_right) and N = 8 (N = T: the paper's initialisation), and kappa x L in
# closed loop (kappa = 1000 turns decisions into STOPs, so halted dances end early).
SUBJECTS = ("A", "C")
SWEEP = ["--set", "sim.subjects=A,C", "--set", "sim.train_trials=2", "--set", "sim.test_trials=2",
         "--set", "hmm.n_mix=1", "--set", "hmm.n_iter=3", "--set", "hmm.n_segments=8", "--set", "n_states=7,8",
         "--set", "kappa=1,1000", "--set", "n_last=1,8", "--set", "n_mix=1,2", "--set", "t_effective=0.3",
         "--set", "nn.epochs=40", "--set", "nn.widths=8", "--set", "nn.learning_rates=0.01", "--no-progress",
         "--closed-loop"]
TRANSITIONS = 2 * 8 + 2 * 4  # per subject: 2 test trials of sequence 1 (8 transitions) and of sequence 2 (4)


@pytest.fixture(scope="module")
def sweep_folder(tmp_path_factory):
    """One finished sweep (grid, NN trade-off, closed loop) and what its run wrote."""
    out = tmp_path_factory.mktemp("sweep") / "sweep"
    assert cli.main(["sweep", "--out", str(out)] + SWEEP) == 0
    return out, _rows(out / "cells.csv"), json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_sweep_grid_with_fixed_t(sweep_folder):
    """N != T and N = T at one T: each N one group, L only up to its N, every count complete."""
    _, rows, summary = sweep_folder
    # L = 8 only exists for N = 8: subject x kappa x M x ((1 L for N=7) + (2 L for N=8))
    assert len(rows) == 2 * 2 * 2 * (1 + 2)
    assert {r["subject"] for r in rows} == set(SUBJECTS)
    assert {r["n_segments"] for r in rows} == {"8"} and {r["n_states"] for r in rows} == {"7", "8"}
    assert {(r["n_states"], r["n_last"]) for r in rows} == {("7", "1"), ("8", "1"), ("8", "8")}
    for r in rows:
        assert int(r["success"]) + int(r["stop"]) + int(r["mistake"]) == int(r["transitions"]) == TRANSITIONS
    assert summary["cells"] == summary["cells_done"] == summary["cells_computed"] == 24
    assert summary["groups_trained"] == [[8, 7], [8, 8]]


@pytest.mark.slow
def test_sweep_resumes_without_loss_or_duplicates(sweep_folder, tmp_path):
    ref, full, _ = sweep_folder
    out = tmp_path / "sweep"
    shutil.copytree(ref, out)
    # interrupt: drop the N=8 group and leave a torn half-line behind
    lines = (out / "cells.csv").read_text().splitlines(keepends=True)
    kept = [lines[0]] + [l for l in lines[1:] if ",8,8," not in l]
    assert len(kept) == 1 + 8
    (out / "cells.csv").write_text("".join(kept) + "A,1.0,1,1,8,8,0.3,1")
    assert cli.main(["sweep", "--out", str(out)] + SWEEP) == 0
    again = _rows(out / "cells.csv")
    keys = [(r["subject"], r["kappa"], r["n_last"], r["n_mix"], r["n_states"], r["n_segments"]) for r in again]
    assert len(keys) == len(set(keys)) == 24
    assert sorted(map(str, again)) == sorted(map(str, full))  # same cells, same numbers
    summary = json.loads((out / "summary.json").read_text())
    assert summary["groups_trained"] == [[8, 8]]  # only the N=8 group was trained and scored again
    assert (summary["cells_reused"], summary["cells_computed"]) == (8, 16)
    assert summary["closed_loop"]["computed"] == 0  # the rerun reuses every closed-loop row
    assert (out / "closed_loop.csv").read_text() == (ref / "closed_loop.csv").read_text()
    for f in ["heat_kappa_L_A.png", "heat_M_N_A.png", "heat_kappa_L_C.png", "heat_M_N_C.png",
              "tradeoff_stop_mistake.png"]:
        assert (out / f).exists()
    assert_parquet_copies(out, ["cells", "nn_tradeoff", "closed_loop"])  # rewritten from the final CSVs


@pytest.mark.slow
def test_sweep_closed_loop_kappa_l(sweep_folder, tmp_path):
    """``sweep --closed-loop``: one row per subject x kappa x L beside the offline decisions on
    the same dances (a rerun reuses every row: the resume test above); sharding it is refused."""
    out, _, summary = sweep_folder
    rows = _rows(out / "closed_loop.csv")
    assert [(r["subject"], r["kappa"], r["n_last"]) for r in rows] == [
        (s, k, l_) for s in SUBJECTS for k, l_ in [("1.0", "1"), ("1000.0", "1"), ("1.0", "8"), ("1000.0", "8")]]
    for r in rows:
        closed = sum(int(r[f"closed_{k}"]) for k in ("success", "stop", "mistake", "not_reached"))
        assert closed == int(r["transitions"]) == TRANSITIONS
        # the closed loop halts at the first error: it completes exactly the dances offline gets right
        assert int(r["closed_completed"]) == int(r["offline_successful_sequences"])
    assert (out / "closed_loop.png").stat().st_size > 0
    assert summary["closed_loop"]["cells"] == summary["closed_loop"]["computed"] == 4  # kappa x L
    assert cli.main(["sweep", "--out", str(tmp_path / "s"), "--shard", "1/2"] + SWEEP) == 2
