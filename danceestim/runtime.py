"""Process set-up for applications (the CLI, benchmarks, tests): XLA flags, set on request.

``import danceestim`` changes no global state; an application that wants the project's flags
calls :func:`configure_xla` *before* JAX runs its first computation (flags are read when the
backend starts):

* ``--xla_force_host_platform_device_count=<n>``: n host devices, so the simulator can split
  worlds over the CPU cores with ``shard_map``;
* ``--xla_cpu_enable_concurrency_optimized_scheduler=false``: a precaution against a deadlock
  (all threads idle in futex) seen with jax 0.10 on small CPU machines when EM is vmapped
  over many models.

A flag the user already put in ``XLA_FLAGS`` is never overridden. :func:`backends_started`
tells whether it is too late for flags (and for ``jax.distributed.initialize``).
"""

from __future__ import annotations

import os
import sys
import warnings

__all__ = ["backends_started", "configure_xla"]

_SCHEDULER = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def configure_xla(host_devices: int | None = None) -> str:
    """Add the project's XLA flags to ``XLA_FLAGS`` (unless set); returns the resulting value.

    Args:
        host_devices: number of host (CPU) devices; ``None`` leaves the device count alone.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    extra = []
    if "xla_cpu_enable_concurrency_optimized_scheduler" not in flags:
        extra.append(_SCHEDULER)
    if host_devices is not None and "xla_force_host_platform_device_count" not in flags:
        extra.append(f"--xla_force_host_platform_device_count={int(host_devices)}")
    if extra:
        if backends_started():
            warnings.warn("configure_xla called after JAX started: the new XLA flags take effect in new processes only",
                          RuntimeWarning, stacklevel=2)
        os.environ["XLA_FLAGS"] = " ".join([flags] + extra).strip()
    return os.environ.get("XLA_FLAGS", "")


def backends_started() -> bool | None:
    """Whether JAX has started its backends in this process (after which XLA flags, the CPU
    device count and ``jax.distributed.initialize`` no longer take effect); ``None``: this JAX
    version gives no way to tell.

    JAX has no public API for this question (``jax.extend.backend.backends()`` answers it by
    starting them), so this is the one place that reads a private name:
    ``jax._src.xla_bridge.backends_are_initialized``, the check ``jax.distributed.initialize``
    makes itself (checked with jax and jaxlib 0.10.2). Without ``jax`` imported nothing has
    started, and ``jax`` is not imported here.
    """
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        check = xla_bridge.backends_are_initialized
    except (ImportError, AttributeError):
        return None
    return bool(check())
