"""Input validation of the engine, run before anything is traced or compiled.

Every public entry point of ``danceestim.hmm`` calls these first, so bad input raises a
``ValueError`` (wrong values) or ``TypeError`` (wrong kind) that names the argument instead of
producing NaN or a silently wrong number. Shape and dtype checks always run (they read no
data). Value checks (NaN/inf, magnitude, normalisation, the band, the Cholesky factors, finite
scores) read the data, so the pure entry points run them only on what is on the host already
(:func:`on_host`: NumPy arrays, Python lists), never on a ``jax.Array`` (no copy back, no
wait); the boundaries (the estimator, the datasets and readers, the online estimator, the
CLI, ``baum_welch(devices=...)``) call the public checks on whatever they hold. The public
checks themselves check any concrete array, on the host or not, and skip abstract tracers (a
caller's own ``jit``).
"""

from __future__ import annotations

import jax
import numpy as np

from danceestim.validation import (
    as_array,
    check_finite_array,
    check_float_dtype,
    check_int,
    check_int_array,
    is_concrete,
)

PROB_ATOL = 1e-4  # float32 probabilities summed over ~10 entries: a few ulps, with margin
LOGPROB_ATOL = 1e-4  # |log sum p - 0| for normalised log-probability rows, same margin

EVENT_SHAPES = ("log_init", "log_trans", "log_weights", "means", "chol")


def band_mask(n_states: int, max_jump: int) -> np.ndarray:
    """Boolean ``[N, N]`` mask of allowed transitions ``i -> j``, ``i <= j <= i + max_jump``."""
    i = np.arange(n_states)[:, None]
    j = np.arange(n_states)[None, :]
    return (j >= i) & (j <= i + max_jump)


def on_host(tree) -> bool:
    """Whether no leaf of ``tree`` is a ``jax.Array`` (nor a tracer): NumPy arrays, Python
    numbers and lists, ``None``. Reading those costs no device transfer."""
    return not any(isinstance(x, jax.Array) for x in jax.tree.leaves(tree))


def magnitude_limit(dtype) -> float:
    """Largest |value| the engine scores reliably in ``dtype``.

    Squared whitened distances of values up to ``max ** 0.25`` stay far from overflow even
    against components ~1e-9 times narrower than the data (float32: 4.3e9; float64: 1e77).
    """
    return float(np.finfo(dtype).max) ** 0.25


def check_max_jump(max_jump) -> int:
    return check_int("max_jump", max_jump, lo=0)


def check_prob_arrays(pi, A, weights, means, covs, max_jump) -> None:
    check_max_jump(max_jump)
    for name, arr in (("pi", pi), ("A", A), ("weights", weights), ("means", means), ("covs", covs)):
        if arr.dtype.kind not in "fiu" or arr.dtype.kind == "b":
            raise TypeError(f"{name} must be real numbers, got dtype {arr.dtype}")
    if pi.ndim < 1:
        raise ValueError(f"pi must have shape [..., N], got {pi.shape}")
    n = pi.shape[-1]
    if n < 1:
        raise ValueError("N (number of states) must be >= 1")
    if means.ndim < 3:
        raise ValueError(f"means must have shape [..., N, M, D], got {means.shape}")
    m, d = means.shape[-2], means.shape[-1]
    if m < 1:
        raise ValueError("M (number of mixture components) must be >= 1")
    if d < 1:
        raise ValueError("D (number of features) must be >= 1")
    expect = {
        "A": (A, (n, n)),
        "weights": (weights, (n, m)),
        "means": (means, (n, m, d)),
        "covs": (covs, (n, m, d, d)),
    }
    for name, (arr, ev) in expect.items():
        if arr.shape[arr.ndim - len(ev):] != ev or arr.ndim < len(ev):
            raise ValueError(f"{name} must have trailing shape {ev} (N={n}, M={m}, D={d}), got {arr.shape}")
    for name, arr in (("pi", pi), ("A", A), ("weights", weights), ("means", means), ("covs", covs)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN/inf values")
    for name, arr in (("pi", pi), ("A", A), ("weights", weights)):
        if np.any(arr < 0):
            raise ValueError(f"{name} has negative probabilities")
        sums = arr.sum(-1)
        if not np.allclose(sums, 1.0, atol=PROB_ATOL):
            worst = float(np.max(np.abs(sums - 1.0)))
            raise ValueError(f"{name} rows must sum to one (worst deviation {worst:.3g})")
    outside = ~band_mask(n, int(max_jump))
    if np.any(A[..., outside] != 0):
        i, j = np.argwhere((A != 0) & outside)[0][-2:]
        raise ValueError(
            f"transition {i}->{j} lies outside the left-to-right band "
            f"(allowed: i <= j <= i + {max_jump}); it must be exactly zero"
        )
    if not np.allclose(covs, np.swapaxes(covs, -1, -2), rtol=1e-5, atol=1e-8):
        raise ValueError("covs must be symmetric")
    eig_min = np.linalg.eigvalsh(covs.astype(np.float64)).min()
    if eig_min <= 0:
        raise ValueError(f"covs must be positive definite (smallest eigenvalue {eig_min:.3g})")


def _log_rows_normalised(name: str, x: np.ndarray) -> None:
    """Rows of log-probabilities: no NaN, no +inf, ``logsumexp`` within tolerance of 0."""
    if np.any(np.isnan(x)) or np.any(x == np.inf):
        raise ValueError(f"{name} contains NaN or +inf (log-probabilities must be finite or -inf)")
    x64 = x.astype(np.float64)
    top = x64.max(-1, keepdims=True)
    safe = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        lse = (safe + np.log(np.sum(np.exp(x64 - safe), -1, keepdims=True)))[..., 0]
    worst = float(np.max(np.abs(lse))) if lse.size else 0.0
    if not worst <= LOGPROB_ATOL:  # also catches an all -inf row (lse = -inf)
        raise ValueError(
            f"{name} rows must be normalised log-probabilities (log sum exp = 0); worst row is off by {worst:.3g}"
        )


def check_params(params, what: str = "params", *, values: bool = True) -> None:
    """Shapes, dtypes and (for concrete arrays, unless ``values=False``) values of an
    ``HMMParams`` pytree. The value checks copy ``jax.Array`` leaves to the host; the pure
    entry points pass ``values=on_host(params)``."""
    if not all(hasattr(params, name) for name in EVENT_SHAPES + ("max_jump",)):
        raise TypeError(f"{what} must be danceestim.hmm.HMMParams, got {type(params).__name__}")
    max_jump = check_int(f"{what}.max_jump", params.max_jump, lo=0)
    dtypes = {name: check_float_dtype(f"{what}.{name}", getattr(params, name)) for name in EVENT_SHAPES}
    if len(set(dtypes.values())) != 1:
        raise TypeError(f"{what} leaves must share one float dtype, got "
                        + ", ".join(f"{k}: {v}" for k, v in dtypes.items()))
    if np.ndim(params.means) < 3:
        raise ValueError(f"{what}.means must have shape [..., N, M, D], got {np.shape(params.means)}")
    if params.n_states < 1 or params.n_mix < 1 or params.n_features < 1:
        raise ValueError(
            f"N, M and D must all be >= 1, got N={params.n_states}, M={params.n_mix}, D={params.n_features}"
        )
    bs = params.batch_shape
    n, m, d = params.n_states, params.n_mix, params.n_features
    expect = {
        "log_init": (n,), "log_trans": (n, n), "log_weights": (n, m), "means": (n, m, d), "chol": (n, m, d, d),
    }
    for name, ev in expect.items():
        arr = getattr(params, name)
        if tuple(arr.shape) != bs + ev:
            raise ValueError(f"{what}.{name} must have shape {bs + ev}, got {tuple(arr.shape)}")
    if not values or not all(is_concrete(getattr(params, name)) for name in EVENT_SHAPES):
        return
    h = {name: np.asarray(getattr(params, name)) for name in EVENT_SHAPES}
    _log_rows_normalised(f"{what}.log_init", h["log_init"])
    _log_rows_normalised(f"{what}.log_trans", h["log_trans"])
    _log_rows_normalised(f"{what}.log_weights", h["log_weights"])
    outside = ~band_mask(n, max_jump)
    if np.any(h["log_trans"][..., outside] != -np.inf):
        i, j = np.argwhere((h["log_trans"] != -np.inf) & outside)[0][-2:]
        raise ValueError(
            f"{what}.log_trans: transition {i}->{j} lies outside the left-to-right band "
            f"(allowed: i <= j <= i + {max_jump}); its log-probability must be -inf"
        )
    check_finite_array(f"{what}.means", h["means"])
    chol = h["chol"]
    check_finite_array(f"{what}.chol", chol)
    if np.any(np.triu(chol, 1) != 0):
        raise ValueError(f"{what}.chol must be lower triangular (Cholesky factors); its strict upper part is not zero")
    diag = np.diagonal(chol, axis1=-2, axis2=-1)
    if np.any(diag <= 0):
        raise ValueError(f"{what}.chol must have a positive diagonal (smallest {float(diag.min()):.3g})")


def check_obs(obs, n_features: int, *, min_rank: int = 2, what: str = "obs") -> None:
    shape = tuple(np.shape(obs)) if hasattr(obs, "shape") else as_array(what, obs).shape  # ragged lists: TypeError
    if len(shape) < min_rank:
        dims = "[..., V, T, D]" if min_rank == 3 else "[..., T, D]"
        raise ValueError(f"{what} must have shape {dims}, got rank {len(shape)} {shape}")
    if shape[-1] != n_features:
        raise ValueError(f"{what} has D={shape[-1]} features but the model has D={n_features}")
    if shape[-2] < 1:
        raise ValueError(f"{what} has no time steps (T=0)")
    check_float_dtype(what, obs)


def check_lengths(lengths, obs_shape, *, what: str = "obs", values: bool = True):
    """Validate the integer dtype, shape and (unless ``values=False``) range of ``lengths``
    against ``obs``.

    ``obs_shape`` is ``[*S, T, D]``; lengths broadcast against ``S``. Returns nothing; raises.
    """
    t = obs_shape[-2]
    if lengths is None:
        return
    ls = tuple(np.shape(lengths))
    s = tuple(obs_shape[:-2])
    try:
        full = np.broadcast_shapes(ls, s)
    except ValueError:
        raise ValueError(f"lengths of shape {ls} do not broadcast against the sequence axes {s} of {what}") from None
    if len(ls) > len(s) or full != s:
        raise ValueError(f"lengths of shape {ls} must broadcast to the sequence axes {s} of {what}")
    if not values:  # the dtype only (read from the array, not its data)
        if np.dtype(lengths.dtype).kind not in "iu":
            raise TypeError(f"lengths must be integers, got array of {np.dtype(lengths.dtype)}")
        return
    h = check_int_array("lengths", lengths)
    if h is not None and h.size and (np.any(h < 1) or np.any(h > t)):
        raise ValueError(f"lengths must lie in 1..T={t}, got min {h.min()} max {h.max()}")


def check_obs_values(obs, lengths, work_dtype, what: str = "obs") -> None:
    """Finite, and within what ``work_dtype`` scores reliably, on the frames ``lengths`` covers.

    Reads the values: a ``jax.Array`` is copied to the host (and waited for). The engine's pure
    functions run it only on data that is on the host already (NumPy arrays, lists); the
    boundaries (the estimator, the online estimator, the datasets) run it on what they are
    given. Call it yourself to check device data before a pure function. Skipped for tracers.
    """
    if not is_concrete(obs) or (lengths is not None and not is_concrete(lengths)):
        return
    h = np.asarray(obs)
    if lengths is None:
        valid = np.ones(h.shape[:-1], bool)
    else:
        t = h.shape[-2]
        valid = np.arange(t) < np.broadcast_to(np.asarray(lengths), h.shape[:-2])[..., None]
    with np.errstate(invalid="ignore"):
        frames_ok = np.all(np.isfinite(h), axis=-1)
    if np.any(valid & ~frames_ok):
        where = "" if lengths is None else " inside the sequence lengths"
        raise ValueError(f"{what} contains NaN/inf values{where}")
    limit = magnitude_limit(work_dtype)
    big = np.max(np.abs(np.where(valid[..., None], h, 0.0)), initial=0.0)
    if big > limit:
        raise ValueError(
            f"{what} holds values up to {big:.3g}, beyond what {np.dtype(work_dtype).name} scores reliably "
            f"(|x| <= {limit:.3g}); rescale the data (e.g. other units) or enable float64 (jax_enable_x64)"
        )


def check_scores_finite(log_lik, what: str = "obs") -> None:
    """A finite log-likelihood is the only possible exact answer: a non-finite one is round-off.

    Reads the values (a blocking copy of a ``jax.Array`` to the host): the engine's pure
    functions run it only on calls with host data (NumPy ``obs``), the boundaries (the
    estimator, ``baum_welch(devices=...)``) always. Call it yourself on device scores where you
    want the check and can afford the wait. Skipped for tracers.
    """
    if not is_concrete(log_lik):
        return
    h = np.asarray(log_lik)
    if not np.all(np.isfinite(h)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(h))[0])
        raise ValueError(
            f"{what}: the log-likelihood of entry {idx} is not representable in {h.dtype} (the data lie too far "
            f"from the model); rescale the data or enable float64 (jax_enable_x64)"
        )
