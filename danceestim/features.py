"""Feature Extractor (paper Fig. 4): windows of F/T data cut into T segment means.

The window of length ``t_effective`` ends at the step boundary plus ``offset`` (seconds;
negative = before the boundary). It is cut into ``n_segments`` equal parts (edges rounded to
whole samples) and each part is averaged, giving ``O [T, D]``. Segment means come from one
cumulative sum per dance, so any number of windows costs one gather.
"""

from __future__ import annotations

import numpy as np

from danceestim.data import Dataset, Transitions

__all__ = ["segment_edges", "extract_windows", "extract_instant", "windows_for"]


def segment_edges(t_effective: float, n_segments: int, rate_hz: float) -> np.ndarray:
    """Sample offsets ``[T + 1]`` of the segment edges relative to the window start."""
    if not t_effective > 0:
        raise ValueError(f"t_effective must be positive, got {t_effective}")
    if int(n_segments) != n_segments or n_segments < 1:
        raise ValueError(f"n_segments must be an integer >= 1, got {n_segments}")
    length = int(round(t_effective * rate_hz))
    edges = np.round(np.linspace(0, length, n_segments + 1)).astype(np.int64)
    if np.any(np.diff(edges) < 1):
        raise ValueError(
            f"window too short: t_effective={t_effective} s at {rate_hz} Hz gives {length} samples, "
            f"fewer than n_segments={n_segments}"
        )
    return edges


def extract_windows(forces, n_samples, rollout, boundary, *, t_effective, n_segments, rate_hz, offset=0.0):
    """Observation sequences for windows ending at ``boundary + offset``.

    Args:
        forces: ``[R, S, D]`` samples; ``n_samples`` ``[R]`` valid lengths.
        rollout, boundary: ``[B]`` dance index and boundary sample of each window.
        t_effective, n_segments, rate_hz, offset: window geometry (seconds, count, Hz, seconds).

    Returns:
        ``[B, T, D]`` float32 segment means.

    Raises:
        ValueError: if a window does not fit inside its dance's valid samples, or is too short.
    """
    forces = np.asarray(forces)
    rollout = np.asarray(rollout, np.int64)
    boundary = np.asarray(boundary, np.int64)
    edges = segment_edges(t_effective, n_segments, rate_hz)
    end = boundary + int(round(offset * rate_hz))
    start = end - edges[-1]
    bad = (start < 0) | (end > np.asarray(n_samples)[rollout])
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(
            f"window {i} (dance {rollout[i]}, samples {start[i]}..{end[i]}) does not fit the data "
            f"(0..{np.asarray(n_samples)[rollout[i]]}); shorten t_effective or change the offset"
        )
    if not np.all(np.isfinite(forces[np.unique(rollout)])):
        raise ValueError("forces contain NaN/inf values")
    cs = np.concatenate([np.zeros(forces.shape[:1] + (1,) + forces.shape[2:]), np.cumsum(forces, axis=1, dtype=np.float64)], 1)
    idx = start[:, None] + edges[None, :]  # [B, T + 1]
    c = cs[rollout[:, None], idx]  # [B, T + 1, D]
    sums = c[:, 1:] - c[:, :-1]
    return (sums / np.diff(edges)[None, :, None]).astype(np.float32)


def windows_for(dataset: Dataset, table: Transitions, *, t_effective, n_segments, offset=0.0):
    return extract_windows(
        dataset.forces, dataset.n_samples, table.rollout, table.boundary,
        t_effective=t_effective, n_segments=n_segments, rate_hz=dataset.rate_hz, offset=offset,
    )


def extract_instant(dataset: Dataset, table: Transitions, *, t_instant=0.02, offset=0.0):
    """The "instantaneous" force/moment at the transition: mean over ``t_instant`` s ``[B, D]``."""
    return windows_for(dataset, table, t_effective=t_instant, n_segments=1, offset=offset)[:, 0]
