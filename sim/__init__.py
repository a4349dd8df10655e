"""danceestim.sim (the ``sim/`` folder): MuJoCo MJX simulation of MS DanceR dancing with a synthetic human leader.

Public entry points: :func:`simulate` (and its first step, :func:`plan_worlds`, which returns
a :class:`WorldPlan`), :data:`SUBJECTS`, :class:`Subject`, :func:`sample_subjects`;
:mod:`sim.distributed` runs one simulation over several processes. Depends on ``danceestim``
(Knowledge, the dataset type); never the reverse.

The names are imported on first use: ``from danceestim import sim`` (or ``danceestim.sim.distributed``) runs no
JAX computation, so :func:`sim.distributed.initialize` can still start ``jax.distributed``
after it (``sim.human`` computes constants with JAX when it is imported).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__all__ = ["simulate", "plan_worlds", "WorldPlan", "SUBJECTS", "Subject", "sample_subjects", "SIM_VERSION"]

SIM_VERSION = 2
"""Version of what the simulator computes from a key (the dances, not the file layout): 2 = each
dance starts with a lead-in measure before ``boundaries[0]``, the leader turns his frame about
his own axis, vague leads are the mean of the candidates' leads, the stiffer Motion Generator
and the calibrated subjects (issue 13). Stored in ``Dataset.meta["sim_version"]``."""

_HOME = {"simulate": "danceestim.sim.rollout", "plan_worlds": "danceestim.sim.rollout", "WorldPlan": "danceestim.sim.rollout",
         "SUBJECTS": "danceestim.sim.human", "Subject": "danceestim.sim.human", "sample_subjects": "danceestim.sim.human"}
_SUBMODULES = ("controller", "distributed", "human", "model", "rollout")

if TYPE_CHECKING:
    from danceestim.sim.human import SUBJECTS, Subject, sample_subjects
    from danceestim.sim.rollout import WorldPlan, plan_worlds, simulate


def __getattr__(name: str):
    if name in _HOME:
        value = getattr(importlib.import_module(_HOME[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"danceestim.sim.{name}")
    raise AttributeError(f"module 'danceestim.sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | set(_SUBMODULES))
