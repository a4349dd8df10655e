"""Figures (PNG): Fig. 11-like outcome grids, Fig. 12/13-like Fy overlays, sweep plots.

Every figure is written through :mod:`danceestim.files` (whole or not at all)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402,F401
import numpy as np  # noqa: E402

from danceestim import files  # noqa: E402
from danceestim.data import Dataset, Transitions  # noqa: E402
from danceestim.knowledge import PAPER_SEQUENCES, Outcome, Step  # noqa: E402
from danceestim.metrics import outcomes  # noqa: E402

_COLORS = {Outcome.SUCCESS: "#2a9d3a", Outcome.STOP: "#e9a21b", Outcome.MISTAKE: "#d62828"}
_MARKS = {Outcome.SUCCESS: "o", Outcome.STOP: "s", Outcome.MISTAKE: "x"}


def _save(fig, path) -> None:
    """Save ``fig`` as PNG atomically (a kill never leaves a truncated image) and close it."""
    try:
        with files.atomic_open(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=110)
    finally:
        plt.close(fig)


def outcome_grid(path, subject: str, table: Transitions, decisions: dict[str, np.ndarray], sequence_of: np.ndarray):
    """Fig. 11-like: one panel per method; rows = trials, columns = transitions of the sequence."""
    methods = list(decisions)
    fig, axes = plt.subplots(2, len(methods), figsize=(3.2 * len(methods), 6.5), squeeze=False)
    names = list(PAPER_SEQUENCES)
    for col, m in enumerate(methods):
        o = outcomes(decisions[m], table.next)
        for row, seq_name in enumerate(names):
            ax = axes[row, col]
            sel = sequence_of[table.rollout] == row
            dances = np.unique(table.rollout[sel])
            for i, r in enumerate(dances):
                rs = sel & (table.rollout == r)
                for j, oo in zip(table.index[rs], o[rs]):
                    ax.scatter(j, i, c=_COLORS[Outcome(int(oo))], marker=_MARKS[Outcome(int(oo))], s=28)
            seq = PAPER_SEQUENCES[seq_name]
            ax.set_xticks(range(len(seq) - 1))
            ax.set_xticklabels([f"{a.name}\n{b.name}" for a, b in zip(seq[:-1], seq[1:])], fontsize=6)
            ax.set_ylabel("trial" if col == 0 else "")
            ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
            ax.set_title(f"{m}: {seq_name}", fontsize=9)
            ax.invert_yaxis()
    handles = [plt.Line2D([], [], color=_COLORS[k], marker=_MARKS[k], linestyle="", label=k.label) for k in Outcome]
    fig.legend(handles=handles, loc="lower center", ncol=3)
    fig.suptitle(f"Subject {subject}: estimates per trial and transition")
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    _save(fig, path)


def fy_overlay(path, data: dict[str, Dataset], *, before=1.0, after=0.5):
    """Fig. 12/13-like: Fy around CCR->CCL vs CCR->RT, mean and trial spread, per subject."""
    fig, axes = plt.subplots(1, len(data), figsize=(5 * len(data), 3.6), squeeze=False)
    for ax, (name, ds) in zip(axes[0], data.items()):
        tab = ds.transitions()
        rate = ds.rate_hz
        lo, hi = int(round(before * rate)), int(round(after * rate))
        t = (np.arange(-lo, hi)) / rate
        for nxt, color in ((Step.CCL, "#1d3557"), (Step.RT, "#e63946")):
            sel = (tab.prev == Step.CCR) & (tab.next == nxt)
            traces = np.stack([ds.forces[r, b - lo: b + hi, 1] for r, b in zip(tab.rollout[sel], tab.boundary[sel])])
            mu, sd = traces.mean(0), traces.std(0)
            ax.plot(t, mu, color=color, label=f"CCR->{nxt.name} (n={len(traces)})")
            ax.fill_between(t, mu - sd, mu + sd, color=color, alpha=0.2)
        ax.axvline(0, color="k", lw=0.8)
        ax.set_xlabel("time from step boundary [s]")
        ax.set_ylabel("Fy [N]")
        ax.set_title(f"subject {name}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def heatmap(path, matrix, xlabels, ylabels, xname, yname, title):
    fig, ax = plt.subplots(figsize=(1 + 0.7 * len(xlabels), 1 + 0.5 * len(ylabels)))
    im = ax.imshow(matrix, cmap="viridis", vmin=0, vmax=100, aspect="auto")
    ax.set_xticks(range(len(xlabels)))
    ax.set_xticklabels(xlabels, rotation=45, fontsize=7)
    ax.set_yticks(range(len(ylabels)))
    ax.set_yticklabels(ylabels, fontsize=7)
    for i in range(len(ylabels)):
        for j in range(len(xlabels)):
            ax.text(j, i, f"{matrix[i, j]:.0f}", ha="center", va="center", fontsize=6, color="w")
    ax.set_xlabel(xname)
    ax.set_ylabel(yname)
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="success rate, method 1 [%]")
    fig.tight_layout()
    _save(fig, path)


def tradeoff(path, curves: dict[str, tuple[np.ndarray, np.ndarray]], title):
    """STOP rate vs mistake rate as kappa varies, one curve per label."""
    fig, ax = plt.subplots(figsize=(5, 4))
    for label, (stop, mistake) in curves.items():
        ax.plot(stop, mistake, marker="o", ms=3, label=label)
    ax.set_xlabel("STOP rate [%]")
    ax.set_ylabel("mistake rate [%]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def skill_curve(path, skill, rates: dict[str, np.ndarray]):
    fig, ax = plt.subplots(figsize=(5, 3.5))
    order = np.argsort(skill)
    for label, r in rates.items():
        ax.plot(np.asarray(skill)[order], np.asarray(r)[order], marker="o", label=label)
    ax.set_xlabel("leader skill (0 = novice, 1 = expert)")
    ax.set_ylabel("success rate, method 1 [%]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def closed_loop_curves(path, curves: dict[str, dict[str, np.ndarray]], n_last: int):
    """STOP, mistakes and completed dances against kappa per subject: closed loop (solid)
    against offline decisions on the same dances (dashed)."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    panels = [("stop", "STOP decisions"), ("mistake", "mistakes"), ("completed", "completed dances")]
    for ax, (what, title) in zip(axes, panels):
        for i, (subj, c) in enumerate(curves.items()):
            color = f"C{i}"
            off_key = "offline_successful_sequences" if what == "completed" else f"offline_{what}"
            ax.plot(c["kappa"], c[f"closed_{what}"], "o-", color=color, label=f"{subj} closed loop")
            ax.plot(c["kappa"], c[off_key], "s--", color=color, alpha=0.7, label=f"{subj} offline")
        ax.set_xscale("log")
        ax.set_xlabel("kappa")
        ax.set_ylabel("count")
        ax.set_title(title)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Closed loop (halt) vs offline, L = {n_last}: a closed-loop dance ends at its first error")
    _save(fig, path)
