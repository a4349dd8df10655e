"""Outcome metrics of the paper (Tables I and II) and confusion matrices."""

from __future__ import annotations

import numpy as np

from danceestim.data import Transitions
from danceestim.knowledge import STOP, Step

__all__ = ["SUCCESS", "STOP_OUTCOME", "MISTAKE", "outcomes", "summarize", "confusion", "format_table"]

SUCCESS, STOP_OUTCOME, MISTAKE = 0, 1, 2
OUTCOME_NAMES = ("success", "stop", "mistake")


def outcomes(decisions, truth) -> np.ndarray:
    """Per decision: 0 success, 1 STOP, 2 mistake."""
    d, t = np.asarray(decisions), np.asarray(truth)
    return np.where(d == t, SUCCESS, np.where(d == int(STOP), STOP_OUTCOME, MISTAKE)).astype(np.int8)


def summarize(decisions, table: Transitions) -> dict:
    """Table I counts and Table II rates for one method on one set of dances.

    Method 1: successful transitions / transitions tried. Method 2: dances whose every
    transition succeeded / dances tried.
    """
    o = outcomes(decisions, table.next)
    dances = np.unique(table.rollout)
    seq_ok = np.array([np.all(o[table.rollout == r] == SUCCESS) for r in dances])
    n = len(o)
    return {
        "success": int(np.sum(o == SUCCESS)),
        "stop": int(np.sum(o == STOP_OUTCOME)),
        "mistake": int(np.sum(o == MISTAKE)),
        "transitions": n,
        "sequences": int(len(dances)),
        "successful_sequences": int(seq_ok.sum()),
        "rate_method1": 100.0 * float(np.mean(o == SUCCESS)) if n else float("nan"),
        "rate_method2": 100.0 * float(np.mean(seq_ok)) if len(dances) else float("nan"),
    }


def confusion(decisions, truth) -> np.ndarray:
    """``[5, 6]`` counts: rows true next step, columns decided step (last column STOP)."""
    m = np.zeros((len(Step), len(Step) + 1), np.int64)
    for d, t in zip(np.asarray(decisions), np.asarray(truth)):
        m[int(t), len(Step) if d < 0 else int(d)] += 1
    return m


def format_table(rows: list[dict], columns: list[str]) -> str:
    """A Markdown table of ``rows`` (dicts) over ``columns``."""
    def fmt(v):
        return f"{v:.2f}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
