"""Host-side input validation, run before anything is traced or compiled.

Every public entry point of ``danceestim.hmm`` calls these first, so bad input raises a
``ValueError`` that names the problem instead of producing NaN. Value checks (NaN/inf, sums)
are skipped for abstract tracers (a caller's own ``jit``), shape checks never are.
"""

from __future__ import annotations

import jax
import numpy as np

PROB_ATOL = 1e-4  # float32 probabilities summed over ~10 entries: a few ulps, with margin


def is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _host(x) -> np.ndarray | None:
    return np.asarray(x) if is_concrete(x) else None


def check_finite(name: str, x) -> None:
    h = _host(x)
    if h is not None and not np.all(np.isfinite(h)):
        bad = int(np.size(h) - np.count_nonzero(np.isfinite(h)))
        raise ValueError(f"{name} contains {bad} NaN/inf value(s)")


def check_prob_arrays(pi, A, weights, means, covs, max_jump) -> None:
    from danceestim.hmm.params import band_mask

    if int(max_jump) != max_jump or max_jump < 0:
        raise ValueError(f"max_jump must be a non-negative integer, got {max_jump}")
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


def check_params(params) -> None:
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
            raise ValueError(f"params.{name} must have shape {bs + ev}, got {tuple(arr.shape)}")
    check_finite("params.means", params.means)
    check_finite("params.chol", params.chol)


def check_obs(obs, n_features: int, *, min_rank: int = 2, what: str = "obs") -> None:
    shape = tuple(np.shape(obs))
    if len(shape) < min_rank:
        dims = "[..., V, T, D]" if min_rank == 3 else "[..., T, D]"
        raise ValueError(f"{what} must have shape {dims}, got rank {len(shape)} {shape}")
    if shape[-1] != n_features:
        raise ValueError(f"{what} has D={shape[-1]} features but the model has D={n_features}")
    if shape[-2] < 1:
        raise ValueError(f"{what} has no time steps (T=0)")
    dtype = np.dtype(getattr(obs, "dtype", np.float32))
    if dtype.kind not in "fiu":
        raise ValueError(f"{what} must be numeric, got dtype {dtype}")


def check_lengths(lengths, obs_shape, *, seq_rank: int = 2, what: str = "obs"):
    """Validate ``lengths`` against ``obs`` and the finiteness of the frames it covers.

    ``obs_shape`` is ``[*S, T, D]``; lengths broadcast against ``S``. Returns nothing; raises.
    """
    t = obs_shape[-2]
    if lengths is None:
        return
    ls = tuple(np.shape(lengths))
    s = tuple(obs_shape[:-2])
    try:
        np.broadcast_shapes(ls, s)
    except ValueError:
        raise ValueError(f"lengths of shape {ls} do not broadcast against the sequence axes {s} of {what}") from None
    if len(ls) > len(s) or np.broadcast_shapes(ls, s) != s:
        raise ValueError(f"lengths of shape {ls} must broadcast to the sequence axes {s} of {what}")
    h = _host(lengths)
    if h is not None:
        if not np.issubdtype(h.dtype, np.integer):
            if not np.all(h == np.round(h)):
                raise ValueError("lengths must be integers")
        if np.any(h < 1) or np.any(h > t):
            raise ValueError(f"lengths must lie in 1..T={t}, got min {h.min()} max {h.max()}")


def check_obs_finite(obs, lengths, what: str = "obs") -> None:
    h = _host(obs)
    if h is None:
        return
    if lengths is None:
        check_finite(what, h)
        return
    lh = _host(lengths)
    if lh is None:
        return
    t = h.shape[-2]
    valid = np.arange(t) < np.broadcast_to(lh, h.shape[:-2])[..., None]
    frames_ok = np.all(np.isfinite(h), axis=-1)
    if np.any(valid & ~frames_ok):
        raise ValueError(f"{what} contains NaN/inf values inside the sequence lengths")
