"""Host-level dispatch over the local devices, shared by the fit's chunks
(:func:`danceestim.hmm.learning.baum_welch`) and the Calculator's window slices
(:func:`danceestim.calculator.tails_for_windows`): the device list argument, and calls made
side by side from worker threads under the caller's JAX settings."""

from __future__ import annotations

import concurrent.futures
import contextlib
from collections.abc import Callable, Sequence

import jax


def local(devices: Sequence[jax.Device] | None) -> list[jax.Device]:
    """``devices`` as a list (default: every local device); a clear error for anything else."""
    devices = jax.local_devices() if devices is None else list(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise TypeError(f"devices must be a non-empty sequence of jax.Device, got {devices!r}")
    return devices


def _callers_config():
    """``f(fn, *args)`` that calls ``fn(*args)`` under this thread's JAX settings (x64, the
    default matmul precision, dtype promotion, disable_jit), which a worker thread would
    otherwise not see: a float64 fit would come back float32."""
    x64 = jax.config.jax_enable_x64
    precision = jax.config.jax_default_matmul_precision
    promotion = jax.config.jax_numpy_dtype_promotion
    no_jit = jax.config.jax_disable_jit

    def call(fn, *args):
        with contextlib.ExitStack() as stack:
            stack.enter_context(jax.enable_x64(x64))
            stack.enter_context(jax.numpy_dtype_promotion(promotion))
            stack.enter_context(jax.disable_jit(no_jit))
            if precision is not None:
                stack.enter_context(jax.default_matmul_precision(precision))
            return fn(*args)

    return call


def side_by_side(fn: Callable, calls: Sequence[tuple]) -> list:
    """``[fn(*args) for args in calls]``, each from its own worker thread under the caller's
    JAX settings. A program not yet compiled for a call's device compiles in that thread, so
    the devices' compiles run side by side, not one after another (JAX's configuration
    contexts are per thread: the workers re-enter the caller's)."""
    in_callers_config = _callers_config()
    with concurrent.futures.ThreadPoolExecutor(max(len(calls), 1)) as pool:
        return list(pool.map(lambda args: in_callers_config(fn, *args), calls))
