"""Process set-up for applications (the CLI, benchmarks, tests): XLA flags, set on request.

``import danceestim`` changes no global state; an application that wants the project's flags
calls :func:`configure_xla` *before* JAX runs its first computation (flags are read when the
backend starts):

* ``--xla_force_host_platform_device_count=<n>``: n host devices, so the simulator can split
  worlds over the CPU cores with ``shard_map``;
* ``--xla_cpu_enable_concurrency_optimized_scheduler=false``: a precaution against a deadlock
  (all threads idle in futex) seen with jax 0.10 on small CPU machines when EM is vmapped
  over many models.

A flag the user already put in ``XLA_FLAGS`` is never overridden.
"""

from __future__ import annotations

import os
import warnings

__all__ = ["configure_xla"]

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
        try:
            from jax._src import xla_bridge

            started = xla_bridge.backends_are_initialized()
        except Exception:  # noqa: BLE001 -- private API; only used for a warning
            started = False
        if started:
            warnings.warn("configure_xla called after JAX started: the new XLA flags take effect in new processes only",
                          RuntimeWarning, stacklevel=2)
        os.environ["XLA_FLAGS"] = " ".join([flags] + extra).strip()
    return os.environ.get("XLA_FLAGS", "")
