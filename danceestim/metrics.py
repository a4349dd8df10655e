"""Outcome metrics of the paper (Tables I and II) and confusion matrices."""

from __future__ import annotations

import numpy as np

from danceestim.data import Transitions, check_table
from danceestim.validation import int_ids
from danceestim.knowledge import STOP, Outcome, Step

__all__ = ["Outcome", "outcomes", "summarize", "confusion", "format_table"]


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
