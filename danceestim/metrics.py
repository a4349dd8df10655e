"""Outcome metrics of the paper (Tables I and II) and confusion matrices."""

from __future__ import annotations

import numpy as np

from danceestim.data import Transitions, check_table
from danceestim.validation import int_ids
from danceestim.knowledge import STOP, Outcome, Step

__all__ = ["Outcome", "outcomes", "summarize", "summarize_closed_loop", "confusion", "format_table"]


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
        for name, sel in (("success", o == Outcome.SUCCESS), ("mistake", o == Outcome.MISTAKE), ("stop", o == Outcome.STOP)):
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
