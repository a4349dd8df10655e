"""Compile counts: the XLA programs a process built, from ``jax.monitoring``.

Imports JAX; :mod:`experiments.runs` loads it on first use.
"""

from __future__ import annotations

from typing import Any

import jax

BACKEND_COMPILE = "backend_compile"
"""``jax.monitoring`` reports every XLA program a process builds under an event whose name
contains this (``/jax/core/compile/backend_compile_duration``), loads from the persistent
compilation cache included; ``/jax/compilation_cache/cache_hits`` counts the loads."""
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_TOTALS = {"programs": 0, "cache_hits": 0, "seconds": 0.0}
_LISTENING = False


def _on_duration(event: str, duration: float, **_) -> None:
    if BACKEND_COMPILE in event:
        _TOTALS["programs"] += 1
        _TOTALS["seconds"] += float(duration)


def _on_event(event: str, **_) -> None:
    if event == _CACHE_HIT:
        _TOTALS["cache_hits"] += 1


class CompileCount:
    """The XLA programs this process built since the count started, from ``jax.monitoring``
    (listeners registered once per process: JAX has no public way to remove them)."""

    def __init__(self):
        global _LISTENING
        if not _LISTENING:
            jax.monitoring.register_event_duration_secs_listener(_on_duration)
            jax.monitoring.register_event_listener(_on_event)
            _LISTENING = True
        self._start = dict(_TOTALS)

    def so_far(self) -> dict[str, Any]:
        """``{"compiled", "loaded_from_cache", "compile_s"}``: programs XLA compiled, programs
        read from the persistent cache, and the seconds both took."""
        programs = _TOTALS["programs"] - self._start["programs"]
        hits = _TOTALS["cache_hits"] - self._start["cache_hits"]
        return {"compiled": programs - hits, "loaded_from_cache": hits,
                "compile_s": round(_TOTALS["seconds"] - self._start["seconds"], 3)}
