"""Argument checks shared by every public entry point (host side, before anything compiles).

Each check names the argument in its message and raises ``TypeError`` for a value of the
wrong kind (a string where a number belongs, a float where an integer belongs, a complex
array) and ``ValueError`` for a value of the right kind that is out of range (NaN, kappa < 1,
a negative count). ``bool`` is never accepted as a number. Arrays that are abstract tracers
(inside a caller's own ``jit``) get their shape and dtype checked but not their values.
"""

from __future__ import annotations

import numbers

import jax
import numpy as np

__all__ = [
    "FLOAT_DTYPES",
    "is_concrete",
    "check_int",
    "check_real",
    "check_float_dtype",
    "check_int_array",
    "check_finite_array",
    "int_ids",
    "as_array",
    "check_key",
]

FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))
"""The floating dtypes the engine computes in (float16 has no LAPACK kernels; complex is no
probability)."""


def is_concrete(x) -> bool:
    """False for an abstract tracer (values unknown at trace time)."""
    return not isinstance(x, jax.core.Tracer)


def _kind(value) -> str:
    return f"{type(value).__name__} {value!r}" if np.ndim(value) == 0 else f"array of {np.asarray(value).dtype}"


def check_int(name: str, value, *, lo: int | None = None, hi: int | None = None) -> int:
    """An integer scalar (Python or NumPy int; not bool, not float) in ``[lo, hi]``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {_kind(value)}")
    v = int(value)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else (f"<= {hi}" if lo is None else f"in {lo}..{hi}")
        raise ValueError(f"{name} must be {rng}, got {v}")
    return v


def check_real(
    name: str,
    value,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    allow_inf: bool = False,
) -> float:
    """A real scalar (not bool, not complex, not a string), finite unless ``allow_inf``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {_kind(value)}")
    v = float(value)
    if np.isnan(v) or (not allow_inf and not np.isfinite(v)):
        raise ValueError(f"{name} must be a finite number, got {v}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{name} must be <= {hi}, got {v}")
    return v


def _dtype_of(x) -> np.dtype:
    dt = getattr(x, "dtype", None)
    return np.dtype(dt) if dt is not None else np.asarray(x).dtype


def check_float_dtype(name: str, x) -> np.dtype:
    """``x`` must hold float32 or float64 values; returns its dtype."""
    dt = _dtype_of(x)
    if dt not in FLOAT_DTYPES:
        hint = " (cast with .astype(np.float32))" if dt.kind in "iub" or dt == np.float16 else ""
        raise TypeError(f"{name} must be float32 or float64, got {dt}{hint}")
    return dt


def check_int_array(name: str, x, *, lo: int | None = None, hi: int | None = None) -> np.ndarray | None:
    """Integer ids (Python/NumPy ints; not bools, not floats) in ``[lo, hi]``.

    Returns the host array (``None`` for an abstract tracer, whose values are unknown).
    """
    dt = _dtype_of(x)
    if dt.kind not in "iu":
        raise TypeError(f"{name} must be integers, got {_kind(x)}")
    if not is_concrete(x):
        return None
    h = np.asarray(x)
    if h.size and ((lo is not None and h.min() < lo) or (hi is not None and h.max() > hi)):
        bad = h[(h < (lo if lo is not None else h.min())) | (h > (hi if hi is not None else h.max()))]
        rng = f">= {lo}" if hi is None else (f"<= {hi}" if lo is None else f"in {lo}..{hi}")
        raise ValueError(f"{name} must be {rng}, got {np.unique(bad)[:5].tolist()}")
    return h


def check_finite_array(name: str, x) -> None:
    """No NaN or inf anywhere in ``x`` (skipped for tracers); the message counts them."""
    if not is_concrete(x):
        return
    h = np.asarray(x)
    ok = np.isfinite(h)
    if not np.all(ok):
        raise ValueError(f"{name} contains {int(h.size - np.count_nonzero(ok))} NaN/inf value(s)")


def int_ids(name: str, x, *, lo: int | None = None, hi: int | None = None, ndim: int | None = None) -> np.ndarray:
    """``x`` as a host array of integers in ``[lo, hi]`` (see :func:`~danceestim.validation.check_int_array`:
    bools and floats are a ``TypeError``, even integral ones); an *empty* list/array of any real
    dtype is taken as an empty integer array (``np.asarray([])`` is float64)."""
    try:
        a = np.asarray(x)
    except (ValueError, TypeError) as exc:
        raise TypeError(f"{name} must be an integer array, got {type(x).__name__} ({exc})") from None
    if a.size == 0 and a.dtype.kind in "fiu":
        a = a.astype(np.int64)
    a = check_int_array(name, a, lo=lo, hi=hi)
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-dimensional, got shape {a.shape}")
    return a


def as_array(name: str, x) -> np.ndarray:
    """``np.asarray(x)``; a value that is no array (ragged nested lists ...) is a ``TypeError``."""
    try:
        return np.asarray(x)
    except (ValueError, TypeError) as exc:  # ragged nested lists ...
        raise TypeError(f"{name} must be an array, got {type(x).__name__} ({exc})") from None


def check_key(name: str, key):
    """A JAX PRNG key: a typed key scalar (``jax.random.key``) or a raw ``uint32 [2]`` key
    (``jax.random.PRNGKey``); anything else (``None``, an int seed, a batch of keys) is a
    ``TypeError`` naming the argument. Returns ``key`` unchanged."""
    dt = getattr(key, "dtype", None)
    if dt is not None and jax.dtypes.issubdtype(dt, jax.dtypes.prng_key):
        if np.ndim(key) != 0:
            raise ValueError(f"{name} must be one PRNG key, got a batch of shape {np.shape(key)}")
        return key
    if dt is not None and np.dtype(dt) == np.uint32 and np.shape(key) == (2,):
        return key
    hint = " (make one with jax.random.key(seed))" if key is None or isinstance(key, numbers.Integral) else ""
    raise TypeError(f"{name} must be a JAX PRNG key, got {_kind(key) if key is not None else 'None'}{hint}")
