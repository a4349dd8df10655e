"""How a process that runs an experiment is set up: one function, :func:`set_up_process`.

Every entry point that owns its process calls it once its command line is parsed, before JAX
starts: the ``danceestim`` script (``experiments.cli.main``, every command) and ``python -m``
of each experiment module with a ``__main__`` block (``experiments.cli``,
``experiments.demo``, ``experiments.calibrate``). Called in-process (the tests, a notebook),
the commands leave the process's JAX set-up alone.

1. XLA flags (:func:`danceestim.runtime.configure_xla`): one host device per CPU core, at most
   :data:`MAX_HOST_DEVICES`, so the simulator splits worlds over the cores, and the scheduler
   deadlock precaution;
2. JAX's persistent compilation cache (:func:`experiments.compile_cache.use_compile_cache`),
   off with ``--no-compile-cache``.

Imports: the standard library, ``danceestim.runtime`` and ``experiments.compile_cache`` (JAX
only inside :func:`set_up_process`, through ``use_compile_cache``).
"""

from __future__ import annotations

import os

from danceestim.experiments.compile_cache import use_compile_cache
from danceestim.runtime import configure_xla

__all__ = ["MAX_HOST_DEVICES", "set_up_process"]

MAX_HOST_DEVICES = 8
"""The most host devices an experiment process asks for (one per CPU core up to this)."""


def set_up_process(*, compile_cache: bool = True) -> str | None:
    """Set this process up for an experiment (before JAX starts): the XLA flags, then the
    compilation cache (``compile_cache`` False: off). Returns the cache folder, or None where
    the cache stays off."""
    configure_xla(host_devices=min(os.cpu_count() or 1, MAX_HOST_DEVICES))
    return use_compile_cache(enabled=compile_cache)
