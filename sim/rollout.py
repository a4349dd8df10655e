"""The simulator's rollout names under one module, for code that imports them from ``sim.rollout``.

A facade: nothing is defined here. Each name lives in the module of its job, where new code
imports it from:

* :mod:`sim.plan`: :class:`WorldPlan`, :func:`plan_worlds`, ``PLAN_CHUNK``, the ``Subjects``
  and ``Sequences`` annotations;
* :mod:`sim.physics`: :func:`run_worlds` (the open loop over a batch of worlds);
* :mod:`sim.closed_loop`: :func:`run_closed_worlds`, :class:`ClosedLoop`, :class:`ClosedOut`,
  ``ON_ERROR`` and the detector's ``DETECT_FORCE_N``, ``DETECT_ARM_S``, ``DETECT_DISARM_S``;
* :mod:`sim.parallel`: ``XLA_CPU_OPTIONS``, ``LOCAL_BATCH``;
* :mod:`sim.simulation`: :func:`simulate`, :func:`closed_loop_summary`, ``TAIL_S``,
  ``BUCKET_S``, ``BACKENDS``;
* the package: ``SIM_VERSION``.

Imports: those modules only.
"""

from __future__ import annotations

from danceestim.sim import SIM_VERSION
from danceestim.sim.closed_loop import (
    DETECT_ARM_S,
    DETECT_DISARM_S,
    DETECT_FORCE_N,
    ON_ERROR,
    ClosedLoop,
    ClosedOut,
    run_closed_worlds,
)
from danceestim.sim.parallel import LOCAL_BATCH, XLA_CPU_OPTIONS
from danceestim.sim.physics import run_worlds
from danceestim.sim.plan import PLAN_CHUNK, Sequences, Subjects, WorldPlan, plan_worlds
from danceestim.sim.simulation import BACKENDS, BUCKET_S, TAIL_S, closed_loop_summary, simulate

__all__ = [
    "BACKENDS",
    "BUCKET_S",
    "DETECT_ARM_S",
    "DETECT_DISARM_S",
    "DETECT_FORCE_N",
    "LOCAL_BATCH",
    "ON_ERROR",
    "PLAN_CHUNK",
    "SIM_VERSION",
    "TAIL_S",
    "XLA_CPU_OPTIONS",
    "ClosedLoop",
    "ClosedOut",
    "Sequences",
    "Subjects",
    "WorldPlan",
    "closed_loop_summary",
    "plan_worlds",
    "run_closed_worlds",
    "run_worlds",
    "simulate",
]
