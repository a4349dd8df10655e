"""danceestim.sim (the ``sim/`` folder): MuJoCo MJX simulation of MS DanceR dancing with a synthetic human leader.

Public entry points: :func:`simulate` (and its first step, :func:`plan_worlds`, which returns
a :class:`WorldPlan`), :data:`SUBJECTS`, :class:`Subject`, :func:`sample_subjects`;
:mod:`sim.distributed` runs one simulation over several processes. Depends on ``danceestim``
(Knowledge, the dataset type); never the reverse.

Its modules, each importing only those above it:

* :mod:`sim.model` (the MJCF, its geometry), :mod:`sim.controller` (coupling, Motion
  Generator), :mod:`sim.human` (leaders, their trials and hand motion);
* :mod:`sim.plan`: every world of a simulation and its trial parameters;
* :mod:`sim.parallel`: compile options and the split of a batch over devices and processes;
* :mod:`sim.physics`: the 1 kHz step, one world's open-loop rollout, batches, native MuJoCo;
* :mod:`sim.closed_loop`: the robot deciding online inside the rollout;
* :mod:`sim.simulation`: :func:`simulate` (chunks, the Dataset) and ``closed_loop_summary``;
* :mod:`sim.rollout`: the names of the last five under one module, for code importing them
  from there; :mod:`sim.distributed`: processes (imports only this package's ``__init__``).

The names are imported on first use: ``from danceestim import sim`` (or ``danceestim.sim.distributed``) runs no
JAX computation, so :func:`sim.distributed.initialize` can still start ``jax.distributed``
after it (``sim.human`` computes constants with JAX when it is imported).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__all__ = ["SIM_VERSION", "SUBJECTS", "Subject", "WorldPlan", "plan_worlds", "sample_subjects", "simulate"]

SIM_VERSION = 3
"""Version of what the simulator computes from a key (the dances, not the file layout): 2 = each
dance starts with a lead-in measure before ``boundaries[0]``, the leader turns his frame about
his own axis, vague leads are the mean of the candidates' leads, the stiffer Motion Generator
and the calibrated subjects; 3 = a batch smaller than ``chunk_size`` runs padded to a bucket
width (:func:`sim.simulation.chunk_width`), which moves its forces by float32 round-off.
Stored in ``Dataset.meta["sim_version"]``."""

_HOME = {"simulate": "danceestim.sim.simulation", "plan_worlds": "danceestim.sim.plan",
         "WorldPlan": "danceestim.sim.plan", "SUBJECTS": "danceestim.sim.human", "Subject": "danceestim.sim.human",
         "sample_subjects": "danceestim.sim.human"}
_SUBMODULES = ("closed_loop", "controller", "distributed", "human", "model", "parallel", "physics", "plan", "rollout",
               "simulation")

if TYPE_CHECKING:
    from danceestim.sim.human import SUBJECTS, Subject, sample_subjects
    from danceestim.sim.plan import WorldPlan, plan_worlds
    from danceestim.sim.simulation import simulate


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
