"""How a process that runs an experiment is set up: one function, :func:`set_up_process`.

Every entry point that owns its process calls it once its command line is parsed, before JAX
starts: the ``danceestim`` script (``experiments.cli.main``, every command) and ``python -m``
of each experiment module with a ``__main__`` block (``experiments.cli``,
``experiments.demo``, ``experiments.calibrate``). Called in-process (the tests, a notebook),
the commands leave the process's JAX set-up alone.

It is :func:`danceestim.setup` (one host device per core, the scheduler flag, the persistent
compilation cache; ``--no-compile-cache`` turns the cache off), the call a script or notebook
makes, with its warnings printed as the command line's one-line ``danceestim: warning:``.

Imports: the standard library and ``danceestim.runtime``.
"""

from __future__ import annotations

import sys
import warnings

from danceestim import runtime

__all__ = ["set_up_process"]


def set_up_process(*, compile_cache: bool = True) -> str | None:
    """Set this process up for an experiment (before JAX starts): :func:`danceestim.setup`
    with every core a host device (``compile_cache`` False: the cache off). Returns the cache
    folder, or None where the cache stays off."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        done = runtime.setup(host_devices="auto", compile_cache=compile_cache)
    for w in caught:
        print(f"danceestim: warning: {w.message}", file=sys.stderr, flush=True)
    return done.compile_cache
