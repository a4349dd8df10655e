"""Outcome metrics of the paper (Tables I and II) and confusion matrices."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from danceestim.data import Dataset, Transitions, check_table
from danceestim.knowledge import STOP, Outcome, Step, Transition, transition_index
from danceestim.validation import check_int, check_real, int_ids

__all__ = ["Outcome", "outcomes", "summarize", "summarize_closed_loop", "confusion", "format_table", "lead_forces",
           "LEAD_TRANSITIONS"]

LEAD_TRANSITIONS = (("CCR", "CCL"), ("CCR", "RT"))
"""The transitions of the paper's Figs. 12 and 13 (Sec. V-C: the novice's Fy at CCR->CCL spans
about 40-60 N, at CCR->RT about 30-50 N)."""


def _check(decisions, truth) -> tuple[np.ndarray, np.ndarray]:
    """Integer decisions in -1..4 (-1 = STOP) and true next steps in 0..4, of one shape."""
    d = int_ids("decisions", decisions, lo=int(STOP), hi=len(Step) - 1)
    t = int_ids("truth", truth, lo=0, hi=len(Step) - 1)
    if d.shape != t.shape:
        raise ValueError(f"decisions and truth must have the same shape, got {d.shape} and {t.shape}")
    return d, t


def outcomes(decisions, truth) -> np.ndarray:
    """Per decision its :class:`~danceestim.knowledge.Outcome`: 0 success, 1 STOP, 2 mistake.

    ``decisions`` are integer Step values or -1 (STOP), ``truth`` integer Step values, of the
    same shape; anything else is a ``TypeError``/``ValueError`` naming the argument.
    """
    d, t = _check(decisions, truth)
    return np.where(d == t, Outcome.SUCCESS, np.where(d == int(STOP), Outcome.STOP, Outcome.MISTAKE)).astype(np.int8)


def summarize(decisions, table: Transitions) -> dict:
    """Table I counts and Table II rates for one method on one set of dances.

    Method 1: successful transitions / transitions tried. Method 2: dances whose every
    transition succeeded / dances tried.
    """
    table = check_table(table)
    d = int_ids("decisions", decisions)
    if d.shape != (len(table),):
        raise ValueError(f"decisions must have shape [{len(table)}] (one per transition of table), got {d.shape}")
    o = outcomes(d, table.next)
    dances = np.unique(table.rollout)
    seq_ok = np.array([np.all(o[table.rollout == r] == Outcome.SUCCESS) for r in dances])
    n = len(o)
    return {
        "success": int(np.sum(o == Outcome.SUCCESS)),
        "stop": int(np.sum(o == Outcome.STOP)),
        "mistake": int(np.sum(o == Outcome.MISTAKE)),
        "transitions": n,
        "sequences": int(len(dances)),
        "successful_sequences": int(seq_ok.sum()),
        "rate_method1": 100.0 * float(np.mean(o == Outcome.SUCCESS)) if n else float("nan"),
        "rate_method2": 100.0 * float(np.mean(seq_ok)) if len(dances) else float("nan"),
    }


def summarize_closed_loop(decisions, table: Transitions, peak_force=None) -> dict:
    """Tables I/II of closed-loop dances, where a decision has consequences.

    Args:
        decisions: ``[R, K-1]`` per dance the decision at the transition into step ``k+1``
            (a Step value, -1 STOP, -2 never reached: the dance had halted before it), as
            ``sim.simulate(..., estimator=...)`` returns them.
        table: the dances' transitions (``dataset.transitions()``), or a selection of them.
        peak_force: optional ``[R, K-1]`` peak interaction force after each transition (N).

    Method 1 counts the transitions that were reached (``rate_method1``) and, as the
    stricter reading, every transition with the never-reached ones failed
    (``rate_method1_all``); method 2 counts a dance successful when every transition
    succeeded (never-reached ones included, so a halted dance failed).
    """
    table = check_table(table)
    d_all = int_ids("decisions", decisions, lo=-2, hi=len(Step) - 1)
    if d_all.ndim != 2:
        raise ValueError(f"decisions must have shape [R, K-1], got {d_all.shape}")
    if len(table) and (table.rollout.max() >= d_all.shape[0] or table.index.max() >= d_all.shape[1]):
        raise ValueError(f"decisions of shape {d_all.shape} do not cover the table's dances and transitions")
    d = d_all[table.rollout, table.index]
    reached = d != -2
    o = np.where(reached, outcomes(np.where(reached, d, int(STOP)), table.next), -1)
    dances = np.unique(table.rollout)
    ok = np.array([np.all(o[table.rollout == r] == Outcome.SUCCESS) for r in dances])
    n, n_reached = len(o), int(reached.sum())
    out = {
        "success": int(np.sum(o == Outcome.SUCCESS)),
        "stop": int(np.sum(o == Outcome.STOP)),
        "mistake": int(np.sum(o == Outcome.MISTAKE)),
        "not_reached": int(n - n_reached),
        "transitions": n,
        "sequences": int(len(dances)),
        "completed_sequences": int(ok.sum()),
        "rate_method1": 100.0 * float(np.sum(o == Outcome.SUCCESS)) / n_reached if n_reached else float("nan"),
        "rate_method1_all": 100.0 * float(np.mean(o == Outcome.SUCCESS)) if n else float("nan"),
        "rate_method2": 100.0 * float(np.mean(ok)) if len(dances) else float("nan"),
    }
    if peak_force is not None:
        f = np.asarray(peak_force, np.float64)[table.rollout, table.index]
        for name, sel in (("success", o == Outcome.SUCCESS), ("mistake", o == Outcome.MISTAKE),
                          ("stop", o == Outcome.STOP)):
            out[f"peak_force_{name}_n"] = float(np.mean(f[sel])) if sel.any() else float("nan")
    return out


def confusion(decisions, truth) -> np.ndarray:
    """``[5, 6]`` counts: rows true next step, columns decided step (last column STOP)."""
    d, t = _check(decisions, truth)
    if d.ndim != 1:
        raise ValueError(f"decisions and truth must be 1-dimensional, got shape {d.shape}")
    m = np.zeros((len(Step), len(Step) + 1), np.int64)
    np.add.at(m, (t, np.where(d < 0, len(Step), d)), 1)
    return m


def format_table(rows: list[dict], columns: list[str]) -> str:
    """A Markdown table of ``rows`` (dicts) over ``columns``."""
    def fmt(v):
        return f"{v:.2f}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def lead_forces(
    dataset: Dataset,
    transitions: Sequence[tuple[Step | str | int, Step | str | int]] = LEAD_TRANSITIONS,
    *,
    channel: int = 1,
    t_instant: float = 0.02,
    before: float = 1.0,
    after: float = 0.5,
    percentiles: tuple[float, float] = (5.0, 95.0),
    values: bool = False,
) -> dict[str, dict[str, dict]]:
    """The lead force at step transitions, per subject and transition (the paper's Figs. 12/13).

    Args:
        dataset: the dances (any :class:`~danceestim.data.Dataset`; real recordings too).
        transitions: ``(prev, next)`` pairs (names, Steps or values), each a waltz transition.
        channel: the F/T channel (0..5: Fx Fy Fz Mx My Mz; default 1, Fy).
        t_instant: the "instantaneous" value at a boundary is the mean of the samples in the
            ``t_instant`` seconds before it (as the baselines' ``extract_instant``), at least one.
        before, after: seconds of the mean curve before and after the boundary.
        percentiles: ``(lo, hi)`` of the instantaneous values over the trials (``fy_range``).
        values: also return every trial's instantaneous value (``"fy"``, in dance order).

    Returns:
        ``{subject name: {"CCR->CCL": {"fy_range": [p_lo, p_hi], "fy_median", "n", "mean_curve",
        "t"}, ...}}``: ``n`` transitions of that kind found, ``fy_range`` and ``fy_median`` of
        their instantaneous values (N or N m, whatever ``channel`` is), ``mean_curve`` the mean
        over them of the channel at times ``t`` (s, relative to the boundary, one per sample;
        samples outside a dance are left out of the mean). Plain Python floats (JSON-ready). A
        subject without such a transition has no entry for it.

    Raises:
        TypeError, ValueError: not a Dataset, a transition that breaks the waltz rules, a
            channel outside 0..5, non-finite or negative times, percentiles outside 0..100 or
            not increasing, a ``t_instant`` shorter than one sample.
    """
    if not isinstance(dataset, Dataset):
        raise TypeError(f"dataset must be a Dataset, got {type(dataset).__name__}")
    if isinstance(transitions, (str, bytes)) or not isinstance(transitions, Sequence):
        raise TypeError(f"transitions must be a sequence of (prev, next) pairs, got {type(transitions).__name__}")
    pairs = []
    for t in transitions:
        if isinstance(t, (str, bytes)) or not isinstance(t, Sequence) or len(t) != 2:
            raise TypeError(f"transitions must be (prev, next) pairs, got {t!r}")
        transition_index(*t)  # a ValueError naming the rule it breaks
        pairs.append(Transition(Step.parse(t[0]), Step.parse(t[1])))
    channel = check_int("channel", channel, lo=0, hi=dataset.forces.shape[-1] - 1)
    rate = float(dataset.rate_hz)
    t_instant = check_real("t_instant", t_instant, lo=0.0, lo_open=True)
    before = check_real("before", before, lo=0.0)
    after = check_real("after", after, lo=0.0)
    if not (isinstance(percentiles, (tuple, list)) and len(percentiles) == 2):
        raise TypeError(f"percentiles must be a (lo, hi) pair, got {percentiles!r}")
    p_lo, p_hi = (check_real("percentiles", p, lo=0.0, hi=100.0) for p in percentiles)
    if p_lo > p_hi:
        raise ValueError(f"percentiles must be increasing, got {percentiles!r}")
    n_inst = int(round(t_instant * rate))
    if n_inst < 1:
        raise ValueError(f"t_instant={t_instant} s at {rate} Hz is shorter than one sample")
    lo, hi = int(round(before * rate)), int(round(after * rate))
    offsets = np.arange(-lo, hi)
    table = dataset.transitions()
    f = np.asarray(dataset.forces[:, :, channel], np.float64)
    out: dict[str, dict[str, dict]] = {}
    for s, name in enumerate(dataset.subject_names):
        entries = {}
        for pair in pairs:
            sel = (table.subject == s) & (table.prev == pair.prev) & (table.next == pair.next)
            rows, bounds = table.rollout[sel].astype(np.int64), table.boundary[sel].astype(np.int64)
            if not len(rows):
                continue
            if np.any(bounds < n_inst):
                raise ValueError(f"a {pair} boundary of subject {name} lies less than t_instant after its "
                                 "dance's start")
            inst = np.array([f[r, b - n_inst: b].mean() for r, b in zip(rows, bounds)])
            idx = bounds[:, None] + offsets[None, :]  # [n, L]
            inside = (idx >= 0) & (idx < dataset.n_samples[rows][:, None])
            trace = np.where(inside, f[rows[:, None], np.clip(idx, 0, f.shape[1] - 1)], 0.0)
            count = inside.sum(0)
            keep = count > 0
            entry = {"fy_range": [float(np.percentile(inst, p_lo)), float(np.percentile(inst, p_hi))],
                     "fy_median": float(np.median(inst)), "n": int(len(inst)),
                     "mean_curve": (trace.sum(0)[keep] / count[keep]).tolist(),
                     "t": (offsets[keep] / rate).tolist()}
            if values:
                entry["fy"] = inst.tolist()
            entries[str(pair)] = entry
        out[name] = entries
    return out
