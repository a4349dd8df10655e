"""The experiment figures, drawn on small synthetic inputs and inspected as matplotlib objects
(before saving: the builders return the Figure), then written as PNG."""

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb

from danceestim import PAPER_SEQUENCES, STOP, WALTZ, Step, transition_index
from danceestim.data import Dataset
from danceestim.experiments import figures

RATE = 100.0
STEP = 120  # samples per step
PNG = b"\x89PNG\r\n\x1a\n"


def _luminance(color) -> float:
    """WCAG relative luminance, written out here independently of figures.relative_luminance."""
    out = []
    for c in to_rgb(color):
        out.append(c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4)
    r, g, b = out
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


def _contrast(a, b) -> float:
    la, lb = sorted((_luminance(a), _luminance(b)))
    return (lb + 0.05) / (la + 0.05)


def _png(path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG and len(data) > 1000, path


def _renderer(fig):
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def _inside(extent, box, tol=1.0) -> bool:
    return (extent.x0 >= box.x0 - tol and extent.y0 >= box.y0 - tol and extent.x1 <= box.x1 + tol
            and extent.y1 <= box.y1 + tol)


def dataset(rng, n_subjects=2, n_trials=3) -> Dataset:
    """Dances of the paper sequences, a transition-specific push before each boundary."""
    amps = np.random.default_rng(7).normal(scale=20.0, size=(len(WALTZ), 6))
    seqs = list(PAPER_SEQUENCES.values())
    dances = [(si, sub, tr) for sub in range(n_subjects) for si in range(len(seqs)) for tr in range(n_trials)]
    k_max = max(len(s) for s in seqs)
    forces = np.zeros((len(dances), (k_max + 1) * STEP, 6), np.float32)
    steps = -np.ones((len(dances), k_max), np.int32)
    bounds = -np.ones((len(dances), k_max + 1), np.int32)
    ramp = np.clip((np.arange(STEP) - 60) / 60.0, 0, 1)
    for r, (si, sub, _) in enumerate(dances):
        seq = seqs[si]
        steps[r, : len(seq)] = [int(s) for s in seq]
        bounds[r, : len(seq) + 1] = np.arange(len(seq) + 1) * STEP
        for k in range(len(seq) - 1):
            a = amps[transition_index(seq[k], seq[k + 1])] * (1 + 0.5 * sub) * (1 + 0.1 * rng.normal())
            forces[r, k * STEP:(k + 1) * STEP] += ramp[:, None] * a
        forces[r] += rng.normal(size=forces[r].shape)
    return Dataset(forces=forces, n_samples=np.array([len(seqs[d[0]]) * STEP for d in dances], np.int32), steps=steps,
                   boundaries=bounds, subject=np.array([d[1] for d in dances], np.int32),
                   trial=np.array([d[2] for d in dances], np.int32), rate_hz=RATE,
                   subject_names=tuple("AC"[:n_subjects]), seed=0,
                   meta={"sequence": [d[0] for d in dances]})


# ----------------------------------------------------------------------------- names, colour
def test_human_names():
    assert [figures.method_label(m) for m in ("hmm", "hmm_mmi", "nn", "rules")] == [
        "HMM", "HMM + MMI", "NN", "Threshold rules"]
    assert figures.method_label("my_new_method") == "my new method"  # fallback: never a KeyError
    assert figures.sequence_label("sequence1") == "Sequence 1"
    assert figures.sequence_label("sequence12") == "Sequence 12"
    assert figures.sequence_label("long_dance") == "Long dance"


def test_text_color_contrasts_on_every_colour():
    from matplotlib import colormaps

    for name in ("viridis", "magma", "coolwarm", "Greys"):
        for x in np.linspace(0, 1, 101):
            face = colormaps[name](x)
            ink = figures.text_color(face)
            other = "white" if ink == "black" else "black"
            # the better of the two, and at least WCAG AA for normal text (4.5:1)
            assert _contrast(ink, face) >= _contrast(other, face) and _contrast(ink, face) >= 4.5, (name, x)
            assert abs(_luminance(ink) - _luminance(face)) >= 0.17, (name, x)
    assert figures.text_color("#fde725") == "black"  # viridis' yellow: white on it was unreadable
    assert figures.text_color("#440154") == "white"


def test_color_limits():
    assert figures.color_limits([62.0, 65.0, 72.0]) == (62.0, 72.0)  # the data's range
    lo, hi = figures.color_limits([67.0])
    assert (lo, hi) == (64.5, 69.5)  # widened to the minimum span around the value
    assert figures.color_limits([100.0, 100.0]) == (95.0, 100.0)  # and kept inside 0..100
    assert figures.color_limits([0.5]) == (0.0, 5.0)
    assert figures.color_limits([np.nan, np.nan]) == (0.0, 100.0)
    with pytest.raises(ValueError, match="min_span"):
        figures.color_limits([1.0], min_span=0.0)


# ----------------------------------------------------------------------------- heat maps
def _heat_checks(fig, matrix):
    ax = fig.axes[0]
    im = ax.images[0]
    finite = matrix[np.isfinite(matrix)]
    assert im.norm.vmin <= finite.min() and im.norm.vmax >= finite.max()
    assert im.norm.vmax - im.norm.vmin <= max(np.ptp(finite), 5.0) + 1e-9  # no wider than the data (or 5 points)
    assert ax.get_xlabel() and ax.get_ylabel()
    for t in ax.texts:
        j, i = (int(round(c)) for c in t.get_position())
        v = matrix[i, j]
        face = im.cmap(im.norm(v)) if np.isfinite(v) else im.cmap.get_bad()
        assert _contrast(t.get_color(), face) >= 4.5, (t.get_text(), t.get_color(), face)
        assert abs(_luminance(t.get_color()) - _luminance(face)) >= 0.17
        assert t.get_text() == ("n/a" if not np.isfinite(v) else f"{v:.{len(t.get_text().partition('.')[2])}f}")
    r = _renderer(fig)
    box = fig.bbox
    assert _inside(ax.title.get_window_extent(r), box), "title clipped"
    cbar_ax = fig.axes[1]
    assert _inside(cbar_ax.get_tightbbox(r), box), "colour bar clipped"


def test_heatmap_one_by_one(tmp_path):
    m = np.array([[67.0]])
    fig = figures.heatmap(tmp_path / "h.png", m, ["2"], ["4"], "kappa", "L",
                          "subject C: M=2, T=8, N=8, T_eff=0.3s, a long title that has to wrap onto two lines")
    _png(tmp_path / "h.png")
    _heat_checks(fig, m)
    assert len(fig.axes[0].texts) == 1 and fig.axes[0].texts[0].get_text() == "67.0"
    assert fig.axes[0].texts[0].get_fontsize() >= 8  # big cell, big number


def test_heatmap_narrow_range_uses_the_colours(tmp_path, rng):
    m = rng.uniform(62, 72, (4, 10))
    m[0, 0], m[-1, -1] = 62.0, 72.0
    fig = figures.heatmap_figure(m, [f"{k:g}" for k in np.geomspace(1, 1000, 10)], ["1", "2", "3", "4"], "kappa", "L",
                                 "62-72 %")
    im = fig.axes[0].images[0]
    assert (im.norm.vmin, im.norm.vmax) == (62.0, 72.0)
    # the extremes look different (with 0..100 both were the same green)
    assert abs(_luminance(im.cmap(im.norm(62.0))) - _luminance(im.cmap(im.norm(72.0)))) > 0.5
    assert len(fig.axes[0].texts) == m.size
    _heat_checks(fig, m)
    colours = {t.get_color() for t in fig.axes[0].texts}
    assert colours == {"black", "white"}  # dark and light cells both present, each readable
    figures.save(fig, tmp_path / "h.png")
    _png(tmp_path / "h.png")


def test_heatmap_sizes_nan_and_tiny_cells(tmp_path, rng):
    small = figures.heatmap_figure(rng.uniform(0, 100, (3, 3)), list("abc"), list("xyz"), "M", "N", "3 x 3")
    big = rng.uniform(0, 100, (30, 40))
    big[2, 3] = np.nan
    mid = figures.heatmap_figure(big, [str(i) for i in range(40)], [str(i) for i in range(30)], "x", "y", "30 x 40")
    assert len(mid.axes[0].texts) == big.size  # still annotated, in a smaller font
    assert mid.axes[0].texts[0].get_fontsize() < small.axes[0].texts[0].get_fontsize()
    assert [t.get_text() for t in mid.axes[0].texts if not t.get_text().isdigit()] == ["n/a"]
    _heat_checks(mid, big)
    huge = rng.uniform(0, 100, (80, 120))
    fig = figures.heatmap(tmp_path / "huge.png", huge, [str(i) for i in range(120)], [str(i) for i in range(80)],
                          "x", "y", "80 x 120")
    assert not fig.axes[0].texts  # cells too small for a legible number: none drawn
    _png(tmp_path / "huge.png")
    empty = figures.heatmap_figure(np.full((2, 2), np.nan), ["1", "2"], ["1", "2"], "x", "y", "nothing yet")
    assert (empty.axes[0].images[0].norm.vmin, empty.axes[0].images[0].norm.vmax) == (0.0, 100.0)
    with pytest.raises(ValueError, match="shape"):
        figures.heatmap_figure(np.zeros((2, 3)), ["1", "2"], ["1", "2"], "x", "y", "t")


# ----------------------------------------------------------------------------- Fig. 11
def test_outcome_grid(tmp_path, rng):
    ds = dataset(rng, n_subjects=1)
    table = ds.transitions()
    truth = table.next
    wrong = np.array([int(Step.CCL) if t != Step.CCL else int(Step.CCR) for t in truth])
    dec = {"hmm": truth.copy(), "hmm_mmi": np.where(rng.random(len(truth)) < 0.2, int(STOP), truth),
           "nn": np.where(rng.random(len(truth)) < 0.3, wrong, truth), "rules": np.full(len(truth), int(STOP))}
    fig = figures.outcome_grid(tmp_path / "fig11.png", "A", table, dec, np.asarray(ds.meta["sequence"]))
    _png(tmp_path / "fig11.png")
    axes = fig.axes
    assert len(axes) == 2 * 4
    titles = [a.get_title() for a in axes]
    assert {"HMM: Sequence 1", "HMM + MMI: Sequence 2", "NN: Sequence 1", "Threshold rules: Sequence 2"} <= set(titles)
    assert not [t for t in titles if "hmm" in t or "sequence1" in t or "_" in t]
    assert all(a.get_xlabel() for a in axes)
    # every transition drawn once per method: the points of each panel sum to the transitions
    for col, m in enumerate(dec):
        n = sum(len(c.get_offsets()) for a in axes[col::4] for c in a.collections)
        assert n == len(truth), m
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend == ["success", "STOP", "mistake"]


# ----------------------------------------------------------------------------- Fig. 12/13
def test_fy_overlay(tmp_path, rng):
    ds = dataset(rng, n_subjects=2)
    data = {n: ds.select(ds.subject == i) for i, n in enumerate(ds.subject_names)}
    fig = figures.fy_overlay(tmp_path / "fy.png", data, t_effective=0.4)
    _png(tmp_path / "fy.png")
    axes = fig.axes
    assert len(axes) == 2
    assert axes[0].get_ylim() == axes[1].get_ylim()  # one scale across subjects
    # C's pushes are 1.5x A's: the shared scale holds C's curves, wider than A's own would be
    def span(ax):
        ys = np.concatenate([line.get_ydata() for line in ax.lines if len(line.get_ydata()) > 2])
        return ys.min(), ys.max()
    (a_lo, a_hi), (c_lo, c_hi) = span(axes[0]), span(axes[1])
    lo, hi = axes[0].get_ylim()
    assert c_hi - c_lo > 1.2 * (a_hi - a_lo) and lo <= min(a_lo, c_lo) and hi >= max(a_hi, c_hi)
    for ax in axes:
        assert ax.get_xlabel() == "time from step boundary [s]"
        spans = [p for p in ax.patches if abs(p.get_width() - 0.4) < 1e-9]  # axvspan: a Rectangle
        assert len(spans) == 1 and abs(spans[0].get_x() + 0.4) < 1e-9  # [-T_eff, 0]
    assert axes[0].get_ylabel() == "Fy [N]"
    legend = " ".join(t.get_text() for t in fig.legends[0].get_texts())
    assert "±1 SD" in legend and "T_effective = 0.4 s" in legend
    subject_legend = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert subject_legend == ["CCR→CCL: mean, n=3", "CCR→RT: mean, n=3"]

    six = figures.fy_overlay_figure(data, channels="all")
    grid = np.array(six.axes).reshape(6, 2)
    assert [a.get_ylabel() for a in grid[:, 0]] == ["Fx [N]", "Fy [N]", "Fz [N]", "Mx [N m]", "My [N m]", "Mz [N m]"]
    for row in grid:
        assert row[0].get_ylim() == row[1].get_ylim()
    assert all(a.get_xlabel() for a in grid[-1])
    with pytest.raises(ValueError, match="unknown channel"):
        figures.fy_overlay_figure(data, channels="Fw")
    with pytest.raises(ValueError, match="t_effective"):
        figures.fy_overlay_figure(data, t_effective=0.0)


# ----------------------------------------------------------------------------- trade-off
def test_tradeoff(tmp_path):
    kappa = np.geomspace(1.0, 1e6, 14)  # many kappa
    zeros = np.zeros(len(kappa))
    curves = {"A (hmm)": (zeros, zeros, kappa), "A (nn)": (zeros, np.r_[np.full(7, 0.6), np.zeros(7)], kappa),
              "B (hmm)": (np.linspace(0, 2, 14), np.linspace(1.1, 0.5, 14), kappa),
              ("C", "nn"): (np.linspace(0, 50, 14), np.linspace(40, 15, 14), kappa),
              "C (hmm)": (np.linspace(2, 40, 14), np.linspace(30, 10, 14))}
    fig = figures.tradeoff(tmp_path / "t.png", curves, "STOP vs mistakes", kappa={"C (hmm)": kappa})
    _png(tmp_path / "t.png")
    ax = fig.axes[0]
    assert ax.get_xlabel().startswith("STOP rate [%]") and ax.get_ylabel().startswith("mistake rate [%]")
    assert ax.get_xscale() == "symlog" and ax.get_yscale() == "symlog"  # A, B near 0 apart from C's tens of %
    by_label = {line.get_label(): line for line in ax.lines}
    assert set(by_label) == {"A (HMM)", "A (NN)", "B (HMM)", "C (NN)", "C (HMM)"}
    hmm, nn = by_label["C (HMM)"], by_label["C (NN)"]
    assert hmm.get_marker() != nn.get_marker() and hmm.get_linestyle() != nn.get_linestyle()
    assert by_label["A (HMM)"].get_color() == by_label["A (NN)"].get_color() != hmm.get_color()
    notes = [t.get_text() for t in ax.texts]
    assert all(n.startswith("κ ") for n in notes)
    # A (HMM) sits at the origin for every kappa: one label with the range, not 14 on top of each other
    assert "κ 1–1e6" in notes
    # every kappa of a spread curve is named (alone or as an end of a range)
    named = {s for n in notes for s in n.removeprefix("κ ").split("–")}
    assert {figures.kappa_label(k) for k in (kappa[0], kappa[-1])} <= named
    assert len(notes) >= 14  # C's 14 points are far enough apart to be labelled one by one (at least)
    with pytest.raises(ValueError, match="kappa values"):
        figures.tradeoff_figure({"A (hmm)": (zeros, zeros, kappa[:3])}, "t")
    lin = figures.tradeoff_figure({"A (hmm)": (zeros, zeros)}, "t", scale="linear")
    assert lin.axes[0].get_xscale() == "linear" and not lin.axes[0].texts  # no kappa given: no labels


def test_skill_and_closed_loop(tmp_path, rng):
    fig = figures.skill_curve(tmp_path / "skill.png", rng.uniform(0, 1, 6), {"hmm": rng.uniform(50, 100, 6),
                                                                              "nn": rng.uniform(40, 100, 6)})
    _png(tmp_path / "skill.png")
    ax = fig.axes[0]
    assert (ax.get_xlabel().startswith("leader skill")
            and [t.get_text() for t in ax.get_legend().get_texts()] == ["HMM", "NN"])
    xs = ax.lines[0].get_xdata()
    assert np.all(np.diff(xs) >= 0)  # drawn in order of skill
    k = np.array([1.0, 2.0, 10.0])
    c = {f"closed_{w}": np.array([1.0, 2.0, 3.0]) for w in ("stop", "mistake", "completed")}
    c |= {"offline_stop": k, "offline_mistake": k, "offline_successful_sequences": k, "kappa": k}
    fig = figures.closed_loop_curves(tmp_path / "cl.png", {"A": c}, 4)
    _png(tmp_path / "cl.png")
    assert all(a.get_xlabel() == "kappa" for a in fig.axes)
