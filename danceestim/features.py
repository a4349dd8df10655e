"""Feature Extractor (paper Fig. 4): windows of F/T data cut into T segment means.

The window of length ``t_effective`` ends at the step boundary plus ``offset`` (seconds;
negative = before the boundary). It is cut into ``n_segments`` equal *time* segments and each
is averaged, giving ``O [T, D]`` (the paper's equal time segments, eq. for ``O_t``).

Geometry, in sample time (sample ``i`` is the value of the signal on ``[i, i + 1)``, the
signal piecewise constant): the window's end ``e = boundary + round(offset * rate)`` is on the
sample grid (the offset is rounded to whole samples, as the boundaries are); its length is
``L = t_effective * rate`` samples, exactly, so its start ``e - L`` and the segment edges
``e - L + k L / T`` may fall inside a sample. Segment ``k``'s mean is the integral of the
signal over its ``L / T`` samples divided by ``L / T``: a sample cut by an edge counts with
the part of its period inside the segment (at T_eff = 0.3 s, T = 8, 100 Hz every segment
covers 3.75 samples, not 4/4/3/4/4/3/4/4). Where ``L / T`` is a whole number the result is
the plain block means, bit for bit. Products within 1e-9 (relative) of a whole number of
samples are taken as that number (``0.3 * 100`` is ``30.000000000000004`` in floating point).
A window needs ``L >= T`` (each segment at least one sample period long): "window too short".

Segment means come from one cumulative sum ``C`` per dance: ``C(x) = cumsum[floor(x)] +
frac(x) * f[floor(x)]`` at the ``T + 1`` edges, so any number of windows costs one gather.
:func:`segment_weights` gives the same means as a ``[T, W]`` matrix on the window's
``W = ceil(L)`` samples (the streaming estimator's form, ``danceestim.online``).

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
from jaxtyping import Float, Shaped

from danceestim.data import Dataset, Transitions, check_table
from danceestim.shapes import ArrayLike
from danceestim.validation import as_array, check_float_dtype, check_int, check_real, int_ids

__all__ = ["window_samples", "segment_edges", "segment_weights", "extract_windows", "extract_instant", "windows_for"]

_MAX_SAMPLES = 2**53  # sample counts and shifts beyond this are not exact in float64
_SNAP = 1e-9  # relative: a position this close to a whole sample is that sample


def _snap(x, scale: float):
    """``x`` with values within ``_SNAP * max(1, scale)`` of a whole number set to it."""
    r = np.round(x)
    return np.where(np.abs(x - r) <= _SNAP * max(1.0, scale), r, x)


def _length(name: str, t: float, rate_hz: float) -> float:
    samples = t * rate_hz
    if not samples < _MAX_SAMPLES:
        raise ValueError(f"{name}={t} s at rate_hz={rate_hz} Hz is too long a window ({samples} samples)")
    return float(_snap(samples, samples))


def window_samples(t_effective: float, rate_hz: float) -> float:
    """The window length ``t_effective * rate_hz`` in samples: fractional where the product is
    (``0.305`` s at 100 Hz: 30.5), a whole number where it is within 1e-9 of one."""
    t_effective = check_real("t_effective", t_effective, lo=0.0, lo_open=True)
    rate_hz = check_real("rate_hz", rate_hz, lo=0.0, lo_open=True)
    return _length("t_effective", t_effective, rate_hz)


def segment_edges(t_effective: float, n_segments: int, rate_hz: float) -> Float[np.ndarray, " edges"]:
    """The ``T + 1`` segment edges ``k L / T`` (float64, in samples from the window start;
    ``L = t_effective * rate_hz``, see :func:`window_samples`): whole numbers where ``L / T``
    is one, fractional otherwise.

    Raises:
        ValueError: "window too short" where ``L < T`` (a segment shorter than one sample
            period).
    """
    t_effective = check_real("t_effective", t_effective, lo=0.0, lo_open=True)
    n_segments = check_int("n_segments", n_segments, lo=1)
    rate_hz = check_real("rate_hz", rate_hz, lo=0.0, lo_open=True)
    length = _length("t_effective", t_effective, rate_hz)
    if length < n_segments:
        raise ValueError(
            f"window too short: t_effective={t_effective} s at {rate_hz} Hz gives {length:.15g} samples, "
            f"fewer than n_segments={n_segments} (every segment must span at least one sample period)"
        )
    edges = _snap(np.arange(n_segments + 1) * length / n_segments, length)
    edges[0], edges[-1] = 0.0, length
    return edges


def _grid(edges) -> tuple[int, np.ndarray, np.ndarray]:
    """``(W, idx, frac)``: the window's ``W = ceil(L)`` samples and each edge as a whole
    sample ``idx`` plus a fraction ``frac`` in ``[0, 1)``, counted from the first of them
    (the window end ``W`` is whole: ``idx[-1] = W``, ``frac[-1] = 0``)."""
    edges = np.asarray(edges, np.float64)
    if (edges.ndim != 1 or len(edges) < 2 or edges[0] != 0 or not np.all(np.isfinite(edges))
            or np.any(np.diff(edges) <= 0)):
        raise ValueError("edges must be T + 1 >= 2 finite, increasing segment edges from 0 (segment_edges), "
                         f"got {edges}")
    length = float(edges[-1])
    width = int(np.ceil(length))
    pos = _snap(edges + (width - length), length)  # width - length is exact (Sterbenz)
    idx = np.floor(pos).astype(np.int64)
    return width, idx, pos - idx


def segment_weights(edges: Shaped[ArrayLike, " edges"]) -> Float[np.ndarray, "T samples"]:
    """``[T, W]`` weights of the segment means on the ``W = ceil(L)`` samples that end at the
    window's end, oldest first: ``O = weights @ x[end - W: end]`` (as :func:`extract_windows`).

    ``weights[k, j]`` is the part of sample ``j``'s period ``[j, j + 1)`` inside segment ``k``
    divided by the segment's length; every row sums to 1, and with whole-sample edges a
    row is ``1 / n_k`` on the segment's ``n_k`` samples. ``edges`` as :func:`segment_edges`.
    """
    width, idx, frac = _grid(edges)
    pos = idx + frac
    j = np.arange(width, dtype=np.float64)[None, :]
    overlap = np.clip(np.minimum(j + 1.0, pos[1:, None]) - np.maximum(j, pos[:-1, None]), 0.0, None)
    return overlap / np.diff(pos)[:, None]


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
        t_effective, n_segments, rate_hz, offset: window geometry (seconds, count, Hz, seconds;
            the offset is rounded to whole samples, the window length is not -- see the
            module docstring).

    Returns:
        ``[B, T, D]`` float32 means of ``T`` equal time segments (``[0, T, D]`` for no windows).

    Raises:
        TypeError: an argument of the wrong kind (see the module docstring).
        ValueError: a bad value, or a window that does not fit inside its dance's valid
            samples, or is too short (fewer than ``n_segments`` samples).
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
    width, idx, frac = _grid(edges)
    rollout = rollout.astype(np.int64)
    end = boundary.astype(np.int64) + int(round(shift))
    first = end - width  # the first sample the window touches (all of it, or its last part)
    bad = (first < 0) | (end > n_samples[rollout])
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(
            f"window {i} (dance {rollout[i]}, samples {end[i] - edges[-1]:.15g}..{end[i]}) does not fit the data "
            f"(0..{n_samples[rollout[i]]}); shorten t_effective or change the offset"
        )
    used = np.unique(rollout)
    finite = np.isfinite(forces[used]).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(f"forces of dance {int(used[np.argmin(finite)])} contain NaN/inf values")
    cs = np.concatenate([np.zeros(forces.shape[:1] + (1,) + forces.shape[2:]),
                         np.cumsum(forces, axis=1, dtype=np.float64)], 1)
    at = first[:, None] + idx[None, :]  # [B, T + 1] whole samples of the edges
    c = cs[rollout[:, None], at]  # [B, T + 1, D]: C at the whole sample
    if np.any(frac):  # plus the cut sample's part: C(x) = cumsum[floor x] + frac(x) f[floor x]
        cut = np.minimum(at, s_max - 1)  # frac = 0 wherever at = S (the window's end)
        c = c + frac[None, :, None] * forces[rollout[:, None], cut]
    sums = c[:, 1:] - c[:, :-1]
    return (sums / np.diff(idx + frac)[None, :, None]).astype(np.float32)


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
    """The "instantaneous" force/moment at the transition: mean over ``t_instant`` s ``[B, D]``
    (``t_instant * rate`` samples, fractional as :func:`extract_windows`; at least one)."""
    t_instant = check_real("t_instant", t_instant, lo=0.0, lo_open=True)
    if isinstance(dataset, Dataset):
        length = t_instant * float(dataset.rate_hz)
        if length < _MAX_SAMPLES and _length("t_instant", t_instant, float(dataset.rate_hz)) < 1:
            raise ValueError(f"t_instant={t_instant} s at {dataset.rate_hz} Hz is shorter than one sample")
    return windows_for(dataset, table, t_effective=t_instant, n_segments=1, offset=offset)[:, 0]
