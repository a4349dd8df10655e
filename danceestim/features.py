"""Feature Extractor (paper Fig. 4): windows of F/T data cut into T segment means.

The window of length ``t_effective`` ends at the step boundary plus ``offset`` (seconds;
negative = before the boundary). It is cut into ``n_segments`` equal parts (edges rounded to
whole samples) and each part is averaged, giving ``O [T, D]``. Segment means come from one
cumulative sum per dance, so any number of windows costs one gather.

Inputs are checked before any work, each error naming the argument: ``forces`` must be
float32 or float64 (float16, integer, bool: ``TypeError`` -- cast first; complex:
``TypeError``) and finite in the dances used; ``n_samples``, ``rollout`` and ``boundary`` must
be integer arrays (floats are a ``TypeError``, even integral ones -- ``boundary=1.7`` is never
truncated); ``t_effective``, ``rate_hz`` must be finite and positive, ``offset`` finite;
``n_segments`` a true integer >= 1 (not 2.5, "2" or True). No windows (B = 0) gives an empty
``[0, T, D]`` result.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int, Shaped

from danceestim.shapes import ArrayLike
from danceestim.data import Dataset, Transitions, check_table
from danceestim.validation import as_array, check_float_dtype, check_int, check_real, int_ids

__all__ = ["segment_edges", "extract_windows", "extract_instant", "windows_for"]

_MAX_SAMPLES = 2**53  # sample counts and shifts beyond this are not exact in float64


def segment_edges(t_effective: float, n_segments: int, rate_hz: float) -> Int[np.ndarray, " edges"]:
    """Sample offsets ``[T + 1]`` of the segment edges relative to the window start."""
    t_effective = check_real("t_effective", t_effective, lo=0.0, lo_open=True)
    n_segments = check_int("n_segments", n_segments, lo=1)
    rate_hz = check_real("rate_hz", rate_hz, lo=0.0, lo_open=True)
    samples = t_effective * rate_hz
    if not samples < _MAX_SAMPLES:
        raise ValueError(f"t_effective={t_effective} s at rate_hz={rate_hz} Hz is too long a window ({samples} samples)")
    length = int(round(samples))
    edges = np.round(np.linspace(0, length, n_segments + 1)).astype(np.int64)
    if np.any(np.diff(edges) < 1):
        raise ValueError(
            f"window too short: t_effective={t_effective} s at {rate_hz} Hz gives {length} samples, "
            f"fewer than n_segments={n_segments}"
        )
    return edges


def extract_windows(
    forces: Shaped[ArrayLike, "R F D"],
    n_samples: Shaped[ArrayLike, " R"],
    rollout: Shaped[ArrayLike, " B"],
    boundary: Shaped[ArrayLike, " B"],
    *,
    t_effective: float,
    n_segments: int,
    rate_hz: float,
    offset: float = 0.0,
) -> Float[np.ndarray, "B T D"]:
    """Observation sequences for windows ending at ``boundary + offset``.

    Args:
        forces: ``[R, S, D]`` float32/float64 samples; ``n_samples`` ``[R]`` valid lengths.
        rollout, boundary: ``[B]`` integer dance index and boundary sample of each window.
        t_effective, n_segments, rate_hz, offset: window geometry (seconds, count, Hz, seconds).

    Returns:
        ``[B, T, D]`` float32 segment means (``[0, T, D]`` for no windows).

    Raises:
        TypeError: an argument of the wrong kind (see the module docstring).
        ValueError: a bad value, or a window that does not fit inside its dance's valid
            samples, or is too short.
    """
    forces = as_array("forces", forces)
    check_float_dtype("forces", forces)
    if forces.ndim != 3:
        raise ValueError(f"forces must have shape [R, S, D], got {forces.shape}")
    r, s_max, d = forces.shape
    n_samples = int_ids("n_samples", n_samples, lo=0, hi=s_max)
    if n_samples.shape != (r,):
        raise ValueError(f"n_samples must have shape [R={r}], got {n_samples.shape}")
    rollout = int_ids("rollout", rollout, ndim=1)
    boundary = int_ids("boundary", boundary, lo=0, hi=_MAX_SAMPLES, ndim=1)
    if boundary.shape != rollout.shape:
        raise ValueError(f"rollout and boundary must have the same shape [B], got {rollout.shape} and {boundary.shape}")
    if len(rollout):
        if r == 0:
            raise ValueError("rollout refers to dances, but forces has none (R = 0)")
        int_ids("rollout", rollout, lo=0, hi=r - 1)
    offset = check_real("offset", offset)
    edges = segment_edges(t_effective, n_segments, rate_hz)
    shift = offset * float(rate_hz)
    if not abs(shift) < _MAX_SAMPLES:
        raise ValueError(f"offset={offset} s at rate_hz={rate_hz} Hz is out of range ({shift} samples)")
    if len(rollout) == 0:
        return np.zeros((0, len(edges) - 1, d), np.float32)
    rollout = rollout.astype(np.int64)
    end = boundary.astype(np.int64) + int(round(shift))
    start = end - edges[-1]
    bad = (start < 0) | (end > n_samples[rollout])
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(
            f"window {i} (dance {rollout[i]}, samples {start[i]}..{end[i]}) does not fit the data "
            f"(0..{n_samples[rollout[i]]}); shorten t_effective or change the offset"
        )
    used = np.unique(rollout)
    finite = np.isfinite(forces[used]).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(f"forces of dance {int(used[np.argmin(finite)])} contain NaN/inf values")
    cs = np.concatenate([np.zeros(forces.shape[:1] + (1,) + forces.shape[2:]), np.cumsum(forces, axis=1, dtype=np.float64)], 1)
    idx = start[:, None] + edges[None, :]  # [B, T + 1]
    c = cs[rollout[:, None], idx]  # [B, T + 1, D]
    sums = c[:, 1:] - c[:, :-1]
    return (sums / np.diff(edges)[None, :, None]).astype(np.float32)


def _check_dataset(dataset, table):
    if not isinstance(dataset, Dataset):
        raise TypeError(f"dataset must be a Dataset, got {type(dataset).__name__}")
    return check_table(table, dataset)


def windows_for(
    dataset: Dataset, table: Transitions, *, t_effective: float, n_segments: int, offset: float = 0.0
) -> Float[np.ndarray, "B T D"]:
    """:func:`extract_windows` at every transition of ``table`` (rows of ``dataset``)."""
    table = _check_dataset(dataset, table)
    return extract_windows(
        dataset.forces, dataset.n_samples, table.rollout, table.boundary,
        t_effective=t_effective, n_segments=n_segments, rate_hz=dataset.rate_hz, offset=offset,
    )


def extract_instant(
    dataset: Dataset, table: Transitions, *, t_instant: float = 0.02, offset: float = 0.0
) -> Float[np.ndarray, "B D"]:
    """The "instantaneous" force/moment at the transition: mean over ``t_instant`` s ``[B, D]``."""
    t_instant = check_real("t_instant", t_instant, lo=0.0, lo_open=True)
    length = t_instant * float(dataset.rate_hz) if isinstance(dataset, Dataset) else None
    if length is not None and length < _MAX_SAMPLES and int(round(length)) < 1:
        raise ValueError(f"t_instant={t_instant} s at {dataset.rate_hz} Hz is shorter than one sample")
    return windows_for(dataset, table, t_effective=t_instant, n_segments=1, offset=offset)[:, 0]
