"""The sweep's figures: heat maps (kappa x L, M x N per subject) and the STOP/mistake trade-off.

Drawn from the cells of the current grid only, around :func:`reference_cell`.

Imports numpy, :mod:`experiments.figures`, :mod:`experiments.configs` and, of
:mod:`experiments.sweep`, ``store`` and ``grid`` only.
"""

from __future__ import annotations

import pathlib
from typing import NamedTuple

import numpy as np

from danceestim.experiments import figures
from danceestim.experiments.configs import SweepConfig
from danceestim.experiments.sweep.grid import grid_keys
from danceestim.experiments.sweep.store import cell_key, read_rows


class Reference(NamedTuple):
    """The cell the sweep's figures are drawn around: the config's ``hmm`` value of each
    coordinate where the grid has it, else the grid's first (for (T, N): its last group)."""

    n_segments: int
    n_states: int
    t_effective: float
    n_mix: int
    n_last: int
    kappa: float


def reference_cell(cfg: SweepConfig) -> Reference:
    groups = cfg.groups()
    ref = (cfg.hmm.n_segments, cfg.hmm.states)
    t, n = ref if ref in groups else groups[-1]
    pick = lambda value, grid: value if value in grid else grid[0]  # noqa: E731
    return Reference(t, n, pick(cfg.hmm.t_effective, cfg.t_effective), pick(cfg.hmm.n_mix, cfg.n_mix),
                     pick(cfg.hmm.n_last, cfg.n_last), pick(cfg.hmm.kappa, cfg.kappa))


def _at(row, **coords) -> bool:
    """Whether a CSV row has every given coordinate (numbers compared to 1e-9)."""
    return all(abs(float(row[k]) - v) < 1e-9 for k, v in coords.items())


def _stop_mistake(rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """STOP and mistake rates [%] of rows and their kappa (the trade-off plot labels its points),
    in increasing kappa."""
    rows = sorted(rows, key=lambda r: float(r["kappa"]))
    n = np.array([float(r["transitions"]) for r in rows])
    return (100 * np.array([float(r["stop"]) for r in rows]) / n,
            100 * np.array([float(r["mistake"]) for r in rows]) / n,
            np.array([float(r["kappa"]) for r in rows]))


def make_sweep_figures(cfg: SweepConfig, out: pathlib.Path) -> None:
    """Heat maps (kappa x L, M x N per subject) and the STOP/mistake trade-off, from the cells
    of the current grid only, around :func:`reference_cell`."""
    out = pathlib.Path(out)
    keys = set(grid_keys(cfg))
    rows = [r for r in read_rows(out / "cells.csv")[1] if cell_key(r) in keys] if (out / "cells.csv").exists() else []
    if not rows:
        return
    ref = reference_cell(cfg)
    subjects = [s for s in cfg.sim.subjects if any(r["subject"] == s for r in rows)]
    for subj in subjects:
        sr = [r for r in rows if r["subject"] == subj]
        heat_kappa_l(cfg, out, subj, sr, ref)
        heat_m_n(cfg, out, subj, sr, ref)
    curves = {}
    for subj in subjects:
        at_ref = {"n_segments": ref.n_segments, "n_states": ref.n_states, "n_mix": ref.n_mix,
                  "t_effective": ref.t_effective, "n_last": ref.n_last}
        curves[f"{subj} (hmm)"] = _stop_mistake([r for r in rows if r["subject"] == subj and _at(r, **at_ref)])
    if (out / "nn_tradeoff.csv").exists():
        kappas = {float(k) for k in cfg.kappa}
        nn_rows = [r for r in read_rows(out / "nn_tradeoff.csv")[1] if float(r["kappa"]) in kappas]
        for subj in subjects:
            curves[f"{subj} (nn)"] = _stop_mistake([r for r in nn_rows if r["subject"] == subj])
    figures.tradeoff(out / "tradeoff_stop_mistake.png", curves,
                     "STOP vs mistakes as kappa grows (per subject and method)")


def heat_kappa_l(cfg: SweepConfig, out: pathlib.Path, subj: str, rows: list[dict], ref: Reference) -> None:
    """Success over kappa x L at the reference M, (T, N) and T_effective (``heat_kappa_L_<s>.png``)."""
    l_idx = {int(l_): i for i, l_ in enumerate(cfg.n_last)}
    k_idx = {float(k): i for i, k in enumerate(cfg.kappa)}
    mat = np.full((len(cfg.n_last), len(cfg.kappa)), np.nan)
    for r in rows:
        if _at(r, n_segments=ref.n_segments, n_states=ref.n_states, n_mix=ref.n_mix, t_effective=ref.t_effective):
            mat[l_idx[int(r["n_last"])], k_idx[float(r["kappa"])]] = float(r["rate_method1"])
    figures.heatmap(out / f"heat_kappa_L_{subj}.png", mat, [f"{k:g}" for k in cfg.kappa],
                    [str(l_) for l_ in cfg.n_last], "kappa", "L",
                    f"subject {subj}: M={ref.n_mix}, T={ref.n_segments}, N={ref.n_states}, T_eff={ref.t_effective}s")


def heat_m_n(cfg: SweepConfig, out: pathlib.Path, subj: str, rows: list[dict], ref: Reference) -> None:
    """Success over M x N at the reference kappa, L and T_effective (``heat_M_N_<s>.png``)."""
    n_axis = [ns for _, ns in cfg.groups()]
    m_idx = {int(m): i for i, m in enumerate(cfg.n_mix)}
    n_idx = {int(n): i for i, n in enumerate(n_axis)}
    mat = np.full((len(n_axis), len(cfg.n_mix)), np.nan)
    for r in rows:
        if _at(r, n_last=ref.n_last, kappa=ref.kappa, t_effective=ref.t_effective) and int(r["n_states"]) in n_idx:
            mat[n_idx[int(r["n_states"])], m_idx[int(r["n_mix"])]] = float(r["rate_method1"])
    figures.heatmap(out / f"heat_M_N_{subj}.png", mat, [str(m) for m in cfg.n_mix], [str(n) for n in n_axis],
                    "M", "N" + (" = T" if not cfg.n_states else f" (T={cfg.hmm.n_segments})"),
                    f"subject {subj}: kappa={ref.kappa:g}, L={ref.n_last}, T_eff={ref.t_effective}s")
