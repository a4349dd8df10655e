"""The parameter-study notebook end to end in small mode, judged by its outputs (not its
source): no errors, a figure for every study, printed numbers in range, and the parameters
visibly matter.

The numbers themselves move whenever the simulator or the Feature Extractor changes, so the
checks are ranges and properties that hold by construction (success never rises with kappa, STOP
never falls, the kappa grid is placed on the margins so it turns decisions into STOPs)."""

import pathlib
import re

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

NOTEBOOK = pathlib.Path(__file__).parent.parent / "experiments" / "notebooks" / "parameter_study.ipynb"


def _tagged(printed: str, tag: str) -> dict[str, list[float]]:
    """``{label: values}`` of the printed lines ``[tag] label: v v v``."""
    out = {}
    for line in printed.splitlines():
        m = re.fullmatch(rf"\[{re.escape(tag)}\] (.+?): ([-+0-9.e ]+)", line.strip())
        if m:
            out[m.group(1)] = [float(v) for v in m.group(2).split()]
    return out


def _in_range(values) -> bool:
    v = np.asarray(values, np.float64)
    return bool(np.all(np.isfinite(v)) and np.all((v >= 0.0) & (v <= 100.0)))


@pytest.mark.slow
def test_notebook_runs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert any(c.cell_type == "code" and re.search(r"^SMALL = True", c.source, re.M) for c in nb.cells)
    NotebookClient(nb, timeout=600, kernel_name="python3").execute()
    code = [c for c in nb.cells if c.cell_type == "code"]
    outputs = [o for c in code for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 5, len(images)
    printed = "".join(o.get("text", "") for o in outputs
                      if o.get("output_type") == "stream" and o.get("name") == "stdout")

    # every cell that prints a study also shows its figure
    for c in code:
        text = "".join(o.get("text", "") for o in c.get("outputs", []) if o.get("output_type") == "stream")
        if re.search(r"^\[(kappa x L|M x N|T_eff|trade-off|population)\]", text, re.M):
            assert any("image/png" in o.get("data", {}) for o in c.outputs), text[:200]

    # kappa x L: every subject and L, one value per kappa, in range; the novice's grid is not flat
    kl = _tagged(printed, "kappa x L")
    ls = sorted({int(k.split("L=")[1]) for k in kl})
    assert {k.split()[0] for k in kl} == {"A", "C"} and len(ls) >= 2, printed
    widths = {len(v) for v in kl.values()}
    assert len(widths) == 1 and widths.pop() >= 4, kl
    assert all(_in_range(v) for v in kl.values())
    novice = np.array([kl[f"C L={l_}"] for l_ in ls])
    assert np.ptp(novice) >= 5.0, novice  # the parameters visibly matter (points of success)
    assert np.all(np.diff(novice, axis=1) <= 1e-9), novice  # a larger kappa only adds STOPs

    # M x N and T_effective: complete grids in range, the T_effective grid over all 2 + 6 leaders
    mn = _tagged(printed, "M x N")
    assert ({k.split()[0] for k in mn} == {"A", "C"} and len(mn) >= 4
            and all(_in_range(v) and len(v) >= 2 for v in mn.values()))
    te = _tagged(printed, "T_eff")
    assert len(te) >= 3 and all(_in_range(v) and len(v) == 8 for v in te.values()), te
    assert np.ptp(np.array(list(te.values()))) >= 5.0  # leaders (and windows) differ

    # trade-off: HMM and NN for each subject; kappa from 1 up, STOP up and mistakes down with it
    to = _tagged(printed, "trade-off")
    for subj in ("A", "C"):
        for method in ("HMM", "NN"):
            kappa, stop, mistake = (np.array(to[f"{subj} {method} {what}"])
                                    for what in ("kappa", "STOP %", "mistake %"))
            assert kappa[0] == 1.0 and kappa[-1] > 1.0 and np.all(np.diff(kappa) >= 0)  # printed rounded
            assert len(kappa) == len(stop) == len(mistake) >= 3
            assert _in_range(stop) and _in_range(mistake) and np.all(stop + mistake <= 100.0 + 1e-9)
            assert np.all(np.diff(stop) >= 0) and np.all(np.diff(mistake) <= 0), (subj, method, stop, mistake)
    # kappa spans the novice's margins: its largest turns a good share of decisions into STOPs
    assert to["C HMM STOP %"][-1] >= 20.0 and to["C NN STOP %"][-1] >= 20.0

    # population: every sampled leader, skills 0..1 in order, success in range and rising with skill
    pop = re.findall(r"^\[population\] (\S+) skill=([0-9.]+): HMM ([0-9.]+) NN ([0-9.]+)$", printed, re.M)
    assert len(pop) >= 4, printed
    skill = np.array([float(p[1]) for p in pop])
    hmm, nn = (np.array([float(p[i]) for p in pop]) for i in (2, 3))
    assert skill[0] == 0.0 and skill[-1] == 1.0 and np.all(np.diff(skill) > 0)
    assert _in_range(hmm) and _in_range(nn)
    # experts are easier to follow than novices (both methods together: the HMM alone can sit
    # near 100 % for most of a small population)
    both, half = (hmm + nn) / 2, len(pop) // 2
    assert both[-half:].mean() > both[:half].mean(), (hmm, nn)
