"""sim: MuJoCo MJX simulation of MS DanceR dancing with a synthetic human leader.

Public entry points: :func:`simulate` (and its first step, :func:`plan_worlds`, which returns
a :class:`WorldPlan`), :data:`SUBJECTS`, :class:`Subject`, :func:`sample_subjects`;
:mod:`sim.distributed` runs one simulation over several processes. Depends on ``danceestim``
(Knowledge, the dataset type); never the reverse.

The names are imported on first use: ``import sim`` (or ``import sim.distributed``) runs no
JAX computation, so :func:`sim.distributed.initialize` can still start ``jax.distributed``
after it (``sim.human`` computes constants with JAX when it is imported).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__all__ = ["simulate", "plan_worlds", "WorldPlan", "SUBJECTS", "Subject", "sample_subjects"]

_HOME = {"simulate": "sim.rollout", "plan_worlds": "sim.rollout", "WorldPlan": "sim.rollout",
         "SUBJECTS": "sim.human", "Subject": "sim.human", "sample_subjects": "sim.human"}
_SUBMODULES = ("controller", "distributed", "human", "model", "rollout")

if TYPE_CHECKING:
    from sim.human import SUBJECTS, Subject, sample_subjects
    from sim.rollout import WorldPlan, plan_worlds, simulate


def __getattr__(name: str):
    if name in _HOME:
        value = getattr(importlib.import_module(_HOME[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"sim.{name}")
    raise AttributeError(f"module 'sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | set(_SUBMODULES))
