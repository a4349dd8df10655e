"""Figures (PNG): Fig. 11-like outcome grids, Fig. 12/13-like F/T overlays, sweep plots.

Each figure has a builder that returns a :class:`matplotlib.figure.Figure` without touching
pyplot's global state (``heatmap_figure``, ``outcome_grid_figure``, ``fy_overlay_figure``,
``tradeoff_figure``, ``skill_figure``, ``closed_loop_figure``): a notebook displays it inline,
a test inspects it. The writers (``heatmap(path, ...)`` etc., the names the experiments call)
build the same figure, write it through :mod:`danceestim.files` (whole or not at all) with a
tight bounding box (no title or colour bar is ever cut off) and return it.

Names on figures are human ones: :func:`method_label` (``hmm_mmi`` -> "HMM + MMI") and
:func:`sequence_label` (``sequence1`` -> "Sequence 1"), with a readable fallback for any
other name. Heat-map annotations take black or white, whichever contrasts more with their
cell (:func:`text_color`, by WCAG relative luminance).
"""

from __future__ import annotations

import re
import textwrap
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib import colormaps, colors, lines, patches, ticker
from matplotlib.figure import Figure

from danceestim import files
from danceestim.data import Dataset, Transitions
from danceestim.knowledge import PAPER_SEQUENCES, Outcome, Step
from danceestim.metrics import outcomes

__all__ = ["METHOD_NAMES", "CHANNELS", "method_label", "sequence_label", "relative_luminance", "contrast_ratio",
           "text_color", "color_limits", "kappa_label", "heatmap_figure", "heatmap", "outcome_grid_figure",
           "outcome_grid", "fy_overlay_figure", "fy_overlay", "tradeoff_figure", "tradeoff", "skill_figure",
           "skill_curve", "closed_loop_figure", "closed_loop_curves", "save"]

_COLORS = {Outcome.SUCCESS: "#2a9d3a", Outcome.STOP: "#e9a21b", Outcome.MISTAKE: "#d62828"}
_MARKS = {Outcome.SUCCESS: "o", Outcome.STOP: "s", Outcome.MISTAKE: "x"}
DPI = 110
_WINDOW = "#f2d479"  # the Feature Extractor's window (T_effective) on the F/T overlays

METHOD_NAMES = {"hmm": "HMM", "hmm_mmi": "HMM + MMI", "nn": "NN", "rules": "Threshold rules"}
CHANNELS = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")  # the sensor's D = 6 channels, in the data's order
_UNITS = {"F": "N", "M": "N m"}
_METHOD_STYLE = {"hmm": ("o", "-"), "hmm_mmi": ("D", "-."), "nn": ("s", "--"), "rules": ("^", ":")}
_OTHER_STYLES = [("v", ":"), ("P", "-."), ("X", (0, (5, 1))), ("*", (0, (1, 1)))]


# ----------------------------------------------------------------------------- names
def method_label(name: str) -> str:
    """A method's name for figures: "HMM", "HMM + MMI", "NN", "Threshold rules"; any other
    name with its underscores as spaces (``my_method`` -> "my method")."""
    name = str(name)
    return METHOD_NAMES.get(name.lower(), name.replace("_", " "))


def sequence_label(name: str) -> str:
    """A sequence's name for figures: ``sequence1`` -> "Sequence 1"; any other name with its
    underscores as spaces and its first letter capitalised."""
    name = str(name)
    m = re.fullmatch(r"(?i)seq(?:uence)?[ _-]?(\d+)", name)
    if m:
        return f"Sequence {int(m.group(1))}"
    text = name.replace("_", " ")
    return text[:1].upper() + text[1:]


# ----------------------------------------------------------------------------- colour
def relative_luminance(color) -> float:
    """WCAG 2 relative luminance of a colour (0 = black, 1 = white)."""
    rgb = np.asarray(colors.to_rgb(color), np.float64)
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    return float(lin @ np.array([0.2126, 0.7152, 0.0722]))


def contrast_ratio(a, b) -> float:
    """WCAG contrast ratio of two colours, 1 (none) to 21 (black on white)."""
    la, lb = sorted((relative_luminance(a), relative_luminance(b)))
    return (lb + 0.05) / (la + 0.05)


def text_color(background) -> str:
    """"black" or "white", whichever contrasts more with ``background`` (at least 4.58:1,
    the worst case, a mid-grey of luminance 0.18)."""
    return "black" if contrast_ratio(background, "black") >= contrast_ratio(background, "white") else "white"


def color_limits(values, *, min_span: float = 5.0, limits: tuple[float, float] | None = (0.0, 100.0)
                 ) -> tuple[float, float]:
    """``(vmin, vmax)`` of a colour scale from the finite ``values``: their range, widened
    symmetrically to at least ``min_span`` (all-equal data is not one saturated colour) and
    shifted to stay inside ``limits`` (percentages: 0..100). No finite value: ``limits``."""
    if not (np.isfinite(min_span) and min_span > 0):
        raise ValueError(f"min_span must be a positive number, got {min_span!r}")
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return (0.0, max(min_span, 1.0)) if limits is None else (float(limits[0]), float(limits[1]))
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.5 * min_span, mid + 0.5 * min_span
        if limits is not None:
            if lo < limits[0]:
                lo, hi = float(limits[0]), float(limits[0]) + min_span
            if hi > limits[1]:
                lo, hi = float(limits[1]) - min_span, float(limits[1])
            lo = max(lo, float(limits[0]))
    return lo, hi


# ----------------------------------------------------------------------------- saving
def save(fig: Figure, path) -> Figure:
    """Write ``fig`` as PNG atomically (a kill never leaves a truncated image), with a tight
    bounding box so nothing drawn is cut off; returns ``fig``."""
    with files.atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=DPI, bbox_inches="tight", pad_inches=0.08)
    return fig


def _wrap(text: str, width_in: float, fontsize: float) -> str:
    """``text`` wrapped to lines that fit ``width_in`` inches at ``fontsize`` points."""
    chars = max(12, int(width_in * 72 / (0.58 * fontsize)))
    return "\n".join(textwrap.fill(part, chars) for part in str(text).split("\n"))


# ----------------------------------------------------------------------------- heat map
def heatmap_figure(matrix, xlabels: Sequence, ylabels: Sequence, xname: str, yname: str, title: str, *,
                   cbar_label: str = "success rate, method 1 [%]", min_span: float = 5.0,
                   limits: tuple[float, float] | None = (0.0, 100.0), cmap: str = "viridis",
                   decimals: int | None = None) -> Figure:
    """A heat map of ``matrix [len(ylabels), len(xlabels)]`` (NaN = no value, grey).

    The colour scale spans the data (:func:`color_limits`: 62-72 % uses the whole colour map);
    every cell shows its value in black or white by :func:`text_color` (one decimal when the
    data span under 10 units, else none, or ``decimals``), in a font scaled to the cell, and
    only where cells are too small to hold a legible number (< 4.5 pt) are the numbers left
    out. Sizes adapt from 1 x 1 up to large grids.
    """
    m = np.asarray(matrix, np.float64)
    if m.ndim != 2 or m.shape != (len(ylabels), len(xlabels)):
        raise ValueError(f"matrix must have shape [{len(ylabels)}, {len(xlabels)}] (ylabels x xlabels), got {m.shape}")
    ny, nx = m.shape
    vmin, vmax = color_limits(m, min_span=min_span, limits=limits)
    norm = colors.Normalize(vmin=vmin, vmax=vmax)
    cm = colormaps[cmap].with_extremes(bad="#d9d9d9")
    finite = m[np.isfinite(m)]
    if decimals is None:
        decimals = 1 if finite.size and np.ptp(finite) < 10 else 0
    # inches per cell as planned (the axes may get more): 9 x 6 in of cells, more (up to
    # 13.8 x 9 in) before a cell gets smaller than 0.22 x 0.2 in, smaller cells beyond that
    cell_w = min(0.8, max(9.0 / nx, min(0.22, 13.8 / nx)))
    cell_h = min(0.55, max(6.0 / ny, min(0.2, 9.0 / ny)))
    width = max(3.8, 2.2 + cell_w * nx)
    height = max(2.8, 1.6 + cell_h * ny)
    fig = Figure(figsize=(width, height), layout="constrained", dpi=DPI)
    ax = fig.add_subplot()
    im = ax.imshow(np.ma.masked_invalid(m), cmap=cm, norm=norm, aspect="auto", interpolation="nearest")
    tick_fs = float(np.clip(cell_h * 72 * 0.45, 6.0, 9.0))
    xlab = [str(s) for s in xlabels]
    longest = max((len(s) for s in xlab), default=1)
    flat = longest * 0.6 * tick_fs <= cell_w * 72 * 0.9
    # every k-th tick label where the cells are narrower than the labels
    kx = max(1, int(np.ceil(tick_fs * (1.3 if not flat else 0.6 * longest + 0.5) / (cell_w * 72))))
    ky = max(1, int(np.ceil(tick_fs * 1.3 / (cell_h * 72))))
    ax.set_xticks(range(0, nx, kx), xlab[::kx], fontsize=tick_fs, rotation=0 if flat else 45,
                  ha="center" if flat else "right")
    ax.set_yticks(range(0, ny, ky), [str(s) for s in ylabels][::ky], fontsize=tick_fs)
    texts = [f"{v:.{decimals}f}" if np.isfinite(v) else "n/a" for v in m.ravel()]
    chars = max(len(t) for t in texts)
    font = min(10.0, cell_h * 72 * 0.5, cell_w * 72 * 0.85 / (0.6 * chars))
    if font >= 4.5:
        for (i, j), t in zip(np.ndindex(ny, nx), texts):
            face = cm(norm(m[i, j])) if np.isfinite(m[i, j]) else cm.get_bad()
            ax.text(j, i, t, ha="center", va="center", fontsize=font, color=text_color(face))
    ax.set_xlabel(xname)
    ax.set_ylabel(yname)
    ax.set_title(_wrap(title, width - 1.0, 9), fontsize=9)
    cbar = fig.colorbar(im, ax=ax)
    cbar.set_label(_wrap(cbar_label, height - 0.4, 8), fontsize=8)
    cbar.ax.tick_params(labelsize=7)
    return fig


def heatmap(path, matrix, xlabels, ylabels, xname, yname, title, **kw) -> Figure:
    """:func:`heatmap_figure` written to ``path`` (PNG)."""
    return save(heatmap_figure(matrix, xlabels, ylabels, xname, yname, title, **kw), path)


# ----------------------------------------------------------------------------- Fig. 11
def _transition_labels(seq) -> list[str]:
    return [f"{a.name}\n→{b.name}" for a, b in zip(seq[:-1], seq[1:])]


def outcome_grid_figure(subject: str, table: Transitions, decisions: Mapping[str, Any], sequence_of, *,
                        sequences: Mapping[str, Sequence[Any]] | None = None, trial_name: str = "trial") -> Figure:
    """Fig. 11-like: one column per method (human names, :func:`method_label`), one row per
    step sequence that ``table``'s dances dance; in each panel rows = trials (dances),
    columns = the sequence's transitions.

    Args:
        sequence_of: ``[R]`` each dance's position in ``sequences``.
        sequences: name -> steps (Step values or names) of every sequence ``sequence_of``
            counts in; default the paper's (``PAPER_SEQUENCES``). A sequence none of the
            table's dances dances gets no row.
        trial_name: the y-axis label ("trial"; "dance" for recordings).
    """
    methods = list(decisions)
    if not methods:
        raise ValueError("decisions is empty: no method to draw")
    sequences = PAPER_SEQUENCES if sequences is None else sequences
    names = list(sequences)
    sequence_of = np.asarray(sequence_of)
    danced = sequence_of[table.rollout]
    used = [j for j in range(len(names)) if np.any(danced == j)] if len(table) else list(range(len(names)))
    longest = max((len(sequences[names[j]]) for j in used), default=2)
    fig = Figure(figsize=(max(4.0, 3.3 * len(methods), 0.75 * longest), 0.8 + 2.9 * max(len(used), 1)),
                 layout="constrained", dpi=DPI)
    axes = fig.subplots(max(len(used), 1), len(methods), squeeze=False)
    for col, m in enumerate(methods):
        o = outcomes(decisions[m], table.next)
        for row, j in enumerate(used):
            ax = axes[row, col]
            sel = danced == j
            dances = np.unique(table.rollout[sel])
            trial_row = np.searchsorted(dances, table.rollout[sel])
            for kind in Outcome:
                hit = o[sel] == kind
                if hit.any():
                    ax.scatter(table.index[sel][hit], trial_row[hit], c=_COLORS[kind], marker=_MARKS[kind], s=28)
            seq = tuple(Step.parse(x) if isinstance(x, str) else Step(int(x)) for x in sequences[names[j]])
            ax.set_xticks(range(len(seq) - 1), _transition_labels(seq), fontsize=6.5)
            ax.set_xlim(-0.6, len(seq) - 1.4)
            ax.set_xlabel("step transition (current → next)", fontsize=8)
            ax.set_ylabel(trial_name if col == 0 else "", fontsize=8)
            ax.yaxis.set_major_locator(ticker.MaxNLocator(integer=True, min_n_ticks=1))  # whole trials, even one
            ax.tick_params(axis="y", labelsize=7)
            ax.set_title(f"{method_label(m)}: {sequence_label(names[j])}", fontsize=9)
            ax.set_ylim(max(len(dances), 1) - 0.5, -0.5)  # trial 0 at the top
    handles = [lines.Line2D([], [], color=_COLORS[k], marker=_MARKS[k], linestyle="", label=k.label) for k in Outcome]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8)
    fig.suptitle(f"Subject {subject}: estimate per {trial_name} and transition", fontsize=10)
    return fig


def outcome_grid(path, subject: str, table: Transitions, decisions: Mapping[str, Any], sequence_of, **kw) -> Figure:
    """:func:`outcome_grid_figure` written to ``path`` (PNG)."""
    return save(outcome_grid_figure(subject, table, decisions, sequence_of, **kw), path)


# ----------------------------------------------------------------------------- Fig. 12/13
def _channel_index(ch) -> int:
    if isinstance(ch, str):
        if ch not in CHANNELS:
            raise ValueError(f"unknown channel {ch!r}; channels are {', '.join(CHANNELS)}")
        return CHANNELS.index(ch)
    i = int(ch)
    if not 0 <= i < len(CHANNELS):
        raise ValueError(f"channel index must be in 0..{len(CHANNELS) - 1}, got {ch!r}")
    return i


def fy_overlay_figure(data: Mapping[str, Dataset], *, before: float = 1.0, after: float = 0.5,
                      t_effective: float | None = None, offset: float = 0.0, channels="Fy",
                      prev: Step = Step.CCR, nexts: Sequence[Step] = (Step.CCL, Step.RT)) -> Figure:
    """Fig. 12/13-like: the F/T around the ``prev`` -> ``nexts`` boundaries (the paper's
    CCR->CCL against CCR->RT), mean and +-1 SD band over trials, one column per subject with
    one y-scale per channel across subjects. The shaded span is the Feature Extractor's window
    (``t_effective`` seconds ending ``offset`` after the boundary; None: ``EstimatorConfig``'s
    default). ``channels``: a name ("Fy"), several (``("Fx", "Fy")``), or "all" (Fx..Mz)."""
    if not data:
        raise ValueError("data is empty: no subject to draw")
    if t_effective is None:
        from danceestim.estimator import EstimatorConfig

        t_effective = EstimatorConfig().t_effective
    if not (np.isfinite(t_effective) and t_effective > 0 and np.isfinite(offset)):
        raise ValueError(f"t_effective must be a positive number and offset finite, got {t_effective!r} and {offset!r}")
    chans = list(range(len(CHANNELS))) if channels == "all" else [
        _channel_index(c) for c in ([channels] if isinstance(channels, (str, int)) else channels)]
    palette = ["#1d3557", "#e63946", "#2a9d8f", "#f4a261"]
    n_rows, n_cols = len(chans), len(data)
    fig = Figure(figsize=(max(4.5, 4.4 * n_cols), 1.3 + 2.4 * n_rows), layout="constrained", dpi=DPI)
    axes = fig.subplots(n_rows, n_cols, squeeze=False, sharex=True, sharey="row")
    for col, (name, ds) in enumerate(data.items()):
        tab = ds.transitions()
        rate = ds.rate_hz
        lo, hi = int(round(before * rate)), int(round(after * rate))
        t = np.arange(-lo, hi) / rate
        for row, ch in enumerate(chans):
            ax = axes[row, col]
            ax.axvspan(offset - t_effective, offset, color=_WINDOW, alpha=0.55, lw=0, zorder=0)
            for nxt, color in zip(nexts, palette):
                sel = (tab.prev == prev) & (tab.next == nxt)
                inside = sel & (tab.boundary - lo >= 0) & (tab.boundary + hi <= ds.n_samples[tab.rollout])
                if not inside.any():
                    continue
                traces = np.stack([ds.forces[r, b - lo: b + hi, ch]
                                   for r, b in zip(tab.rollout[inside], tab.boundary[inside])])
                mu, sd = traces.mean(0), traces.std(0)
                ax.plot(t, mu, color=color, lw=1.4)
                ax.fill_between(t, mu - sd, mu + sd, color=color, alpha=0.2, lw=0)
                if row == 0:
                    ax.plot([], [], color=color, lw=1.4, label=f"{prev.name}→{Step(nxt).name}: mean, n={len(traces)}")
            ax.axvline(0, color="k", lw=0.8)
            unit = _UNITS[CHANNELS[ch][0]]
            ax.set_ylabel(f"{CHANNELS[ch]} [{unit}]" if col == 0 else "")
            if row == n_rows - 1:
                ax.set_xlabel("time from step boundary [s]")
            if row == 0:
                ax.set_title(f"Subject {name}", fontsize=10)
    for ax in axes[0]:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
    band = patches.Patch(color="0.35", alpha=0.25, lw=0, label="band: ±1 SD over trials")
    window = patches.Patch(color=_WINDOW, alpha=0.55, lw=0,
                           label=f"T_effective = {t_effective:g} s: the estimator's window")
    fig.legend(handles=[band, window], loc="outside lower center", ncol=2, fontsize=8)
    what = "/".join(CHANNELS[c] for c in chans) if len(chans) < len(CHANNELS) else "F/T"
    fig.suptitle(f"{what} around the {prev.name} boundary: mean ± 1 SD over trials, per next step", fontsize=10)
    return fig


def fy_overlay(path, data: Mapping[str, Dataset], *, before: float = 1.0, after: float = 0.5, **kw) -> Figure:
    """:func:`fy_overlay_figure` written to ``path`` (PNG)."""
    return save(fy_overlay_figure(data, before=before, after=after, **kw), path)


# ----------------------------------------------------------------------------- trade-off
def _subject_method(label) -> tuple[str, str | None]:
    """``"A (hmm)"`` or ``("A", "hmm")`` -> ``("A", "hmm")``; a label without a method:
    ``(label, None)``."""
    if isinstance(label, tuple) and len(label) == 2:
        return str(label[0]), str(label[1])
    m = re.fullmatch(r"(.*\S)\s*\((\w+)\)", str(label))
    return (m.group(1), m.group(2)) if m else (str(label), None)


def _groups(xy_px: np.ndarray, min_px: float) -> list[tuple[int, int]]:
    """Runs ``[a, b)`` of consecutive points within ``min_px`` pixels of the run's first."""
    out, a = [], 0
    for i in range(1, len(xy_px) + 1):
        if i == len(xy_px) or np.hypot(*(xy_px[i] - xy_px[a])) > min_px:
            out.append((a, i))
            a = i
    return out


_KAPPA_FS = 6.5


def _free_spot(xy, text: str, boxes: list, dpi: float) -> tuple[float, float]:
    """An offset (points) for ``text`` next to the point ``xy`` (pixels) whose box overlaps
    none of ``boxes`` (tried: right of the point, then above and below it, then left); the
    chosen box is added to ``boxes``."""
    scale = dpi / 72.0
    w, h = 0.58 * _KAPPA_FS * len(text) * scale, 1.25 * _KAPPA_FS * scale
    tries = [(6, 3), (6, -10), (6, 12), (6, -19), (6, 21), (6, -28), (6, 30)]
    tries += [(-6 - w / scale, dy) for _, dy in tries[:5]]
    for dx, dy in tries + [tries[0]]:
        x0, y0 = xy[0] + dx * scale, xy[1] + dy * scale
        box = (x0, y0, x0 + w, y0 + h)
        if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in boxes):
            break
    boxes.append(box)
    return dx, dy


def kappa_label(k: float) -> str:
    """A kappa value for labels, short: 1, 1.5, 1000, 1e4, 3.42e29 (no "e+03")."""
    short = f"{k:.4g}"
    if "e" not in short:
        return short
    mant, exp = f"{k:.2e}".split("e")
    return f"{float(mant):g}e{int(exp)}"


def tradeoff_figure(curves: Mapping[Any, Sequence], title: str, *, kappa=None, scale: str = "symlog",
                    linthresh: float = 1.0) -> Figure:
    """STOP rate against mistake rate [%] as kappa varies, one curve per subject and method.

    ``curves`` maps a label, ``"A (hmm)"`` or ``("A", "hmm")``, to ``(stop, mistake)`` or
    ``(stop, mistake, kappa)`` (kappa of each point; or pass ``kappa=``, one array for all
    curves or a mapping label -> array). Colour = subject, marker and line style = method
    (HMM: circles, solid; NN: squares, dashed; legend with human names). Points are annotated
    with their kappa; consecutive points closer than ~14 px (or at the same place) share one
    label with the range ("κ 1–10"), labels at one place are stacked. ``scale="symlog"``
    (linear below ``linthresh`` %, logarithmic above) keeps experienced subjects' curves near
    the origin apart from a novice's tens of percent, and hollow markers (larger for earlier
    subjects) keep curves that coincide visible; ``"linear"`` for plain axes."""
    if scale not in ("symlog", "linear"):
        raise ValueError(f"scale must be 'symlog' or 'linear', got {scale!r}")
    fig = Figure(figsize=(7.4, 4.8), layout="constrained", dpi=DPI)
    ax = fig.add_subplot()
    subjects: list[str] = []
    others: dict[str, tuple] = {}
    drawn = []
    for label, curve in curves.items():
        stop, mistake = np.asarray(curve[0], np.float64), np.asarray(curve[1], np.float64)
        if stop.shape != mistake.shape or stop.ndim != 1:
            raise ValueError(f"curve {label!r}: stop and mistake must be 1-d of one length, got {stop.shape} and "
                             f"{mistake.shape}")
        kap = curve[2] if len(curve) > 2 else (kappa.get(label) if isinstance(kappa, Mapping) else kappa)
        subj, method = _subject_method(label)
        if subj not in subjects:
            subjects.append(subj)
        key = (method or "").lower()
        if key in _METHOD_STYLE:
            marker, style = _METHOD_STYLE[key]
        else:
            marker, style = others.setdefault(key, _OTHER_STYLES[len(others) % len(_OTHER_STYLES)])
        color = f"C{subjects.index(subj) % 10}"
        text = f"{subj} ({method_label(method)})" if method else subj
        ax.plot(stop, mistake, linestyle=style, marker=marker, ms=max(4.5, 9.0 - 1.5 * subjects.index(subj)),
                mfc="none", mew=1.3, color=color, lw=1.2, label=text, alpha=0.9)
        if kap is not None:
            kap = np.asarray(kap, np.float64)
            if kap.shape != stop.shape:
                raise ValueError(f"curve {label!r}: {kap.size} kappa values for {stop.size} points")
            drawn.append((stop, mistake, kap, color))
    if scale == "symlog":
        for axis in ("x", "y"):
            getattr(ax, f"set_{axis}scale")("symlog", linthresh=linthresh, linscale=1.0)
        ticks = [0, 0.5, 1, 2, 5, 10, 20, 50, 100]
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.set_yticks(ticks, [f"{t:g}" for t in ticks])
        ax.set_xlim(-0.3 * linthresh, 130)  # room for markers at 100 %
        ax.set_ylim(-0.3 * linthresh, 130)
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.set_xlabel("STOP rate [%]" + (f" (linear below {linthresh:g} %, log above)" if scale == "symlog" else ""))
    ax.set_ylabel("mistake rate [%]" + (f" (linear below {linthresh:g} %, log above)" if scale == "symlog" else ""))
    ax.set_title(_wrap(title, 5.8, 9), fontsize=9)
    fig.legend(loc="outside right upper", fontsize=7, title="subject (method)", title_fontsize=7)
    fig.draw_without_rendering()  # the final layout, so pixel distances below are the saved ones
    boxes: list[tuple[float, float, float, float]] = []  # markers and labels placed so far, in pixels
    r = 4.5 * fig.dpi / 72.0
    for line in ax.lines:
        for x, y in ax.transData.transform(np.column_stack([line.get_xdata(), line.get_ydata()]).astype(float)):
            boxes.append((x - r, y - r, x + r, y + r))
    for stop, mistake, kap, color in drawn:
        px = ax.transData.transform(np.column_stack([stop, mistake])) if len(stop) else np.zeros((0, 2))
        for a, b in _groups(px, 14.0):
            lab = f"κ {kappa_label(kap[a])}" if b - a == 1 else f"κ {kappa_label(kap[a])}–{kappa_label(kap[b - 1])}"
            dx, dy = _free_spot(px[a], lab, boxes, fig.dpi)
            ax.annotate(lab, (stop[a], mistake[a]), xytext=(dx, dy), textcoords="offset points", fontsize=_KAPPA_FS,
                        color=color, annotation_clip=False)
    return fig


def tradeoff(path, curves: Mapping[Any, Sequence], title: str, **kw) -> Figure:
    """:func:`tradeoff_figure` written to ``path`` (PNG)."""
    return save(tradeoff_figure(curves, title, **kw), path)


# ----------------------------------------------------------------------------- skill, closed loop
def skill_figure(skill, rates: Mapping[str, Any], *, ylabel: str = "success rate, method 1 [%]",
                 title: str = "Success against leader skill (sampled population)") -> Figure:
    """Success rate against leader skill (0 = novice like C, 1 = expert like A), one line per
    method (human names)."""
    fig = Figure(figsize=(5.6, 3.8), layout="constrained", dpi=DPI)
    ax = fig.add_subplot()
    skill = np.asarray(skill, np.float64)
    order = np.argsort(skill)
    for (label, r), (marker, style) in zip(rates.items(),
                                           [_METHOD_STYLE.get(str(k).lower(), ("o", "-")) for k in rates]):
        ax.plot(skill[order], np.asarray(r, np.float64)[order], marker=marker, linestyle=style,
                label=method_label(label))
    ax.set_xlabel("leader skill (0 = novice like C, 1 = expert like A)")
    ax.set_ylabel(ylabel)
    ax.set_xlim(-0.03, 1.03)
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.set_title(_wrap(title, 5.0, 9), fontsize=9)
    ax.legend(fontsize=8)
    return fig


def skill_curve(path, skill, rates: Mapping[str, Any], **kw) -> Figure:
    """:func:`skill_figure` written to ``path`` (PNG)."""
    return save(skill_figure(skill, rates, **kw), path)


def closed_loop_figure(curves: Mapping[str, Mapping[str, Any]], n_last: int) -> Figure:
    """STOP, mistakes and completed dances against kappa per subject: closed loop (solid)
    against offline decisions on the same dances (dashed)."""
    fig = Figure(figsize=(13, 4.0), layout="constrained", dpi=DPI)
    axes = fig.subplots(1, 3)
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
    return fig


def closed_loop_curves(path, curves: Mapping[str, Mapping[str, Any]], n_last: int) -> Figure:
    """:func:`closed_loop_figure` written to ``path`` (PNG)."""
    return save(closed_loop_figure(curves, n_last), path)
